//! Non-overlapping block means of a series sampled on a regular grid that may have gaps.
//!
//! Blocks are defined on the *sample grid* (sample index = round((t - t0) * fs)), not by
//! counting rows, so a lost row shortens its block instead of shifting every later block.

/// Block layout of a series: which grid block each row falls in.
use crate::kernels::rounding;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Blocks {
    /// Rows per full block on the grid.
    pub block_len: usize,
    /// Per block that has rows: the row range `[start, end)` of the rows in it.
    pub ranges: Vec<(usize, usize)>,
    /// The grid block (0 = the one that starts at the first row) of each range: consecutive
    /// unless a gap emptied whole blocks, which have no range.
    pub block: Vec<usize>,
    /// Complete grid blocks from the first row (those with rows and the empty ones).
    pub grid_blocks: usize,
    /// Rows after the last complete block (dropped).
    pub dropped_rows: usize,
    /// Output blocks that have fewer rows than `block_len` (rows lost inside them).
    pub short_blocks: usize,
    /// Grid blocks with no row at all (the gap was longer than a block).
    pub empty_blocks: usize,
}

/// Why a time column has no sample-grid index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GridError {
    /// The row is more than a quarter sample off the grid (or not finite, or before `t0`).
    OffGrid { row: usize, time: f64 },
    /// The row's grid index is not above the previous row's.
    NotIncreasing { row: usize, time: f64 },
}

/// The sample-grid index `round((t - t0) fs)` of every time in `chunks` (consecutive pieces
/// of one column), checked to be within a quarter sample of the grid and strictly increasing.
/// The first offending row is reported, as a row-by-row check would find it.
#[allow(clippy::needless_bitwise_bool)] // `&` keeps the row loop free of branches
pub fn grid_index(chunks: &[&[f64]], t0: f64, fs: f64) -> Result<Vec<u64>, GridError> {
    let n = chunks.iter().map(|c| c.len()).sum();
    let mut index = Vec::with_capacity(n);
    // The checks are folded into flags so the loop has no branch; the rare failure is
    // located afterwards by the row-by-row walk.
    let mut on_grid = true;
    for chunk in chunks {
        index.extend(chunk.iter().map(|&t| {
            let x = (t - t0) * fs;
            let k = rounding::nearest(x);
            on_grid &= x.is_finite() & ((x - k).abs() <= 0.25) & (k >= 0.0);
            k as u64
        }));
    }
    let increasing = index.windows(2).fold(true, |ok, w| ok & (w[1] > w[0]));
    if on_grid && increasing {
        Ok(index)
    } else {
        Err(first_grid_error(chunks, t0, fs))
    }
}

/// The first row that [`grid_index`] refuses, by the obvious walk.
fn first_grid_error(chunks: &[&[f64]], t0: f64, fs: f64) -> GridError {
    walk_grid(chunks, t0, fs, |_, _| {}).expect_err("called on a column grid_index refused")
}

/// Walks the rows of `chunks` (consecutive pieces of one time column) in order and calls
/// `visit(row, k)` with each row's sample-grid index `k = round((t - t0) fs)`, checked as
/// [`grid_index`] checks it; stops at the first row it refuses. No index is stored, so a
/// caller that only needs the steps between rows (the gaps) costs no memory per row.
pub fn walk_grid(
    chunks: &[&[f64]],
    t0: f64,
    fs: f64,
    mut visit: impl FnMut(usize, u64),
) -> Result<(), GridError> {
    let mut prev: Option<f64> = None;
    for (row, &time) in chunks.iter().flat_map(|c| c.iter()).enumerate() {
        let x = (time - t0) * fs;
        let k = x.round_ties_even();
        if !x.is_finite() || (x - k).abs() > 0.25 || k < 0.0 {
            return Err(GridError::OffGrid { row, time });
        }
        if prev.is_some_and(|p| k <= p) {
            return Err(GridError::NotIncreasing { row, time });
        }
        prev = Some(k);
        visit(row, k as u64);
    }
    Ok(())
}

impl GridError {
    /// The message for a time column sampled at `fs` Hz.
    #[must_use]
    pub fn message(self, fs: f64) -> String {
        match self {
            Self::OffGrid { row, time } => {
                format!("row {row} (time {time} s) is off the {fs} Hz sample grid")
            }
            Self::NotIncreasing { row, time } => {
                format!("time does not increase at row {row} (time {time} s)")
            }
        }
    }
}

/// Splits rows with grid indices `index` (non-decreasing, starting anywhere) into blocks of
/// `block_len` grid samples. The block grid starts at `index[0]`; the last block is kept only
/// if the grid continues to its end.
pub fn block_layout(index: &[u64], block_len: usize) -> Blocks {
    let block_len = block_len.max(1);
    let mut ranges = Vec::new();
    let mut block_of = Vec::new();
    let mut short_blocks = 0;
    let mut empty_blocks = 0;
    let Some(&first) = index.first() else {
        return Blocks {
            block_len,
            ranges,
            block: block_of,
            grid_blocks: 0,
            dropped_rows: 0,
            short_blocks,
            empty_blocks,
        };
    };
    let last = *index.last().expect("non-empty");
    let complete = ((last - first + 1) / block_len as u64) as usize;
    let mut row = 0;
    let mut expected_block = 0usize;
    while row < index.len() {
        let block = ((index[row] - first) / block_len as u64) as usize;
        if block >= complete {
            break;
        }
        empty_blocks += block - expected_block;
        let start = row;
        // One division per block, not per row: a 64-bit division is tens of cycles.
        let end = first + (block as u64 + 1) * block_len as u64;
        while row < index.len() && index[row] < end {
            row += 1;
        }
        if row - start < block_len {
            short_blocks += 1;
        }
        ranges.push((start, row));
        block_of.push(block);
        expected_block = block + 1;
    }
    Blocks {
        block_len,
        ranges,
        block: block_of,
        grid_blocks: complete,
        dropped_rows: index.len() - row,
        short_blocks,
        empty_blocks,
    }
}

/// The mean of `values` over each block range, into `out` (cleared first).
pub fn block_means(values: &[f64], blocks: &Blocks, out: &mut Vec<f64>) {
    out.clear();
    out.reserve(blocks.ranges.len());
    for &(s, e) in &blocks.ranges {
        let chunk = &values[s..e];
        // Pairwise-style: sum in f64 over at most a few thousand values per block; the
        // block mean of a 200-sample 1 s block is exact to rounding.
        let sum: f64 = chunk.iter().sum();
        out.push(sum / chunk.len() as f64);
    }
}

/// [`block_means`] of a series held in consecutive chunks (an Arrow column's batches),
/// without joining them: the same values, summed in the same order, so the same bits.
pub fn block_means_chunked(chunks: &[&[f64]], blocks: &Blocks, out: &mut Vec<f64>) {
    out.clear();
    out.reserve(blocks.ranges.len());
    // The chunk holding the current row and that chunk's first row.
    let (mut c, mut base) = (0, 0);
    for &(s, e) in &blocks.ranges {
        // `Iterator::sum` of f64 starts from -0.0.
        let mut sum = -0.0;
        let mut row = s;
        while row < e {
            while row >= base + chunks[c].len() {
                base += chunks[c].len();
                c += 1;
            }
            let chunk = chunks[c];
            let to = e.min(base + chunk.len());
            sum = chunk[row - base..to - base].iter().fold(sum, |a, &x| a + x);
            row = to;
        }
        out.push(sum / (e - s) as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regular_grid_gives_full_blocks_and_drops_the_tail() {
        let index: Vec<u64> = (10..33).collect();
        let b = block_layout(&index, 5);
        assert_eq!(b.ranges.len(), 4);
        assert_eq!(b.dropped_rows, 3);
        assert_eq!(b.short_blocks, 0);
        let values: Vec<f64> = (0..23).map(f64::from).collect();
        let mut out = Vec::new();
        block_means(&values, &b, &mut out);
        assert_eq!(out, vec![2.0, 7.0, 12.0, 17.0]);
    }

    #[test]
    fn a_lost_row_shortens_its_block_without_shifting_later_ones() {
        // Grid 0..20 with row for sample 7 lost.
        let index: Vec<u64> = (0..20).filter(|&i| i != 7).collect();
        let b = block_layout(&index, 5);
        assert_eq!(b.ranges, vec![(0, 5), (5, 9), (9, 14), (14, 19)]);
        assert_eq!(b.short_blocks, 1);
        assert_eq!(b.empty_blocks, 0);
        // Slow oracle: block of sample i is i / 5.
        let values: Vec<f64> = index.iter().map(|&i| i as f64).collect();
        let mut out = Vec::new();
        block_means(&values, &b, &mut out);
        for (k, m) in out.iter().enumerate() {
            let members: Vec<f64> = index
                .iter()
                .filter(|&&i| i / 5 == k as u64)
                .map(|&i| i as f64)
                .collect();
            assert_eq!(*m, members.iter().sum::<f64>() / members.len() as f64);
        }
    }

    #[test]
    fn chunked_means_are_the_bits_of_the_joined_series() {
        // A lost row, a gap longer than a block and a tail; chunks that cut blocks anywhere.
        let index: Vec<u64> = (0..40).filter(|&i| i != 7).chain(52..83).collect();
        let b = block_layout(&index, 5);
        let values: Vec<f64> = (0..index.len())
            .map(|i| (i as f64 * 0.7).sin() * 1e3)
            .collect();
        let mut joined = Vec::new();
        block_means(&values, &b, &mut joined);
        for cuts in [
            vec![],
            vec![1],
            vec![3, 4, 17],
            vec![5, 10, 15, 20, 60],
            vec![69],
        ] {
            let mut chunks: Vec<&[f64]> = Vec::new();
            let mut from = 0;
            for &c in cuts.iter().chain(std::iter::once(&values.len())) {
                chunks.push(&values[from..c]);
                from = c;
            }
            let mut chunked = vec![f64::NAN];
            block_means_chunked(&chunks, &b, &mut chunked);
            assert_eq!(chunked, joined, "{cuts:?}");
        }
    }

    #[test]
    fn grid_indices_and_the_first_bad_row_are_those_of_a_row_by_row_walk() {
        let fs = 200.0;
        let good: Vec<f64> = (0..50)
            .filter(|&i| i != 7 && i != 30)
            .map(|i| 3.0 + f64::from(i) / fs + 1e-4 * (f64::from(i) * 1.3).sin() / fs)
            .collect();
        let chunks: Vec<&[f64]> = vec![&good[..5], &good[5..6], &good[6..]];
        let index = grid_index(&chunks, 3.0, fs).unwrap();
        let want: Vec<u64> = (0..50).filter(|&i| i != 7 && i != 30).collect();
        assert_eq!(index, want);
        // Each kind of fault, alone and after an earlier one of the other kind.
        let cases: Vec<(Vec<(usize, f64)>, GridError)> = vec![
            (
                vec![(9, 0.3 / fs)],
                GridError::OffGrid { row: 9, time: 0.0 },
            ),
            (
                vec![(12, f64::NAN)],
                GridError::OffGrid {
                    row: 12,
                    time: f64::NAN,
                },
            ),
            (
                vec![(20, -1.0 / fs)],
                GridError::NotIncreasing { row: 20, time: 0.0 },
            ),
            (
                vec![(20, -1.0 / fs), (25, 0.4 / fs)],
                GridError::NotIncreasing { row: 20, time: 0.0 },
            ),
            (
                vec![(20, 0.4 / fs), (25, -1.0 / fs)],
                GridError::OffGrid { row: 20, time: 0.0 },
            ),
        ];
        for (faults, want) in cases {
            let mut t = good.clone();
            for &(row, shift) in &faults {
                // A shift of a whole sample back makes the row repeat the previous index.
                t[row] = if shift.is_nan() {
                    f64::NAN
                } else {
                    t[row - 1] + 1.0 / fs + shift
                };
            }
            let err = grid_index(&[&t[..11], &t[11..]], 3.0, fs).unwrap_err();
            let row_of = |e: GridError| match e {
                GridError::OffGrid { row, .. } | GridError::NotIncreasing { row, .. } => row,
            };
            assert_eq!(
                std::mem::discriminant(&err),
                std::mem::discriminant(&want),
                "{faults:?}: {err:?}"
            );
            assert_eq!(row_of(err), row_of(want), "{faults:?}");
        }
        let before_t0 = [2.99, 3.0];
        assert!(matches!(
            grid_index(&[&before_t0], 3.0, fs),
            Err(GridError::OffGrid { row: 0, .. })
        ));
    }

    #[test]
    fn a_gap_longer_than_a_block_is_counted() {
        let index: Vec<u64> = (0..5).chain(12..20).collect();
        let b = block_layout(&index, 5);
        assert_eq!(b.empty_blocks, 1);
        assert_eq!(b.ranges.len(), 3);
        // The grid blocks are 0..4 (samples 0..20); block 1 (samples 5..10) has no row.
        assert_eq!(b.block, vec![0, 2, 3]);
        assert_eq!(b.grid_blocks, 4);
        assert_eq!(b.ranges, vec![(0, 5), (5, 8), (8, 13)]);
    }
}
