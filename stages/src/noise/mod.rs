//! Noise analysis: Allan deviation and the 5-term model fit.

pub mod allan;
pub mod allan_fit;

#[cfg(test)]
mod allan_fit_tests;
