//! Blocking access to object stores for code that runs on rayon threads: one tokio runtime
//! for the process, one client per bucket (so connections are pooled), settings only from the
//! standard environment, and errors that name the URL and never a credential.

use std::collections::HashMap;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::Duration;

use bytes::Bytes;
use futures::{StreamExt, TryStreamExt};
use object_store::path::Path as StorePath;
use object_store::{
    ClientConfigKey, GetOptions, GetRange, ObjectStore, ObjectStoreExt, PutPayload, RetryConfig,
};

use super::errors::{describe, error_chain, scrub};
use super::url::ObjectUrl;

/// Requests a run may have in flight per object (ranged reads of column chunks, uploads).
const CONCURRENT_REQUESTS: usize = 8;

/// Seconds a request may take before it is retried (`SAGNAC_STORE_TIMEOUT_S`).
const DEFAULT_TIMEOUT_S: f64 = 30.0;

/// Retries of a failed request, with exponential backoff (`SAGNAC_STORE_RETRIES`).
const DEFAULT_RETRIES: usize = 4;

/// Bytes and requests exchanged with object stores by this process.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Traffic {
    pub get_requests: u64,
    pub bytes_fetched: u64,
    pub put_requests: u64,
    pub bytes_stored: u64,
}

static GET_REQUESTS: AtomicU64 = AtomicU64::new(0);
static BYTES_FETCHED: AtomicU64 = AtomicU64::new(0);
static PUT_REQUESTS: AtomicU64 = AtomicU64::new(0);
static BYTES_STORED: AtomicU64 = AtomicU64::new(0);

/// What this process has fetched from and stored to object stores so far.
pub fn traffic() -> Traffic {
    Traffic {
        get_requests: GET_REQUESTS.load(Ordering::Relaxed),
        bytes_fetched: BYTES_FETCHED.load(Ordering::Relaxed),
        put_requests: PUT_REQUESTS.load(Ordering::Relaxed),
        bytes_stored: BYTES_STORED.load(Ordering::Relaxed),
    }
}

fn count_get(bytes: usize) {
    GET_REQUESTS.fetch_add(1, Ordering::Relaxed);
    BYTES_FETCHED.fetch_add(bytes as u64, Ordering::Relaxed);
}

fn runtime() -> &'static tokio::runtime::Runtime {
    static RUNTIME: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RUNTIME.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("sagnac-store")
            .enable_all()
            .build()
            .expect("a tokio runtime (threads and a timer) can be started")
    })
}

fn block_on<F: Future>(f: F) -> F::Output {
    runtime().block_on(f)
}

/// Clients by scheme and bucket.
type Clients = HashMap<(String, String), Arc<dyn ObjectStore>>;

/// A bucket's client.
#[derive(Debug, Clone)]
pub struct Bucket {
    scheme: String,
    name: String,
    store: Arc<dyn ObjectStore>,
}

/// A client for `url`'s bucket from explicit settings (the environment's names, lower case
/// or not: `aws_access_key_id`, `aws_endpoint`, `aws_allow_http`, ...) instead of the
/// environment, for a caller that holds its own (tests, an embedding program). Not cached.
pub fn bucket_with_settings(url: &ObjectUrl, settings: &[(&str, &str)]) -> Result<Bucket, String> {
    let store = build_store(url, Some(settings)).map_err(|e| format!("{url}: {}", scrub(&e)))?;
    Ok(Bucket::new(url, store))
}

fn clients() -> &'static Mutex<Clients> {
    static CLIENTS: OnceLock<Mutex<Clients>> = OnceLock::new();
    CLIENTS.get_or_init(|| Mutex::new(HashMap::new()))
}

/// Makes `store` the client of `url`'s bucket for the rest of the process, instead of one
/// from the environment: for a program embedding the engine with a store of its own, and
/// for tests (an `object_store::memory::InMemory`).
pub fn register_store(url: &ObjectUrl, store: Arc<dyn ObjectStore>) {
    clients()
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert((url.scheme.clone(), url.bucket.clone()), store);
}

/// The client for `url`'s bucket, built once per process from the environment.
pub fn bucket(url: &ObjectUrl) -> Result<Bucket, String> {
    let clients = clients();
    let key = (url.scheme.clone(), url.bucket.clone());
    let mut clients = clients.lock().unwrap_or_else(PoisonError::into_inner);
    let store = match clients.get(&key) {
        Some(s) => s.clone(),
        None => {
            let s = build_store(url, None).map_err(|e| format!("{url}: {}", scrub(&e)))?;
            clients.insert(key, s.clone());
            s
        }
    };
    Ok(Bucket::new(url, store))
}

fn env_number(name: &str, default: f64) -> Result<f64, String> {
    match std::env::var(name) {
        Err(_) => Ok(default),
        Ok(v) => v
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite() && *x >= 0.0)
            .ok_or_else(|| format!("{name}=`{v}` is not a non-negative number")),
    }
}

fn retry_config() -> Result<(RetryConfig, f64), String> {
    let timeout = env_number("SAGNAC_STORE_TIMEOUT_S", DEFAULT_TIMEOUT_S)?;
    let retries = env_number("SAGNAC_STORE_RETRIES", DEFAULT_RETRIES as f64)? as usize;
    // Every attempt may take the whole timeout, and the backoff between them grows from
    // 100 ms by a factor of 2 up to 15 s: the retries end when the attempts would.
    let retry = RetryConfig {
        max_retries: retries,
        retry_timeout: Duration::from_secs_f64(timeout * (retries as f64 + 1.0) + 30.0),
        ..RetryConfig::default()
    };
    Ok((retry, timeout))
}

fn build_store(
    url: &ObjectUrl,
    settings: Option<&[(&str, &str)]>,
) -> Result<Arc<dyn ObjectStore>, String> {
    let (retry, timeout) = retry_config()?;
    // A setting as the explicit ones or else the environment give it (empty is unset).
    let setting = |name: &str| -> Option<String> {
        match settings {
            Some(s) => s
                .iter()
                .find(|(k, _)| k.eq_ignore_ascii_case(name))
                .map(|(_, v)| (*v).to_owned()),
            None => std::env::var(name).ok(),
        }
        .filter(|v| !v.is_empty())
    };
    let given = |name: &str| setting(name).is_some();
    let timeout_text = format!("{}ms", (timeout * 1000.0).round() as u64);
    let store: Arc<dyn ObjectStore> = match url.scheme.as_str() {
        "s3" | "s3a" => {
            let anonymous = setting("AWS_SKIP_SIGNATURE").is_some_and(|v| v == "true");
            let delegated = [
                "AWS_WEB_IDENTITY_TOKEN_FILE",
                "AWS_CONTAINER_CREDENTIALS_RELATIVE_URI",
                "AWS_CONTAINER_CREDENTIALS_FULL_URI",
            ]
            .iter()
            .any(|v| given(v));
            let key = given("AWS_ACCESS_KEY_ID");
            let secret = given("AWS_SECRET_ACCESS_KEY");
            if !anonymous && !delegated && !key {
                // Without this the client would ask an instance-metadata service, which
                // off a cloud machine means a long wait for a confusing error.
                return Err("no credentials: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY \
                     (or AWS_WEB_IDENTITY_TOKEN_FILE, or AWS_SKIP_SIGNATURE=true for a public bucket)"
                    .into());
            }
            if key && !secret {
                return Err("AWS_ACCESS_KEY_ID is set but AWS_SECRET_ACCESS_KEY is not".into());
            }
            let mut builder = match settings {
                None => object_store::aws::AmazonS3Builder::from_env(),
                Some(s) => {
                    let mut b = object_store::aws::AmazonS3Builder::new();
                    for (k, v) in s {
                        let key = k
                            .to_ascii_lowercase()
                            .parse()
                            .map_err(|_| format!("`{k}` is not an S3 setting"))?;
                        b = b.with_config(key, *v);
                    }
                    b
                }
            };
            builder = builder.with_bucket_name(&url.bucket);
            Arc::new(
                builder
                    .with_retry(retry)
                    .with_config(
                        object_store::aws::AmazonS3ConfigKey::Client(ClientConfigKey::Timeout),
                        &timeout_text,
                    )
                    .build()
                    .map_err(|e| e.to_string())?,
            )
        }
        "gs" => Arc::new(
            object_store::gcp::GoogleCloudStorageBuilder::from_env()
                .with_bucket_name(&url.bucket)
                .with_retry(retry)
                .with_config(
                    object_store::gcp::GoogleConfigKey::Client(ClientConfigKey::Timeout),
                    &timeout_text,
                )
                .build()
                .map_err(|e| e.to_string())?,
        ),
        "az" | "abfs" | "abfss" => Arc::new(
            object_store::azure::MicrosoftAzureBuilder::from_env()
                .with_container_name(&url.bucket)
                .with_retry(retry)
                .with_config(
                    object_store::azure::AzureConfigKey::Client(ClientConfigKey::Timeout),
                    &timeout_text,
                )
                .build()
                .map_err(|e| e.to_string())?,
        ),
        "http" | "https" => Arc::new(
            object_store::http::HttpBuilder::new()
                .with_url(format!("{}://{}", url.scheme, url.bucket))
                .with_retry(retry)
                .with_config(ClientConfigKey::Timeout, &timeout_text)
                .build()
                .map_err(|e| e.to_string())?,
        ),
        other => return Err(format!("unsupported scheme `{other}`")),
    };
    Ok(store)
}

/// Runs `f` on every item, `CONCURRENT_REQUESTS` at a time; the first error, if any.
fn concurrently<T, F, Fut>(items: impl IntoIterator<Item = T>, f: F) -> Result<(), String>
where
    F: Fn(T) -> Fut,
    Fut: Future<Output = Result<(), String>>,
{
    let results: Vec<Result<(), String>> = block_on(
        futures::stream::iter(items)
            .map(f)
            .buffer_unordered(CONCURRENT_REQUESTS)
            .collect(),
    );
    results.into_iter().collect()
}

impl Bucket {
    fn new(url: &ObjectUrl, store: Arc<dyn ObjectStore>) -> Self {
        Self {
            scheme: url.scheme.clone(),
            name: url.bucket.clone(),
            store,
        }
    }

    fn url(&self, key: &str) -> String {
        format!("{}://{}/{key}", self.scheme, self.name)
    }

    fn path(key: &str) -> StorePath {
        StorePath::from(key)
    }

    /// The object's size in bytes.
    pub fn size(&self, key: &str) -> Result<u64, String> {
        self.size_if_present(key)?
            .ok_or_else(|| format!("{}: no such object", self.url(key)))
    }

    /// The object's size, or `None` when the bucket has no such key (a missing bucket or a
    /// refused request is an error).
    pub fn size_if_present(&self, key: &str) -> Result<Option<u64>, String> {
        GET_REQUESTS.fetch_add(1, Ordering::Relaxed);
        match block_on(self.store.head(&Self::path(key))) {
            Ok(meta) => Ok(Some(meta.size)),
            // A HEAD answer has no body to say whether the key or the bucket is missing; a
            // listing of the bucket does.
            Err(object_store::Error::NotFound { .. }) => {
                let probe = block_on(self.store.list_with_delimiter(None));
                GET_REQUESTS.fetch_add(1, Ordering::Relaxed);
                match probe {
                    Err(p) if error_chain(&p).contains("NoSuchBucket") => {
                        Err(format!("{}: no such bucket", self.url(key)))
                    }
                    _ => Ok(None),
                }
            }
            // Nor whether the key was refused or the request: a one-byte read's answer has.
            Err(
                e @ (object_store::Error::PermissionDenied { .. }
                | object_store::Error::Unauthenticated { .. }),
            ) => {
                let options = GetOptions {
                    range: Some(GetRange::Bounded(0..1)),
                    ..GetOptions::default()
                };
                let probe = block_on(self.store.get_opts(&Self::path(key), options));
                GET_REQUESTS.fetch_add(1, Ordering::Relaxed);
                match probe {
                    Err(p) => Err(describe(&self.url(key), &p)),
                    Ok(_) => Err(describe(&self.url(key), &e)),
                }
            }
            Err(e) => Err(describe(&self.url(key), &e)),
        }
    }

    /// The last `len` bytes of the object (all of it when it is shorter) and its size: a
    /// file's footer in one request.
    pub fn suffix(&self, key: &str, len: u64) -> Result<(Bytes, u64), String> {
        let url = self.url(key);
        let options = GetOptions {
            range: Some(GetRange::Suffix(len)),
            ..GetOptions::default()
        };
        let bytes = block_on(async {
            let r = self.store.get_opts(&Self::path(key), options).await?;
            let size = r.meta.size;
            Ok::<_, object_store::Error>((r.bytes().await?, size))
        })
        .map_err(|e| describe(&url, &e))?;
        count_get(bytes.0.len());
        Ok(bytes)
    }

    /// Bytes `range` of the object; a short answer is an error (the object was truncated or
    /// replaced while being read).
    pub fn range(&self, key: &str, range: Range<u64>) -> Result<Bytes, String> {
        let mut all = self.ranges(key, std::slice::from_ref(&range))?;
        Ok(all.pop().unwrap_or_default())
    }

    /// Several ranges of one object, fetched concurrently, each exactly as asked (no
    /// coalescing across gaps: what is fetched is what is demanded).
    pub fn ranges(&self, key: &str, ranges: &[Range<u64>]) -> Result<Vec<Bytes>, String> {
        let url = self.url(key);
        let path = Self::path(key);
        let store = &self.store;
        let fetched: Vec<Bytes> = block_on(
            futures::stream::iter(ranges.iter().cloned())
                .map(|r| {
                    let path = path.clone();
                    async move { store.get_range(&path, r).await }
                })
                .buffered(CONCURRENT_REQUESTS)
                .try_collect(),
        )
        .map_err(|e| describe(&url, &e))?;
        for (r, b) in ranges.iter().zip(&fetched) {
            count_get(b.len());
            if b.len() as u64 != r.end - r.start {
                return Err(format!(
                    "{url}: bytes {}..{} gave {} bytes: the object is shorter than its footer says (truncated, or replaced while being read)",
                    r.start,
                    r.end,
                    b.len()
                ));
            }
        }
        Ok(fetched)
    }

    /// The whole object as a blocking reader that fetches as it is read.
    pub fn reader(&self, key: &str) -> Result<StreamReader, String> {
        let url = self.url(key);
        let stream = block_on(self.store.get(&Self::path(key)))
            .map_err(|e| describe(&url, &e))?
            .into_stream();
        GET_REQUESTS.fetch_add(1, Ordering::Relaxed);
        Ok(StreamReader {
            url,
            stream,
            current: Bytes::new(),
        })
    }

    /// The whole object.
    pub fn get(&self, key: &str) -> Result<Bytes, String> {
        let url = self.url(key);
        let bytes = block_on(async { self.store.get(&Self::path(key)).await?.bytes().await })
            .map_err(|e| describe(&url, &e))?;
        count_get(bytes.len());
        Ok(bytes)
    }

    /// Writes an object (replacing one there).
    pub fn put(&self, key: &str, bytes: Bytes) -> Result<(), String> {
        self.put_all(vec![(key.to_owned(), bytes)])
    }

    /// Writes several objects concurrently.
    pub fn put_all(&self, objects: Vec<(String, Bytes)>) -> Result<(), String> {
        concurrently(objects, |(key, bytes)| async move {
            let len = bytes.len();
            self.store
                .put(&Self::path(&key), PutPayload::from(bytes))
                .await
                .map_err(|e| describe(&self.url(&key), &e))?;
            PUT_REQUESTS.fetch_add(1, Ordering::Relaxed);
            BYTES_STORED.fetch_add(len as u64, Ordering::Relaxed);
            Ok(())
        })
    }

    /// Keys and sizes of the objects under `prefix` (every depth), sorted by key.
    pub fn list(&self, prefix: &str) -> Result<Vec<(String, u64)>, String> {
        let prefix_path = (!prefix.is_empty()).then(|| Self::path(prefix));
        let mut found: Vec<(String, u64)> = block_on(
            self.store
                .list(prefix_path.as_ref())
                .map_ok(|m| (m.location.to_string(), m.size))
                .try_collect(),
        )
        .map_err(|e| describe(&self.url(prefix), &e))?;
        GET_REQUESTS.fetch_add(1, Ordering::Relaxed);
        found.sort();
        Ok(found)
    }

    /// Copies objects inside the bucket, concurrently, `(from, to)` keys.
    pub fn copy_all(&self, pairs: &[(String, String)]) -> Result<(), String> {
        concurrently(pairs, |(from, to)| async move {
            self.store
                .copy(&Self::path(from), &Self::path(to))
                .await
                .map_err(|e| describe(&self.url(from), &e))?;
            PUT_REQUESTS.fetch_add(1, Ordering::Relaxed);
            Ok(())
        })
    }

    /// Deletes objects (absent ones are not an error).
    pub fn delete_all(&self, keys: &[String]) -> Result<(), String> {
        concurrently(keys, |key| async move {
            match self.store.delete(&Self::path(key)).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(describe(&self.url(key), &e)),
            }
        })
    }
}

/// A blocking [`std::io::Read`] over an object's byte stream (CSV is read as it arrives).
pub struct StreamReader {
    url: String,
    stream: futures::stream::BoxStream<'static, object_store::Result<Bytes>>,
    current: Bytes,
}

impl std::fmt::Debug for StreamReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamReader")
            .field("url", &self.url)
            .finish_non_exhaustive()
    }
}

impl std::io::Read for StreamReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        while self.current.is_empty() {
            match block_on(self.stream.next()) {
                None => return Ok(0),
                Some(Ok(b)) => {
                    BYTES_FETCHED.fetch_add(b.len() as u64, Ordering::Relaxed);
                    self.current = b;
                }
                Some(Err(e)) => return Err(std::io::Error::other(describe(&self.url, &e))),
            }
        }
        let n = buf.len().min(self.current.len());
        buf[..n].copy_from_slice(&self.current.split_to(n));
        Ok(n)
    }
}
