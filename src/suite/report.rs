//! `octorm suite report DIR`: a suite's final evaluations as the field reports them. Per game,
//! the mean and spread over seeds beside the OC-STORM paper's table; over all runs, the
//! human-normalised mean, median, IQM and optimality gap with stratified-bootstrap intervals,
//! the performance profile, and with `--compare` the probability of improvement over another
//! suite; per game, the learning curves of the runs' training episodes.
//!
//! Everything is read and computed before the first file is written, and files are written only
//! into the report's directory, so a report that fails leaves nothing behind and a suite's own
//! files are never touched. The statistics are in [`super::stats`]; what they mean and how they
//! were checked against rliable is in docs/statistics.md.

use super::paper::{self, METHODS, Normalisation, REPORT_METHODS};
use super::stats::{self, Aggregate, Bootstrap, Interval, Scores, StatsError};
use crate::plot::draw::{self as sheets, Area, DrawResult, FAMILY, color, render, value_label};
use crate::plot::{self, Curve, MetricsError, PlotError, Series};
use plotters::prelude::*;
use serde_json::{Value, json};
use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// How to report, from `octorm suite report`'s flags.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Where the report goes; `DIR/report` when `None`.
    pub out: Option<PathBuf>,
    /// Another suite's directory: its aggregates beside this suite's, and the probability that
    /// this suite's runs beat its runs.
    pub compare: Option<PathBuf>,
    /// Stratified-bootstrap samples per interval (at least 1).
    pub bootstrap_samples: usize,
    /// The bootstrap's seed: the same seed gives the same intervals.
    pub seed: u64,
    /// Normalise with the paper's rounded random and human scores instead of the standard ones.
    pub paper_normalisation: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self {
            out: None,
            compare: None,
            bootstrap_samples: Bootstrap::default().samples,
            seed: 0,
            paper_normalisation: false,
        }
    }
}

impl ReportOptions {
    fn bootstrap(&self) -> Bootstrap {
        Bootstrap {
            samples: self.bootstrap_samples,
            seed: self.seed,
            ..Bootstrap::default()
        }
    }

    fn normalisation(&self) -> Normalisation {
        if self.paper_normalisation {
            Normalisation::Paper
        } else {
            Normalisation::Standard
        }
    }
}

/// Why a report could not be made. Nothing has been written when one is returned, except for
/// [`ReportError::Write`] and [`ReportError::Plot`], which name the file.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(
        "{} is not a suite's directory: it has no suite.json (`octorm suite run SUITE --root DIR` \
         makes one)",
        dir.display()
    )]
    NotASuite { dir: PathBuf },
    #[error("{}: not an octorm suite record ({why})", path.display())]
    Record { path: PathBuf, why: String },
    #[error("cannot read {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not an eval.json of `octorm eval` ({why})", path.display())]
    Eval { path: PathBuf, why: String },
    #[error(
        "no run of the suite in {} has been evaluated yet: none of its {runs} runs has \
         runs/<id>/eval.json (`octorm suite status {}` shows where they stand)",
        dir.display(),
        dir.display()
    )]
    NothingEvaluated { dir: PathBuf, runs: usize },
    #[error("the bootstrap needs at least one sample (--bootstrap-samples)")]
    NoSamples,
    #[error(
        "--compare {}: the two suites have no evaluated Atari 100k game in common, so there is \
         nothing to compare",
        other.display()
    )]
    NothingShared { other: PathBuf },
    #[error("{} is not a directory; --out names the report's directory", path.display())]
    OutNotADirectory { path: PathBuf },
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error(transparent)]
    Stats(#[from] StatsError),
}

impl ReportError {
    /// The input is at fault (exit code 2), not the machine.
    pub fn is_bad_input(&self) -> bool {
        match self {
            Self::Read { .. } | Self::Write { .. } | Self::Stats(_) => false,
            Self::Plot(e) => e.is_bad_input(),
            _ => true,
        }
    }
}

/// A run of the suite with no `eval.json` yet, and what its `state.json` says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MissingRun {
    pub id: String,
    pub game: String,
    /// `pending`, `running`, `failed`, ...; `None` where the run has no `state.json`.
    pub state: Option<String>,
    /// Its Slurm job, where it has one.
    pub job: Option<String>,
}

impl std::fmt::Display for MissingRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.id)?;
        match (&self.state, &self.job) {
            (Some(s), Some(j)) => write!(f, " ({s}, Slurm job {j})"),
            (Some(s), None) => write!(f, " ({s})"),
            (None, Some(j)) => write!(f, " (Slurm job {j})"),
            (None, None) => write!(f, " (not started)"),
        }
    }
}

/// What [`write_report`] did.
#[derive(Debug, Clone)]
pub struct ReportOutcome {
    /// The report's directory.
    pub out: PathBuf,
    /// Every file written.
    pub files: Vec<PathBuf>,
    /// The runs reported (those with an evaluation), by id.
    pub reported: Vec<String>,
    /// The runs left out for want of an evaluation.
    pub missing: Vec<MissingRun>,
    /// The same for the `--compare` suite.
    pub compare_missing: Vec<MissingRun>,
    /// The suite's aggregates; empty where no evaluated game has random and human scores.
    pub aggregates: Vec<(Aggregate, Interval)>,
    /// This suite over the `--compare` suite.
    pub probability_of_improvement: Option<Interval>,
    /// What else the report says about its input (games not normalised, unreadable metrics).
    pub notes: Vec<String>,
}

impl ReportOutcome {
    /// A few lines for the terminal: what was reported, what is missing, the aggregates and the
    /// files.
    pub fn summary(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "reported {}; {} missing an evaluation",
            count(self.reported.len(), "run"),
            self.missing.len()
        );
        for m in &self.missing {
            let _ = writeln!(s, "  missing: {m}");
        }
        for m in &self.compare_missing {
            let _ = writeln!(s, "  missing in the compared suite: {m}");
        }
        for (a, i) in &self.aggregates {
            let _ = writeln!(s, "{:<15} {}", a.label(), percent_interval(i));
        }
        if let Some(p) = &self.probability_of_improvement {
            let _ = writeln!(s, "{:<15} {}", "P(improvement)", probability(p));
        }
        for n in &self.notes {
            let _ = writeln!(s, "note: {n}");
        }
        for f in &self.files {
            let _ = writeln!(s, "wrote {}", f.display());
        }
        s
    }
}

/// The report's files, in `out`.
pub const REPORT_MD: &str = "report.md";
pub const REPORT_JSON: &str = "report.json";
pub const PER_GAME_CSV: &str = "per_game.csv";
pub const AGGREGATES_CSV: &str = "aggregates.csv";
pub const AGGREGATES_PNG: &str = "aggregates.png";
pub const PROFILE_PNG: &str = "performance_profile.png";
pub const CURVES_PNG: &str = "learning_curves.png";

/// Training episodes each learning curve averages over (the progress bar's recent mean).
const CURVE_WINDOW: usize = 10;
/// Thresholds of the performance profile.
const PROFILE_POINTS: usize = 201;

/// Reads the suite in `dir` (and `opts.compare`), computes its report and writes it into
/// `opts.out` (default `dir/report`): report.md, report.json, per_game.csv, aggregates.csv
/// and the PNGs. Runs without an evaluation are listed and left out; a suite with none
/// evaluated is an error.
pub fn write_report(dir: &Path, opts: &ReportOptions) -> Result<ReportOutcome, ReportError> {
    if opts.bootstrap_samples == 0 {
        return Err(ReportError::NoSamples);
    }
    let out = opts.out.clone().unwrap_or_else(|| dir.join("report"));
    if out.exists() && !out.is_dir() {
        return Err(ReportError::OutNotADirectory { path: out });
    }
    let norm = opts.normalisation();
    let bootstrap = opts.bootstrap();
    let this = Suite::read(dir)?.summarise(norm, &bootstrap)?;
    let (other, poi) = match &opts.compare {
        Some(d) => {
            let mut o = Suite::read(d)?;
            // Two suites of one name (the same suite file, two roots) still need two labels.
            if o.name == this.suite.name {
                o.name = format!("{} (compared)", o.name);
            }
            let o = o.summarise(norm, &bootstrap)?;
            let p = compare(&this, &o, &bootstrap, d)?;
            (Some(o), Some(p))
        }
        None => (None, None),
    };
    let taus = profile_taus(&this, other.as_ref());
    let mut profiles = Vec::new();
    for s in std::iter::once(&this).chain(&other) {
        if let Some(scores) = &s.scores {
            profiles.push((
                s.suite.name.clone(),
                stats::performance_profile(scores, &taus, &bootstrap)?,
            ));
        }
    }
    let curves = learning_curves(&this);
    let mut notes = this.notes.clone();
    notes.extend(curves.notes.iter().cloned());
    if let Some(o) = &other {
        notes.extend(o.notes.iter().map(|n| format!("compared suite: {n}")));
    }
    if let Some(p) = &poi {
        notes.extend(p.notes.iter().cloned());
    }

    let report = Report {
        this: &this,
        other: other.as_ref(),
        poi: poi.as_ref(),
        taus: &taus,
        profiles: &profiles,
        bootstrap: &bootstrap,
        norm,
        notes: &notes,
    };
    std::fs::create_dir_all(&out).map_err(|source| ReportError::Write {
        path: out.clone(),
        source,
    })?;
    let mut files = vec![
        write_file(&out.join(PER_GAME_CSV), report.per_game_csv())?,
        write_file(&out.join(AGGREGATES_CSV), report.aggregates_csv())?,
        write_file(&out.join(REPORT_JSON), report.json())?,
    ];
    let mut pngs = Vec::new();
    if !this.aggregates.is_empty() {
        let rows: Vec<(String, &[(Aggregate, Interval)])> = std::iter::once(&this)
            .chain(&other)
            .filter(|s| !s.aggregates.is_empty())
            .map(|s| (s.suite.name.clone(), s.aggregates.as_slice()))
            .collect();
        let path = out.join(AGGREGATES_PNG);
        draw_aggregates(&rows, &bootstrap, &path)?;
        pngs.push(path);
        let path = out.join(PROFILE_PNG);
        draw_profile(&taus, &profiles, &bootstrap, &path)?;
        pngs.push(path);
    }
    if !curves.panels.is_empty() {
        let path = out.join(CURVES_PNG);
        let legend = Series {
            label: format!(
                "mean over seeds, band from the lowest to the highest seed; each seed's training \
                 return averaged over its last {CURVE_WINDOW} episodes"
            ),
            runs: Vec::new(),
            grouped: false,
        };
        let title = format!(
            "{}: learning curves (episode return against env steps)",
            this.suite.name
        );
        sheets::loss_sheet(&[legend], &curves.panels, &title, &path)?;
        pngs.push(path);
    }
    files.extend(pngs.iter().cloned());
    // Last, so a report.md is there only when everything it links to is.
    files.push(write_file(&out.join(REPORT_MD), report.markdown(&pngs))?);
    Ok(ReportOutcome {
        out,
        files,
        reported: this.suite.evaluated.iter().map(|e| e.id.clone()).collect(),
        missing: this.suite.missing.clone(),
        compare_missing: other.map(|o| o.suite.missing).unwrap_or_default(),
        aggregates: this.aggregates.clone(),
        probability_of_improvement: poi.map(|p| p.interval),
        notes,
    })
}

/// A run as `suite.json` lists it.
#[derive(Debug, Clone)]
struct RunEntry {
    id: String,
    game: String,
}

/// A run's final evaluation, from its `eval.json`.
#[derive(Debug, Clone)]
struct Evaluated {
    id: String,
    game: String,
    mean_return: f64,
    std_return: Option<f64>,
    episodes: Option<u64>,
    env_steps: Option<u64>,
}

/// A suite's directory as read: its runs, the evaluated ones and the missing ones.
#[derive(Debug, Clone)]
struct Suite {
    dir: PathBuf,
    name: String,
    source: Option<String>,
    runs: Vec<RunEntry>,
    evaluated: Vec<Evaluated>,
    missing: Vec<MissingRun>,
}

impl Suite {
    fn read(dir: &Path) -> Result<Self, ReportError> {
        let path = dir.join("suite.json");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(ReportError::NotASuite {
                    dir: dir.to_path_buf(),
                });
            }
            Err(source) => return Err(ReportError::Read { path, source }),
        };
        let bad = |why: String| ReportError::Record {
            path: path.clone(),
            why,
        };
        let v: Value = serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
        if let Some(f) = v.get("format")
            && f.as_str() != Some("octorm-suite")
        {
            return Err(bad(format!("format {f}, not \"octorm-suite\"")));
        }
        let name = match v.get("name") {
            Some(Value::String(n)) => n.clone(),
            None => dir
                .file_name()
                .map_or("suite".into(), |n| n.to_string_lossy().into_owned()),
            Some(_) => return Err(bad("\"name\" is not a string".into())),
        };
        // The executors write "source"; the layout's first draft said "suite_file".
        let source = ["source", "suite_file"]
            .iter()
            .find_map(|k| v.get(k).and_then(Value::as_str))
            .map(String::from);
        let list = v
            .get("runs")
            .and_then(Value::as_array)
            .ok_or_else(|| bad("no \"runs\" list".into()))?;
        let mut runs: Vec<RunEntry> = Vec::new();
        for (i, r) in list.iter().enumerate() {
            let field = |k: &str| {
                r.get(k)
                    .and_then(Value::as_str)
                    .ok_or_else(|| bad(format!("run {i} has no \"{k}\" string")))
            };
            let (id, game) = (field("id")?, field("game")?);
            // An id is a directory name under runs/: nothing that leaves it.
            if id.is_empty() || id == "." || id == ".." || id.contains(['/', '\\']) {
                return Err(bad(format!(
                    "run {i}: {id:?} is not a run directory's name"
                )));
            }
            if runs.iter().any(|e| e.id == id) {
                return Err(bad(format!("run {id} is listed twice")));
            }
            runs.push(RunEntry {
                id: id.into(),
                game: game.into(),
            });
        }
        let mut evaluated = Vec::new();
        let mut missing = Vec::new();
        for r in &runs {
            let run_dir = dir.join("runs").join(&r.id);
            match read_eval(&run_dir.join("eval.json"))? {
                Some((mean_return, std_return, episodes, env_steps)) => evaluated.push(Evaluated {
                    id: r.id.clone(),
                    game: r.game.clone(),
                    mean_return,
                    std_return,
                    episodes,
                    env_steps,
                }),
                None => {
                    let (state, job) = read_state(&run_dir);
                    missing.push(MissingRun {
                        id: r.id.clone(),
                        game: r.game.clone(),
                        state,
                        job,
                    });
                }
            }
        }
        if evaluated.is_empty() {
            return Err(ReportError::NothingEvaluated {
                dir: dir.to_path_buf(),
                runs: runs.len(),
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            name,
            source,
            runs,
            evaluated,
            missing,
        })
    }

    fn summarise(self, norm: Normalisation, bootstrap: &Bootstrap) -> Result<Summary, ReportError> {
        let mut order: Vec<String> = Vec::new();
        for r in &self.runs {
            if !order.contains(&r.game) {
                order.push(r.game.clone());
            }
        }
        let games: Vec<GameRow> = order
            .into_iter()
            .map(|game| {
                let planned = self.runs.iter().filter(|r| r.game == game).count();
                let runs: Vec<Evaluated> = self
                    .evaluated
                    .iter()
                    .filter(|e| e.game == game)
                    .cloned()
                    .collect();
                let hns = norm.scores(&game).map(|_| {
                    runs.iter()
                        .filter_map(|e| norm.normalise(&game, e.mean_return))
                        .collect()
                });
                GameRow {
                    game,
                    planned,
                    runs,
                    hns,
                }
            })
            .collect();
        let normalised: Vec<Vec<f64>> = games
            .iter()
            .filter_map(|g| g.hns.clone().filter(|h: &Vec<f64>| !h.is_empty()))
            .collect();
        let scores = if normalised.is_empty() {
            None
        } else {
            Some(Scores::new(normalised)?)
        };
        let aggregates = match &scores {
            Some(s) => stats::aggregates(s, bootstrap)?,
            None => Vec::new(),
        };
        let mut notes = Vec::new();
        let plain: Vec<&str> = games
            .iter()
            .filter(|g| g.hns.is_none())
            .map(|g| g.game.as_str())
            .collect();
        if !plain.is_empty() {
            notes.push(format!(
                "{} {} no random and human scores (not an Atari 100k game): reported as raw \
                 returns, left out of the aggregates",
                plain.join(", "),
                if plain.len() == 1 { "has" } else { "have" }
            ));
        }
        let unevaluated: Vec<&str> = games
            .iter()
            .filter(|g| g.runs.is_empty())
            .map(|g| g.game.as_str())
            .collect();
        if !unevaluated.is_empty() {
            notes.push(format!(
                "no run of {} has been evaluated yet",
                unevaluated.join(", ")
            ));
        }
        Ok(Summary {
            suite: self,
            games,
            scores,
            aggregates,
            notes,
        })
    }
}

/// `(mean_return, std_return, episodes, env_steps)` of an `eval.json`; `None` where there is
/// none.
type EvalFields = (f64, Option<f64>, Option<u64>, Option<u64>);

fn read_eval(path: &Path) -> Result<Option<EvalFields>, ReportError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(ReportError::Read {
                path: path.to_path_buf(),
                source,
            });
        }
    };
    let bad = |why: &str| ReportError::Eval {
        path: path.to_path_buf(),
        why: why.into(),
    };
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(&format!("not JSON: {e}")))?;
    let mean = v
        .get("mean_return")
        .and_then(Value::as_f64)
        .filter(|m| m.is_finite())
        .ok_or_else(|| bad("no finite \"mean_return\""))?;
    Ok(Some((
        mean,
        v.get("std_return").and_then(Value::as_f64),
        v.get("episodes").and_then(Value::as_u64),
        v.get("env_steps").and_then(Value::as_u64),
    )))
}

/// A run's state and Slurm job from its `state.json`, read leniently: it only annotates the
/// list of missing runs.
fn read_state(run_dir: &Path) -> (Option<String>, Option<String>) {
    let Some(v) = std::fs::read_to_string(run_dir.join("state.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
    else {
        return (None, None);
    };
    let text = |k: &str| match v.get(k) {
        Some(Value::String(s)) if !s.is_empty() => Some(s.clone()),
        Some(Value::Number(n)) => Some(n.to_string()),
        _ => None,
    };
    (text("state"), text("job_id").or_else(|| text("slurm_job")))
}

/// One game of a suite.
#[derive(Debug, Clone)]
struct GameRow {
    game: String,
    /// Runs the suite lists for it.
    planned: usize,
    /// Its evaluated runs.
    runs: Vec<Evaluated>,
    /// Each evaluated run's human-normalised score; `None` for a game without random and human
    /// scores.
    hns: Option<Vec<f64>>,
}

impl GameRow {
    fn returns(&self) -> Vec<f64> {
        self.runs.iter().map(|r| r.mean_return).collect()
    }

    fn mean(&self) -> Option<f64> {
        let r = self.returns();
        (!r.is_empty()).then(|| r.iter().sum::<f64>() / r.len() as f64)
    }

    /// The sample standard deviation over seeds (n - 1): the spread of one seed's score.
    fn std(&self) -> Option<f64> {
        let r = self.returns();
        let m = self.mean()?;
        (r.len() > 1)
            .then(|| (r.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (r.len() - 1) as f64).sqrt())
    }

    /// The human-normalised score of the mean over seeds.
    fn hns_mean(&self) -> Option<f64> {
        let h = self.hns.as_ref().filter(|h| !h.is_empty())?;
        Some(h.iter().sum::<f64>() / h.len() as f64)
    }
}

/// A suite, grouped by game, with its aggregates.
struct Summary {
    suite: Suite,
    games: Vec<GameRow>,
    /// The human-normalised scores of the games that have them.
    scores: Option<Scores>,
    aggregates: Vec<(Aggregate, Interval)>,
    notes: Vec<String>,
}

impl Summary {
    fn game(&self, name: &str) -> Option<&GameRow> {
        self.games.iter().find(|g| g.game == name)
    }
}

/// The probability of improvement of one suite over another, on the games both evaluated.
struct Comparison {
    other: PathBuf,
    games: Vec<String>,
    interval: Interval,
    notes: Vec<String>,
}

fn compare(
    this: &Summary,
    other: &Summary,
    bootstrap: &Bootstrap,
    other_dir: &Path,
) -> Result<Comparison, ReportError> {
    let normalised = |s: &Summary| -> BTreeSet<String> {
        s.games
            .iter()
            .filter(|g| g.hns.as_ref().is_some_and(|h| !h.is_empty()))
            .map(|g| g.game.clone())
            .collect()
    };
    let (a, b) = (normalised(this), normalised(other));
    // In this suite's order.
    let games: Vec<String> = this
        .games
        .iter()
        .map(|g| g.game.clone())
        .filter(|g| a.contains(g) && b.contains(g))
        .collect();
    if games.is_empty() {
        return Err(ReportError::NothingShared {
            other: other_dir.to_path_buf(),
        });
    }
    let pick = |s: &Summary| -> Result<Scores, StatsError> {
        Scores::new(
            games
                .iter()
                .map(|g| s.game(g).and_then(|r| r.hns.clone()).unwrap_or_default())
                .collect(),
        )
    };
    let interval =
        stats::probability_of_improvement_interval(&pick(this)?, &pick(other)?, bootstrap)?;
    let mut notes = Vec::new();
    let only = |x: &BTreeSet<String>, y: &BTreeSet<String>| -> Vec<String> {
        x.difference(y).cloned().collect()
    };
    for (games, whose) in [
        (only(&a, &b), "this suite"),
        (only(&b, &a), "the compared suite"),
    ] {
        if !games.is_empty() {
            notes.push(format!(
                "left out of the probability of improvement, evaluated only in {whose}: {}",
                games.join(", ")
            ));
        }
    }
    Ok(Comparison {
        other: other_dir.to_path_buf(),
        games,
        interval,
        notes,
    })
}

/// The performance profile's thresholds: from 0 (or the lowest score) to human level (or the
/// highest score).
fn profile_taus(this: &Summary, other: Option<&Summary>) -> Vec<f64> {
    let all: Vec<f64> = std::iter::once(this)
        .chain(other)
        .filter_map(|s| s.scores.as_ref())
        .flat_map(|s| s.games().iter().flatten().copied())
        .collect();
    let lo = all.iter().copied().fold(0.0, f64::min);
    let hi = all.iter().copied().fold(1.0, f64::max);
    (0..PROFILE_POINTS)
        .map(|i| lo + (hi - lo) * i as f64 / (PROFILE_POINTS - 1) as f64)
        .collect()
}

/// The learning curves' panels, one per game with training episodes logged.
struct Curves {
    panels: Vec<(String, Vec<Curve>)>,
    notes: Vec<String>,
}

fn learning_curves(this: &Summary) -> Curves {
    let mut panels = Vec::new();
    let mut notes = Vec::new();
    for g in &this.games {
        let mut runs = Vec::new();
        for r in this.suite.runs.iter().filter(|r| r.game == g.game) {
            let path = this
                .suite
                .dir
                .join("runs")
                .join(&r.id)
                .join("metrics.jsonl");
            match plot::read_metrics(&path) {
                Ok(m) if !m.returns.is_empty() => runs.push(m),
                // Not started, or no episode ended yet: nothing to draw, nothing wrong.
                Ok(_) | Err(MetricsError::Empty { .. }) => {}
                Err(MetricsError::Read { source, .. })
                    if source.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => notes.push(format!("learning curve of {} left out: {e}", r.id)),
            }
        }
        if runs.is_empty() {
            continue;
        }
        let n = runs.len();
        let series = Series {
            label: g.game.clone(),
            runs,
            grouped: true,
        };
        let curve = series.curve(None, CURVE_WINDOW);
        let seeds = if n == 1 { "seed" } else { "seeds" };
        panels.push((format!("{} ({n} {seeds})", g.game), vec![curve]));
    }
    Curves { panels, notes }
}

/// Everything a report's files are written from.
struct Report<'a> {
    this: &'a Summary,
    other: Option<&'a Summary>,
    poi: Option<&'a Comparison>,
    taus: &'a [f64],
    profiles: &'a [(String, Vec<Interval>)],
    bootstrap: &'a Bootstrap,
    norm: Normalisation,
    notes: &'a [String],
}

fn write_file(path: &Path, text: String) -> Result<PathBuf, ReportError> {
    std::fs::write(path, text).map_err(|source| ReportError::Write {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(path.to_path_buf())
}

/// "1 run", "2 runs".
fn count(n: usize, what: &str) -> String {
    if n == 1 {
        format!("1 {what}")
    } else {
        format!("{n} {what}s")
    }
}

fn percent(v: f64) -> String {
    format!("{:.1} %", 100.0 * v)
}

fn percent_interval(i: &Interval) -> String {
    format!(
        "{:.1} % [{:.1}, {:.1}]",
        100.0 * i.point,
        100.0 * i.lower,
        100.0 * i.upper
    )
}

fn probability(i: &Interval) -> String {
    format!("{:.3} [{:.3}, {:.3}]", i.point, i.lower, i.upper)
}

fn score(v: f64) -> String {
    format!("{v:.1}")
}

/// A CSV field, quoted where it must be.
fn field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |v| v.to_string())
}

/// A number for JSON; NaN and infinities (which JSON lacks) as null.
fn num(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

fn interval_json(i: &Interval) -> Value {
    json!({"point": num(i.point), "lower": num(i.lower), "upper": num(i.upper)})
}

impl Report<'_> {
    fn suites(&self) -> impl Iterator<Item = &Summary> {
        std::iter::once(self.this).chain(self.other)
    }

    fn per_game_csv(&self) -> String {
        let mut s = String::from(
            "game,seeds_evaluated,seeds_planned,mean_return,std_return,hns_of_mean,random,human",
        );
        for m in &METHODS {
            let _ = write!(s, ",{}", m.key);
        }
        s.push('\n');
        let table = paper::paper_table();
        for g in &self.this.games {
            let (random, human) = self.norm.scores(&g.game).unzip();
            let _ = write!(
                s,
                "{},{},{},{},{},{},{},{}",
                field(&g.game),
                g.runs.len(),
                g.planned,
                opt(g.mean()),
                opt(g.std()),
                opt(g.hns_mean()),
                opt(random),
                opt(human)
            );
            for m in &METHODS {
                let _ = write!(s, ",{}", opt(table.score(&g.game, m.key)));
            }
            s.push('\n');
        }
        s
    }

    fn aggregates_csv(&self) -> String {
        let mut s = String::from(
            "suite,statistic,point,lower,upper,runs,games,normalisation,samples,seed,confidence\n",
        );
        let b = self.bootstrap;
        let tail = |runs: usize, games: usize| {
            format!(
                "{runs},{games},{},{},{},{}",
                self.norm.key(),
                b.samples,
                b.seed,
                b.confidence
            )
        };
        for sm in self.suites() {
            let (runs, games) = sm
                .scores
                .as_ref()
                .map_or((0, 0), |s| (s.runs(), s.games().len()));
            for (a, i) in &sm.aggregates {
                let _ = writeln!(
                    s,
                    "{},{},{},{},{},{}",
                    field(&sm.suite.name),
                    a.key(),
                    i.point,
                    i.lower,
                    i.upper,
                    tail(runs, games)
                );
            }
        }
        if let (Some(p), Some(o)) = (self.poi, self.other) {
            let runs = self
                .this
                .games
                .iter()
                .filter(|g| p.games.contains(&g.game))
                .map(|g| g.runs.len())
                .sum();
            let name = format!("{} over {}", self.this.suite.name, o.suite.name);
            let i = &p.interval;
            let _ = writeln!(
                s,
                "{},probability_of_improvement,{},{},{},{}",
                field(&name),
                i.point,
                i.lower,
                i.upper,
                tail(runs, p.games.len())
            );
        }
        s
    }

    fn suite_json(&self, sm: &Summary) -> Value {
        let table = paper::paper_table();
        let games: Vec<Value> = sm
            .games
            .iter()
            .map(|g| {
                let paper: serde_json::Map<String, Value> = METHODS
                    .iter()
                    .filter_map(|m| Some((m.key.to_string(), num(table.score(&g.game, m.key)?))))
                    .collect();
                json!({
                    "game": g.game,
                    "seeds_planned": g.planned,
                    "seeds_evaluated": g.runs.len(),
                    "mean_return": g.mean().map(num),
                    "std_return": g.std().map(num),
                    "human_normalised_mean": g.hns_mean().map(num),
                    "runs": g.runs.iter().enumerate().map(|(k, r)| json!({
                        "id": r.id,
                        "mean_return": num(r.mean_return),
                        "std_return": r.std_return.map(num),
                        "episodes": r.episodes,
                        "env_steps": r.env_steps,
                        "human_normalised_score": g.hns.as_ref().and_then(|h| h.get(k)).copied().map(num),
                    })).collect::<Vec<_>>(),
                    "paper": paper,
                })
            })
            .collect();
        let aggregates: serde_json::Map<String, Value> = sm
            .aggregates
            .iter()
            .map(|(a, i)| (a.key().to_string(), interval_json(i)))
            .collect();
        json!({
            "name": sm.suite.name,
            "dir": sm.suite.dir.display().to_string(),
            "suite_file": sm.suite.source,
            "runs": sm.suite.runs.len(),
            "evaluated": sm.suite.evaluated.len(),
            "missing": sm.suite.missing.iter().map(|m| json!({
                "id": m.id, "game": m.game, "state": m.state, "job": m.job,
            })).collect::<Vec<_>>(),
            "normalised_runs": sm.scores.as_ref().map_or(0, Scores::runs),
            "normalised_games": sm.scores.as_ref().map_or(0, |s| s.games().len()),
            "games": games,
            "aggregates": aggregates,
        })
    }

    fn json(&self) -> String {
        let paper: Vec<Value> = METHODS
            .iter()
            .map(|m| {
                let (mean, median) = paper_aggregates(m.key, self.norm);
                json!({
                    "key": m.key, "label": m.label,
                    "mean": mean.map(num), "median": median.map(num),
                    "printed_mean_percent": m.printed_mean, "printed_median_percent": m.printed_median,
                })
            })
            .collect();
        let v = json!({
            "format": "octorm-suite-report",
            "version": 1,
            "normalisation": {"table": self.norm.key(), "file": self.norm.file()},
            "bootstrap": {
                "samples": self.bootstrap.samples,
                "seed": self.bootstrap.seed,
                "confidence": self.bootstrap.confidence,
                "method": "stratified (runs resampled within each game), percentile intervals",
            },
            "suite": self.suite_json(self.this),
            "compare": self.other.map(|o| self.suite_json(o)),
            "probability_of_improvement": self.poi.map(|p| json!({
                "over": p.other.display().to_string(),
                "games": p.games,
                "interval": interval_json(&p.interval),
            })),
            "performance_profile": {
                "taus": self.taus.iter().copied().map(num).collect::<Vec<_>>(),
                "suites": self.profiles.iter().map(|(name, p)| json!({
                    "name": name,
                    "fraction_above": p.iter().map(|i| num(i.point)).collect::<Vec<_>>(),
                    "lower": p.iter().map(|i| num(i.lower)).collect::<Vec<_>>(),
                    "upper": p.iter().map(|i| num(i.upper)).collect::<Vec<_>>(),
                })).collect::<Vec<_>>(),
            },
            "paper": paper,
            "notes": self.notes,
        });
        let mut s = serde_json::to_string_pretty(&v).expect("a report serialises");
        s.push('\n');
        s
    }

    fn markdown(&self, pngs: &[PathBuf]) -> String {
        let this = self.this;
        let suite = &this.suite;
        let b = self.bootstrap;
        let pong = self.norm.scores("pong").expect("pong has scores");
        let mut s = String::new();
        let _ = writeln!(s, "# Suite report: {}\n", suite.name);
        let from = suite
            .source
            .as_deref()
            .map_or(String::new(), |f| format!(" from `{f}`"));
        let _ = writeln!(
            s,
            "{} of {}{from}: {} evaluated, {} missing an evaluation{}.\n",
            count(suite.runs.len(), "run"),
            count(this.games.len(), "game"),
            suite.evaluated.len(),
            suite.missing.len(),
            if suite.missing.is_empty() {
                ""
            } else {
                " (listed below; the report covers the rest)"
            }
        );
        let _ = writeln!(
            s,
            "Scores are each run's final evaluation (`eval.json`: the mean return of its \
             evaluation episodes). Human-normalised with {} (`{}`; Pong: random {}, human {}); \
             intervals are {:.0} % stratified-bootstrap percentile intervals, {} samples, seed \
             {}.\n",
            self.norm.describe(),
            self.norm.file(),
            pong.0,
            pong.1,
            100.0 * b.confidence,
            b.samples,
            b.seed
        );

        let _ = writeln!(s, "## Aggregates\n");
        if this.aggregates.is_empty() {
            let _ = writeln!(
                s,
                "No evaluated game has random and human scores, so there are no human-normalised \
                 aggregates.\n"
            );
        } else {
            let _ = writeln!(
                s,
                "Human-normalised scores over all runs (mean and median of the per-game means; IQM \
                 and optimality gap, gamma = 1, over runs; a lower optimality gap is better).\n"
            );
            let _ = writeln!(
                s,
                "| | runs | games | mean | median | IQM | optimality gap |\n|---|--:|--:|--:|--:|--:|--:|"
            );
            for sm in self.suites() {
                if let Some(sc) = &sm.scores {
                    let _ = write!(
                        s,
                        "| {} | {} | {} |",
                        sm.suite.name,
                        sc.runs(),
                        sc.games().len()
                    );
                    for (_, i) in &sm.aggregates {
                        let _ = write!(s, " {} |", percent_interval(i));
                    }
                    s.push('\n');
                }
            }
            for key in REPORT_METHODS {
                let m = paper::method_by_key(key).expect("a method");
                if let (Some(mean), Some(median)) = paper_aggregates(key, self.norm) {
                    let _ = writeln!(
                        s,
                        "| {} (paper, per-game means) | | 26 | {} | {} | | |",
                        m.label,
                        percent(mean),
                        percent(median)
                    );
                }
            }
            s.push('\n');
            let _ = writeln!(
                s,
                "The paper's rows are computed from its per-game table with the same \
                 normalisation; its own figures (paper normalisation): {}.\n",
                REPORT_METHODS
                    .iter()
                    .filter_map(|k| paper::method_by_key(k))
                    .map(|m| format!(
                        "{} {:.1} % / {:.1} %",
                        m.label, m.printed_mean, m.printed_median
                    ))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        if let (Some(p), Some(o)) = (self.poi, self.other) {
            let _ = writeln!(
                s,
                "Probability of improvement of {} over {}, over the {} games both \
                 evaluated: **{}** (the probability that a run of the first scores higher than a \
                 run of the second on the same game, ties counting one half, averaged over \
                 games).\n",
                suite.name,
                o.suite.name,
                p.games.len(),
                probability(&p.interval)
            );
        }

        let _ = writeln!(s, "## Per game\n");
        let _ = write!(s, "| game | seeds | mean | std | HNS of the mean |");
        for key in REPORT_METHODS {
            let _ = write!(
                s,
                " {} |",
                paper::method_by_key(key).expect("a method").label
            );
        }
        let _ = write!(s, "\n|---|--:|--:|--:|--:|");
        for _ in REPORT_METHODS {
            s.push_str("--:|");
        }
        s.push('\n');
        let table = paper::paper_table();
        for g in &this.games {
            let seeds = if g.runs.len() == g.planned {
                g.planned.to_string()
            } else {
                format!("{} of {}", g.runs.len(), g.planned)
            };
            let dash = || "–".to_string();
            let _ = write!(
                s,
                "| {} | {seeds} | {} | {} | {} |",
                g.game,
                g.mean().map_or_else(dash, score),
                g.std().map_or_else(dash, score),
                g.hns_mean().map_or_else(dash, percent),
            );
            for key in REPORT_METHODS {
                let v = table.score(&g.game, key);
                let _ = write!(s, " {} |", v.map_or_else(dash, |v| format!("{v:.0}")));
            }
            s.push('\n');
        }
        let _ = writeln!(
            s,
            "\nmean and std: over seeds (std with n - 1; none for one seed) of each run's mean \
             evaluation return. The paper's columns are its reported per-game means \
             (`data/atari100k_paper.csv`; every method's column is in per_game.csv).\n"
        );

        if !suite.missing.is_empty() {
            let _ = writeln!(
                s,
                "## Missing an evaluation ({} of {} runs)\n",
                suite.missing.len(),
                suite.runs.len()
            );
            for m in &suite.missing {
                let _ = writeln!(s, "- {m}");
            }
            s.push('\n');
        }
        if let Some(o) = self.other
            && !o.suite.missing.is_empty()
        {
            let _ = writeln!(
                s,
                "Missing an evaluation in the compared suite: {}.\n",
                o.suite
                    .missing
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        if !self.notes.is_empty() {
            let _ = writeln!(s, "## Notes\n");
            for n in self.notes {
                let _ = writeln!(s, "- {n}");
            }
            s.push('\n');
        }
        let _ = writeln!(s, "## Files\n");
        let _ = writeln!(
            s,
            "- `{PER_GAME_CSV}`, `{AGGREGATES_CSV}`, `{REPORT_JSON}`: the numbers above (scores \
             as fractions, 1 = human)"
        );
        for p in pngs {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let what = match name.as_str() {
                AGGREGATES_PNG => "the aggregates with their intervals",
                PROFILE_PNG => {
                    "the performance profile: the fraction of runs above each score, with its band"
                }
                CURVES_PNG => "the learning curves, one panel per game",
                _ => "",
            };
            let _ = writeln!(s, "- [`{name}`]({name}): {what}");
        }
        s
    }
}

/// The HNS mean and median of a paper method's per-game scores under `norm` (the paper's
/// aggregates, recomputed).
fn paper_aggregates(key: &str, norm: Normalisation) -> (Option<f64>, Option<f64>) {
    let t = paper::paper_table();
    let hns: Option<Vec<Vec<f64>>> = t
        .games
        .iter()
        .map(|g| Some(vec![norm.normalise(g, t.score(g, key)?)?]))
        .collect();
    match hns.and_then(|h| Scores::new(h).ok()) {
        Some(s) => (Some(stats::mean(&s)), Some(stats::median(&s))),
        None => (None, None),
    }
}

/// `aggregates.png`: one panel per aggregate, one bar per suite from the interval's lower to
/// its upper end, the point estimate marked.
fn draw_aggregates(
    rows: &[(String, &[(Aggregate, Interval)])],
    bootstrap: &Bootstrap,
    path: &Path,
) -> Result<(u32, u32), PlotError> {
    let size = (1200, 150 + 70 * rows.len() as u32);
    render(path, size, |root: &Area<'_>| -> DrawResult {
        let (header, body) = root.split_vertically(40);
        header.draw_text(
            &format!(
                "human-normalised aggregates ({:.0} % stratified-bootstrap intervals, {} samples)",
                100.0 * bootstrap.confidence,
                bootstrap.samples
            ),
            &(FAMILY, 18).into_font().color(&BLACK),
            (16, 10),
        )?;
        let panels = body.split_evenly((1, Aggregate::ALL.len()));
        for (k, (agg, panel)) in Aggregate::ALL.iter().zip(&panels).enumerate() {
            let ivs: Vec<Interval> = rows
                .iter()
                .filter_map(|(_, a)| a.iter().find(|(x, _)| x == agg).map(|(_, i)| *i))
                .map(|i| Interval {
                    point: 100.0 * i.point,
                    lower: 100.0 * i.lower,
                    upper: 100.0 * i.upper,
                })
                .collect();
            let lo = ivs.iter().map(|i| i.lower).fold(f64::INFINITY, f64::min);
            let hi = ivs
                .iter()
                .map(|i| i.upper)
                .fold(f64::NEG_INFINITY, f64::max);
            let pad = if hi > lo {
                (hi - lo) * 0.15
            } else {
                lo.abs().max(1.0) * 0.1
            };
            let n = rows.len() as f64;
            let caption = match agg {
                Aggregate::OptimalityGap => "optimality gap (lower is better)".to_string(),
                a => a.label().to_string(),
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(caption, (FAMILY, 16))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(8)
                .build_cartesian_2d(lo - pad..hi + pad, -0.6..n - 0.4)?;
            chart
                .configure_mesh()
                .disable_y_mesh()
                .y_labels(0)
                .x_labels(5)
                .x_label_formatter(&|v| format!("{} %", value_label(*v)))
                .x_desc("human-normalised score")
                .label_style((FAMILY, 13))
                .axis_desc_style((FAMILY, 14))
                .light_line_style(RGBColor(238, 238, 238))
                .draw()?;
            for (r, ((name, _), i)) in rows.iter().zip(&ivs).enumerate() {
                // The first suite on top.
                let y = n - 1.0 - r as f64;
                let c = color(r);
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(i.lower, y - 0.2), (i.upper, y + 0.2)],
                    c.mix(0.55).filled(),
                )))?;
                chart.draw_series(std::iter::once(PathElement::new(
                    vec![(i.point, y - 0.3), (i.point, y + 0.3)],
                    BLACK.stroke_width(2),
                )))?;
                let label = if k == 0 {
                    format!("{name}: {:.1}", i.point)
                } else {
                    format!("{:.1}", i.point)
                };
                chart.draw_series(std::iter::once(Text::new(
                    label,
                    (lo - pad * 0.8, y + 0.42),
                    (FAMILY, 13).into_font().color(&BLACK),
                )))?;
            }
        }
        Ok(())
    })
}

/// `performance_profile.png`: per suite, the fraction of runs scoring above each threshold,
/// with its bootstrap band, and human level marked.
fn draw_profile(
    taus: &[f64],
    profiles: &[(String, Vec<Interval>)],
    bootstrap: &Bootstrap,
    path: &Path,
) -> Result<(u32, u32), PlotError> {
    render(path, (1000, 600), |root: &Area<'_>| -> DrawResult {
        let x: Vec<f64> = taus.iter().map(|t| 100.0 * t).collect();
        let (x0, x1) = (x[0], x[x.len() - 1]);
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "performance profile (band: {:.0} % stratified-bootstrap interval, {} samples)",
                    100.0 * bootstrap.confidence,
                    bootstrap.samples
                ),
                (FAMILY, 20),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, 0.0..1.02)?;
        chart
            .configure_mesh()
            .x_label_formatter(&|v| format!("{} %", value_label(*v)))
            .y_label_formatter(&|v| value_label(*v))
            .x_desc("human-normalised score τ")
            .y_desc("fraction of runs with score > τ")
            .label_style((FAMILY, 14))
            .axis_desc_style((FAMILY, 16))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()?;
        for (k, (name, p)) in profiles.iter().enumerate() {
            let c = color(k);
            let band: Vec<(f64, f64)> = x
                .iter()
                .zip(p)
                .map(|(&t, i)| (t, i.upper))
                .chain(x.iter().zip(p).rev().map(|(&t, i)| (t, i.lower)))
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.2).filled())))?;
            chart
                .draw_series(LineSeries::new(
                    x.iter().zip(p).map(|(&t, i)| (t, i.point)),
                    c.stroke_width(2),
                ))?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
        }
        if (x0..=x1).contains(&100.0) {
            let grey = RGBColor(90, 90, 90);
            chart
                .draw_series(DashedLineSeries::new(
                    [(100.0, 0.0), (100.0, 1.02)],
                    8,
                    6,
                    grey.stroke_width(1),
                ))?
                .label("human level")
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 8, y)], grey.stroke_width(1))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FAMILY, 15))
            .draw()?;
        Ok(())
    })
}
