//! # sagnac-stages
//!
//! Every built-in stage of sagnac: reading and writing recordings, the simulator, unit scaling,
//! block averaging, the overlapping Allan deviation and the 5-term Allan fit. The numeric
//! work lives in [`kernels`] as plain slice functions; the stage modules adapt them to Arrow
//! tables and typed parameters.

pub mod kernels;
