//! Splitting columns into stretches of rows that parallel tasks fill independently.

/// The rows `i * stretch .. (i + 1) * stretch` of every column, gathered per stretch `i`, so
/// that one task per stretch can write all the columns' rows of its stretch.
///
/// # Panics
/// If a column is not `rows` long, or `stretch` is zero.
pub fn split_by_stretch<'a>(
    columns: impl IntoIterator<Item = &'a mut [f64]>,
    rows: usize,
    stretch: usize,
) -> Vec<Vec<&'a mut [f64]>> {
    assert!(stretch > 0);
    let mut pieces: Vec<Vec<&mut [f64]>> =
        (0..rows.div_ceil(stretch)).map(|_| Vec::new()).collect();
    for column in columns {
        assert_eq!(column.len(), rows);
        for (piece, chunk) in pieces.iter_mut().zip(column.chunks_mut(stretch)) {
            piece.push(chunk);
        }
    }
    pieces
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stretch_holds_its_rows_of_every_column() {
        let mut a: Vec<f64> = (0..10).map(f64::from).collect();
        let mut b: Vec<f64> = (10..20).map(f64::from).collect();
        let pieces = split_by_stretch([a.as_mut_slice(), b.as_mut_slice()], 10, 4);
        let got: Vec<Vec<Vec<f64>>> = pieces
            .iter()
            .map(|p| p.iter().map(|c| c.to_vec()).collect())
            .collect();
        assert_eq!(
            got,
            vec![
                vec![vec![0.0, 1.0, 2.0, 3.0], vec![10.0, 11.0, 12.0, 13.0]],
                vec![vec![4.0, 5.0, 6.0, 7.0], vec![14.0, 15.0, 16.0, 17.0]],
                vec![vec![8.0, 9.0], vec![18.0, 19.0]],
            ]
        );
        assert!(split_by_stretch(std::iter::empty(), 0, 4).is_empty());
    }
}
