//! # sagnac-engine
//!
//! Typed TOML pipelines of stages over Arrow tables. The engine knows nothing about gyros:
//! it parses pipeline files (keeping spans for errors), builds the stage graph, plans every
//! stage against its input schemas before any data is read, runs the graph on one rayon pool
//! and writes the results. Stages live in other crates and register through [`Registry`].

pub mod column;
pub mod config;
pub mod diagnostic;
pub mod error;
pub mod exec;
pub mod fan_in;
pub mod fan_in_run;
pub mod gather;
pub mod graph;
pub mod memory;
pub mod output;
pub mod owned_column;
pub mod plan;
pub mod plugin;
pub mod registry;
pub mod repeat;
pub mod results_dir;
pub mod runner;
pub mod schema;
pub mod shard;
pub mod stage;
pub mod store;
pub mod table;

pub use config::{PipelineConfig, StageParams};
pub use diagnostic::{Diagnostic, Diagnostics};
pub use error::{ParamError, PlanError, RunError, StageError};
pub use registry::{
    ParamDoc, PortDoc, Registry, StageDoc, StageFactory, TypedFactory, parse_params,
};
pub use stage::{CreateCtx, ExecCtx, Needs, Stage, StagePlan};
pub use table::Table;
