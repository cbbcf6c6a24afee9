//! Sources and sinks: recordings in Parquet and CSV, tables to files, and the simulator.

pub(crate) mod common;
pub mod input_file;
mod parquet_columns;
pub mod read;
pub mod read_table;
pub mod recording;
pub mod simulate;
#[cfg(test)]
mod testutil;
pub mod write;
