//! Fewer points that draw the same picture: a time series of hours at 200 Hz has far more
//! points than a panel has pixel columns, and an SVG with every one of them would be tens of
//! megabytes without showing anything more.
//!
//! All functions take pixel positions and return indices into them, in their original order.

use std::collections::HashSet;

/// Vertices of a polyline that keep its picture: for each run of consecutive points in one
/// pixel column, the first, the lowest, the highest and the last. The line between runs and the
/// vertical extent within each column are unchanged, so the drawn envelope is the same.
pub fn line_vertices(px: &[(f64, f64)]) -> Vec<usize> {
    let mut keep = Vec::new();
    let mut start = 0;
    while start < px.len() {
        let column = px[start].0.floor();
        let mut end = start + 1;
        while end < px.len() && px[end].0.floor() == column {
            end += 1;
        }
        let (mut lo, mut hi) = (start, start);
        for i in start..end {
            if px[i].1 < px[lo].1 {
                lo = i;
            }
            if px[i].1 > px[hi].1 {
                hi = i;
            }
        }
        let mut run = [start, lo, hi, end - 1];
        run.sort_unstable();
        for i in run {
            if keep.last() != Some(&i) {
                keep.push(i);
            }
        }
        start = end;
    }
    keep
}

/// Markers that keep the picture: the first point in each occupied pixel (later markers in the
/// same pixel would be drawn exactly over it).
pub fn distinct_pixels(px: &[(f64, f64)]) -> Vec<usize> {
    let mut seen = HashSet::with_capacity(px.len().min(1 << 16));
    (0..px.len())
        .filter(|&i| seen.insert((px[i].0.floor() as i64, px[i].1.floor() as i64)))
        .collect()
}

/// Stems that keep the picture: in each pixel column the one reaching farthest from the
/// baseline at pixel row `base` (the others lie inside it).
pub fn tallest_stems(px: &[(f64, f64)], base: f64) -> Vec<usize> {
    let mut best: std::collections::BTreeMap<i64, usize> = std::collections::BTreeMap::new();
    for (i, p) in px.iter().enumerate() {
        let column = p.0.floor() as i64;
        let e = best.entry(column).or_insert(i);
        if (p.1 - base).abs() > (px[*e].1 - base).abs() {
            *e = i;
        }
    }
    let mut keep: Vec<usize> = best.into_values().collect();
    keep.sort_unstable();
    keep
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// A random walk sampled much more densely than the pixel grid, some of it backwards.
    fn dense(n: usize, seed: u64) -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut y = 200.0;
        (0..n)
            .map(|i| {
                y += rng.random_range(-1.0..1.0);
                let x = if i % 997 < 5 { 50.0 } else { i as f64 * 0.01 };
                (x, y)
            })
            .collect()
    }

    /// Per run of points in one pixel column: the column, lowest and highest row, first and
    /// last point.
    type Run = (f64, f64, f64, (f64, f64), (f64, f64));

    /// The drawn envelope of a polyline, naively: per pixel column and run, the extreme rows.
    fn runs(px: &[(f64, f64)]) -> Vec<Run> {
        let mut out: Vec<Run> = Vec::new();
        for (i, p) in px.iter().enumerate() {
            let c = p.0.floor();
            match out.last_mut() {
                Some(r) if r.0 == c && i > 0 && px[i - 1].0.floor() == c => {
                    r.1 = r.1.min(p.1);
                    r.2 = r.2.max(p.1);
                    r.4 = *p;
                }
                _ => out.push((c, p.1, p.1, *p, *p)),
            }
        }
        out
    }

    #[test]
    fn decimated_lines_have_the_same_envelope_and_ends_per_column() {
        let px = dense(100_000, 7);
        let keep = line_vertices(&px);
        assert!(keep.len() < px.len() / 20, "{} vertices", keep.len());
        assert!(keep.windows(2).all(|w| w[0] < w[1]));
        let reduced: Vec<(f64, f64)> = keep.iter().map(|&i| px[i]).collect();
        assert_eq!(runs(&reduced), runs(&px));
    }

    #[test]
    fn sparse_lines_are_untouched() {
        let px: Vec<(f64, f64)> = (0..50)
            .map(|i| (f64::from(i) * 3.0, f64::from(i % 7)))
            .collect();
        assert_eq!(line_vertices(&px), (0..50).collect::<Vec<_>>());
        assert!(line_vertices(&[]).is_empty());
    }

    #[test]
    fn markers_keep_every_occupied_pixel() {
        let px = dense(50_000, 3);
        let keep = distinct_pixels(&px);
        let cells = |pts: &mut dyn Iterator<Item = (f64, f64)>| -> HashSet<(i64, i64)> {
            pts.map(|p| (p.0.floor() as i64, p.1.floor() as i64))
                .collect()
        };
        assert_eq!(
            cells(&mut keep.iter().map(|&i| px[i])),
            cells(&mut px.iter().copied())
        );
        assert_eq!(keep.len(), cells(&mut px.iter().copied()).len());
    }

    #[test]
    fn stems_keep_the_tallest_per_column() {
        let px = dense(20_000, 5);
        let base = 400.0;
        let keep = tallest_stems(&px, base);
        let mut naive: std::collections::BTreeMap<i64, f64> = std::collections::BTreeMap::new();
        for p in &px {
            let e = naive.entry(p.0.floor() as i64).or_insert(0.0);
            *e = e.max((p.1 - base).abs());
        }
        assert_eq!(keep.len(), naive.len());
        for &i in &keep {
            assert_eq!(naive[&(px[i].0.floor() as i64)], (px[i].1 - base).abs());
        }
    }
}
