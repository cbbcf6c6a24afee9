//! Per-sample and block signal processing.

pub mod average;
pub mod scale;
pub mod sync;
