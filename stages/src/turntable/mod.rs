//! Dual-axis turntable procedures: scale factor versus rate (methods.md 2).

pub mod scale_factor;

#[cfg(test)]
mod scale_factor_tests;
