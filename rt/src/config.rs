//! Conventions every tribo config file follows, shared by `tribod` and `tribo-plant`.
//!
//! A file is parsed into raw serde structs (`deny_unknown_fields`), then validated with a
//! [`Validator`], which collects every problem with its TOML key and line rather than
//! stopping at the first. The result is a [`ConfigError`] an operator can act on:
//!
//! ```text
//! configs/rig.toml: 2 problems
//!   line 7, plant.mass_kg: must be > 0, got -0.6
//!   line 12, control.kd_n_s_per_m: must be finite, got NaN
//! ```

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// One thing wrong with a config file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Dotted TOML key, for example `plant.mass_kg` (empty when unknown).
    pub key: String,
    /// 1-based line of the key, when it is in the file.
    pub line: Option<usize>,
    /// What is wrong.
    pub message: String,
}

/// A config file that was refused, with every problem found.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct ConfigError {
    /// The file.
    pub file: PathBuf,
    /// Every problem, in file order where known.
    pub problems: Vec<Problem>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.problems.len();
        write!(
            f,
            "{}: {n} problem{}",
            self.file.display(),
            if n == 1 { "" } else { "s" }
        )?;
        for p in &self.problems {
            write!(f, "\n  ")?;
            if let Some(line) = p.line {
                write!(f, "line {line}, ")?;
            }
            if !p.key.is_empty() {
                write!(f, "{}: ", p.key)?;
            }
            write!(f, "{}", p.message)?;
        }
        Ok(())
    }
}

impl ConfigError {
    /// A single problem not tied to a key (for example an unreadable file).
    pub fn file(file: &Path, message: impl Into<String>) -> Self {
        Self {
            file: file.to_owned(),
            problems: vec![Problem {
                key: String::new(),
                line: None,
                message: message.into(),
            }],
        }
    }
}

fn line_of(src: &str, offset: usize) -> usize {
    src[..offset.min(src.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// Line of dotted `key` (parts like `steps[1]` index arrays of tables) in the document; the
/// deepest part found when the full key is absent (a missing key is reported at its table).
fn locate(doc: Option<&toml_edit::Document<String>>, src: &str, key: &str) -> Option<usize> {
    let mut table: &dyn toml_edit::TableLike = doc?.as_table();
    let mut span = None;
    for part in key.split('.') {
        let (name, index) = match part.split_once('[') {
            Some((name, rest)) => (name, rest.trim_end_matches(']').parse::<usize>().ok()),
            None => (part, None),
        };
        let Some((k, item)) = table.get_key_value(name) else {
            break;
        };
        span = k.span().or(span);
        let next = match (item, index) {
            (toml_edit::Item::ArrayOfTables(array), Some(i)) => match array.get(i) {
                Some(t) => {
                    span = t.span().or(span);
                    Some(t as &dyn toml_edit::TableLike)
                }
                None => None,
            },
            _ => item.as_table_like(),
        };
        match next {
            Some(t) => table = t,
            None => break,
        }
    }
    span.map(|s| line_of(src, s.start))
}

/// The `[ipc]` section both processes share: which instance's services to use.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IpcSection {
    /// The instance prefix (see [`tribo_protocol::ServiceNames`]).
    pub instance: String,
}

impl Default for IpcSection {
    fn default() -> Self {
        Self {
            instance: "default".into(),
        }
    }
}

impl IpcSection {
    /// The validated instance name.
    pub fn validate(self, v: &mut Validator) -> String {
        if let Err(e) = tribo_protocol::ServiceNames::new(&self.instance) {
            v.problem("ipc.instance", e.to_string());
        }
        self.instance
    }
}

/// Collects the problems of one file while its raw values are turned into validated ones.
pub struct Validator<'a> {
    file: PathBuf,
    src: &'a str,
    doc: Option<toml_edit::Document<String>>,
    problems: Vec<Problem>,
}

impl<'a> Validator<'a> {
    /// Starts validating `src`, read from `file`.
    pub fn new(file: &Path, src: &'a str) -> Self {
        Self {
            file: file.to_owned(),
            src,
            doc: toml_edit::Document::parse(src.to_owned()).ok(),
            problems: Vec::new(),
        }
    }

    /// Records a problem with `key`.
    pub fn problem(&mut self, key: &str, message: impl Into<String>) {
        let line = locate(self.doc.as_ref(), self.src, key);
        self.problems.push(Problem {
            key: key.to_owned(),
            line,
            message: message.into(),
        });
    }

    /// `value` must be finite.
    pub fn finite(&mut self, key: &str, value: f64) -> f64 {
        if !value.is_finite() {
            self.problem(key, format!("must be finite, got {value}"));
        }
        value
    }

    /// `value` must be finite and > 0.
    pub fn positive(&mut self, key: &str, value: f64) -> f64 {
        if !value.is_finite() {
            self.problem(key, format!("must be finite, got {value}"));
        } else if value <= 0.0 {
            self.problem(key, format!("must be > 0, got {value}"));
        }
        value
    }

    /// `value` must be finite and >= 0.
    pub fn non_negative(&mut self, key: &str, value: f64) -> f64 {
        if !value.is_finite() {
            self.problem(key, format!("must be finite, got {value}"));
        } else if value < 0.0 {
            self.problem(key, format!("must be >= 0, got {value}"));
        }
        value
    }

    /// `value` must lie in `[min, max]`.
    pub fn in_range<T: PartialOrd + fmt::Display + Copy>(
        &mut self,
        key: &str,
        value: T,
        min: T,
        max: T,
    ) -> T {
        // Written so that NaN fails too.
        if !(value >= min && value <= max) {
            self.problem(key, format!("must be in [{min}, {max}], got {value}"));
        }
        value
    }

    /// Ends validation: the value when nothing was wrong, else every problem.
    pub fn finish<T>(mut self, value: T) -> Result<T, ConfigError> {
        if self.problems.is_empty() {
            Ok(value)
        } else {
            self.problems.sort_by_key(|p| p.line.unwrap_or(usize::MAX));
            Err(ConfigError {
                file: self.file,
                problems: self.problems,
            })
        }
    }
}

/// Reads and parses `file` into the raw struct `T`, mapping TOML and serde errors (unknown
/// keys, wrong types) to a [`ConfigError`] with the line. Returns the text for validation.
///
/// A file that others may write (mode `o+w`) is refused: whoever can edit it controls
/// what the process loads and commands.
pub fn parse_file<T: DeserializeOwned>(file: &Path) -> Result<(T, String), ConfigError> {
    use std::os::unix::fs::PermissionsExt;
    if let Ok(meta) = std::fs::metadata(file)
        && meta.is_file()
        && meta.permissions().mode() & 0o002 != 0
    {
        return Err(ConfigError::file(
            file,
            format!(
                "the config file is writable by others (mode {:04o}); refused (chmod o-w)",
                meta.permissions().mode() & 0o7777
            ),
        ));
    }
    let src = std::fs::read_to_string(file)
        .map_err(|e| ConfigError::file(file, format!("cannot read the config file: {e}")))?;
    let raw = parse_str(file, &src)?;
    Ok((raw, src))
}

/// Parses `src` (read from `file`) into the raw struct `T`.
pub fn parse_str<T: DeserializeOwned>(file: &Path, src: &str) -> Result<T, ConfigError> {
    toml::from_str(src).map_err(|e| {
        let line = e.span().map(|s| line_of(src, s.start));
        let key = e
            .span()
            .and_then(|s| key_at(src, s.start))
            .unwrap_or_default();
        ConfigError {
            file: file.to_owned(),
            problems: vec![Problem {
                key,
                line,
                message: e.message().trim().to_owned(),
            }],
        }
    })
}

/// The dotted key whose entry starts on the line of `offset`, from the table headers above
/// it: good enough to name the key a parse error points at.
fn key_at(src: &str, offset: usize) -> Option<String> {
    let line_start = src[..offset.min(src.len())]
        .rfind('\n')
        .map(|i| i + 1)
        .unwrap_or(0);
    let line = src[line_start..].lines().next()?.trim();
    let mut table = String::new();
    for l in src[..line_start].lines() {
        let l = l.trim();
        if l.starts_with('[') {
            table = l.trim_matches(|c| c == '[' || c == ']').trim().to_owned();
        }
    }
    if line.starts_with('[') {
        return Some(
            line.trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_owned(),
        );
    }
    let name = line.split('=').next()?.trim();
    if name.is_empty() {
        return None;
    }
    Some(if table.is_empty() {
        name.to_owned()
    } else {
        format!("{table}.{name}")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Raw {
        plant: Plant,
    }
    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Plant {
        mass_kg: f64,
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let src = "# rig\n[plant]\nmass_kg = 0.6\nmass_gk = 1.0\n";
        let err = parse_str::<Raw>(Path::new("rig.toml"), src).unwrap_err();
        let p = &err.problems[0];
        assert_eq!(p.line, Some(4));
        assert_eq!(p.key, "plant.mass_gk");
        assert!(p.message.contains("mass_gk"), "{}", p.message);
    }

    #[test]
    fn validation_problems_carry_key_and_line() {
        let src = "[plant]\n\nmass_kg = -0.6\n";
        let mut v = Validator::new(Path::new("rig.toml"), src);
        v.positive("plant.mass_kg", -0.6);
        v.positive("plant.absent", f64::NAN);
        let err = v.finish(()).unwrap_err();
        // A key absent from the file is reported at its table.
        assert_eq!(err.problems[0].key, "plant.absent");
        assert_eq!(err.problems[0].line, Some(1));
        assert_eq!(err.problems[1].line, Some(3));
        let text = err.to_string();
        assert!(
            text.contains("line 3, plant.mass_kg: must be > 0, got -0.6"),
            "{text}"
        );
        assert!(text.contains("plant.absent: must be finite"), "{text}");
    }

    #[test]
    fn keys_in_arrays_of_tables_are_located() {
        let src =
            "[belt]\nprofile = \"steps\"\n[[belt.steps]]\nat_s = 0\n[[belt.steps]]\nat_s = -1\n";
        let mut v = Validator::new(Path::new("p.toml"), src);
        v.non_negative("belt.steps[1].at_s", -1.0);
        assert_eq!(v.finish(()).unwrap_err().problems[0].line, Some(6));
    }
}
