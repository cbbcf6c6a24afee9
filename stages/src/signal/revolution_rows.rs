//! The row ranges of the revolutions in a table that went through `revolution`.

use arrow::array::{Array, UInt32Array};
use sagnac_engine::{StageError, Table};

/// Rows `start_row..end_row` of one revolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RevolutionSpan {
    pub index: u32,
    pub start_row: usize,
    pub end_row: usize,
}

impl RevolutionSpan {
    /// Time from the first to the last row scaled to whole revolution: rows / (rows - 1) x span.
    pub fn duration(&self, time: &[f64]) -> f64 {
        let n = self.end_row - self.start_row;
        if n < 2 {
            return f64::NAN;
        }
        (time[self.end_row - 1] - time[self.start_row]) * n as f64 / (n - 1) as f64
    }
}

/// Every revolution of the table, in row order; rows with a null revolution are in none.
#[derive(Debug, Clone, Default)]
pub struct RevolutionRows {
    pub revolutions: Vec<RevolutionSpan>,
}

/// Reads the `revolution` column: each revolution must be one run of consecutive rows.
pub fn revolution_rows(table: &Table, column: &str) -> Result<RevolutionRows, StageError> {
    let mut out: Vec<RevolutionSpan> = Vec::new();
    let mut row = 0;
    for chunk in table
        .column_chunks(column)
        .ok_or_else(|| StageError::Internal(format!("column `{column}` missing at run time")))?
    {
        let a = chunk
            .as_any()
            .downcast_ref::<UInt32Array>()
            .ok_or_else(|| StageError::Internal(format!("`{column}` is not UInt32")))?;
        let values = a.values();
        let mut i = 0;
        while i < a.len() {
            if a.is_valid(i) {
                let r = values[i];
                // The rest of this row's run of equal, valid values (a revolution is about a
                // thousand rows): found by a plain search instead of row by row.
                let run = match a.nulls() {
                    None => values[i..]
                        .iter()
                        .position(|&v| v != r)
                        .unwrap_or(a.len() - i),
                    Some(_) => (i..a.len())
                        .position(|j| !a.is_valid(j) || values[j] != r)
                        .unwrap_or(a.len() - i),
                };
                match out.last_mut() {
                    Some(last) if last.index == r && last.end_row == row => {
                        last.end_row = row + run;
                    }
                    _ => {
                        if out.last().is_some_and(|l| l.index >= r) {
                            return Err(StageError::data(format!(
                                "revolution {r} at row {row} is out of order or split; `{column}` must come from the `revolution` stage"
                            )));
                        }
                        out.push(RevolutionSpan {
                            index: r,
                            start_row: row,
                            end_row: row + run,
                        });
                    }
                }
                i += run;
                row += run;
            } else {
                i += 1;
                row += 1;
            }
        }
    }
    Ok(RevolutionRows { revolutions: out })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::ArrayRef;
    use arrow::datatypes::{DataType, Field, Schema};

    use super::*;

    fn table(values: &[Option<u32>], batch_rows: usize) -> Table {
        let schema = Arc::new(Schema::new(vec![Field::new("r", DataType::UInt32, true)]));
        let col: ArrayRef = Arc::new(UInt32Array::from(values.to_vec()));
        Table::from_columns(schema, &[col], batch_rows).unwrap()
    }

    /// The definition: every valid row extends the last span if it has the same revolution
    /// and follows it directly, or starts a new one, which must have a higher revolution.
    fn oracle(values: &[Option<u32>]) -> Result<Vec<RevolutionSpan>, usize> {
        let mut out: Vec<RevolutionSpan> = Vec::new();
        for (row, v) in values.iter().enumerate() {
            let Some(r) = *v else { continue };
            match out.last_mut() {
                Some(last) if last.index == r && last.end_row == row => last.end_row = row + 1,
                _ => {
                    if out.last().is_some_and(|l| l.index >= r) {
                        return Err(row);
                    }
                    out.push(RevolutionSpan {
                        index: r,
                        start_row: row,
                        end_row: row + 1,
                    });
                }
            }
        }
        Ok(out)
    }

    #[test]
    fn spans_are_those_of_a_row_by_row_walk_across_chunks_and_nulls() {
        let mut values: Vec<Option<u32>> = Vec::new();
        for r in 0..40u32 {
            // Revolutions of varying length, some separated by null rows, one run of nulls
            // inside a revolution (which then appears as two spans of one index: an error).
            let len = 3 + (r as usize * 7) % 11;
            values.extend(std::iter::repeat_n(Some(r), len));
            if r % 5 == 0 {
                values.extend(std::iter::repeat_n(None, 2));
            }
        }
        for batch_rows in [1, 4, 13, 1000] {
            let got = revolution_rows(&table(&values, batch_rows), "r").unwrap();
            assert_eq!(got.revolutions, oracle(&values).unwrap(), "{batch_rows}");
        }
        let mut split = values.clone();
        let inside = values.iter().position(|v| *v == Some(10)).unwrap() + 2;
        split[inside] = None;
        let err_row = oracle(&split).unwrap_err();
        for batch_rows in [1, 7, 1000] {
            let err = revolution_rows(&table(&split, batch_rows), "r")
                .unwrap_err()
                .to_string();
            assert!(
                err.contains(&format!("at row {err_row} is out of order or split")),
                "{err}"
            );
        }
        let mut backwards = values.clone();
        backwards[100] = Some(3);
        let err_row = oracle(&backwards).unwrap_err();
        let err = revolution_rows(&table(&backwards, 16), "r")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("revolution 3 at row {err_row}")),
            "{err}"
        );
        assert!(
            revolution_rows(&table(&[], 16), "r")
                .unwrap()
                .revolutions
                .is_empty()
        );
    }
}
