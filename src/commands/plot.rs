//! `octorm plot`: learning curves (episode returns, losses) from run directories as PNG.

use crate::plot::{self, Baseline, EvalSeries, Overlays, Series};
use anyhow::Context;
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct PlotArgs {
    /// Run directories (or their metrics.jsonl files), each drawn as its own curve.
    #[arg(value_name = "RUN_DIR", required_unless_present_any = ["group", "evals"])]
    pub runs: Vec<PathBuf>,
    /// Runs drawn as one curve (the seeds of one config, say): their mean, with a band from
    /// the lowest to the highest run. `--group both=runs/s0,runs/s1,runs/s2`; repeatable.
    #[arg(long, value_name = "NAME=DIR,DIR,...", value_parser = parse_group)]
    pub group: Vec<Group>,
    /// `octorm eval` results drawn on returns.png as points with one standard deviation each
    /// side: every eval.json in DIR, DIR/* and DIR/checkpoints/* (a run directory, or a folder
    /// of checkpoint copies that outlived pruning). `--evals greedy=runs/boxing`; repeatable.
    #[arg(long, value_name = "NAME=DIR", value_parser = parse_evals)]
    pub evals: Vec<(String, PathBuf)>,
    /// A dashed horizontal line on returns.png, such as the random policy's score:
    /// `--baseline random=0.1`; repeatable.
    #[arg(long, value_name = "NAME=VALUE", value_parser = parse_baseline)]
    pub baseline: Vec<Baseline>,
    /// Where returns.png and losses.png go (default: the run's directory when one run is
    /// given, else `plots`).
    #[arg(long, short, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Smoothing: each point is the mean of the last N episode returns (or logged losses).
    #[arg(long, value_name = "N", default_value_t = 10,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub window: u32,
}

/// `--group NAME=DIR,DIR,...`.
#[derive(Debug, Clone)]
pub struct Group {
    pub name: String,
    pub runs: Vec<PathBuf>,
}

/// `NAME=VALUE` of `--evals` and `--baseline`: the legend's name and the parsed value.
fn parse_named<T>(
    s: &str,
    what: &str,
    value: impl FnOnce(&str) -> Option<T>,
) -> Result<(String, T), String> {
    let bad = || format!("expected NAME={what} (a name for the legend, then {what})");
    let (name, v) = s.split_once('=').ok_or_else(bad)?;
    let (name, v) = (name.trim(), v.trim());
    if name.is_empty() || v.is_empty() {
        return Err(bad());
    }
    Ok((name.to_string(), value(v).ok_or_else(bad)?))
}

fn parse_evals(s: &str) -> Result<(String, PathBuf), String> {
    parse_named(s, "DIR", |v| Some(PathBuf::from(v)))
}

fn parse_baseline(s: &str) -> Result<Baseline, String> {
    let (label, value) = parse_named(s, "VALUE", |v| {
        v.parse::<f64>().ok().filter(|x| x.is_finite())
    })?;
    Ok(Baseline { label, value })
}

fn parse_group(s: &str) -> Result<Group, String> {
    let (name, dirs) = s
        .split_once('=')
        .ok_or("expected NAME=DIR,DIR,... (a name for the legend, then its runs)")?;
    let runs: Vec<PathBuf> = dirs
        .split(',')
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .collect();
    if name.trim().is_empty() || runs.is_empty() {
        return Err("expected NAME=DIR,DIR,... with a name and at least one run".into());
    }
    Ok(Group {
        name: name.trim().to_string(),
        runs,
    })
}

/// A run's name in the legend: its directory's name.
fn run_label(run: &Path) -> String {
    let dir = if run.is_file() {
        run.parent()
    } else {
        Some(run)
    };
    dir.and_then(Path::file_name).map_or_else(
        || run.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

pub fn run(args: PlotArgs) -> anyhow::Result<ExitCode> {
    let read =
        |run: &Path| plot::read_metrics(&plot::metrics_path(run)).map_err(plot::PlotError::from);
    let mut series = Vec::new();
    for run in &args.runs {
        series.push(Series {
            label: run_label(run),
            runs: vec![read(run)?],
            grouped: false,
        });
    }
    for g in &args.group {
        series.push(Series {
            label: g.name.clone(),
            runs: g.runs.iter().map(|r| read(r)).collect::<Result<_, _>>()?,
            grouped: true,
        });
    }
    let overlays = Overlays {
        evals: args
            .evals
            .iter()
            .map(|(label, dir)| {
                Ok(EvalSeries {
                    label: label.clone(),
                    points: plot::read_evals(dir).map_err(plot::PlotError::from)?,
                })
            })
            .collect::<anyhow::Result<_>>()?,
        baselines: args.baseline.clone(),
    };
    let out = match (&args.out, args.runs.as_slice(), args.group.is_empty()) {
        (Some(out), _, _) => out.clone(),
        (None, [run], true) => plot::metrics_path(run)
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
        _ => PathBuf::from("plots"),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let written = plot::write_sheets(&series, &overlays, args.window as usize, &out)?;
    for w in &written {
        println!(
            "wrote {} ({}x{}, {})",
            w.path.display(),
            w.size.0,
            w.size.1,
            w.what
        );
    }
    if !written.iter().any(|w| w.path.ends_with("returns.png")) {
        println!("no episode has ended yet: returns.png not written");
    }
    if !written.iter().any(|w| w.path.ends_with("losses.png")) {
        println!("no train step is logged yet: losses.png not written");
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_parse() {
        let g = parse_group("both=runs/a,runs/b,").unwrap();
        assert_eq!(g.name, "both");
        assert_eq!(
            g.runs,
            vec![PathBuf::from("runs/a"), PathBuf::from("runs/b")]
        );
        for bad in ["runs/a", "=runs/a", "x=", "x=,"] {
            assert!(parse_group(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn evals_and_baselines_parse() {
        let e = parse_evals("greedy=runs/boxing").unwrap();
        assert_eq!(e, ("greedy".into(), PathBuf::from("runs/boxing")));
        let b = parse_baseline(" random = -6.2").unwrap();
        assert_eq!((b.label.as_str(), b.value), ("random", -6.2));
        for bad in [
            "random",
            "=1",
            "random=",
            "random=abc",
            "random=NaN",
            "random=inf",
        ] {
            let e = parse_baseline(bad).unwrap_err();
            assert!(e.contains("NAME=VALUE"), "{bad}: {e}");
        }
        assert!(parse_evals("runs/boxing").is_err());
    }

    #[test]
    fn labels_are_directory_names() {
        assert_eq!(run_label(Path::new("runs/catch-both")), "catch-both");
        assert_eq!(run_label(Path::new("runs/catch-both/")), "catch-both");
    }
}
