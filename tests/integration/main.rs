//! The one integration-test harness: tests through the real `sagnac` binary and through the
//! library on simulated recordings.

mod alignment_experiment;
mod alignment_study;
mod arw_dithered;
mod arw_rate_biased;
mod calibration_3step;
mod calibration_study;
mod cli_inspect;
mod cli_run;
mod cli_validate;
mod cluster_docs;
mod common;
mod compare_modes;
mod fan_in;
mod navigate;
mod navigation_check;
mod object_store;
mod plot;
mod plugins;
mod robust_arw_study;
mod scale_factor_vs_rate;
mod shard;
