//! Random streams and carried quantisation.
//!
//! Every random number comes from a `ChaCha8` stream keyed by the seed and selected by a
//! stream id (`purpose << 40 | index`), so the output does not depend on the thread count:
//! chunk-parallel work uses one stream per fixed-size chunk, sequential work (Gauss-Markov,
//! rate random walk, quantisation) one stream per sensor, the table jitter one stream.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Stream purposes.
pub(crate) mod purpose {
    /// Parameter draws (counter phases, harmonic phases, ...).
    pub const PARAMS: u64 = 1;
    /// Gyro white angle noise (per chunk).
    pub const GYRO_WHITE: u64 = 2;
    /// Accelerometer white velocity noise (per chunk).
    pub const ACC_WHITE: u64 = 3;
    /// Encoder noise (per chunk).
    pub const ENCODER: u64 = 4;
    /// Bias instability and rate random walk (per gyro).
    pub const GYRO_SLOW: u64 = 5;
    /// Random dropped rows.
    pub const DROPS: u64 = 6;
    /// Turntable angle jitter (one sequential stream).
    pub const TABLE_JITTER: u64 = 7;
    /// The dither's offset of each counter reading (per gyro).
    pub const DITHER: u64 = 8;
    /// Scale-factor offsets of the runs (one sequential stream).
    pub const SF_RUNS: u64 = 9;
    /// Phases of the turntable's encoder errors and wobble (one stream).
    pub const TABLE_ERRORS: u64 = 10;
}

pub(crate) fn stream(seed: u64, purpose: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((purpose << 40) | index);
    rng
}

#[inline]
pub(crate) fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// Carried quantisation: the counter keeps the fractional part `frac` in `[0, 1)` of the
/// accumulated input (in quanta), so `N_cum(t_k) = floor(phase + sum of increments)` and the
/// output of a step is `N_cum(t_k) - N_cum(t_{k-1})`. `x - floor(x)` is exact, so the only
/// rounding is that of `frac + increment` (relative 1e-16 of one increment, not accumulating
/// with the counter value).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Quantiser {
    frac: f64,
}

impl Quantiser {
    /// The fraction of a pulse carried, in `[0, 1)`.
    #[inline]
    pub fn fraction(self) -> f64 {
        self.frac
    }

    /// `phase` in `[0, 1)` quanta.
    pub fn new(phase: f64) -> Self {
        Self { frac: phase }
    }

    /// Adds `inc` quanta and returns the whole quanta completed.
    #[inline]
    pub fn step(&mut self, inc: f64) -> i64 {
        let x = self.frac + inc;
        let n = super::kernel::fast_floor(x);
        self.frac = x - n;
        n as i64
    }
}
