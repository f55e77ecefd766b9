//! What the three TOML loaders share (`server::config`, `edge::config`,
//! `experiment::spec_file`): reading a file under the name its errors show, deserializing it with
//! toml's own errors placed on their line, and turning the span the parser kept for a value
//! (`toml::Spanned`) into `file:line: key: reason`.
//!
//! Lines come from the parser's spans only. Searching the text for a key finds the wrong line as
//! soon as another key shares its prefix (`arm` and `arm_on_start`, `heartbeat_timeout_ms` and
//! `heartbeat_period_ms`), a string or another table starts with it, or the key sits in an inline
//! table or after a dotted key. A value that was left out has no span: its error points at the
//! table it belongs to, whose span the parser keeps as well.
//!
//! ```
//! use torqued::config_file::Source;
//! #[derive(serde::Deserialize)]
//! struct File {
//!     arm_on_start: bool,
//!     arm: toml::Spanned<String>,
//! }
//! let src = Source::new("edge.toml", "arm_on_start = true\narm = \"sim\"\n");
//! let f: File = src.parse().unwrap();
//! assert!(f.arm_on_start);
//! let e = src.at(&f.arm, "experiments.arm", "reserved");
//! assert_eq!(e.to_string(), "edge.toml:2: experiments.arm: reserved");
//! ```

use std::ops::Range;
use std::path::Path;

use toml::Spanned;

/// A file that could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{path}: cannot read: {source}")]
pub struct ReadError {
    pub path: String,
    #[source]
    pub source: std::io::Error,
}

/// Text that is not TOML or does not fit the loader's schema: toml's own message, on the line of
/// the key or value it names.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}:{line}: {message}")]
pub struct SyntaxError {
    pub path: String,
    pub line: usize,
    pub message: String,
}

/// A value the loader refuses: `file:line: key: reason`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}:{line}: {key}: {reason}")]
pub struct KeyError {
    pub path: String,
    /// 1-based.
    pub line: usize,
    /// The key as the file spells it, with its table: `agent.cycle_hz`, `joint[1].node`.
    pub key: String,
    pub reason: String,
}

/// Reads a config file's text.
pub fn read(path: &Path) -> Result<String, ReadError> {
    std::fs::read_to_string(path).map_err(|source| ReadError {
        path: path.display().to_string(),
        source,
    })
}

/// The 1-based line on which `span` starts.
pub fn line(text: &str, span: Range<usize>) -> usize {
    // Counted on bytes: a span past the end, or one that toml reports inside a multi-byte
    // character, must not panic a loader on bad input.
    let end = span.start.min(text.len());
    text.as_bytes()[..end]
        .iter()
        .filter(|b| **b == b'\n')
        .count()
        + 1
}

/// A config file's text and the name its errors show.
#[derive(Debug, Clone, Copy)]
pub struct Source<'a> {
    pub path: &'a str,
    pub text: &'a str,
}

impl<'a> Source<'a> {
    pub fn new(path: &'a str, text: &'a str) -> Self {
        Self { path, text }
    }

    /// Deserializes the whole file. The schema's `Spanned` fields keep where each value was.
    pub fn parse<T: serde::Deserialize<'a>>(&self) -> Result<T, SyntaxError> {
        toml::from_str(self.text).map_err(|e| SyntaxError {
            path: self.path.to_string(),
            // toml gives a span for everything it can place; the rest is about the document.
            line: e.span().map_or(1, |s| self.line(s)),
            message: e.message().to_string(),
        })
    }

    /// The 1-based line on which `span` starts.
    pub fn line(&self, span: Range<usize>) -> usize {
        line(self.text, span)
    }

    /// The line of a value (of a table: of its header).
    pub fn line_of<T>(&self, value: &Spanned<T>) -> usize {
        self.line(value.span())
    }

    /// The line of an optional value, or `fallback` (its table's line) when it was left out.
    pub fn line_or<T>(&self, value: Option<&Spanned<T>>, fallback: usize) -> usize {
        value.map_or(fallback, |v| self.line_of(v))
    }

    /// An error at a value's line.
    pub fn at<T>(
        &self,
        value: &Spanned<T>,
        key: impl Into<String>,
        reason: impl Into<String>,
    ) -> KeyError {
        self.at_line(self.line_of(value), key, reason)
    }

    /// An error at a line found from a span (a table's, for a key that was left out).
    pub fn at_line(
        &self,
        line: usize,
        key: impl Into<String>,
        reason: impl Into<String>,
    ) -> KeyError {
        KeyError {
            path: self.path.to_string(),
            line,
            key: key.into(),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_counted_from_one_and_never_panic() {
        let text = "a = 1\nb = \"é\"\n";
        assert_eq!(line(text, 0..1), 1);
        assert_eq!(line(text, 6..7), 2);
        // Inside the two bytes of 'é', and past the end.
        assert_eq!(line(text, 12..13), 2);
        assert_eq!(line(text, 500..501), 3);
    }

    #[test]
    fn syntax_errors_carry_the_line_of_the_key() {
        #[derive(Debug, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct File {
            a: i64,
        }
        let e = Source::new("f.toml", "a = 1\nb = 2\n")
            .parse::<File>()
            .unwrap_err();
        assert_eq!(e.line, 2);
        assert!(
            e.to_string().starts_with("f.toml:2: unknown field `b`"),
            "{e}"
        );
    }
}
