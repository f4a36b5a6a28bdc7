//! What the plots show, read from runs: `metrics.jsonl` parsed into series, eval results,
//! smoothing, seeds aggregated into a mean and band, histogram bins, and the errors of reading
//! them.

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A metrics file that cannot be read as one of ours.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("cannot read {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} is empty: the run has logged nothing yet", path.display())]
    Empty { path: PathBuf },
    #[error(
        "{}:{line}: not an octorm metrics file ({why}); expected one JSON object a line, \
         {{\"step\": <env step>, \"kind\": \"episode\" | \"train\", ...}}",
        path.display()
    )]
    Foreign {
        path: PathBuf,
        line: usize,
        why: String,
    },
}

/// `eval.json` results that cannot be read (`octorm plot --evals`).
#[derive(Debug, thiserror::Error)]
pub enum EvalsError {
    #[error(
        "no eval.json in {} (looked in it, its subdirectories and its checkpoints/*): \
         run `octorm eval --checkpoint CKPT` first",
        dir.display()
    )]
    None { dir: PathBuf },
    #[error("cannot read {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not an eval.json of `octorm eval` ({why})", path.display())]
    Foreign { path: PathBuf, why: String },
}

/// Why a plot could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    #[error(transparent)]
    Evals(#[from] EvalsError),
    #[error("nothing to plot: no episode has ended and no train step is logged in {runs}")]
    Nothing { runs: String },
    #[error("cannot draw {}: {message}", path.display())]
    Draw { path: PathBuf, message: String },
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
}

impl PlotError {
    /// The input is at fault (exit code 2), not the machine.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::Metrics(_) | Self::Evals(_) | Self::Nothing { .. }
        )
    }
}

/// One run's metrics: the episode returns and every loss, each as `(env step, value)` in file
/// order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metrics {
    pub path: PathBuf,
    pub returns: Vec<(u64, f64)>,
    pub losses: BTreeMap<String, Vec<(u64, f64)>>,
}

/// Where a run's metrics are: `DIR/metrics.jsonl`, or the path itself when it is a file.
pub fn metrics_path(run: &Path) -> PathBuf {
    if run.is_file() {
        run.to_path_buf()
    } else {
        run.join("metrics.jsonl")
    }
}

/// Reads a run's `metrics.jsonl` (see [`parse`]).
pub fn read_metrics(path: &Path) -> Result<Metrics, MetricsError> {
    let text = std::fs::read(path).map_err(|source| MetricsError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    // Not UTF-8 is foreign too, and is said so with the line it is on.
    let text = String::from_utf8(text).map_err(|e| {
        let line = 1 + e.as_bytes()[..e.utf8_error().valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        MetricsError::Foreign {
            path: path.to_path_buf(),
            line,
            why: "not UTF-8 text".into(),
        }
    })?;
    parse(path, &text)
}

/// One `octorm eval` result: the checkpoint's env step and the returns' mean and spread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalPoint {
    pub step: u64,
    pub mean: f64,
    pub std: f64,
    pub episodes: u64,
}

/// Named eval results (`--evals NAME=DIR`), drawn on `returns.png` as points with their
/// standard deviation.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSeries {
    pub label: String,
    pub points: Vec<EvalPoint>,
}

/// A horizontal reference line on `returns.png` (`--baseline random=-6.2`).
#[derive(Debug, Clone, PartialEq)]
pub struct Baseline {
    pub label: String,
    pub value: f64,
}

/// What `returns.png` draws besides the runs' training returns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overlays {
    pub evals: Vec<EvalSeries>,
    pub baselines: Vec<Baseline>,
}

/// Every `eval.json` of `dir`: the file itself, `dir/eval.json`, `dir/*/eval.json` (a folder of
/// checkpoints) and `dir/checkpoints/*/eval.json` (a run directory), ordered by env step.
/// Checkpoints are pruned as a run goes on, so the eval results of early ones are often kept
/// in copies elsewhere: any folder of them will do.
pub fn read_evals(dir: &Path) -> Result<Vec<EvalPoint>, EvalsError> {
    let mut files = Vec::new();
    if dir.is_file() {
        files.push(dir.to_path_buf());
    } else {
        files.push(dir.join("eval.json"));
        for sub in [dir.to_path_buf(), dir.join("checkpoints")] {
            if let Ok(entries) = std::fs::read_dir(&sub) {
                files.extend(entries.flatten().map(|e| e.path().join("eval.json")));
            }
        }
        files.retain(|f| f.is_file());
    }
    if files.is_empty() {
        return Err(EvalsError::None {
            dir: dir.to_path_buf(),
        });
    }
    let mut points = files
        .iter()
        .map(|f| read_eval(f))
        .collect::<Result<Vec<_>, _>>()?;
    points.sort_by_key(|p| p.step);
    Ok(points)
}

fn read_eval(path: &Path) -> Result<EvalPoint, EvalsError> {
    let foreign = |why: &str| EvalsError::Foreign {
        path: path.to_path_buf(),
        why: why.into(),
    };
    let text = std::fs::read_to_string(path).map_err(|source| EvalsError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let v: Value = serde_json::from_str(&text).map_err(|e| foreign(&format!("not JSON: {e}")))?;
    let int = |k: &str| v.get(k).and_then(Value::as_u64);
    let real = |k: &str| v.get(k).and_then(Value::as_f64).filter(|x| x.is_finite());
    Ok(EvalPoint {
        step: int("env_steps").ok_or_else(|| foreign("no \"env_steps\" whole number"))?,
        mean: real("mean_return").ok_or_else(|| foreign("no finite \"mean_return\""))?,
        std: real("std_return").ok_or_else(|| foreign("no finite \"std_return\""))?,
        episodes: int("episodes").ok_or_else(|| foreign("no \"episodes\" whole number"))?,
    })
}

/// Values of `train` lines that get a panel beside the losses: what docs/learning.md's
/// "Diagnosing a run that does not learn" says to look at first, the reward head's read on
/// reward events and the policy's entropy.
pub const DIAGNOSTICS: [&str; 3] = [
    "world_model/reward_event_error",
    "world_model/reward_event_sign_accuracy",
    "actor/entropy",
];

/// Parses the lines `{"step": .., "kind": .., <values>}` that `RunDir::metrics` writes.
///
/// Kept: `episode/return` of `episode` lines, and every finite `*_loss` and [`DIAGNOSTICS`]
/// value of `train` lines
/// (null, which stands for NaN, is skipped). Lines of other kinds are ignored, so a later
/// octorm's new kinds still plot. A last line without its newline is a run writing it now and
/// is ignored; any other line that is not ours makes the whole file foreign.
pub fn parse(path: &Path, text: &str) -> Result<Metrics, MetricsError> {
    let foreign = |line: usize, why: String| MetricsError::Foreign {
        path: path.to_path_buf(),
        line,
        why,
    };
    let mut m = Metrics {
        path: path.to_path_buf(),
        ..Metrics::default()
    };
    let lines: Vec<&str> = text.split('\n').collect();
    let mut seen = 0;
    for (i, line) in lines.iter().enumerate() {
        let (n, partial) = (i + 1, i + 1 == lines.len());
        if line.trim().is_empty() {
            continue;
        }
        let value: Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(_) if partial && seen > 0 => break,
            Err(e) => return Err(foreign(n, format!("not JSON: {e}"))),
        };
        let Value::Object(obj) = value else {
            return Err(foreign(n, "not a JSON object".into()));
        };
        let step = obj
            .get("step")
            .and_then(Value::as_u64)
            .ok_or_else(|| foreign(n, "no \"step\" with a whole number".into()))?;
        let kind = obj
            .get("kind")
            .and_then(Value::as_str)
            .ok_or_else(|| foreign(n, "no \"kind\" string".into()))?;
        seen += 1;
        match kind {
            "episode" => match obj.get("episode/return") {
                Some(Value::Number(r)) => m.returns.extend(r.as_f64().map(|r| (step, r))),
                Some(Value::Null) => {}
                _ => {
                    return Err(foreign(
                        n,
                        "an episode line without \"episode/return\"".into(),
                    ));
                }
            },
            "train" => {
                for (name, v) in &obj {
                    if !name.ends_with("_loss") && !DIAGNOSTICS.contains(&name.as_str()) {
                        continue;
                    }
                    if let Some(v) = v.as_f64().filter(|v| v.is_finite()) {
                        m.losses.entry(name.clone()).or_default().push((step, v));
                    }
                }
            }
            _ => {}
        }
    }
    if seen == 0 {
        return Err(MetricsError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(m)
}

/// The trailing mean over the last `window` values at every value (fewer at the start): the
/// progress bar's "recent mean return" with `window = 10`. Unlike an EMA it forgets an old
/// value completely, so a curve's height at a step is a plain average one can check.
pub fn trailing_mean(values: &[f64], window: usize) -> Vec<f64> {
    let window = window.max(1);
    let mut sum = 0.0;
    values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            sum += v;
            if i >= window {
                sum -= values[i - window];
            }
            sum / (i + 1).min(window) as f64
        })
        .collect()
}

/// `points` smoothed by [`trailing_mean`], as `(step, value)` for drawing.
pub fn smooth(points: &[(u64, f64)], window: usize) -> Vec<(f64, f64)> {
    let values: Vec<f64> = points.iter().map(|p| p.1).collect();
    points
        .iter()
        .zip(trailing_mean(&values, window))
        .map(|(p, v)| (p.0 as f64, v))
        .collect()
}

/// A group's curve at one step: the mean across its runs and the lowest and highest run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandPoint {
    pub x: f64,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

/// Mean, min and max across curves on `points` evenly spaced steps.
///
/// Seeds log episodes at different steps, so each curve is read between its points as its
/// line is drawn, linearly. The steps span the range every curve covers, from the latest first
/// point to the earliest last one, so the band is always across all runs; where they share no
/// range, the whole range is used, each step with the runs whose range holds it.
pub fn aggregate(curves: &[Vec<(f64, f64)>], points: usize) -> Vec<BandPoint> {
    let curves: Vec<&Vec<(f64, f64)>> = curves.iter().filter(|c| !c.is_empty()).collect();
    if curves.is_empty() {
        return Vec::new();
    }
    let firsts = curves.iter().map(|c| c[0].0);
    let lasts = curves.iter().map(|c| c[c.len() - 1].0);
    let (mut start, mut end) = (
        firsts.clone().fold(f64::MIN, f64::max),
        lasts.clone().fold(f64::MAX, f64::min),
    );
    if end < start {
        start = firsts.fold(f64::MAX, f64::min);
        end = lasts.fold(f64::MIN, f64::max);
    }
    let points = if end > start { points.max(2) } else { 1 };
    (0..points)
        .filter_map(|i| {
            // The ends exactly, so rounding cannot put the last step past a curve's end.
            let x = match i {
                0 => start,
                i if i == points - 1 => end,
                i => start + (end - start) * i as f64 / (points - 1) as f64,
            };
            let at: Vec<f64> = curves.iter().filter_map(|c| interpolate(c, x)).collect();
            (!at.is_empty()).then(|| BandPoint {
                x,
                mean: at.iter().sum::<f64>() / at.len() as f64,
                lo: at.iter().copied().fold(f64::INFINITY, f64::min),
                hi: at.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            })
        })
        .collect()
}

/// The curve's value at `x` on the straight line between its neighbouring points; `None`
/// outside its range.
fn interpolate(curve: &[(f64, f64)], x: f64) -> Option<f64> {
    let k = curve.partition_point(|p| p.0 <= x);
    if k == 0 {
        return None;
    }
    let (x0, y0) = curve[k - 1];
    if x0 == x {
        return Some(y0);
    }
    let &(x1, y1) = curve.get(k)?;
    Some(y0 + (y1 - y0) * (x - x0) / (x1 - x0))
}

/// What one legend entry draws: a run on its own, or a group of runs (seeds) as mean and band.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub runs: Vec<Metrics>,
    pub grouped: bool,
}

/// One drawn curve: smoothed (and, for a single run, the raw values behind it), or a band.
#[derive(Debug, Clone, PartialEq)]
pub enum Curve {
    Run {
        raw: Vec<(f64, f64)>,
        smooth: Vec<(f64, f64)>,
    },
    Group(Vec<BandPoint>),
}

/// Steps on a group's curve: enough for a smooth line at the sheet's width.
const GROUP_POINTS: usize = 300;

impl Series {
    /// This series' curve of one metric (`None` for the returns), empty when no run has it.
    pub fn curve(&self, loss: Option<&str>, window: usize) -> Curve {
        let pick = |m: &Metrics| -> Vec<(u64, f64)> {
            match loss {
                None => m.returns.clone(),
                Some(name) => m.losses.get(name).cloned().unwrap_or_default(),
            }
        };
        if self.grouped {
            let curves: Vec<_> = self.runs.iter().map(|m| smooth(&pick(m), window)).collect();
            Curve::Group(aggregate(&curves, GROUP_POINTS))
        } else {
            let points: Vec<(u64, f64)> = self.runs.iter().flat_map(pick).collect();
            Curve::Run {
                raw: points.iter().map(|p| (p.0 as f64, p.1)).collect(),
                smooth: smooth(&points, window),
            }
        }
    }
}

impl Curve {
    pub fn is_empty(&self) -> bool {
        match self {
            Self::Run { smooth, .. } => smooth.is_empty(),
            Self::Group(b) => b.is_empty(),
        }
    }
}

/// The losses to draw, one panel each: every `*_loss` and [`DIAGNOSTICS`] value some run
/// logged, world model first. A
/// loss that is zero throughout belongs to a module the run does not have (the object losses
/// of a visual-only model), and gets no panel.
pub fn loss_names(series: &[Series]) -> Vec<String> {
    let mut names: Vec<&String> = series
        .iter()
        .flat_map(|s| &s.runs)
        .flat_map(|m| &m.losses)
        .filter(|(_, v)| v.iter().any(|p| p.1 != 0.0))
        .map(|(n, _)| n)
        .collect();
    names.sort_by_key(|n| (!n.starts_with("world_model/"), n.as_str()));
    names.dedup();
    names.into_iter().cloned().collect()
}

/// One bar of a histogram: values in `lo..hi`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bin {
    pub lo: f64,
    pub hi: f64,
    pub count: usize,
}

/// The largest magnitude a plot's axis spans: with values near the largest float, the span and
/// its margins overflowed to infinity and plotters looked for ticks forever. Values beyond it
/// are drawn off the chart.
pub const AXIS_LIMIT: f64 = f64::MAX / 8.0;

/// Histogram bars over `values`. Returns are often whole numbers (Atari scores, catches minus
/// misses): then one bar per whole number, centred on it, while they span at most 40;
/// otherwise about the square root of the count of equal bars (5 to 30).
pub fn histogram_bins(values: &[f64]) -> Vec<Bin> {
    let values: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if values.is_empty() {
        return Vec::new();
    }
    // Clamped so that `max - min` stays finite (values near the largest float).
    let min = values
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
        .max(-AXIS_LIMIT);
    let max = values
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
        .min(AXIS_LIMIT);
    let (start, width, n) = if values.iter().all(|v| v.fract() == 0.0) && max - min <= 40.0 {
        (min - 0.5, 1.0, (max - min) as usize + 1)
    } else if max > min {
        let n = ((values.len() as f64).sqrt().ceil() as usize).clamp(5, 30);
        (min, (max - min) / n as f64, n)
    } else {
        (min - 0.5, 1.0, 1)
    };
    let mut bins: Vec<Bin> = (0..n)
        .map(|i| Bin {
            lo: start + width * i as f64,
            hi: start + width * (i + 1) as f64,
            count: 0,
        })
        .collect();
    for v in values {
        // The maximum belongs to the last bar, not one past it.
        let i = (((v - start) / width).floor() as usize).min(n - 1);
        bins[i].count += 1;
    }
    bins
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parsed(text: &str) -> Result<Metrics, MetricsError> {
        parse(Path::new("m.jsonl"), text)
    }

    #[test]
    fn parses_our_lines() {
        let m = parsed(concat!(
            r#"{"step":10,"kind":"episode","episode/return":-3.0,"episode/length":5}"#,
            "\n",
            r#"{"step":12,"kind":"train","world_model/total_loss":2.5,"actor/entropy":0.9,"#,
            r#""critic/value_loss":null,"actor/policy_loss":-0.1}"#,
            "\n",
            r#"{"step":12,"kind":"future","x_loss":1}"#,
            "\n\n",
            r#"{"step":20,"kind":"episode","episode/return":1}"#,
            "\n",
        ))
        .unwrap();
        assert_eq!(m.returns, vec![(10, -3.0), (20, 1.0)]);
        assert_eq!(m.losses.len(), 3);
        assert_eq!(m.losses["world_model/total_loss"], vec![(12, 2.5)]);
        assert_eq!(m.losses["actor/entropy"], vec![(12, 0.9)]);
        assert_eq!(m.losses["actor/policy_loss"], vec![(12, -0.1)]);
    }

    #[test]
    fn a_line_being_written_is_ignored() {
        let m = parsed("{\"step\":1,\"kind\":\"episode\",\"episode/return\":2}\n{\"step\":2,\"ki")
            .unwrap();
        assert_eq!(m.returns, vec![(1, 2.0)]);
        // ... but not when it is the only one, or not the last.
        assert!(matches!(
            parsed("{\"step\":2,\"ki"),
            Err(MetricsError::Foreign { line: 1, .. })
        ));
        assert!(matches!(
            parsed("{\"step\":1,\"kind\":\"train\"}\n{\"step\":2,\"ki\n"),
            Err(MetricsError::Foreign { line: 2, .. })
        ));
    }

    #[test]
    fn empty_and_foreign_files_are_refused() {
        for text in ["", "\n\n  \n"] {
            let e = parsed(text).unwrap_err();
            assert!(matches!(e, MetricsError::Empty { .. }), "{e}");
            assert!(e.to_string().contains("m.jsonl is empty"), "{e}");
        }
        for (text, why) in [
            ("step,kind\n1,train\n", "not JSON"),
            ("[1, 2]\n", "not a JSON object"),
            ("{\"loss\": 1}\n", "\"step\""),
            ("{\"step\": -1, \"kind\": \"train\"}\n", "\"step\""),
            ("{\"step\": 1, \"type\": \"train\"}\n", "\"kind\""),
            ("{\"step\": 1, \"kind\": \"episode\"}\n", "episode/return"),
        ] {
            let e = parsed(text).unwrap_err();
            let msg = e.to_string();
            assert!(
                msg.starts_with("m.jsonl:1: not an octorm metrics file"),
                "{msg}"
            );
            assert!(msg.contains(why), "{msg} lacks {why}");
        }
    }

    #[test]
    fn bytes_that_are_not_text_name_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        std::fs::write(&path, b"{\"step\":1,\"kind\":\"train\"}\n\xff\xfe\n").unwrap();
        let e = read_metrics(&path).unwrap_err();
        assert!(matches!(e, MetricsError::Foreign { line: 2, .. }), "{e}");
        let e = read_metrics(&dir.path().join("nope.jsonl")).unwrap_err();
        assert!(e.to_string().contains("nope.jsonl"), "{e}");
    }

    #[test]
    fn evals_are_read_from_a_run_or_a_folder_of_checkpoints() {
        let dir = tempfile::tempdir().unwrap();
        let eval = |step: u64, mean: f64| {
            format!(
                r#"{{"env_steps":{step},"episodes":20,"mean_return":{mean},"std_return":1.5,"returns":[]}}"#
            )
        };
        let run = dir.path().join("run");
        for (step, mean) in [(4000, 2.0), (2000, -1.0)] {
            let ckpt = run.join(format!("checkpoints/step-{step:09}"));
            std::fs::create_dir_all(&ckpt).unwrap();
            std::fs::write(ckpt.join("eval.json"), eval(step, mean)).unwrap();
        }
        // A checkpoint without an eval is passed over.
        std::fs::create_dir_all(run.join("checkpoints/step-000006000")).unwrap();
        let points = read_evals(&run).unwrap();
        assert_eq!(
            points,
            vec![
                EvalPoint {
                    step: 2000,
                    mean: -1.0,
                    std: 1.5,
                    episodes: 20
                },
                EvalPoint {
                    step: 4000,
                    mean: 2.0,
                    std: 1.5,
                    episodes: 20
                }
            ]
        );
        // The checkpoints folder itself, and one file, read the same.
        assert_eq!(read_evals(&run.join("checkpoints")).unwrap(), points);
        let one = run.join("checkpoints/step-000004000/eval.json");
        assert_eq!(read_evals(&one).unwrap(), points[1..]);

        let e = read_evals(dir.path().join("nope").as_path()).unwrap_err();
        assert!(matches!(e, EvalsError::None { .. }), "{e}");
        assert!(e.to_string().contains("octorm eval"), "{e}");
        std::fs::write(&one, r#"{"env_steps": 4000, "mean_return": null}"#).unwrap();
        let e = read_evals(&run).unwrap_err().to_string();
        assert!(
            e.contains("step-000004000/eval.json") && e.contains("mean_return"),
            "{e}"
        );
        std::fs::write(&one, "step,mean\n").unwrap();
        let e = read_evals(&run).unwrap_err().to_string();
        assert!(e.contains("not JSON"), "{e}");
    }

    #[test]
    fn trailing_mean_averages_the_last_window() {
        let v = [1.0, 3.0, 5.0, 7.0, 9.0];
        assert_eq!(trailing_mean(&v, 1), v.to_vec());
        assert_eq!(trailing_mean(&v, 2), vec![1.0, 2.0, 4.0, 6.0, 8.0]);
        assert_eq!(trailing_mean(&v, 3), vec![1.0, 2.0, 3.0, 5.0, 7.0]);
        assert_eq!(trailing_mean(&v, 100), vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(trailing_mean(&v, 0), v.to_vec());
        assert!(trailing_mean(&[], 3).is_empty());
        assert_eq!(
            smooth(&[(4, 2.0), (9, 4.0)], 10),
            vec![(4.0, 2.0), (9.0, 3.0)]
        );
    }

    #[test]
    fn groups_are_mean_min_and_max_on_the_shared_range() {
        let a = vec![(0.0, 0.0), (10.0, 10.0), (20.0, 20.0)];
        let b = vec![(5.0, 2.0), (15.0, 4.0)];
        let band = aggregate(&[a, b], 3);
        // Shared range: from b's first step to b's last, a and b read between their points.
        assert_eq!(
            band,
            vec![
                BandPoint {
                    x: 5.0,
                    mean: 3.5,
                    lo: 2.0,
                    hi: 5.0
                },
                BandPoint {
                    x: 10.0,
                    mean: 6.5,
                    lo: 3.0,
                    hi: 10.0
                },
                BandPoint {
                    x: 15.0,
                    mean: 9.5,
                    lo: 4.0,
                    hi: 15.0
                },
            ]
        );
        // Ranges that do not meet: all of it, each step with the runs that cover it.
        let band = aggregate(&[vec![(0.0, 1.0), (2.0, 1.0)], vec![(10.0, 3.0)]], 2);
        assert_eq!(band.len(), 2);
        assert_eq!((band[0].mean, band[1].mean), (1.0, 3.0));
        assert_eq!(aggregate(&[vec![(3.0, 1.0)]], 50).len(), 1);
        assert!(aggregate(&[vec![]], 5).is_empty());
        // A run grouped with itself is that run, at its own points.
        let run = vec![(0.0, 1.0), (30.0, 4.0), (90.0, -2.0)];
        let band = aggregate(&[run.clone(), run], 4);
        let mean: Vec<(f64, f64)> = band.iter().map(|b| (b.x, b.mean)).collect();
        assert_eq!(
            mean,
            vec![(0.0, 1.0), (30.0, 4.0), (60.0, 1.0), (90.0, -2.0)]
        );
        assert!(band.iter().all(|b| b.lo == b.hi));
    }

    #[test]
    fn histogram_bins_fit_whole_and_real_returns() {
        let b = histogram_bins(&[-2.0, 0.0, 0.0, 1.0]);
        assert_eq!(b.len(), 4);
        assert_eq!((b[0].lo, b[0].hi, b[0].count), (-2.5, -1.5, 1));
        assert_eq!(
            b.iter().map(|b| b.count).collect::<Vec<_>>(),
            vec![1, 0, 2, 1]
        );
        let b = histogram_bins(&[0.5, 1.5, 2.5, 3.0]);
        assert_eq!(b.len(), 5);
        assert_eq!((b[0].lo, b[4].hi), (0.5, 3.0));
        assert_eq!(b.iter().map(|b| b.count).sum::<usize>(), 4);
        assert_eq!(
            b.iter().map(|b| b.count).collect::<Vec<_>>(),
            vec![1, 0, 1, 0, 2]
        );
        let b = histogram_bins(&[0.25, 0.25]);
        assert_eq!((b.len(), b[0].count), (1, 2));
        assert!(b[0].lo < 0.25 && b[0].hi > 0.25);
        let wide: Vec<f64> = (0..100).map(|i| f64::from(i * 10)).collect();
        assert_eq!(histogram_bins(&wide).len(), 10);
        assert!(histogram_bins(&[]).is_empty());
    }

    #[test]
    fn loss_panels_are_world_model_first_without_all_zero_losses() {
        let m = parsed(concat!(
            r#"{"step":1,"kind":"train","actor/policy_loss":0.5,"world_model/reward_loss":1,"#,
            r#""world_model/reconstruction_objects_loss":0,"critic/value_loss":2}"#,
            "\n"
        ))
        .unwrap();
        let s = Series {
            label: "r".into(),
            runs: vec![m],
            grouped: false,
        };
        assert_eq!(
            loss_names(&[s]),
            vec![
                "world_model/reward_loss",
                "actor/policy_loss",
                "critic/value_loss"
            ]
        );
    }
}
