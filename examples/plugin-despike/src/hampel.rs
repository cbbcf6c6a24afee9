//! The despike kernel: a Hampel rule on plain slices, no Arrow.
//!
//! A sample is an outlier when it is further from the median of its window (`2h + 1` samples,
//! shifted inwards at the ends so it always holds `2h + 1`) than `threshold` robust standard
//! deviations, and further than `min_jump`. The robust standard deviation is taken over the
//! whole series, `1.4826 * median |x - local median|` (the median absolute deviation, scaled to a
//! Gaussian sigma), and never below the series' resolution.
//!
//! Both choices come from the data: gyro rates are pulse counts. At rest a channel reads mostly
//! 0 with an occasional 1 (Earth rate); almost every residual is exactly zero, so a window-local
//! MAD, or even the series-wide one, is zero and would flag every single count. The resolution,
//! the smallest step between consecutive samples that occurs at least three times (a lone
//! glitch makes at most two such steps), is one pulse there, and a spike must then be more than
//! `threshold` pulses off. For continuous data the resolution is negligible. Should both be
//! zero (a constant series with a few glitches), the mean absolute residual (`* 1.2533`, again a
//! Gaussian sigma) sets the scale.
//!
//! Only isolated outliers are replaced (by the local median): a serial-link glitch corrupts one
//! sample. Two or more outliers in a row are a real event (a step, a shock) or a longer fault
//! and are left alone, counted in [`Report::runs_kept`].

/// One replaced sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spike {
    /// Index in the series.
    pub index: usize,
    /// The value before despiking.
    pub value: f64,
    /// The local median that replaced it.
    pub replacement: f64,
}

/// What [`despike`] did to one series.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Report {
    pub spikes: Vec<Spike>,
    /// Runs of two or more consecutive outliers, left unchanged.
    pub runs_kept: usize,
    /// The robust standard deviation of the residuals the threshold applied to.
    pub sigma: f64,
    /// The series' resolution (see the module documentation).
    pub resolution: f64,
}

/// How to despike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rule {
    /// Samples on each side of the centre of a window.
    pub half_window: usize,
    /// Outlier threshold in robust standard deviations.
    pub threshold: f64,
    /// An outlier must also be further than this from its local median (series units).
    pub min_jump: f64,
}

/// MAD to Gaussian sigma: `1 / Phi^-1(3/4)`.
const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;
/// Mean absolute deviation to Gaussian sigma: `sqrt(pi / 2)`.
const MEAN_ABS_TO_SIGMA: f64 = 1.253_314_137_315_500_3;

/// The first index of the window of sample `i` in a series of `n`.
fn window_start(i: usize, n: usize, w: usize) -> usize {
    if n <= w {
        0
    } else {
        i.saturating_sub(w / 2).min(n - w)
    }
}

/// The median of `values` (reordered in place); the mean of the two middle values for an even
/// count.
fn median_in_place(values: &mut [f64]) -> f64 {
    let n = values.len();
    let mid = n / 2;
    let (lower, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    let m = *m;
    if n % 2 == 1 {
        m
    } else {
        let below = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (below + m)
    }
}

/// The median of each sample's window into `out`; `scratch` is reused between calls.
pub fn local_medians(x: &[f64], half_window: usize, scratch: &mut Vec<f64>, out: &mut Vec<f64>) {
    let n = x.len();
    let w = 2 * half_window + 1;
    out.clear();
    out.reserve(n);
    for i in 0..n {
        let start = window_start(i, n, w);
        let end = (start + w).min(n);
        scratch.clear();
        scratch.extend_from_slice(&x[start..end]);
        out.push(median_in_place(scratch));
    }
}

/// The smallest positive step between consecutive samples that occurs at least three times; 0
/// when there is none.
pub fn resolution(x: &[f64]) -> f64 {
    let mut steps: Vec<f64> = x
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .filter(|d| *d > 0.0 && d.is_finite())
        .collect();
    steps.sort_unstable_by(f64::total_cmp);
    steps
        .windows(3)
        .find(|w| w[0] == w[2])
        .map_or(0.0, |w| w[0])
}

/// Replaces isolated outliers in `x` by their local median and reports them.
pub fn despike(x: &mut [f64], rule: &Rule) -> Report {
    let n = x.len();
    if n < 3 {
        return Report::default();
    }
    let mut scratch = Vec::with_capacity(2 * rule.half_window + 1);
    let mut medians = Vec::new();
    local_medians(x, rule.half_window, &mut scratch, &mut medians);
    let residual: Vec<f64> = x.iter().zip(&medians).map(|(v, m)| (v - m).abs()).collect();
    let mut sorted = residual.clone();
    let resolution = resolution(x);
    let mut sigma = (MAD_TO_SIGMA * median_in_place(&mut sorted)).max(resolution);
    if sigma == 0.0 {
        sigma = MEAN_ABS_TO_SIGMA * residual.iter().sum::<f64>() / n as f64;
    }
    let limit = (rule.threshold * sigma).max(rule.min_jump);
    let outlier: Vec<bool> = residual.iter().map(|&r| r > limit).collect();
    let mut report = Report {
        sigma,
        resolution,
        ..Report::default()
    };
    let mut i = 0;
    while i < n {
        if !outlier[i] {
            i += 1;
            continue;
        }
        let run_end = (i..n).find(|&j| !outlier[j]).unwrap_or(n);
        if run_end - i == 1 {
            report.spikes.push(Spike {
                index: i,
                value: x[i],
                replacement: medians[i],
            });
            x[i] = medians[i];
        } else {
            report.runs_kept += 1;
        }
        i = run_end;
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// The obvious median: sort a copy.
    fn naive_median(v: &[f64]) -> f64 {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        if n % 2 == 1 {
            s[n / 2]
        } else {
            0.5 * (s[n / 2 - 1] + s[n / 2])
        }
    }

    #[test]
    fn local_medians_match_sorting_each_window() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut scratch = Vec::new();
        let mut out = Vec::new();
        for n in [1, 2, 5, 10, 11, 12, 57] {
            let x: Vec<f64> = (0..n)
                .map(|_| rng.random_range(-3.0..3.0_f64).round())
                .collect();
            for h in [1, 2, 5] {
                local_medians(&x, h, &mut scratch, &mut out);
                let w = 2 * h + 1;
                for (i, &median) in out.iter().enumerate() {
                    // The window of `i`: centred where possible, else the first or last `w`.
                    let (lo, hi) = if n <= w {
                        (0, n)
                    } else if i < h {
                        (0, w)
                    } else if i + h >= n {
                        (n - w, n)
                    } else {
                        (i - h, i + h + 1)
                    };
                    assert_eq!(median, naive_median(&x[lo..hi]), "n {n} h {h} i {i}");
                }
            }
        }
    }

    #[test]
    fn finds_exactly_the_injected_spikes_in_gaussian_noise() {
        // 200 000 samples of unit Gaussian noise with 50 spikes of +-30 sigma at least 20 samples
        // apart. At 6 robust sigmas the chance that any clean sample is flagged is about
        // 2e5 * 2e-9 = 4e-4, and a 30-sigma spike stays above 6 sigmas of its window's median
        // (moved by the spike by at most one order statistic, ~0.1 sigma) with certainty.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 200_000;
        let clean: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut x = clean.clone();
        let mut positions: Vec<usize> = Vec::new();
        while positions.len() < 50 {
            let p = rng.random_range(0..n);
            if positions.iter().all(|&q| q.abs_diff(p) > 20) {
                positions.push(p);
            }
        }
        positions.sort_unstable();
        for (k, &p) in positions.iter().enumerate() {
            x[p] += if k % 2 == 0 { 30.0 } else { -30.0 };
        }
        let rule = Rule {
            half_window: 5,
            threshold: 6.0,
            min_jump: 0.0,
        };
        let report = despike(&mut x, &rule);
        let found: Vec<usize> = report.spikes.iter().map(|s| s.index).collect();
        assert_eq!(found, positions);
        assert_eq!(report.runs_kept, 0);
        // The scale is 1.4826 * MAD of the residuals from the local medians (oracle: sorted
        // windows). It sits below the residual's standard deviation sqrt(1 - pi/22) = 0.93
        // because a sample is its own window's median with probability 1/11 (residual 0).
        let mut residual: Vec<f64> = (0..n)
            .map(|i| {
                let lo = i.saturating_sub(5).min(n - 11);
                (x[i] - naive_median(&x[lo..lo + 11])).abs()
            })
            .collect();
        let oracle = MAD_TO_SIGMA * naive_median(&residual);
        residual.clear();
        assert!(
            (report.sigma - oracle).abs() < 1e-3,
            "sigma {} vs {oracle}",
            report.sigma
        );
        assert!(
            report.sigma > 0.8 && report.sigma < 0.93,
            "sigma {}",
            report.sigma
        );
        for (i, (a, b)) in x.iter().zip(&clean).enumerate() {
            if !positions.contains(&i) {
                assert_eq!(a, b, "sample {i} changed");
            }
        }
    }

    #[test]
    fn steps_and_double_glitches_are_left_alone() {
        // A clean step and a two-sample glitch on a quantised series (mostly equal values, so
        // the series-wide MAD is zero and the mean-absolute fallback sets the scale).
        let mut x: Vec<f64> = (0..400).map(|i| if i < 200 { 0.0 } else { 5.0 }).collect();
        for i in (0..400).step_by(7) {
            x[i] += 1.0;
        }
        x[100] = 80.0;
        x[300] = 90.0;
        x[301] = 90.0;
        let before = x.clone();
        let rule = Rule {
            half_window: 5,
            threshold: 6.0,
            min_jump: 0.0,
        };
        let report = despike(&mut x, &rule);
        assert_eq!(report.spikes.len(), 1, "{report:?}");
        assert_eq!(report.spikes[0].index, 100);
        assert_eq!(report.spikes[0].value, 80.0);
        assert_eq!(x[100], 0.0);
        assert_eq!(report.runs_kept, 1);
        for i in (0..400).filter(|&i| i != 100) {
            assert_eq!(x[i], before[i], "sample {i}");
        }
    }

    #[test]
    fn sparse_pulse_counts_are_not_spikes() {
        // A channel at rest: 0 pulses per sample, a 1 every 35 samples (Earth rate); the MAD is 0.
        let mut x: Vec<f64> = (0..10_000).map(|i| f64::from(i % 35 == 0)).collect();
        x[5000] = 7.0;
        x[7001] = 6.0;
        let rule = Rule {
            half_window: 5,
            threshold: 6.0,
            min_jump: 0.0,
        };
        let report = despike(&mut x, &rule);
        assert_eq!(report.resolution, 1.0);
        // 7 pulses off is more than 6 resolution steps; 6 is not.
        let found: Vec<usize> = report.spikes.iter().map(|s| s.index).collect();
        assert_eq!(found, [5000]);
        assert_eq!(resolution(&[0.0, 2.0, 0.0, 2.0, 2.5, 0.0]), 2.0);
        assert_eq!(resolution(&[0.0, 0.0, 9.0, 0.0]), 0.0);
    }

    #[test]
    fn min_jump_raises_the_bar() {
        let mut x = vec![0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let rule = Rule {
            half_window: 2,
            threshold: 3.0,
            min_jump: 5.0,
        };
        assert!(despike(&mut x, &rule).spikes.is_empty());
        let rule = Rule {
            min_jump: 2.0,
            ..rule
        };
        assert_eq!(despike(&mut x, &rule).spikes[0].index, 3);
    }
}
