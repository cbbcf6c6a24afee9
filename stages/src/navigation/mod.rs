//! Navigation from compensated increments: strapdown mechanization (methods.md 3.0, 10.1).

pub mod alignment_fit;
pub mod coarse_align;
pub mod errors;
pub mod fine_align;
pub mod setup;
pub mod strapdown;

#[cfg(test)]
mod alignment_fit_tests;
#[cfg(test)]
mod coarse_align_tests;
#[cfg(test)]
mod fine_align_tests;
#[cfg(test)]
mod strapdown_tests;
