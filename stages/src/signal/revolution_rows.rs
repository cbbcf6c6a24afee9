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
        for i in 0..a.len() {
            if a.is_valid(i) {
                let r = a.value(i);
                match out.last_mut() {
                    Some(last) if last.index == r && last.end_row == row => last.end_row = row + 1,
                    _ => {
                        if out.last().is_some_and(|l| l.index >= r) {
                            return Err(StageError::data(format!(
                                "revolution {r} at row {row} is out of order or split; `{column}` must come from the `revolution` stage"
                            )));
                        }
                        out.push(RevolutionSpan {
                            index: r,
                            start_row: row,
                            end_row: row + 1,
                        });
                    }
                }
            }
            row += 1;
        }
    }
    Ok(RevolutionRows { revolutions: out })
}
