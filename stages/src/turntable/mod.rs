//! Dual-axis turntable procedures: scale factor versus rate (methods.md 2), and the
//! compensation of the gyros and accelerometers with a calibration (methods.md 1.2, 10.5).

pub mod calibration;
pub mod compensate;
pub mod scale_factor;

#[cfg(test)]
mod scale_factor_tests;
