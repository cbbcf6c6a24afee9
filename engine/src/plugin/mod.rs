//! Custom stages as plugins: a stage type in another crate, built as a `cdylib`, loaded at run
//! time and used in pipelines like a built-in.
//!
//! - [`abi`]: the C ABI (`#[repr(C)]` types, function pointers, the Arrow C Data and Stream
//!   Interfaces) and its version.
//! - [`sdk`]: the plugin side; authors implement [`crate::Stage`] and export factories with
//!   [`crate::export_plugin!`].
//! - [`host`]: the loader and the wrappers that make plugin stages ordinary registry entries.
//!
//! A table crosses as one Arrow C stream of record batches (each batch a struct array); units
//! and the sample rate travel in the field and schema metadata. Buffers are shared, not copied.

pub mod abi;
pub mod host;
pub mod sdk;
mod stream;
mod wire;

pub use abi::ABI_VERSION;
pub use host::{
    LoadedPlugin, PluginLoadError, load, load_into, register_plugin, with_pipeline_plugins,
};

#[cfg(test)]
mod tests;
