//! A remote object read as a Parquet [`ChunkReader`]: the byte ranges a reader will ask for are
//! fetched first, concurrently and exactly (the footer, or the column chunks a plan demands),
//! and served from memory; a read outside them is fetched on its own, so a wrong guess costs a
//! request, never a wrong byte.

use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use bytes::{Buf, Bytes};
use parquet::errors::ParquetError;
use parquet::file::reader::{ChunkReader, Length};

use super::client::{Bucket, bucket};
use super::url::ObjectUrl;

/// Bytes fetched with the footer: Parquet footers of narrow tables are a few KiB; a larger one
/// costs one more request.
const FOOTER_GUESS: u64 = 64 * 1024;

/// An object with some of its bytes in memory.
#[derive(Debug, Clone)]
pub struct ObjectFile {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    url: ObjectUrl,
    bucket: Bucket,
    size: u64,
    /// Fetched ranges by start (the footer's tail may overlap the last column chunks).
    held: Mutex<Vec<(u64, Bytes)>>,
    /// Bytes fetched for this object, footer included.
    fetched: AtomicU64,
}

impl ObjectFile {
    /// Opens `url`, fetching its last 64 KiB (a Parquet footer) in the same request that
    /// learns its size.
    pub fn open_with_footer(url: &ObjectUrl) -> Result<Self, String> {
        let bucket = bucket(url)?;
        let (tail, size) = bucket.suffix(&url.key, FOOTER_GUESS)?;
        let file = Self::new(url, bucket, size);
        file.inner
            .fetched
            .fetch_add(tail.len() as u64, Ordering::Relaxed);
        file.hold(size - tail.len() as u64, tail);
        Ok(file)
    }

    /// Opens `url`, learning only its size.
    pub fn open(url: &ObjectUrl) -> Result<Self, String> {
        let bucket = bucket(url)?;
        let size = bucket.size(&url.key)?;
        Ok(Self::new(url, bucket, size))
    }

    fn new(url: &ObjectUrl, bucket: Bucket, size: u64) -> Self {
        Self {
            inner: Arc::new(Inner {
                url: url.clone(),
                bucket,
                size,
                held: Mutex::new(Vec::new()),
                fetched: AtomicU64::new(0),
            }),
        }
    }

    /// Bytes fetched for this object so far.
    pub fn fetched_bytes(&self) -> u64 {
        self.inner.fetched.load(Ordering::Relaxed)
    }

    fn hold(&self, start: u64, bytes: Bytes) {
        if bytes.is_empty() {
            return;
        }
        let end = start + bytes.len() as u64;
        let mut held = self
            .inner
            .held
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        // Ranges inside the new one are no longer needed.
        held.retain(|(s, b)| !(*s >= start && s + b.len() as u64 <= end));
        let at = held.partition_point(|(s, _)| *s < start);
        held.insert(at, (start, bytes));
    }

    /// Fetches the ranges not yet held, concurrently; adjacent ones are joined into one
    /// request, ranges with a gap between them are not (the gap is not demanded).
    pub fn prefetch(&self, ranges: &[Range<u64>]) -> Result<(), String> {
        let mut wanted: Vec<Range<u64>> = ranges
            .iter()
            .filter(|r| r.start < r.end && self.held_slice(r.start, r.end - r.start).is_none())
            .cloned()
            .collect();
        wanted.sort_by_key(|r| r.start);
        let mut joined: Vec<Range<u64>> = Vec::with_capacity(wanted.len());
        for r in wanted {
            match joined.last_mut() {
                Some(last) if r.start <= last.end => last.end = last.end.max(r.end),
                _ => joined.push(r),
            }
        }
        if joined.is_empty() {
            return Ok(());
        }
        let fetched = self.inner.bucket.ranges(&self.inner.url.key, &joined)?;
        for (r, b) in joined.iter().zip(fetched) {
            self.inner
                .fetched
                .fetch_add(b.len() as u64, Ordering::Relaxed);
            self.hold(r.start, b);
        }
        Ok(())
    }

    /// Releases every held byte (a decoded file's chunks are no longer needed).
    pub fn release(&self) {
        self.inner
            .held
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clear();
    }

    /// The held range containing `start..start + len`, searched from the nearest start down
    /// (ranges may overlap: the footer's tail and the last column chunks).
    fn held_containing(&self, start: u64, len: u64) -> Option<(u64, Bytes)> {
        let held = self
            .inner
            .held
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let at = held.partition_point(|(s, _)| *s <= start);
        held[..at]
            .iter()
            .rev()
            .find(|(s, b)| start + len <= s + b.len() as u64)
            .cloned()
    }

    fn held_slice(&self, start: u64, len: u64) -> Option<Bytes> {
        let (s, b) = self.held_containing(start, len)?;
        let offset = (start - s) as usize;
        Some(b.slice(offset..offset + len as usize))
    }

    /// The held bytes from `start` to the end of the held range containing it.
    fn held_from(&self, start: u64) -> Option<Bytes> {
        let (s, b) = self.held_containing(start, 1)?;
        Some(b.slice((start - s) as usize..))
    }

    /// Fetches bytes no prefetch asked for, and keeps them: the rows a plan probes are read
    /// again when the file runs.
    fn fetch(&self, start: u64, len: u64) -> parquet::errors::Result<Bytes> {
        let end = (start + len).min(self.inner.size);
        if start >= end {
            return Ok(Bytes::new());
        }
        let bytes = self
            .inner
            .bucket
            .range(&self.inner.url.key, start..end)
            .map_err(|m| ParquetError::External(m.into()))?;
        self.inner
            .fetched
            .fetch_add(bytes.len() as u64, Ordering::Relaxed);
        self.hold(start, bytes.clone());
        Ok(bytes)
    }
}

impl Length for ObjectFile {
    fn len(&self) -> u64 {
        self.inner.size
    }
}

impl ChunkReader for ObjectFile {
    type T = bytes::buf::Reader<Bytes>;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        let bytes = match self.held_from(start) {
            Some(b) => b,
            None => self.fetch(start, FOOTER_GUESS)?,
        };
        Ok(bytes.reader())
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        match self.held_slice(start, length as u64) {
            Some(b) => Ok(b),
            None => {
                let b = self.fetch(start, length as u64)?;
                if b.len() != length {
                    return Err(ParquetError::EOF(format!(
                        "{}: wanted bytes {start}..{} of a {}-byte object",
                        self.inner.url,
                        start + length as u64,
                        self.inner.size
                    )));
                }
                Ok(b)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::super::client::register_store;
    use super::*;

    /// An object of `len` seeded bytes in a fresh in-memory bucket.
    fn object(name: &str, len: usize, seed: u64) -> (ObjectUrl, Vec<u8>) {
        let url = ObjectUrl::parse(&format!("s3://{name}/data.bin")).unwrap();
        register_store(&url, Arc::new(object_store::memory::InMemory::new()));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let data: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        bucket(&url)
            .unwrap()
            .put(&url.key, Bytes::from(data.clone()))
            .unwrap();
        (url, data)
    }

    #[test]
    fn reads_serve_the_objects_bytes_from_any_mix_of_held_and_fetched_ranges() {
        let (url, data) = object("object-file-reads", 300_000, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..20 {
            let f = ObjectFile::open_with_footer(&url).unwrap();
            assert_eq!(f.len(), data.len() as u64);
            let ranges: Vec<Range<u64>> = (0..rng.random_range(0..6))
                .map(|_| {
                    let s = rng.random_range(0..data.len() as u64);
                    s..(s + rng.random_range(1..40_000)).min(data.len() as u64)
                })
                .collect();
            f.prefetch(&ranges).unwrap();
            for _ in 0..30 {
                let s = rng.random_range(0..data.len());
                let len = rng.random_range(0..=(data.len() - s).min(50_000));
                let got = f.get_bytes(s as u64, len).unwrap();
                assert_eq!(got.as_ref(), &data[s..s + len], "bytes {s}+{len}");
                let mut head = vec![0; len.min(100)];
                std::io::Read::read_exact(&mut f.get_read(s as u64).unwrap(), &mut head).unwrap();
                assert_eq!(head, &data[s..s + head.len()]);
            }
        }
        let f = ObjectFile::open(&url).unwrap();
        assert!(
            f.get_bytes(data.len() as u64 - 10, 20).is_err(),
            "past the end"
        );
    }

    #[test]
    fn a_prefetch_fetches_each_demanded_byte_once_and_nothing_between() {
        let (url, _) = object("object-file-prefetch", 1_000_000, 3);
        let f = ObjectFile::open_with_footer(&url).unwrap();
        assert_eq!(f.fetched_bytes(), FOOTER_GUESS);
        // Two adjacent ranges, one overlapping them, one apart, one inside the footer.
        let ranges = [
            0..1000,
            1000..5000,
            4000..6000,
            100_000..100_500,
            999_000..999_100,
        ];
        f.prefetch(&ranges).unwrap();
        assert_eq!(f.fetched_bytes(), FOOTER_GUESS + 6000 + 500);
        f.prefetch(&ranges).unwrap();
        assert_eq!(
            f.fetched_bytes(),
            FOOTER_GUESS + 6000 + 500,
            "held ranges are not fetched again"
        );
        f.get_bytes(2000, 3000).unwrap();
        assert_eq!(f.fetched_bytes(), FOOTER_GUESS + 6500, "served from memory");
        f.release();
        f.get_bytes(2000, 10).unwrap();
        assert_eq!(
            f.fetched_bytes(),
            FOOTER_GUESS + 6510,
            "released bytes are fetched again"
        );
    }
}
