//! Rustc-style diagnostics: a message, a location in a source file, a label and notes.
//!
//! Every user mistake that the engine can place in a pipeline file becomes one of these, so
//! the CLI can print them all at once with the offending line underlined.

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The text of a pipeline file, kept so that byte spans can be turned into line:column.
#[derive(Debug, Clone)]
pub struct SourceFile {
    pub path: PathBuf,
    pub text: Arc<str>,
}

impl SourceFile {
    pub fn new(path: impl Into<PathBuf>, text: impl Into<Arc<str>>) -> Self {
        Self {
            path: path.into(),
            text: text.into(),
        }
    }

    /// 1-based line and column (in characters) of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        let before = &self.text[..offset];
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        let col = self.text[line_start..offset].chars().count() + 1;
        (line, col)
    }

    fn line_text(&self, line: usize) -> &str {
        self.text
            .lines()
            .nth(line - 1)
            .unwrap_or("")
            .trim_end_matches('\r')
    }
}

/// Where a diagnostic points.
#[derive(Debug, Clone)]
pub struct Location {
    pub source: SourceFile,
    pub span: Range<usize>,
}

/// One problem, ready to print.
#[derive(Debug, Clone)]
pub struct Diagnostic {
    pub message: String,
    pub location: Option<Location>,
    /// Short text printed under the underlined span.
    pub label: Option<String>,
    pub notes: Vec<String>,
}

impl Diagnostic {
    pub fn new(message: impl Into<String>) -> Self {
        Self {
            message: message.into(),
            location: None,
            label: None,
            notes: Vec::new(),
        }
    }

    #[must_use]
    pub fn at(mut self, source: &SourceFile, span: Range<usize>) -> Self {
        self.location = Some(Location {
            source: source.clone(),
            span,
        });
        self
    }

    #[must_use]
    pub fn label(mut self, label: impl Into<String>) -> Self {
        self.label = Some(label.into());
        self
    }

    #[must_use]
    pub fn note(mut self, note: impl Into<String>) -> Self {
        self.notes.push(note.into());
        self
    }

    /// `path:line:column` of the start of the span, if the diagnostic has a location.
    pub fn position(&self) -> Option<(PathBuf, usize, usize)> {
        self.location.as_ref().map(|loc| {
            let (line, col) = loc.source.line_col(loc.span.start);
            (loc.source.path.clone(), line, col)
        })
    }

    /// The file the diagnostic points into, if any.
    pub fn file(&self) -> Option<&Path> {
        self.location.as_ref().map(|l| l.source.path.as_path())
    }
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "error: {}", self.message)?;
        if let Some(loc) = &self.location {
            let (line, col) = loc.source.line_col(loc.span.start);
            let gutter = line.to_string().len();
            let pad = " ".repeat(gutter);
            writeln!(f, "{pad}--> {}:{line}:{col}", loc.source.path.display())?;
            writeln!(f, "{pad} |")?;
            let text = loc.source.line_text(line);
            writeln!(f, "{line} | {text}")?;
            let (end_line, end_col) = loc.source.line_col(loc.span.end.max(loc.span.start));
            let width = if end_line == line && end_col > col {
                end_col - col
            } else {
                text.chars().count().saturating_sub(col - 1).max(1)
            };
            let label = self.label.as_deref().unwrap_or("");
            writeln!(
                f,
                "{pad} | {}{} {label}",
                " ".repeat(col - 1),
                "^".repeat(width)
            )?;
        } else if let Some(label) = &self.label {
            writeln!(f, "  = {label}")?;
        }
        for note in &self.notes {
            writeln!(f, "  = note: {note}")?;
        }
        Ok(())
    }
}

/// Several diagnostics printed together, with a closing count.
#[derive(Debug, Clone, Default)]
pub struct Diagnostics(pub Vec<Diagnostic>);

impl fmt::Display for Diagnostics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for d in &self.0 {
            writeln!(f, "{d}")?;
        }
        let n = self.0.len();
        write!(
            f,
            "error: pipeline is invalid: {n} problem{}",
            if n == 1 { "" } else { "s" }
        )
    }
}

impl std::error::Error for Diagnostics {}

/// Edit distance used for "did you mean" suggestions.
pub fn levenshtein(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, ca) in a.chars().enumerate() {
        cur[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let cost = usize::from(ca != *cb);
            cur[j + 1] = (prev[j] + cost).min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// The closest candidate to `name`, if it is close enough to be a plausible typo.
pub fn did_you_mean<'a>(
    name: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<&'a str> {
    candidates
        .into_iter()
        .map(|c| (levenshtein(name, c), c))
        .filter(|(d, c)| *d <= (c.chars().count().max(name.chars().count()) / 3).max(1) + 1)
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_col_counts_from_one() {
        let src = SourceFile::new("p.toml", "a = 1\nbc = 2\n");
        assert_eq!(src.line_col(0), (1, 1));
        assert_eq!(src.line_col(6), (2, 1));
        assert_eq!(src.line_col(8), (2, 3));
    }

    #[test]
    fn suggestions_pick_close_names_only() {
        assert_eq!(
            did_you_mean("alan", ["allan", "allan_fit", "read"]),
            Some("allan")
        );
        assert_eq!(did_you_mean("zzzzzz", ["allan", "read"]), None);
        assert_eq!(levenshtein("kitten", "sitting"), 3);
    }

    #[test]
    fn rendering_underlines_the_span() {
        let src = SourceFile::new("p.toml", "x = 1\ntype = \"alan\"\n");
        let d = Diagnostic::new("unknown stage type `alan`")
            .at(&src, 13..19)
            .label("did you mean `allan`?");
        let text = d.to_string();
        assert!(text.contains("--> p.toml:2:8"), "{text}");
        assert!(text.contains("^^^^^^ did you mean"), "{text}");
    }
}
