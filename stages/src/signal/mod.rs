//! Per-sample and block signal processing.

pub mod average;
pub mod detrend;
pub mod gaps;
pub mod harmonic_fit;
pub mod revolution;
pub mod revolution_rows;
pub mod scale;
pub mod spectrum;
pub mod sync;

#[cfg(test)]
pub(crate) mod rotation_tests;
#[cfg(test)]
pub(crate) mod test_stage;
