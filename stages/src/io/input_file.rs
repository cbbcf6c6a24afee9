//! A recording to read, on local disk or in an object store, as the Parquet and CSV readers
//! need it: the footer alone for planning, the demanded column chunks for running (fetched
//! together and concurrently when remote), a byte stream for CSV. Local files are read
//! exactly as before: one handle per reader, nothing held in memory.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock, PoisonError};

use bytes::Bytes;
use parquet::arrow::arrow_reader::ArrowReaderMetadata;
use parquet::file::reader::{ChunkReader, Length};
use sagnac_engine::store::{ObjectFile, ObjectUrl, remote_url};

/// Where a recording is.
#[derive(Debug, Clone)]
pub enum InputFile {
    Local(PathBuf),
    Remote(ObjectUrl),
}

impl InputFile {
    /// `path` as written in the recipe or on the command line.
    pub fn new(path: &Path) -> Result<Self, String> {
        match remote_url(path) {
            Some(url) => Ok(Self::Remote(url?)),
            None => Ok(Self::Local(path.to_path_buf())),
        }
    }

    /// Whether the file starts with the Parquet magic `PAR1` (false when it cannot be read).
    pub fn starts_with_parquet_magic(&self) -> bool {
        match self {
            Self::Local(p) => {
                let mut magic = [0u8; 4];
                File::open(p)
                    .and_then(|mut f| f.read_exact(&mut magic))
                    .is_ok_and(|()| &magic == b"PAR1")
            }
            Self::Remote(_) => self
                .chunks()
                .and_then(|c| c.reader().map_err(|e| e.to_string()))
                .and_then(|r| r.get_bytes(0, 4).map_err(|e| e.to_string()))
                .is_ok_and(|b| b.as_ref() == b"PAR1"),
        }
    }

    /// The byte source of the file's Parquet pages; remote bytes fetched while planning
    /// (footer, first time values) are kept for the run of the same object in this process.
    pub fn chunks(&self) -> Result<Chunks, String> {
        match self {
            Self::Local(p) => Ok(Chunks::Local(p.clone())),
            Self::Remote(url) => Ok(Chunks::Remote(shared_object(url)?)),
        }
    }

    /// The file's bytes from the start, read as they arrive.
    pub fn stream(&self) -> Result<Box<dyn Read + Send>, String> {
        match self {
            Self::Local(p) => Ok(Box::new(BufReader::new(
                File::open(p).map_err(|e| e.to_string())?,
            ))),
            Self::Remote(url) => {
                let bucket = sagnac_engine::store::bucket(url)?;
                Ok(Box::new(BufReader::with_capacity(
                    1 << 20,
                    bucket.reader(&url.key)?,
                )))
            }
        }
    }

    /// Remote bytes held for this file are no longer needed.
    pub fn release(&self) {
        if let Self::Remote(url) = self {
            let mut cache = cache().lock().unwrap_or_else(PoisonError::into_inner);
            if let Some(f) = cache.remove(url) {
                f.release();
            }
        }
    }
}

fn cache() -> &'static Mutex<HashMap<ObjectUrl, ObjectFile>> {
    static CACHE: OnceLock<Mutex<HashMap<ObjectUrl, ObjectFile>>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The process's handle on `url`: planning and running the same file share its fetched bytes.
fn shared_object(url: &ObjectUrl) -> Result<ObjectFile, String> {
    if let Some(f) = cache()
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .get(url)
    {
        return Ok(f.clone());
    }
    let f = ObjectFile::open_with_footer(url)?;
    cache()
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(url.clone(), f.clone());
    Ok(f)
}

/// Where Parquet pages are read from.
#[derive(Debug, Clone)]
pub enum Chunks {
    Local(PathBuf),
    Remote(ObjectFile),
}

impl Chunks {
    /// A reader of its own (local: a new handle, since clones of one share a cursor).
    pub fn reader(&self) -> std::io::Result<ChunkSource> {
        match self {
            Self::Local(p) => Ok(ChunkSource::File(File::open(p)?)),
            Self::Remote(o) => Ok(ChunkSource::Object(o.clone())),
        }
    }

    /// Fetches the column chunks `roots` of row groups `groups` (all when `None`) in one
    /// concurrent batch of ranged reads; nothing to do for a local file.
    pub fn prefetch(
        &self,
        metadata: &ArrowReaderMetadata,
        roots: &[usize],
        groups: Option<&[usize]>,
    ) -> Result<(), String> {
        let Self::Remote(o) = self else {
            return Ok(());
        };
        o.prefetch(&chunk_ranges(metadata, roots, groups))
    }
}

/// The byte ranges of the column chunks of leaf columns under `roots` in row groups `groups`.
pub fn chunk_ranges(
    metadata: &ArrowReaderMetadata,
    roots: &[usize],
    groups: Option<&[usize]>,
) -> Vec<Range<u64>> {
    let md = metadata.metadata();
    let schema = md.file_metadata().schema_descr();
    let leaves: Vec<usize> = (0..schema.num_columns())
        .filter(|&c| roots.contains(&schema.get_column_root_idx(c)))
        .collect();
    let all: Vec<usize> = (0..md.num_row_groups()).collect();
    let mut ranges = Vec::new();
    for &g in groups.unwrap_or(&all) {
        for &c in &leaves {
            let (start, len) = md.row_group(g).column(c).byte_range();
            ranges.push(start..start + len);
        }
    }
    ranges
}

/// One reader's byte source.
#[derive(Debug)]
pub enum ChunkSource {
    File(File),
    Object(ObjectFile),
}

impl Length for ChunkSource {
    fn len(&self) -> u64 {
        match self {
            Self::File(f) => f.len(),
            Self::Object(o) => o.len(),
        }
    }
}

/// A [`Read`] of either source.
#[derive(Debug)]
pub enum SourceRead {
    File(BufReader<File>),
    Object(bytes::buf::Reader<Bytes>),
}

impl Read for SourceRead {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Self::File(r) => r.read(buf),
            Self::Object(r) => r.read(buf),
        }
    }
}

impl ChunkReader for ChunkSource {
    type T = SourceRead;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        match self {
            Self::File(f) => f.get_read(start).map(SourceRead::File),
            Self::Object(o) => o.get_read(start).map(SourceRead::Object),
        }
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        match self {
            Self::File(f) => f.get_bytes(start, length),
            Self::Object(o) => o.get_bytes(start, length),
        }
    }
}
