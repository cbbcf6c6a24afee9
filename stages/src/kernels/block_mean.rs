//! Non-overlapping block means of a series sampled on a regular grid that may have gaps.
//!
//! Blocks are defined on the *sample grid* (sample index = round((t - t0) * fs)), not by
//! counting rows, so a lost row shortens its block instead of shifting every later block.

/// Block layout of a series: which grid block each row falls in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Blocks {
    /// Rows per full block on the grid.
    pub block_len: usize,
    /// Per output block: the row range `[start, end)` of the rows in it.
    pub ranges: Vec<(usize, usize)>,
    /// Rows after the last complete block (dropped).
    pub dropped_rows: usize,
    /// Output blocks that have fewer rows than `block_len` (rows lost inside them).
    pub short_blocks: usize,
    /// Grid blocks with no row at all (the gap was longer than a block).
    pub empty_blocks: usize,
}

/// Splits rows with grid indices `index` (non-decreasing, starting anywhere) into blocks of
/// `block_len` grid samples. The block grid starts at `index[0]`; the last block is kept only
/// if the grid continues to its end.
pub fn block_layout(index: &[u64], block_len: usize) -> Blocks {
    let block_len = block_len.max(1);
    let mut ranges = Vec::new();
    let mut short_blocks = 0;
    let mut empty_blocks = 0;
    let Some(&first) = index.first() else {
        return Blocks {
            block_len,
            ranges,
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
        while row < index.len() && ((index[row] - first) / block_len as u64) as usize == block {
            row += 1;
        }
        if row - start < block_len {
            short_blocks += 1;
        }
        ranges.push((start, row));
        expected_block = block + 1;
    }
    Blocks {
        block_len,
        ranges,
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
    fn a_gap_longer_than_a_block_is_counted() {
        let index: Vec<u64> = (0..5).chain(12..20).collect();
        let b = block_layout(&index, 5);
        assert_eq!(b.empty_blocks, 1);
        assert_eq!(b.ranges.len(), 3);
    }
}
