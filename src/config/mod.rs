//! Run configuration: the TOML schema, where config files are found, `--set` overrides and
//! validation with messages that point at the offending line.
//!
//! Loading is three steps, each with its own kind of error:
//! 1. the file is parsed into [`Config`] (syntax, unknown keys, wrong types: the toml span
//!    gives the line and column);
//! 2. `--set section.key=value` overrides are applied (errors name the override);
//! 3. [`validate`] checks ranges and cross-field rules (errors are located in the file by key,
//!    or attributed to the override that set the value).

mod schema;
mod validate;

pub use schema::*;
pub use validate::validate;

use std::fmt;
use std::path::{Path, PathBuf};

/// Configs shipped inside the binary, so `--config atari/pong.toml` works from any directory.
static EMBEDDED: &[(&str, &str)] = include!(concat!(env!("OUT_DIR"), "/embedded_configs.rs"));

/// The names of the configs shipped with the binary (`atari/pong.toml`, ...).
pub fn shipped_configs() -> impl Iterator<Item = &'static str> {
    EMBEDDED.iter().map(|(name, _)| *name)
}

/// A config that failed to load. Shown to people as is; the command layer exits with code 2.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(
        "config `{name}` not found: no such file relative to {cwd}, and no shipped config of that name (shipped: {shipped})"
    )]
    NotFound {
        name: String,
        cwd: String,
        shipped: String,
    },
    #[error("cannot read config {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid config {source_name}:\n{}", DisplayProblems(problems))]
    Invalid {
        source_name: String,
        problems: Vec<Problem>,
    },
}

/// One thing wrong with a config, with where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// `file:line:column`, `--set key=value`, or the file alone for a default value.
    pub location: String,
    /// Dotted key (`train.batch_size`), when known.
    pub key: Option<String>,
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.key {
            Some(key) => write!(f, "{}: `{}`: {}", self.location, key, self.message),
            None => write!(f, "{}: {}", self.location, self.message),
        }
    }
}

struct DisplayProblems<'a>(&'a [Problem]);

impl fmt::Display for DisplayProblems<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, p) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "  {p}")?;
        }
        Ok(())
    }
}

/// A config as loaded: the settings plus where they came from (for messages and run records).
#[derive(Debug, Clone)]
pub struct LoadedConfig {
    pub config: Config,
    /// The path read, or `<shipped>/atari/pong.toml` for a config embedded in the binary.
    pub source_name: String,
    /// The `--set` overrides applied, as given.
    pub overrides: Vec<String>,
}

/// Finds `name`: a path relative to the working directory first, then a shipped config
/// (`atari/pong.toml`, `atari/pong` or `configs/atari/pong.toml`). Returns the display name and
/// the text.
pub fn resolve(name: &str) -> Result<(String, String), ConfigError> {
    find_shipped(name, "configs", EMBEDDED)
        .map_err(|(path, source)| ConfigError::Io { path, source })?
        .ok_or_else(|| ConfigError::NotFound {
            name: name.to_string(),
            cwd: working_dir(),
            shipped: shipped_configs().collect::<Vec<_>>().join(", "),
        })
}

/// The display name and text of `name`: a file relative to the working directory first, else
/// one of `embedded`, the shipped files of `folder` (named with or without `folder/` and
/// `.toml`); `None` where it is neither. Configs and suites are found this way.
pub(crate) fn find_shipped(
    name: &str,
    folder: &str,
    embedded: &[(&str, &str)],
) -> Result<Option<(String, String)>, (PathBuf, std::io::Error)> {
    let path = Path::new(name);
    if path.is_file() {
        let text = std::fs::read_to_string(path).map_err(|e| (path.to_path_buf(), e))?;
        return Ok(Some((path.display().to_string(), text)));
    }
    let key = name
        .strip_prefix(folder)
        .and_then(|k| k.strip_prefix('/'))
        .unwrap_or(name);
    let with_ext = if key.ends_with(".toml") {
        key.to_string()
    } else {
        format!("{key}.toml")
    };
    Ok(embedded
        .iter()
        .find(|(n, _)| *n == with_ext)
        .map(|(shipped, text)| (format!("<shipped>/{shipped}"), text.to_string())))
}

/// The working directory for messages.
pub(crate) fn working_dir() -> String {
    std::env::current_dir()
        .map(|d| d.display().to_string())
        .unwrap_or_else(|_| "the working directory".into())
}

/// Resolves, parses, overrides and validates a config.
pub fn load(name: &str, overrides: &[String]) -> Result<LoadedConfig, ConfigError> {
    let (source_name, text) = resolve(name)?;
    let config = parse(&source_name, &text, overrides)?;
    Ok(LoadedConfig {
        config,
        source_name,
        overrides: overrides.to_vec(),
    })
}

/// Parses config text, applies overrides and validates. `source_name` is used in messages.
pub fn parse(source_name: &str, text: &str, overrides: &[String]) -> Result<Config, ConfigError> {
    let invalid = |problems| ConfigError::Invalid {
        source_name: source_name.to_string(),
        problems,
    };
    let mut config: Config = toml::from_str(text).map_err(|e| {
        let (location, key) = match e.span() {
            Some(span) => (
                line_col(source_name, text, span.start),
                key_at(text, span.start),
            ),
            None => (source_name.to_string(), None),
        };
        invalid(vec![Problem {
            location,
            key,
            message: e.message().trim().to_string(),
        }])
    })?;

    let mut set_by: Vec<(String, String)> = Vec::new();
    for arg in overrides {
        let (key, applied) = apply_override(&config, arg).map_err(|message| {
            invalid(vec![Problem {
                location: format!("--set {arg}"),
                key: None,
                message,
            }])
        })?;
        config = applied;
        set_by.push((key, arg.clone()));
    }

    let problems: Vec<Problem> = validate(&config)
        .into_iter()
        .map(|(key, message)| {
            let location = if let Some((_, arg)) = set_by.iter().rev().find(|(k, _)| *k == key) {
                format!("--set {arg}")
            } else if let Some(offset) = key_offset(text, &key) {
                line_col(source_name, text, offset)
            } else {
                format!("{source_name} (default value)")
            };
            Problem {
                location,
                key: Some(key),
                message,
            }
        })
        .collect();
    if problems.is_empty() {
        Ok(config)
    } else {
        Err(invalid(problems))
    }
}

/// Applies one `section.key=value` (or `section.sub.key=value`) to a config. The value is read
/// as a TOML value (`1e-4`, `true`, `["a", "b"]`, `"text"`); anything that does not parse as one
/// is taken as a bare string, so `--set env.game=breakout` works unquoted.
fn apply_override(config: &Config, arg: &str) -> Result<(String, Config), String> {
    let (key, raw) = arg
        .split_once('=')
        .ok_or_else(|| "expected section.key=value".to_string())?;
    let key = key.trim();
    let path: Vec<&str> = key.split('.').collect();
    if path.len() < 2 || path.iter().any(|p| p.is_empty()) {
        return Err(format!("`{key}` is not of the form section.key"));
    }
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("just parsed"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let mut table = toml::Table::try_from(config).map_err(|e| e.to_string())?;
    let (field, parents) = path.split_last().expect("at least two parts");
    let mut current = &mut table;
    for (depth, part) in parents.iter().enumerate() {
        let names: Vec<String> = current
            .iter()
            .filter(|(_, v)| v.is_table())
            .map(|(k, _)| k.clone())
            .collect();
        current = current
            .get_mut(*part)
            .and_then(toml::Value::as_table_mut)
            .ok_or_else(|| {
                let what = if depth == 0 { "section" } else { "table" };
                format!(
                    "unknown {what} `{}`, expected one of {}",
                    parents[..=depth].join("."),
                    names.join(", ")
                )
            })?;
    }
    current.insert(field.to_string(), value);
    let config = Config::deserialize(toml::Value::Table(table))
        .map_err(|e| format!("in [{}]: {}", parents.join("."), e.message().trim()))?;
    Ok((key.to_string(), config))
}

use serde::Deserialize as _;

/// `source_name:line:column` of byte `offset` in `text` (also for suite files, [`crate::suite::file`]).
pub(crate) fn line_col(source_name: &str, text: &str, offset: usize) -> String {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    format!("{source_name}:{line}:{col}")
}

/// Byte offset of a dotted key (`train.seed`, `env.catch.size`) in the file, if the file sets it.
fn key_offset(text: &str, dotted: &str) -> Option<usize> {
    let doc = toml::de::DeTable::parse(text).ok()?;
    let mut table = doc.get_ref();
    let mut parts = dotted.split('.').peekable();
    while let Some(part) = parts.next() {
        let (k, v) = table.iter().find(|(k, _)| k.get_ref() == part)?;
        if parts.peek().is_none() {
            return Some(k.span().start);
        }
        let toml::de::DeValue::Table(inner) = v.get_ref() else {
            return None;
        };
        table = inner;
    }
    None
}

/// The dotted key of the innermost entry (key or value) that covers `offset`, for errors that
/// only carry a span.
pub(crate) fn key_at(text: &str, offset: usize) -> Option<String> {
    fn search(table: &toml::de::DeTable<'_>, offset: usize, prefix: &str) -> Option<String> {
        for (k, v) in table.iter() {
            let name = if prefix.is_empty() {
                k.get_ref().to_string()
            } else {
                format!("{prefix}.{}", k.get_ref())
            };
            if let toml::de::DeValue::Table(inner) = v.get_ref() {
                if let Some(found) = search(inner, offset, &name) {
                    return Some(found);
                }
                if k.span().contains(&offset) {
                    return Some(name);
                }
            } else if (k.span().start..v.span().end.max(k.span().end)).contains(&offset) {
                return Some(name);
            }
        }
        None
    }
    let doc = toml::de::DeTable::parse(text).ok()?;
    search(doc.get_ref(), offset, "")
}

#[cfg(test)]
mod tests {
    use super::*;

    const OBJ: &str = "[objects]\nnames = [\"a\"]\n";

    fn problems(text: &str, overrides: &[&str]) -> Vec<Problem> {
        let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        match parse("test.toml", text, &overrides) {
            Err(ConfigError::Invalid { problems, .. }) => problems,
            other => panic!("expected invalid config, got {other:?}"),
        }
    }

    #[test]
    fn unset_fields_are_the_paper_defaults() {
        let c = parse("x.toml", OBJ, &[]).unwrap();
        assert_eq!(
            c,
            Config {
                objects: ObjectsSection {
                    names: vec!["a".into()],
                    ..Default::default()
                },
                ..Default::default()
            }
        );
        assert_eq!(c.world_model.learning_rate, 1e-4);
        assert_eq!(c.agent.gamma, 0.985);
        assert_eq!(c.env.frame_skip, 4);
    }

    #[test]
    fn unknown_key_points_at_its_line() {
        let p = problems("[env]\ngame = \"pong\"\nframe_skipp = 4\n", &[]);
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].location, "test.toml:3:1");
        assert_eq!(p[0].key.as_deref(), Some("env.frame_skipp"));
        assert!(
            p[0].message.contains("unknown field `frame_skipp`"),
            "{p:?}"
        );
        assert!(
            p[0].message.contains("frame_skip"),
            "lists accepted keys: {p:?}"
        );
    }

    #[test]
    fn wrong_type_names_key_and_position() {
        let p = problems("[train]\n\nbatch_size = \"big\"\n", &[]);
        assert_eq!(p[0].key.as_deref(), Some("train.batch_size"));
        assert!(p[0].location.starts_with("test.toml:3:"), "{p:?}");
    }

    #[test]
    fn out_of_range_is_located_in_file() {
        let p = problems(&format!("{OBJ}[env]\nframe_skip = 0\n"), &[]);
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].location, "test.toml:4:1");
        assert_eq!(p[0].key.as_deref(), Some("env.frame_skip"));
    }

    #[test]
    fn overrides_apply_and_are_blamed() {
        let ok = parse("", OBJ, &["world_model.learning_rate=3e-4".into()]).unwrap();
        assert_eq!(ok.world_model.learning_rate, 3e-4);
        let ok = parse("", OBJ, &["env.game=breakout".into()]).unwrap();
        assert_eq!(ok.env.game, "breakout");
        let p = problems(OBJ, &["agent.learning_rate=-1"]);
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!(p[0].location, "--set agent.learning_rate=-1");
        let p = problems(OBJ, &["agent.nope=1"]);
        assert!(p[0].message.contains("unknown field `nope`"), "{p:?}");
        let p = problems(OBJ, &["nosection.x=1"]);
        assert!(p[0].message.contains("unknown section"), "{p:?}");
    }

    #[test]
    fn nested_tables_are_located_and_overridable() {
        let text =
            "[env]\nkind = \"catch\"\n[env.catch]\nballs = 0\n[objects]\nnames = [\"ball\"]\n";
        let p = problems(text, &[]);
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!(p[0].location, "test.toml:4:1");
        assert_eq!(p[0].key.as_deref(), Some("env.catch.balls"));
        let c = parse("t", text, &["env.catch.balls=3".into()]).unwrap();
        assert_eq!(c.env.catch.balls, 3);
        let p = problems(text, &["env.catch.bals=3"]);
        assert!(
            p[0].message
                .contains("in [env.catch]: unknown field `bals`"),
            "{p:?}"
        );
        let p = problems("[env.catch]\nsize = \"x\"\n", &[]);
        assert_eq!(p[0].key.as_deref(), Some("env.catch.size"), "{p:?}");
    }

    #[test]
    fn a_default_that_is_invalid_says_so() {
        let p = problems("", &[]);
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!(p[0].location, "test.toml (default value)");
        assert_eq!(p[0].key.as_deref(), Some("objects.names"));
    }

    #[test]
    fn every_shipped_config_is_valid() {
        let mut n = 0;
        for (name, text) in EMBEDDED {
            parse(name, text, &[]).unwrap_or_else(|e| panic!("{name}: {e}"));
            n += 1;
        }
        assert!(n >= 26, "only {n} shipped configs");
    }
}
