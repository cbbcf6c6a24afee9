//! Turntable angle jitter: a real motion of the inner axis that the gyros and the encoder both
//! see, over the whole record (the rest too: the servo holds the axis with the same jitter).
//!
//! The jitter angle is a first-order Gauss-Markov process with steady-state std `sigma` and
//! correlation time `tau`: `E[j(t) j(t + h)] = sigma^2 exp(-|h| / tau)`. Sampled at the sample
//! instants `k / fs` it is exactly the AR(1) sequence `j[k+1] = phi j[k] + q w[k]`,
//! `phi = exp(-dt / tau)`, `q = sigma sqrt(1 - phi^2)`, `w` white N(0, 1), started in the steady
//! state. It is generated in one sequential pass over a fixed grid before the chunk-parallel
//! kernel, so the output does not depend on the thread count. Between grid instants the angle
//! is linear (a constant jitter rate over each sample interval), so a gyro sample sees exactly
//! `j[n+1] - j[n]` and the profile stays piecewise quadratic. The grid extends beyond the
//! record where the delayed encoder instants `time - delay_s` fall outside `[0, T]`.

use super::noise::{normal, purpose, stream};

/// The jitter angle on the sample grid.
#[derive(Debug, Clone, PartialEq)]
pub struct TableJitter {
    /// Grid index of `angle_rad[0]`: `angle_rad[i]` is the jitter at `(first_index + i) / fs`
    /// (0 or negative: the grid starts at or before the record).
    pub first_index: i64,
    /// Sample rate of the grid, Hz.
    pub sample_rate_hz: f64,
    /// Jitter angle at the grid instants, rad.
    pub angle_rad: Vec<f64>,
}

impl TableJitter {
    /// Generates the jitter for a record of `rows` samples at `fs` whose encoder instants are
    /// `(n + 1) / fs - delay_s`: steady-state std `sigma_rad`, correlation time `tau_s`.
    pub(crate) fn generate(
        sigma_rad: f64,
        tau_s: f64,
        fs: f64,
        rows: usize,
        delay_s: f64,
        seed: u64,
    ) -> Self {
        let dt = 1.0 / fs;
        let lag = delay_s * fs;
        // Encoder instants span grid positions [1 - lag, rows - lag]; one spare instant on
        // each side keeps the interpolation inside the grid.
        let first_index = ((1.0 - lag).floor() as i64).min(0) - 1;
        let last_index = ((rows as f64 - lag).ceil() as i64).max(rows as i64) + 1;
        let len = (last_index - first_index + 1) as usize;
        let phi = (-dt / tau_s).exp();
        let q = sigma_rad * (-(-2.0 * dt / tau_s).exp_m1()).sqrt();
        let mut rng = stream(seed, purpose::TABLE_JITTER, 0);
        let mut x = sigma_rad * normal(&mut rng);
        let mut angle_rad = Vec::with_capacity(len);
        angle_rad.push(x);
        for _ in 1..len {
            x = phi * x + q * normal(&mut rng);
            angle_rad.push(x);
        }
        Self {
            first_index,
            sample_rate_hz: fs,
            angle_rad,
        }
    }

    /// Jitter at the sample instant `row / fs` (the start of sample interval `row`), rad.
    #[inline]
    pub(crate) fn at_row(&self, row: u64) -> f64 {
        self.angle_rad[(row as i64 - self.first_index) as usize]
    }

    /// Jitter at the (fractional) sample position `x = t fs`, linear between grid instants, rad.
    #[inline]
    pub(crate) fn at_position(&self, x: f64) -> f64 {
        let y = x - self.first_index as f64;
        let last = self.angle_rad.len() - 2;
        let i = (y.floor().max(0.0) as usize).min(last);
        let f = y - i as f64;
        let (a, b) = (self.angle_rad[i], self.angle_rad[i + 1]);
        a + f * (b - a)
    }

    /// Jitter at time `t` (s), deg: linear between grid instants, the end values held outside
    /// the grid.
    pub fn angle_deg_at(&self, t: f64) -> f64 {
        let x = (t * self.sample_rate_hz).clamp(self.first_index as f64, self.last_index() as f64);
        self.at_position(x).to_degrees()
    }

    /// Grid index of the last value.
    fn last_index(&self) -> i64 {
        self.first_index + self.angle_rad.len() as i64 - 1
    }
}
