//! Stages that report on results: comparisons between runs.

pub mod compare;
