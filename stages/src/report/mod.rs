//! Report output: the `plot` stage and what it draws with.

pub mod axis;
pub mod decimate;
pub mod figure;
pub mod font;
pub mod plot;
#[cfg(test)]
mod plot_tests;
pub mod png;
pub mod render;
