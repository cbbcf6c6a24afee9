//! Per-sample and block signal processing.

pub mod average;
pub mod detrend;
pub mod scale;
pub mod sync;

#[cfg(test)]
pub(crate) mod test_stage;
