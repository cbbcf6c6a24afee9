//! The three-step calibration of rate-biased RLGs on a dual-axis turntable (methods.md 3): the
//! error-model stages that turn a step's record into measurements and regressors for `rls`.

pub mod motion;
pub mod parameter_list;
pub mod rate;
pub mod update;
pub mod velocity;

#[cfg(test)]
mod rate_tests;
#[cfg(test)]
pub(crate) mod test_support;
#[cfg(test)]
mod update_tests;
#[cfg(test)]
mod velocity_tests;
