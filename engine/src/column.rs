//! One numeric column seen as a single `&[f64]`, borrowed when its chunks already lie end to
//! end in one buffer.
//!
//! Stages hand their new columns on as one Arrow array sliced along the batches, so the
//! chunks of such a column are consecutive pieces of one allocation: reading it whole needs
//! no copy. A column that does not (decoded batch by batch, or not `Float64`) is joined into
//! one vector, as [`crate::Table::f64_values`] does.

use std::ops::Deref;

use arrow::array::{Array, Float64Array};

/// The values of one column, in one slice (see the module documentation).
#[derive(Debug)]
pub struct F64Column {
    /// The chunks the borrowed slice lies in; kept so that their buffer stays alive.
    chunks: Vec<Float64Array>,
    /// The joined values when the chunks are not one run of one buffer.
    joined: Option<Vec<f64>>,
    len: usize,
}

impl F64Column {
    /// The column of these `f64` chunks (in row order).
    #[must_use]
    pub fn new(chunks: Vec<Float64Array>) -> Self {
        let len = chunks.iter().map(Array::len).sum();
        let joined = if is_one_run(&chunks) {
            None
        } else {
            let mut v = Vec::with_capacity(len);
            for c in &chunks {
                v.extend_from_slice(c.values());
            }
            Some(v)
        };
        Self {
            chunks,
            joined,
            len,
        }
    }

    /// Whether the values are borrowed from the chunks (no copy was made).
    #[must_use]
    pub fn is_borrowed(&self) -> bool {
        self.joined.is_none()
    }
}

/// True when every chunk's values start where the previous chunk's end, inside one shared
/// buffer (the same allocation, so one slice may span them).
fn is_one_run(chunks: &[Float64Array]) -> bool {
    let Some(first) = chunks.first() else {
        return true;
    };
    let base = first.values().inner().data_ptr();
    let mut next = first.values().as_ptr();
    chunks.iter().all(|c| {
        let v = c.values();
        let ok = v.inner().data_ptr() == base && v.as_ptr() == next;
        next = v.as_ptr().wrapping_add(v.len());
        ok
    })
}

impl Deref for F64Column {
    type Target = [f64];

    fn deref(&self) -> &[f64] {
        match &self.joined {
            Some(v) => v,
            None => match self.chunks.first() {
                // SAFETY: `is_one_run` checked that the chunks are consecutive pieces of one
                // allocation starting at the first chunk's values, so `len` values from there
                // are initialised `f64`s of that allocation, which `self.chunks` keeps alive and
                // nothing mutates (Arrow buffers are immutable while shared).
                Some(first) => unsafe {
                    std::slice::from_raw_parts(first.values().as_ptr(), self.len)
                },
                None => &[],
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(v: &[f64]) -> Float64Array {
        Float64Array::from(v.to_vec())
    }

    #[test]
    fn slices_of_one_array_are_borrowed_in_place() {
        let whole = values(&(0..10).map(f64::from).collect::<Vec<_>>());
        let chunks = vec![whole.slice(0, 4), whole.slice(4, 1), whole.slice(5, 5)];
        let col = F64Column::new(chunks);
        assert!(col.is_borrowed());
        assert_eq!(col.as_ptr(), whole.values().as_ptr());
        assert_eq!(&*col, whole.values().as_ref());
        // A slice that does not start at the buffer's start is still one run.
        let tail = F64Column::new(vec![whole.slice(3, 2), whole.slice(5, 4)]);
        assert!(tail.is_borrowed());
        assert_eq!(&*tail, &[3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
    }

    #[test]
    fn chunks_that_are_not_one_run_are_joined() {
        let whole = values(&(0..10).map(f64::from).collect::<Vec<_>>());
        let cases: Vec<(Vec<Float64Array>, Vec<f64>)> = vec![
            // Separate allocations.
            (
                vec![values(&[1.0, 2.0]), values(&[3.0])],
                vec![1.0, 2.0, 3.0],
            ),
            // One buffer, out of order.
            (
                vec![whole.slice(5, 2), whole.slice(0, 2)],
                vec![5.0, 6.0, 0.0, 1.0],
            ),
            // One buffer with a hole.
            (
                vec![whole.slice(0, 2), whole.slice(3, 2)],
                vec![0.0, 1.0, 3.0, 4.0],
            ),
        ];
        for (chunks, want) in cases {
            let col = F64Column::new(chunks);
            assert!(!col.is_borrowed());
            assert_eq!(&*col, want.as_slice());
        }
        let empty = F64Column::new(Vec::new());
        assert!(empty.is_empty());
        let empty_chunks = F64Column::new(vec![values(&[]), values(&[])]);
        assert!(empty_chunks.is_empty());
    }
}
