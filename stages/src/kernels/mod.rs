//! Pure numeric functions on slices: no Arrow, no I/O. Each is tested against a slow, obvious
//! oracle on seeded inputs and, where one exists, against published reference results.

pub mod alignment_fit;
pub mod allan;
pub mod allan_fit;
pub mod angle;
pub mod bartlett;
pub mod block_mean;
pub mod coarse_align;
pub mod delay;
pub mod fit_quality;
pub mod gap_fill;
pub mod harmonic_fit;
pub mod lost_samples;
pub mod motion;
pub mod phasor;
pub mod polynomial_trend;
pub mod quantisation_check;
pub mod random_walk_score;
pub mod rate_regressors;
pub mod revolution;
pub mod rls;
pub mod robust_ls;
pub mod rounding;
pub mod scale_factor;
pub mod scan;
pub mod schedule;
pub mod sensitivity;
pub mod simulate;
pub mod spectrum;
pub mod spread;
pub mod steady;
pub mod strapdown;
pub mod stretch;
pub mod weighted_sum;
