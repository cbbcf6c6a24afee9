//! Stages that report on results: comparisons between runs, and the `plot` stage with what it
//! draws with.

pub mod axis;
pub mod compare;
pub mod decimate;
pub mod figure;
pub mod font;
pub mod plot;
#[cfg(test)]
mod plot_tests;
pub mod png;
pub mod render;
pub mod unpivot;
