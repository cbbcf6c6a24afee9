//! Small helpers shared by the `read` and `write` stages.

use std::path::Path;

/// True when a parameter still holds an unsubstituted `${name}` reference.
pub(crate) fn is_unset(value: &str) -> bool {
    value.contains("${")
}

/// The lower-case extension of a path (`"parquet"`), if any.
pub(crate) fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
}

/// A path for messages.
pub(crate) fn show(path: &Path) -> String {
    path.display().to_string()
}
