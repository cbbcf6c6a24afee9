//! Validity scans of a whole column: the first non-finite value, the runs between NaN
//! (missing) values, the first row where time does not increase.
//!
//! Stages check every input column before they trust it, and a row-by-row search with an
//! early exit keeps those loops scalar. Here each stretch is first tested with a branch-free
//! fold that vectorises; only a stretch that fails is searched for its first bad row, so the
//! answer is the same as the plain search's.

// `&` instead of `&&` keeps the folds free of branches, so they vectorise.
#![allow(clippy::needless_bitwise_bool)]

/// Rows tested per stretch before deciding whether to search it.
const STRETCH: usize = 4096;

/// The first index whose value is NaN or infinite.
#[must_use]
pub fn first_non_finite(v: &[f64]) -> Option<usize> {
    let mut base = 0;
    for part in v.chunks(STRETCH) {
        let all_finite = part.iter().fold(true, |ok, x| ok & x.is_finite());
        if !all_finite {
            return part.iter().position(|x| !x.is_finite()).map(|i| base + i);
        }
        base += part.len();
    }
    None
}

/// The ranges of consecutive non-NaN values, in order (empty ranges left out).
#[must_use]
pub fn finite_runs(v: &[f64]) -> Vec<std::ops::Range<usize>> {
    let mut runs = Vec::new();
    let mut base = 0;
    let mut start = 0;
    for part in v.chunks(STRETCH) {
        // Most stretches hold no NaN: one vectorised fold, then nothing to do.
        if part.iter().fold(false, |any, x| any | x.is_nan()) {
            for (i, x) in part.iter().enumerate() {
                if x.is_nan() {
                    if base + i > start {
                        runs.push(start..base + i);
                    }
                    start = base + i + 1;
                }
            }
        }
        base += part.len();
    }
    if v.len() > start {
        runs.push(start..v.len());
    }
    runs
}

/// The first index `k >= 1` where `v[k]` is not greater than `v[k - 1]` (NaN included).
#[must_use]
pub fn first_not_increasing(v: &[f64]) -> Option<usize> {
    if v.len() < 2 {
        return None;
    }
    let mut k0 = 1;
    while k0 < v.len() {
        let k1 = (k0 + STRETCH).min(v.len());
        let (prev, next) = (&v[k0 - 1..k1 - 1], &v[k0..k1]);
        let increasing = prev.iter().zip(next).fold(true, |ok, (a, b)| ok & (b > a));
        if !increasing {
            return (k0..k1)
                .find(|&k| v[k].partial_cmp(&v[k - 1]) != Some(std::cmp::Ordering::Greater));
        }
        k0 = k1;
    }
    None
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn finite_runs_are_those_of_a_plain_walk() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for n in [0, 1, 2, STRETCH, STRETCH + 3, 3 * STRETCH + 5] {
            for p_nan in [0.0, 0.001, 0.3, 1.0] {
                let v: Vec<f64> = (0..n)
                    .map(|_| {
                        if rng.random::<f64>() < p_nan {
                            f64::NAN
                        } else {
                            rng.random::<f64>()
                        }
                    })
                    .collect();
                let mut want = Vec::new();
                let mut open: Option<usize> = None;
                for (i, x) in v.iter().enumerate() {
                    match (x.is_nan(), open) {
                        (false, None) => open = Some(i),
                        (true, Some(s)) => {
                            want.push(s..i);
                            open = None;
                        }
                        _ => {}
                    }
                }
                if let Some(s) = open {
                    want.push(s..n);
                }
                assert_eq!(finite_runs(&v), want, "n {n} p {p_nan}");
            }
        }
    }

    #[test]
    fn the_first_non_finite_value_is_that_of_a_plain_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in [0, 1, 5, STRETCH - 1, STRETCH, STRETCH + 1, 3 * STRETCH + 17] {
            let clean: Vec<f64> = (0..n)
                .map(|_| (rng.random::<f64>() - 0.5) * 1e300)
                .collect();
            assert_eq!(first_non_finite(&clean), None, "{n}");
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                for at in [0, n / 2, n.saturating_sub(1), STRETCH, STRETCH + 1] {
                    if at >= n {
                        continue;
                    }
                    let mut v = clean.clone();
                    v[at] = bad;
                    if at + 3 < n {
                        v[at + 3] = f64::NAN;
                    }
                    assert_eq!(first_non_finite(&v), v.iter().position(|x| !x.is_finite()));
                    assert_eq!(first_non_finite(&v), Some(at), "{n} {at} {bad}");
                }
            }
        }
        // Huge finite values whose sum overflows are still finite.
        assert_eq!(first_non_finite(&[f64::MAX, f64::MAX, -f64::MAX]), None);
    }

    #[test]
    fn the_first_row_that_does_not_increase_is_that_of_a_plain_search() {
        let plain = |v: &[f64]| {
            (1..v.len()).find(|&k| v[k].partial_cmp(&v[k - 1]) != Some(std::cmp::Ordering::Greater))
        };
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for n in [0, 1, 2, 7, STRETCH, STRETCH + 1, 2 * STRETCH + 5] {
            let mut t = 0.0;
            let clean: Vec<f64> = (0..n)
                .map(|_| {
                    t += rng.random::<f64>() + 1e-9;
                    t
                })
                .collect();
            assert_eq!(first_not_increasing(&clean), None, "{n}");
            for at in [1, 2, n / 2, n.saturating_sub(1), STRETCH, STRETCH + 1] {
                if at == 0 || at >= n {
                    continue;
                }
                for fault in [0.0, -1.0, f64::NAN] {
                    let mut v = clean.clone();
                    v[at] = if fault.is_nan() {
                        f64::NAN
                    } else {
                        v[at - 1] + fault
                    };
                    assert_eq!(first_not_increasing(&v), plain(&v), "{n} {at} {fault}");
                    assert_eq!(first_not_increasing(&v), Some(at), "{n} {at} {fault}");
                }
            }
        }
    }
}
