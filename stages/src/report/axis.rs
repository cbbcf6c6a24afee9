//! One plot axis: its range, its ticks and their labels, on a linear or a log10 scale.
//!
//! Plotters' own log coordinate labels every light grid line (2, 3, ... 9 per decade), which is
//! unreadable in a report; this scale labels decades (or 1-2-5 steps when the range is short)
//! and draws the rest as unlabelled grid lines.

use std::ops::Range;

use plotters::coord::ranged1d::{
    KeyPointHint, KeyPointWeight, NoDefaultFormatting, Ranged, ValueFormatter,
};

/// An axis range on a linear or log10 scale. `lo < hi`; on a log scale `lo > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    pub lo: f64,
    pub hi: f64,
    pub log: bool,
}

/// Fraction of the axis length left empty beyond the data on a linear axis, so that markers at
/// the extremes are not cut by the frame.
const LINEAR_PAD: f64 = 0.04;
/// The same on a log axis, as a fraction of the decades spanned.
const LOG_PAD: f64 = 0.03;
/// A log axis ends on a whole decade when that is at most this many decades beyond the data.
const LOG_SNAP_DECADES: f64 = 0.3;
/// Least distance from the data to a log axis' end when it snaps to a decade.
const LOG_EDGE_DECADES: f64 = 0.02;
/// Grid positions within a decade on a log axis.
const ALL_MANTISSAS: [f64; 9] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0];

impl Scale {
    /// The range that shows every value (non-finite values, and non-positive ones on a log
    /// scale, must have been removed by the caller; they are ignored here). `include_zero`
    /// makes a linear axis reach 0 (stems stand on it). Without values: a unit range.
    pub fn fit(values: impl IntoIterator<Item = f64>, log: bool, include_zero: bool) -> Self {
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            if v.is_finite() && (!log || v > 0.0) {
                min = min.min(v);
                max = max.max(v);
            }
        }
        if log {
            if min > max {
                return Self {
                    lo: 1.0,
                    hi: 10.0,
                    log,
                };
            }
            // Out to the next whole decade when that is close (Allan plots are usually drawn
            // so), else a little beyond the data: a decade of empty axis wastes the panel.
            let (lmin, lmax) = (min.log10(), max.log10());
            let span = (lmax - lmin).max(0.1);
            let pad = LOG_PAD * span;
            // Data on a decade itself is kept off the frame.
            let out_lo = (lmin - LOG_EDGE_DECADES).floor();
            let out_hi = (lmax + LOG_EDGE_DECADES).ceil();
            let lo = if lmin - out_lo <= LOG_SNAP_DECADES {
                out_lo
            } else {
                lmin - pad
            };
            let hi = if out_hi - lmax <= LOG_SNAP_DECADES {
                out_hi
            } else {
                lmax + pad
            };
            return Self {
                lo: 10f64.powf(lo),
                hi: 10f64.powf(hi),
                log,
            };
        }
        if include_zero {
            min = min.min(0.0);
            max = max.max(0.0);
        }
        if min > max {
            return Self {
                lo: 0.0,
                hi: 1.0,
                log,
            };
        }
        if min == max {
            let half = if min == 0.0 { 1.0 } else { min.abs() * 0.1 };
            return Self {
                lo: min - half,
                hi: max + half,
                log,
            };
        }
        let pad = (max - min) * LINEAR_PAD;
        // Stems stand on zero: no gap below the baseline.
        let lo = if include_zero && min == 0.0 {
            0.0
        } else {
            min - pad
        };
        let hi = if include_zero && max == 0.0 {
            0.0
        } else {
            max + pad
        };
        Self { lo, hi, log }
    }

    /// Where `v` lies along the axis, 0 at `lo` and 1 at `hi`.
    pub fn fraction(&self, v: f64) -> f64 {
        if self.log {
            (v.log10() - self.lo.log10()) / (self.hi.log10() - self.lo.log10())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        }
    }

    /// The labelled tick positions.
    pub fn major_ticks(&self) -> Vec<f64> {
        if self.log {
            let decades = self.hi.log10() - self.lo.log10();
            if decades <= 1.0 {
                return log_steps(self.lo, self.hi, &ALL_MANTISSAS, 1);
            }
            if decades <= 2.5 {
                return log_steps(self.lo, self.hi, &[1.0, 2.0, 5.0], 1);
            }
            // At most about eight labelled decades.
            let every = (decades / 8.0).ceil().max(1.0) as i32;
            return log_steps(self.lo, self.hi, &[1.0], every);
        }
        let step = self.linear_step();
        let first = (self.lo / step).ceil() as i64;
        let last = (self.hi / step).floor() as i64;
        (first..=last).map(|k| k as f64 * step).collect()
    }

    /// Unlabelled grid positions between the labelled ones.
    pub fn minor_ticks(&self) -> Vec<f64> {
        if self.log {
            let decades = self.hi.log10() - self.lo.log10();
            if decades > 8.0 {
                return Vec::new();
            }
            let majors = self.major_ticks();
            let all = log_steps(self.lo, self.hi, &ALL_MANTISSAS, 1);
            return all
                .into_iter()
                .filter(|v| !majors.iter().any(|m| (m / v - 1.0).abs() < 1e-9))
                .collect();
        }
        let step = self.linear_step() / 2.0;
        let first = (self.lo / step).ceil() as i64;
        let last = (self.hi / step).floor() as i64;
        (first..=last)
            .filter(|k| k % 2 != 0)
            .map(|k| k as f64 * step)
            .collect()
    }

    /// A 1, 2 or 5 times a power of ten that gives four to eight labelled ticks.
    fn linear_step(&self) -> f64 {
        let raw = (self.hi - self.lo) / 6.0;
        let p = 10f64.powf(raw.log10().floor());
        let m = raw / p;
        let nice = if m < 1.5 {
            1.0
        } else if m < 3.5 {
            2.0
        } else if m < 7.5 {
            5.0
        } else {
            10.0
        };
        nice * p
    }

    /// The text of the tick label at `v` (one of [`Scale::major_ticks`]).
    pub fn label(&self, v: f64) -> String {
        if self.log {
            return log_label(v);
        }
        let step = self.linear_step();
        let largest = self.lo.abs().max(self.hi.abs());
        if !(1e-3..1e6).contains(&largest) {
            return scientific(v, step);
        }
        if v.abs() < step * 1e-9 {
            return "0".into();
        }
        let decimals = (-step.log10().floor()).max(0.0) as usize;
        minus(&format!("{v:.decimals$}"))
    }
}

/// `m * 10^k` for every mantissa `m` in `mantissas` and every `every`-th decade `k`, within
/// `[lo, hi]` (with a little slack for rounding).
fn log_steps(lo: f64, hi: f64, mantissas: &[f64], every: i32) -> Vec<f64> {
    let first = lo.log10().floor() as i32;
    let last = hi.log10().ceil() as i32;
    let mut out = Vec::new();
    for k in first..=last {
        if k.rem_euclid(every) != 0 {
            continue;
        }
        for m in mantissas {
            let v = m * 10f64.powi(k);
            if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                out.push(v);
            }
        }
    }
    out
}

/// `0.01`, `2`, `500` as plain numbers from 10⁻³ to 10⁴; beyond, `10⁻⁵` or `2×10⁶`.
fn log_label(v: f64) -> String {
    let k = v.log10().floor() as i32;
    let m = (v / 10f64.powi(k)).round() as i64;
    if (-3..=4).contains(&k) {
        let decimals = (-k).max(0) as usize;
        return format!("{v:.decimals$}");
    }
    if m == 1 {
        format!("10{}", superscript(k))
    } else {
        format!("{m}×10{}", superscript(k))
    }
}

/// `1.5×10⁶`, with as many digits as the tick step needs.
fn scientific(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let k = v.abs().log10().floor() as i32;
    let mantissa = v / 10f64.powi(k);
    let digits = (f64::from(k) - step.log10().floor()).max(0.0) as usize;
    minus(&format!("{mantissa:.digits$}×10{}", superscript(k)))
}

/// A typographic minus sign, as in printed tables.
fn minus(text: &str) -> String {
    text.replace('-', "\u{2212}")
}

fn superscript(k: i32) -> String {
    const DIGITS: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let mut s = String::new();
    if k < 0 {
        s.push('⁻');
    }
    for c in k.unsigned_abs().to_string().chars() {
        s.push(DIGITS[c.to_digit(10).expect("decimal digit") as usize]);
    }
    s
}

impl Ranged for Scale {
    type FormatOption = NoDefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let t = self.fraction(*value);
        // Values off the axis (a stem's foot on a log axis) are pinned just outside it rather
        // than overflowing the pixel type.
        let t = if t.is_finite() {
            t.clamp(-1.0, 2.0)
        } else {
            -1.0
        };
        limit.0 + (f64::from(limit.1 - limit.0) * t).round() as i32
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        match hint.weight() {
            KeyPointWeight::Bold => self.major_ticks(),
            KeyPointWeight::Any => {
                let mut all = self.major_ticks();
                all.extend(self.minor_ticks());
                all
            }
        }
    }

    fn range(&self) -> Range<f64> {
        self.lo..self.hi
    }
}

/// Tick labels for plotters' mesh: the axis' own formatting.
impl ValueFormatter<f64> for Scale {
    fn format(value: &f64) -> String {
        format!("{value}")
    }

    fn format_ext(&self, value: &f64) -> String {
        self.label(*value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_axes_span_whole_decades_and_label_them() {
        let s = Scale::fit([0.012, 3.0, 850.0], true, false);
        assert_eq!((s.lo, s.hi), (0.01, 1000.0));
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(labels, ["0.01", "0.1", "1", "10", "100", "1000"]);
        assert_eq!(s.minor_ticks().len(), 5 * 8, "2..9 in each of five decades");
        // A decade away from the next whole decade: a little padding instead.
        let s = Scale::fit([1.0, 2048.0], true, false);
        assert!(
            s.lo < 1.0 && s.lo > 0.7 && s.hi > 2048.0 && s.hi < 3000.0,
            "{s:?}"
        );
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(labels, ["1", "10", "100", "1000"]);
    }

    #[test]
    fn log_labels_far_from_one_use_powers_of_ten() {
        let s = Scale::fit([1.2e-7, 8e-2], true, false);
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(
            labels,
            ["10⁻⁷", "10⁻⁶", "10⁻⁵", "10⁻⁴", "0.001", "0.01", "0.1"]
        );
        assert_eq!(log_label(2e6), "2×10⁶");
    }

    #[test]
    fn a_short_log_axis_keeps_its_data_tight_range_and_labels_more_steps() {
        let s = Scale::fit([0.3, 0.9], true, false);
        assert!(
            s.lo < 0.3 && s.hi > 0.9 && s.lo > 0.1 && s.hi < 2.0,
            "{s:?}"
        );
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(
            labels,
            ["0.3", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9", "1"]
        );
        let s = Scale::fit([0.012, 0.8], true, false);
        assert_eq!((s.lo, s.hi), (0.01, 1.0));
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(labels, ["0.01", "0.02", "0.05", "0.1", "0.2", "0.5", "1"]);
    }

    #[test]
    fn many_decades_label_every_other_one() {
        let s = Scale::fit([1e-6, 1e10], true, false);
        let ticks = s.major_ticks();
        assert!(ticks.len() <= 9, "{ticks:?}");
        assert!(s.minor_ticks().is_empty());
    }

    #[test]
    fn linear_axes_pad_the_data_and_use_1_2_5_steps() {
        let s = Scale::fit([0.0, 600.0], false, false);
        assert!(s.lo < 0.0 && s.hi > 600.0);
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(labels, ["0", "100", "200", "300", "400", "500", "600"]);
        let s = Scale::fit([-0.013, 0.021], false, false);
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert_eq!(
            labels,
            [
                "\u{2212}0.010",
                "\u{2212}0.005",
                "0",
                "0.005",
                "0.010",
                "0.015",
                "0.020"
            ]
        );
    }

    #[test]
    fn stems_stand_on_zero_and_degenerate_ranges_open_up() {
        let s = Scale::fit([2.0, 5.0], false, true);
        assert_eq!(s.lo, 0.0);
        let s = Scale::fit([3.0, 3.0], false, false);
        assert!(s.lo < 3.0 && s.hi > 3.0);
        let s = Scale::fit([], true, false);
        assert_eq!((s.lo, s.hi), (1.0, 10.0));
        let s = Scale::fit([0.0, -1.0, f64::NAN], true, false);
        assert_eq!((s.lo, s.hi), (1.0, 10.0), "nothing positive on a log axis");
    }

    #[test]
    fn huge_and_tiny_linear_values_are_scientific() {
        let s = Scale::fit([1.0e7, 3.0e7], false, false);
        let labels: Vec<String> = s.major_ticks().iter().map(|v| s.label(*v)).collect();
        assert!(labels.iter().all(|l| l.contains("×10⁷")), "{labels:?}");
    }

    #[test]
    fn mapping_is_linear_in_the_scale() {
        let s = Scale {
            lo: 1.0,
            hi: 100.0,
            log: true,
        };
        assert_eq!(s.map(&10.0, (0, 200)), 100);
        assert_eq!(s.map(&0.0, (0, 200)), -200, "off-axis values are pinned");
        let s = Scale {
            lo: 0.0,
            hi: 10.0,
            log: false,
        };
        assert_eq!(s.map(&2.5, (100, 0)), 75);
    }
}
