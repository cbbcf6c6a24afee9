//! Estimation of unknown parameters from tables of measurements and their regressors:
//! recursive least squares (methods.md 3.0).

pub mod rls;
pub mod spread;

#[cfg(test)]
mod rls_tests;
