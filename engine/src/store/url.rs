//! Object-store URLs: `s3://bucket/key`, `gs://`, `az://`, `http(s)://`. Everything that is not
//! one is a local path and behaves exactly as before.

/// The URL schemes read and written through object storage.
const SCHEMES: [&str; 8] = ["s3", "s3a", "gs", "az", "abfs", "abfss", "http", "https"];

/// Whether `location` names an object (`scheme://...`) rather than a local path.
pub fn is_remote(location: &str) -> bool {
    location
        .split_once("://")
        .is_some_and(|(scheme, _)| SCHEMES.contains(&scheme.to_ascii_lowercase().as_str()))
}

/// An object or a prefix in a bucket.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ObjectUrl {
    /// Lower-case scheme as written (`s3`, `gs`, ...).
    pub scheme: String,
    /// Bucket (container, host for http).
    pub bucket: String,
    /// Key inside the bucket, without a leading or trailing `/` (empty for the bucket itself).
    pub key: String,
}

impl ObjectUrl {
    /// Parses `scheme://bucket/key`. A key with `..` or empty segments is refused: stores
    /// differ on what they mean, and a result prefix must be unambiguous.
    pub fn parse(text: &str) -> Result<Self, String> {
        let Some((scheme, rest)) = text.split_once("://") else {
            return Err(format!(
                "{text} is not an object-store URL (scheme://bucket/key)"
            ));
        };
        let scheme = scheme.to_ascii_lowercase();
        if !SCHEMES.contains(&scheme.as_str()) {
            return Err(format!(
                "{text}: unsupported scheme `{scheme}` (use one of {})",
                SCHEMES.join(", ")
            ));
        }
        let (bucket, key) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(format!("{text} names no bucket (scheme://bucket/key)"));
        }
        let key = key.trim_end_matches('/');
        if key
            .split('/')
            .any(|s| s == ".." || s == "." || (s.is_empty() && !key.is_empty()))
        {
            return Err(format!(
                "{text}: a key may not have empty, `.` or `..` segments"
            ));
        }
        Ok(Self {
            scheme,
            bucket: bucket.to_owned(),
            key: key.to_owned(),
        })
    }

    /// This prefix with `name` (one or more `/`-separated segments) appended.
    #[must_use]
    pub fn join(&self, name: &str) -> Self {
        let name = name.trim_matches('/');
        let key = match (self.key.is_empty(), name.is_empty()) {
            (true, _) => name.to_owned(),
            (false, true) => self.key.clone(),
            (false, false) => format!("{}/{name}", self.key),
        };
        Self {
            key,
            ..self.clone()
        }
    }

    /// The last segment of the key (the object's file name).
    pub fn file_name(&self) -> &str {
        self.key.rsplit('/').next().unwrap_or_default()
    }

    /// The key relative to `prefix`, when this object is under it.
    pub fn strip_prefix(&self, prefix: &Self) -> Option<String> {
        if self.scheme != prefix.scheme || self.bucket != prefix.bucket {
            return None;
        }
        if prefix.key.is_empty() {
            return Some(self.key.clone());
        }
        self.key
            .strip_prefix(&prefix.key)
            .and_then(|r| r.strip_prefix('/'))
            .map(str::to_owned)
    }
}

impl std::fmt::Display for ObjectUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}://{}/{}", self.scheme, self.bucket, self.key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_parse_join_and_show_as_written() {
        let u = ObjectUrl::parse("s3://lab-archive/runs/2026/").unwrap();
        assert_eq!(
            (u.bucket.as_str(), u.key.as_str()),
            ("lab-archive", "runs/2026")
        );
        assert_eq!(
            u.join("a.parquet").to_string(),
            "s3://lab-archive/runs/2026/a.parquet"
        );
        assert_eq!(u.join("a.parquet").file_name(), "a.parquet");
        assert_eq!(
            u.join("x/y").strip_prefix(&u).as_deref(),
            Some("x/y"),
            "a joined key is under its prefix"
        );
        assert_eq!(ObjectUrl::parse("s3://b").unwrap().join("k").key, "k");
        assert!(ObjectUrl::parse("s3:///k").is_err());
        assert!(ObjectUrl::parse("s3://b/a//c").is_err());
        assert!(ObjectUrl::parse("s3://b/a/../c").is_err());
        assert!(ObjectUrl::parse("ftp://b/k").is_err());
        assert!(is_remote("S3://b/k") && is_remote("gs://b/k"));
        assert!(!is_remote("data/a.parquet") && !is_remote("C:\\data\\a.parquet"));
        assert!(!is_remote("file://x"), "file URLs are not object storage");
    }

    #[test]
    fn a_sibling_prefix_is_not_under_another() {
        let out = ObjectUrl::parse("s3://b/out").unwrap();
        assert_eq!(
            ObjectUrl::parse("s3://b/output/x")
                .unwrap()
                .strip_prefix(&out),
            None
        );
        assert_eq!(
            ObjectUrl::parse("s3://c/out/x").unwrap().strip_prefix(&out),
            None
        );
    }
}
