//! Object storage (S3 and S3-compatible stores, with GCS, Azure and plain HTTP as the
//! `object_store` crate offers them): reading inputs, listing them by glob, and committing
//! results. Settings come only from the standard environment (`AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP`, ...), never
//! from a pipeline file; `SAGNAC_STORE_TIMEOUT_S` and `SAGNAC_STORE_RETRIES` bound how long a
//! request is waited for and how often it is retried. No message names a credential.
//!
//! Local paths never come here: everything that is not a `scheme://` URL behaves as before.

mod client;
mod errors;
mod object_file;
mod publish;
mod url;

pub use client::{
    Bucket, StreamReader, Traffic, bucket, bucket_with_settings, register_store, traffic,
};
pub use object_file::ObjectFile;
pub use publish::{SUMMARY, check_target, commit_moves, publish};
pub use url::{ObjectUrl, is_remote};

/// The URL a command-line path names, when it is one.
pub fn remote_url(path: &std::path::Path) -> Option<Result<ObjectUrl, String>> {
    let text = path.to_str()?;
    is_remote(text).then(|| ObjectUrl::parse(text))
}

/// The objects a URL with glob characters in its key matches (`s3://b/runs/*.parquet`),
/// sorted; `*` and `?` do not cross `/`. The listing starts at the key's longest prefix
/// without glob characters.
pub fn glob(pattern: &str) -> Result<Vec<ObjectUrl>, String> {
    let url = ObjectUrl::parse(pattern)?;
    let literal_len = url.key.find(['*', '?', '[']).unwrap_or(url.key.len());
    let dir_end = url.key[..literal_len].rfind('/').map_or(0, |i| i);
    let matcher =
        ::glob::Pattern::new(&url.key).map_err(|e| format!("invalid glob `{pattern}`: {e}"))?;
    let options = ::glob::MatchOptions {
        case_sensitive: true,
        require_literal_separator: true,
        require_literal_leading_dot: false,
    };
    let b = bucket(&url)?;
    Ok(b.list(&url.key[..dir_end])?
        .into_iter()
        .filter(|(k, _)| matcher.matches_with(k, options))
        .map(|(key, _)| ObjectUrl { key, ..url.clone() })
        .collect())
}

/// Whether the object exists (a missing bucket or denied access is an error naming it).
pub fn exists(url: &ObjectUrl) -> Result<bool, String> {
    Ok(bucket(url)?.size_if_present(&url.key)?.is_some())
}
