//! Suite files: which configs ("games") to run, with which seeds and overrides, and how to
//! evaluate them. Parsed and validated like configs ([`crate::config`]): every problem is named
//! with `file:line:column`, and each run's config is loaded with the suite's overrides at load
//! time, so a bad override or a missing config is an error before anything runs.
//!
//! ```toml
//! name = "smoke"
//! games = ["toy/catch.toml", "atari/pong.toml"]     # shipped config names or paths
//! seeds = [1, 2]
//! overrides = ["train.total_steps=300"]            # `--set` strings, for every run
//! [game_overrides]                                 # and per config, after those
//! "atari/pong.toml" = ["train.batch_size=8"]
//! [eval]
//! episodes = 20                                    # default 20, the paper's
//! mode = "greedy"                                  # or "sampled"; default greedy
//! ```

use crate::config::{self, ConfigError, EnvKind, Problem, line_col};
use crate::train::resume::RunConfig;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};
use toml::Spanned;

/// Suites shipped inside the binary, so `octorm suite run smoke.toml` works from any directory.
static EMBEDDED: &[(&str, &str)] = include!(concat!(env!("OUT_DIR"), "/embedded_suites.rs"));

/// The names of the suites shipped with the binary (`atari100k.toml`, `smoke.toml`).
pub fn shipped_suites() -> impl Iterator<Item = &'static str> {
    EMBEDDED.iter().map(|(name, _)| *name)
}

/// A suite file that failed to load (the command layer exits with code 2).
#[derive(Debug, thiserror::Error)]
pub enum SuiteError {
    #[error(
        "suite `{name}` not found: no such file relative to {cwd}, and no shipped suite of that name (shipped: {shipped})"
    )]
    NotFound {
        name: String,
        cwd: String,
        shipped: String,
    },
    #[error("cannot read suite {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid suite {source_name}:\n{}", Problems(problems))]
    Invalid {
        source_name: String,
        problems: Vec<Problem>,
    },
}

struct Problems<'a>(&'a [Problem]);

impl fmt::Display for Problems<'_> {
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

/// How runs are evaluated once trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EvalMode {
    /// The policy's most probable action (the reference's evaluation).
    #[default]
    Greedy,
    /// Actions sampled from the policy.
    Sampled,
}

/// The suite's evaluation: `octorm eval --episodes N --greedy|--sampled` after training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    pub episodes: u32,
    pub mode: EvalMode,
}

impl Default for EvalSpec {
    fn default() -> Self {
        Self {
            episodes: 20,
            mode: EvalMode::Greedy,
        }
    }
}

/// The file as written: spans kept for messages.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSuite {
    name: Option<String>,
    #[serde(default)]
    description: String,
    games: Spanned<Vec<Spanned<String>>>,
    seeds: Spanned<Vec<u64>>,
    #[serde(default)]
    overrides: Vec<Spanned<String>>,
    #[serde(default)]
    game_overrides: BTreeMap<Spanned<String>, Vec<Spanned<String>>>,
    #[serde(default)]
    eval: Option<Spanned<RawEval>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEval {
    episodes: Option<u32>,
    mode: Option<EvalMode>,
}

/// A suite with every default filled in, as `DIR/suite.toml` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resolved {
    pub name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    /// As the runs name them: a shipped config's name, or an absolute path.
    pub games: Vec<String>,
    pub seeds: Vec<u64>,
    pub overrides: Vec<String>,
    #[serde(default)]
    pub game_overrides: BTreeMap<String, Vec<String>>,
    pub eval: EvalSpec,
}

/// One run of a suite: a config trained with one seed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunSpec {
    /// `<config stem>-s<seed>`: the run's directory under `DIR/runs/`.
    pub id: String,
    /// The ROM name for Atari (`pong`, `ms_pacman`), `catch` for the toy game, the boss for
    /// Hollow Knight.
    pub game: String,
    /// A shipped config's name, or an absolute path to a config file.
    pub config: String,
    pub seed: u64,
    /// Every `--set` the run is started with: the suite's, the config's own, then
    /// `train.seed=<seed>`.
    pub overrides: Vec<String>,
    /// The run's planned env steps (`train.total_steps` after the overrides).
    pub total_steps: u64,
}

/// A loaded, validated suite.
#[derive(Debug, Clone)]
pub struct Suite {
    /// The path read, or `<shipped>/smoke.toml`.
    pub source_name: String,
    pub resolved: Resolved,
    /// Game-major, seeds in the order given: the order of the Slurm array's task indices.
    pub runs: Vec<RunSpec>,
    /// Each run's config as its `config.toml` will record it (index-aligned with `runs`).
    pub records: Vec<String>,
}

/// `DIR/suite.json`: what marks a directory as a suite's, read by `suite status` and `suite
/// report`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteRecord {
    pub format: String,
    pub version: u32,
    pub name: String,
    /// The suite file the runs came from.
    pub source: String,
    pub eval: EvalSpec,
    pub runs: Vec<RunSpec>,
}

pub const RECORD_FORMAT: &str = "octorm-suite";
pub const RECORD_VERSION: u32 = 1;

impl Suite {
    /// The record `DIR/suite.json` holds.
    pub fn record(&self) -> SuiteRecord {
        SuiteRecord {
            format: RECORD_FORMAT.into(),
            version: RECORD_VERSION,
            name: self.resolved.name.clone(),
            source: self.source_name.clone(),
            eval: self.resolved.eval,
            runs: self.runs.clone(),
        }
    }
}

impl SuiteRecord {
    /// Reads `dir/suite.json`; `Ok(None)` where there is none.
    pub fn read(dir: &Path) -> anyhow::Result<Option<Self>> {
        use anyhow::Context;
        let path = dir.join("suite.json");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let record: Self = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a suite record", path.display()))?;
        if record.format != RECORD_FORMAT {
            anyhow::bail!(
                "{} is not a suite record (format `{}`)",
                path.display(),
                record.format
            );
        }
        Ok(Some(record))
    }
}

/// Finds `name` as [`config::resolve`] finds configs: a path relative to the working directory
/// first, then a shipped suite (`smoke.toml`, `smoke` or `suites/smoke.toml`).
pub fn resolve(name: &str) -> Result<(String, String), SuiteError> {
    config::find_shipped(name, "suites", EMBEDDED)
        .map_err(|(path, source)| SuiteError::Io { path, source })?
        .ok_or_else(|| SuiteError::NotFound {
            name: name.to_string(),
            cwd: config::working_dir(),
            shipped: shipped_suites().collect::<Vec<_>>().join(", "),
        })
}

/// Resolves, parses and validates a suite, loading every run's config.
pub fn load(name: &str) -> Result<Suite, SuiteError> {
    let (source_name, text) = resolve(name)?;
    parse(&source_name, &text)
}

/// Parses suite text and validates it; `source_name` is used in messages and for the default
/// name (its file stem).
pub fn parse(source_name: &str, text: &str) -> Result<Suite, SuiteError> {
    let at = |offset: usize| line_col(source_name, text, offset);
    let invalid = |problems| SuiteError::Invalid {
        source_name: source_name.to_string(),
        problems,
    };
    let raw: RawSuite = toml::from_str(text).map_err(|e| {
        let (location, key) = match e.span() {
            Some(span) => (at(span.start), config::key_at(text, span.start)),
            None => (source_name.to_string(), None),
        };
        invalid(vec![Problem {
            location,
            key,
            message: e.message().trim().to_string(),
        }])
    })?;
    let mut problems = Vec::new();
    let mut problem = |offset: usize, key: &str, message: String| {
        problems.push(Problem {
            location: at(offset),
            key: Some(key.to_string()),
            message,
        })
    };

    let name = raw.name.clone().unwrap_or_else(|| {
        Path::new(source_name)
            .file_stem()
            .map_or("suite".into(), |s| s.to_string_lossy().into_owned())
    });
    if raw.games.get_ref().is_empty() {
        problem(
            raw.games.span().start,
            "games",
            "no games: name at least one config".into(),
        );
    }
    let seeds = raw.seeds.get_ref();
    if seeds.is_empty() {
        problem(
            raw.seeds.span().start,
            "seeds",
            "no seeds: give at least one".into(),
        );
    }
    if let Some(dup) = first_duplicate(seeds.iter()) {
        problem(
            raw.seeds.span().start,
            "seeds",
            format!("seed {dup} is listed twice"),
        );
    }
    if let Some(dup) = first_duplicate(raw.games.get_ref().iter().map(|g| g.get_ref())) {
        problem(
            raw.games.span().start,
            "games",
            format!("`{dup}` is listed twice"),
        );
    }
    for o in &raw.overrides {
        check_override(o, "overrides", &mut problem);
    }
    for (game, list) in &raw.game_overrides {
        if !raw
            .games
            .get_ref()
            .iter()
            .any(|g| g.get_ref() == game.get_ref())
        {
            problem(
                game.span().start,
                "game_overrides",
                format!("`{}` is not one of the suite's games", game.get_ref()),
            );
        }
        for o in list {
            check_override(o, "game_overrides", &mut problem);
        }
    }
    let eval = match &raw.eval {
        Some(e) => {
            let episodes = e.get_ref().episodes.unwrap_or(EvalSpec::default().episodes);
            if episodes == 0 {
                problem(e.span().start, "eval.episodes", "must be at least 1".into());
            }
            EvalSpec {
                episodes,
                mode: e.get_ref().mode.unwrap_or_default(),
            }
        }
        None => EvalSpec::default(),
    };

    // Every run's config, loaded with its overrides: a missing config or a bad override is an
    // error now, not when its turn comes on a cluster. Configs are checked with the first seed;
    // the seed cannot make a config invalid.
    let mut runs = Vec::new();
    let mut records = Vec::new();
    let mut games = Vec::new();
    let mut ids: BTreeMap<String, String> = BTreeMap::new();
    let mut config_problems = Vec::new();
    for entry in raw.games.get_ref() {
        let given = entry.get_ref();
        let game_overrides = raw
            .game_overrides
            .iter()
            .find(|(g, _)| g.get_ref() == given)
            .map(|(_, l)| l.as_slice())
            .unwrap_or_default();
        let spanned: Vec<&Spanned<String>> = raw.overrides.iter().chain(game_overrides).collect();
        let config_name = match config::resolve(given) {
            Ok((shipped, _)) if shipped.starts_with("<shipped>/") => {
                shipped.trim_start_matches("<shipped>/").to_string()
            }
            Ok(_) => std::path::absolute(given)
                .map_or_else(|_| given.clone(), |p| p.display().to_string()),
            Err(ConfigError::NotFound { cwd, .. }) => {
                problem(
                    entry.span().start,
                    "games",
                    format!(
                        "unknown game `{given}`: no such config file relative to {cwd}, and no shipped config of that name ({})",
                        shipped_like(given)
                    ),
                );
                continue;
            }
            Err(e) => {
                problem(entry.span().start, "games", error_chain(&e));
                continue;
            }
        };
        games.push(config_name.clone());
        // Without seeds (an error already) the configs are still checked, with seed 0.
        let checked: &[u64] = if seeds.is_empty() { &[0] } else { seeds };
        for (i, &seed) in checked.iter().enumerate() {
            let mut overrides: Vec<String> = spanned.iter().map(|o| o.get_ref().clone()).collect();
            overrides.push(format!("train.seed={seed}"));
            let run = match RunConfig::new_run(&config_name, &overrides) {
                Ok(run) => run,
                Err(ConfigError::Invalid { problems: ps, .. }) => {
                    for p in ps {
                        // An override's problem points at the override in the suite file; any
                        // other at the game that names the config.
                        let blamed = p
                            .location
                            .strip_prefix("--set ")
                            .and_then(|arg| spanned.iter().find(|o| o.get_ref() == arg));
                        let (offset, key) = match blamed {
                            Some(o) => (o.span().start, p.key.clone()),
                            None => (entry.span().start, p.key.clone()),
                        };
                        config_problems.push(Problem {
                            location: at(offset),
                            key,
                            message: format!("{} (config {given}: {})", p.message, p.location),
                        });
                    }
                    break;
                }
                Err(e) => {
                    problem(entry.span().start, "games", error_chain(&e));
                    break;
                }
            };
            if i == 0 && spanned.iter().any(|o| setting(o.get_ref()) == "train.seed") {
                problem(
                    entry.span().start,
                    "overrides",
                    "`train.seed` is set by `seeds`; remove it from the overrides".into(),
                );
            }
            let id = format!("{}-s{seed}", run.name);
            if let Some(other) = ids.insert(id.clone(), given.clone())
                && other != *given
            {
                problem(
                    entry.span().start,
                    "games",
                    format!(
                        "`{given}` and `{other}` give the same run names (`{id}`): runs are named after the config file's stem; copy one under another name"
                    ),
                );
            }
            runs.push(RunSpec {
                id,
                game: game_name(&run.config),
                config: config_name.clone(),
                seed,
                overrides,
                total_steps: run.config.train.total_steps,
            });
            records.push(run.record);
        }
    }
    problems.extend(config_problems);
    if !problems.is_empty() {
        return Err(invalid(problems));
    }
    let game_overrides = raw
        .game_overrides
        .iter()
        .map(|(g, l)| {
            let idx = raw
                .games
                .get_ref()
                .iter()
                .position(|e| e.get_ref() == g.get_ref());
            let key = idx.map_or_else(|| g.get_ref().clone(), |i| games[i].clone());
            (key, l.iter().map(|o| o.get_ref().clone()).collect())
        })
        .collect();
    Ok(Suite {
        source_name: source_name.to_string(),
        resolved: Resolved {
            name,
            description: raw.description,
            games,
            seeds: seeds.clone(),
            overrides: raw.overrides.iter().map(|o| o.get_ref().clone()).collect(),
            game_overrides,
            eval,
        },
        runs,
        records,
    })
}

/// The `section.key` an override sets.
fn setting(arg: &str) -> &str {
    arg.split_once('=').map_or(arg, |(k, _)| k).trim()
}

fn check_override(o: &Spanned<String>, key: &str, problem: &mut impl FnMut(usize, &str, String)) {
    if !o.get_ref().contains('=') {
        problem(
            o.span().start,
            key,
            format!(
                "`{}`: expected section.key=value, as `--set` takes",
                o.get_ref()
            ),
        );
    }
}

fn first_duplicate<T: Ord + Clone>(mut items: impl Iterator<Item = T>) -> Option<T> {
    let mut seen = BTreeSet::new();
    items.find(|item| !seen.insert(item.clone()))
}

/// The shipped configs to suggest for a name that matched none: those of the same folder.
fn shipped_like(given: &str) -> String {
    let folder = given
        .trim_start_matches("configs/")
        .split_once('/')
        .map(|(f, _)| format!("{f}/"));
    let mut names: Vec<&str> = config::shipped_configs()
        .filter(|n| folder.as_ref().is_none_or(|f| n.starts_with(f.as_str())))
        .collect();
    if names.is_empty() {
        names = config::shipped_configs().collect();
    }
    format!("shipped: {}", names.join(", "))
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(&format!(": {s}"));
        source = s.source();
    }
    text
}

/// The game a config plays, as the report's tables name it.
fn game_name(config: &config::Config) -> String {
    match config.env.kind {
        EnvKind::Atari => config.env.game.clone(),
        EnvKind::Catch => "catch".into(),
        EnvKind::HollowKnight if !config.env.boss.is_empty() => config.env.boss.clone(),
        EnvKind::HollowKnight => "hollow_knight".into(),
        EnvKind::Remote => "remote".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problems(text: &str) -> Vec<Problem> {
        match parse("s.toml", text) {
            Err(SuiteError::Invalid { problems, .. }) => problems,
            other => panic!("expected an invalid suite, got {other:?}"),
        }
    }

    #[test]
    fn runs_are_game_major_and_named_by_stem_and_seed() {
        let s = parse(
            "dir/smoke.toml",
            "games = [\"toy/catch.toml\", \"atari/pong.toml\"]\nseeds = [3, 1]\noverrides = [\"train.total_steps=50\"]\n[game_overrides]\n\"atari/pong.toml\" = [\"train.batch_size=8\"]\n",
        )
        .unwrap();
        let ids: Vec<&str> = s.runs.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(ids, ["catch-s3", "catch-s1", "pong-s3", "pong-s1"]);
        assert_eq!(s.resolved.name, "smoke");
        assert_eq!(s.runs[2].game, "pong");
        assert_eq!(s.runs[0].game, "catch");
        assert_eq!(s.runs[0].total_steps, 50);
        assert_eq!(
            s.runs[3].overrides,
            ["train.total_steps=50", "train.batch_size=8", "train.seed=1"]
        );
        assert!(s.records[3].contains("batch_size = 8"), "{}", s.records[3]);
        assert_eq!(s.resolved.eval, EvalSpec::default());
    }

    #[test]
    fn an_unknown_game_points_at_its_entry() {
        let p = problems(
            "seeds = [1]\ngames = [\n  \"atari/pong.toml\",\n  \"atari/pongg.toml\",\n]\n",
        );
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!(p[0].location, "s.toml:4:3");
        assert!(
            p[0].message.contains("unknown game `atari/pongg.toml`"),
            "{p:?}"
        );
        assert!(
            p[0].message.contains("atari/pong.toml"),
            "lists shipped: {p:?}"
        );
    }

    #[test]
    fn an_empty_seed_list_and_bad_keys_are_located() {
        let p = problems("games = [\"toy/catch.toml\"]\nseeds = []\n");
        assert_eq!(p[0].location, "s.toml:2:9");
        assert!(p[0].message.contains("no seeds"), "{p:?}");
        let p = problems("games = [\"toy/catch.toml\"]\nseeds = [1]\nseed = 2\n");
        assert_eq!(p[0].location, "s.toml:3:1");
        assert!(p[0].message.contains("unknown field `seed`"), "{p:?}");
        let p = problems("games = [\"toy/catch.toml\"]\nseeds = [1, 1]\n[eval]\nmode = \"best\"\n");
        assert!(p[0].message.contains("unknown variant `best`"), "{p:?}");
    }

    #[test]
    fn a_bad_override_points_at_the_override() {
        let p = problems(
            "games = [\"toy/catch.toml\"]\nseeds = [1]\noverrides = [\"train.total_steps=50\", \"train.batch_size=0\"]\n",
        );
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!(p[0].location, "s.toml:3:38");
        assert_eq!(p[0].key.as_deref(), Some("train.batch_size"));
        let p =
            problems("games = [\"toy/catch.toml\"]\nseeds = [1]\noverrides = [\"train.seed=4\"]\n");
        assert!(p[0].message.contains("set by `seeds`"), "{p:?}");
        let p = problems(
            "games = [\"toy/catch.toml\"]\nseeds = [1]\n[game_overrides]\n\"atari/pong.toml\" = [\"x\"]\n",
        );
        assert_eq!(p.len(), 2, "{p:?}");
    }

    #[test]
    fn every_shipped_suite_is_valid() {
        for (name, text) in EMBEDDED {
            let s = parse(name, text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!s.runs.is_empty());
        }
        let paper = load("atari100k").unwrap();
        assert_eq!(paper.runs.len(), 26 * 5);
        assert!(paper.runs.iter().all(|r| r.total_steps == 100_000));
        assert_eq!(paper.resolved.eval, EvalSpec::default());
    }
}
