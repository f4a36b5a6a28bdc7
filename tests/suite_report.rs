//! `octorm suite report`'s statistics against rliable, and the report over fabricated suite
//! directories (suite.json, eval.json, state.json and metrics.jsonl written here; nothing is
//! trained): its files, its numbers, and the inputs it refuses or reports around.
//!
//! The rliable fixture (`tests/data/suite/rliable_fixture.json`) is made by
//! `scripts/suite/rliable_fixture.py`; docs/statistics.md says how and why the tolerances are
//! what they are.

use octorm::suite::paper::Normalisation;
use octorm::suite::report::{ReportError, ReportOptions, write_report};
use octorm::suite::stats::{self, Aggregate, Bootstrap, Interval, Scores};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn fixture() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/suite/rliable_fixture.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn matrix(v: &Value) -> Vec<Vec<f64>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}

fn num(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("no {key} in {v}"))
}

/// Equal to float precision: the sums run in another order than numpy's.
fn assert_exact(ours: f64, theirs: f64, what: &str) {
    let tol = 1e-12 * theirs.abs().max(1.0);
    eprintln!(
        "{what}: octorm {ours:.17}, rliable {theirs:.17}, off by {:.1e}",
        ours - theirs
    );
    assert!(
        (ours - theirs).abs() <= tol,
        "{what}: octorm {ours:.17} against rliable {theirs:.17}"
    );
}

/// An interval end within the bootstrap's Monte-Carlo error of rliable's. rliable's end at
/// `reps` samples, over the fixture's seeds, has mean `m` and standard deviation `sd`; ours is
/// one more draw of the same distribution (another generator), so `ours - m` has standard
/// deviation `sd * sqrt(1 + 1/seeds)`; four of those, or `floor` for a statistic that moves in
/// steps (a fraction of runs), whichever is larger.
fn assert_within_mc(ours: f64, rec: &Value, end: &str, seeds: f64, floor: f64, what: &str) {
    let (m, sd) = (
        num(rec, &format!("{end}_mean")),
        num(rec, &format!("{end}_sd")),
    );
    let tol = (4.0 * sd * (1.0 + 1.0 / seeds).sqrt()).max(floor);
    // The figures docs/statistics.md quotes (`--nocapture`).
    let off = if sd > 1e-12 {
        format!("{:+.2} sd", (ours - m) / sd)
    } else {
        format!("{:+.5}, no spread", ours - m)
    };
    eprintln!(
        "{what} {end}: octorm {ours:.5}, rliable {:.5} (mean over seeds {m:.5}, sd {sd:.5}), \
         off by {off}, tolerance {tol:.5}",
        num(rec, end),
    );
    assert!(
        (ours - m).abs() <= tol,
        "{what} {end}: octorm {ours:.6} against rliable's {m:.6} (sd {sd:.2e} over {seeds} \
         seeds, tolerance {tol:.2e})"
    );
}

fn bootstrap(f: &Value, seed: u64) -> Bootstrap {
    Bootstrap {
        samples: f["reps"].as_u64().unwrap() as usize,
        seed,
        confidence: num(f, "confidence"),
    }
}

#[test]
fn aggregates_and_their_intervals_match_rliable() {
    let f = fixture();
    let x = Scores::from_runs_by_games(&matrix(&f["scores_x"])).unwrap();
    assert_eq!((x.games().len(), x.runs()), (26, 130));
    let seeds = num(&f, "seeds");
    let ours = stats::aggregates(&x, &bootstrap(&f, 0)).unwrap();
    for (agg, i) in &ours {
        let rec = &f["aggregates"][agg.key()];
        assert_exact(i.point, num(rec, "point"), agg.key());
        assert_exact(agg.of(&x), num(rec, "point"), agg.key());
        assert_within_mc(i.lower, rec, "lower", seeds, 0.0, agg.key());
        assert_within_mc(i.upper, rec, "upper", seeds, 0.0, agg.key());
    }
    // Over as many seeds as rliable's, our ends' spread is rliable's (the same bootstrap, so
    // the same Monte-Carlo error), and their mean is rliable's mean within the error of two
    // means of `seeds` draws each.
    let n = seeds as usize;
    let runs: Vec<Vec<(Aggregate, Interval)>> = (0..n as u64)
        .map(|s| stats::aggregates(&x, &bootstrap(&f, 1000 + s)).unwrap())
        .collect();
    for (k, agg) in Aggregate::ALL.iter().enumerate() {
        let rec = &f["aggregates"][agg.key()];
        for end in ["lower", "upper"] {
            let v: Vec<f64> = runs
                .iter()
                .map(|r| {
                    if end == "lower" {
                        r[k].1.lower
                    } else {
                        r[k].1.upper
                    }
                })
                .collect();
            let mean = v.iter().sum::<f64>() / seeds;
            let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (seeds - 1.0)).sqrt();
            let (their_mean, their_sd) = (
                num(rec, &format!("{end}_mean")),
                num(rec, &format!("{end}_sd")),
            );
            assert!(
                sd > 0.5 * their_sd && sd < 2.0 * their_sd,
                "{} {end}: sd {sd:.2e} against rliable's {their_sd:.2e}",
                agg.key()
            );
            let tol = 4.0 * their_sd * (2.0 / seeds).sqrt();
            eprintln!(
                "{} {end} over {seeds} seeds: octorm mean {mean:.5} sd {sd:.5}, rliable mean \
                 {their_mean:.5} sd {their_sd:.5}",
                agg.key()
            );
            assert!(
                (mean - their_mean).abs() <= tol,
                "{} {end}: mean over seeds {mean:.6} against rliable's {their_mean:.6} \
                 (tolerance {tol:.2e})",
                agg.key()
            );
        }
    }
}

#[test]
fn probability_of_improvement_and_the_profile_match_rliable() {
    let f = fixture();
    let x = Scores::from_runs_by_games(&matrix(&f["scores_x"])).unwrap();
    let y = Scores::from_runs_by_games(&matrix(&f["scores_y"])).unwrap();
    let seeds = num(&f, "seeds");
    let rec = &f["probability_of_improvement"];
    assert_exact(
        stats::probability_of_improvement(&x, &y).unwrap(),
        num(rec, "point"),
        "probability of improvement",
    );
    let i = stats::probability_of_improvement_interval(&x, &y, &bootstrap(&f, 0)).unwrap();
    assert_exact(i.point, num(rec, "point"), "probability of improvement");
    assert_within_mc(
        i.lower,
        rec,
        "lower",
        seeds,
        0.0,
        "probability of improvement",
    );
    assert_within_mc(
        i.upper,
        rec,
        "upper",
        seeds,
        0.0,
        "probability of improvement",
    );

    let taus: Vec<f64> = f["profile"]["taus"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_f64().unwrap())
        .collect();
    let profile = stats::performance_profile(&x, &taus, &bootstrap(&f, 0)).unwrap();
    // A fraction of 130 runs moves in steps of 1/130: an end one step from rliable's is the
    // same interval drawn again.
    let step = 1.0 / x.runs() as f64 + 1e-12;
    for ((tau, ours), rec) in taus
        .iter()
        .zip(&profile)
        .zip(f["profile"]["points"].as_array().unwrap())
    {
        let what = format!("profile at {tau}");
        assert_exact(ours.point, num(rec, "point"), &what);
        assert_exact(
            stats::run_score_distribution(&x, *tau),
            num(rec, "point"),
            &what,
        );
        assert_within_mc(ours.lower, rec, "lower", seeds, step, &what);
        assert_within_mc(ours.upper, rec, "upper", seeds, step, &what);
    }
}

/// A suite directory written by hand, as the executors lay it out (src/suite/mod.rs).
struct Fake {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
}

impl Fake {
    /// `runs`: `(game, seed)`; ids are `<game>-s<seed>`.
    fn new(name: &str, runs: &[(&str, u64)]) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(dir.join("runs")).unwrap();
        let list: Vec<Value> = runs
            .iter()
            .map(|(g, s)| {
                json!({
                    "id": format!("{g}-s{s}"), "game": g, "config": format!("atari/{g}.toml"),
                    "seed": s, "overrides": [format!("train.seed={s}")], "total_steps": 100000,
                })
            })
            .collect();
        let record = json!({
            "format": "octorm-suite", "version": 1, "name": name,
            "source": format!("suites/{name}.toml"), "runs": list,
        });
        std::fs::write(
            dir.join("suite.json"),
            serde_json::to_vec_pretty(&record).unwrap(),
        )
        .unwrap();
        Self { _tmp: tmp, dir }
    }

    fn run(&self, id: &str) -> PathBuf {
        let d = self.dir.join("runs").join(id);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn eval(&self, id: &str, mean: f64) {
        let v = json!({
            "checkpoint": format!("runs/{id}/checkpoints/step-000100000"), "env_steps": 100000,
            "episodes": 20, "seed": 0, "greedy": true, "returns": [mean],
            "mean_return": mean, "std_return": 1.5, "human_normalised_score": null,
        });
        std::fs::write(
            self.run(id).join("eval.json"),
            serde_json::to_vec_pretty(&v).unwrap(),
        )
        .unwrap();
    }

    fn state(&self, id: &str, state: &str, job: Option<&str>) {
        let v = json!({"state": state, "executor": "slurm", "job_id": job});
        std::fs::write(self.run(id).join("state.json"), v.to_string()).unwrap();
    }

    fn metrics(&self, id: &str, returns: &[(u64, f64)]) {
        let mut text = String::new();
        for (step, r) in returns {
            text.push_str(&format!(
                "{{\"step\":{step},\"kind\":\"episode\",\"episode/return\":{r},\"episode/length\":100}}\n"
            ));
            text.push_str(&format!(
                "{{\"step\":{step},\"kind\":\"train\",\"world_model/reward_loss\":0.5}}\n"
            ));
        }
        std::fs::write(self.run(id).join("metrics.jsonl"), text).unwrap();
    }
}

/// The fixture's scores as a suite: every run's eval.json holds the return whose standard
/// human-normalised score is the fixture's.
fn fixture_suite(name: &str, key: &str) -> Fake {
    let f = fixture();
    let games: Vec<String> = f["games"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g.as_str().unwrap().to_string())
        .collect();
    let m = matrix(&f[key]);
    let runs: Vec<(&str, u64)> = games
        .iter()
        .flat_map(|g| (0..m.len() as u64).map(move |s| (g.as_str(), s)))
        .collect();
    let fake = Fake::new(name, &runs);
    for (g, game) in games.iter().enumerate() {
        let (random, human) = Normalisation::Standard.scores(game).unwrap();
        for (s, row) in m.iter().enumerate() {
            fake.eval(&format!("{game}-s{s}"), random + row[g] * (human - random));
        }
    }
    fake
}

fn report_json(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// Every file under `dir` with its bytes.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else {
                files.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    files
}

fn png_size(path: &Path) -> (u32, u32) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let rgb = img.to_rgb8();
    let ink = rgb.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    assert!(ink > 2_000, "{}: {ink} non-white pixels", path.display());
    rgb.dimensions()
}

#[test]
fn a_report_of_the_fixture_suite_has_rliables_aggregates_and_every_file() {
    let f = fixture();
    let fake = fixture_suite("fixture", "scores_x");
    for s in 0..3 {
        fake.metrics(
            &format!("pong-s{s}"),
            &[(1000, -21.0), (2000, -15.0 + s as f64), (3000, -3.0)],
        );
    }
    let before = snapshot(&fake.dir);
    let outcome = write_report(&fake.dir, &ReportOptions::default()).unwrap();
    let out = fake.dir.join("report");
    assert_eq!(outcome.out, out);
    assert_eq!(outcome.reported.len(), 130);
    assert!(outcome.missing.is_empty());
    let mut names: Vec<String> = outcome
        .files
        .iter()
        .map(|p| {
            assert_eq!(p.parent(), Some(out.as_path()));
            p.file_name().unwrap().to_string_lossy().into_owned()
        })
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "aggregates.csv",
            "aggregates.png",
            "learning_curves.png",
            "per_game.csv",
            "performance_profile.png",
            "report.json",
            "report.md"
        ]
    );
    // The suite's own files are as they were; only report/ is new.
    let mut after = snapshot(&fake.dir);
    after.retain(|p, _| !p.starts_with(&out));
    assert_eq!(before, after);

    let v = report_json(&out);
    for a in Aggregate::ALL {
        let rec = &f["aggregates"][a.key()];
        let ours = &v["suite"]["aggregates"][a.key()];
        // Through eval.json's raw returns and back: a rounding's worth from rliable.
        let (p, q) = (num(ours, "point"), num(rec, "point"));
        assert!((p - q).abs() < 1e-9, "{}: {p} against {q}", a.key());
        assert_within_mc(
            num(ours, "lower"),
            rec,
            "lower",
            num(&f, "seeds"),
            0.0,
            a.key(),
        );
        assert_within_mc(
            num(ours, "upper"),
            rec,
            "upper",
            num(&f, "seeds"),
            0.0,
            a.key(),
        );
    }
    assert_eq!(
        outcome.aggregates.iter().map(|a| a.0).collect::<Vec<_>>(),
        Aggregate::ALL
    );
    assert_eq!(v["suite"]["normalised_runs"], 130);
    assert_eq!(v["normalisation"]["table"], "standard");
    assert_eq!(v["bootstrap"]["samples"], 2000);

    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.starts_with("# Suite report: fixture\n"), "{md}");
    assert!(
        md.contains("130 runs of 26 games from `suites/fixture.toml`: 130 evaluated, 0 missing"),
        "{md}"
    );
    let mean = &f["aggregates"]["mean"];
    assert!(
        md.contains(&format!(
            "| fixture | 130 | 26 | {:.1} % [",
            100.0 * num(mean, "point")
        )),
        "{md}"
    );
    // The paper's per-game scores beside ours, and its aggregates recomputed.
    assert!(
        md.contains("| OC-STORM | STORM | DreamerV3 | DIAMOND |"),
        "{md}"
    );
    assert!(md.contains("| pong | 5 |"), "{md}");
    assert!(md.contains(" 21 | 18 | -5 | 20 |"), "{md}");
    assert!(
        md.contains("| OC-STORM (paper, per-game means) | | 26 | 134.7 % | 43.8 % |"),
        "{md}"
    );

    let csv = std::fs::read_to_string(out.join("per_game.csv")).unwrap();
    let mut lines = csv.lines();
    assert!(lines.next().unwrap().starts_with(
        "game,seeds_evaluated,seeds_planned,mean_return,std_return,hns_of_mean,random,human,oc_storm,storm,"
    ));
    assert_eq!(csv.lines().count(), 27);
    let pong = csv.lines().find(|l| l.starts_with("pong,")).unwrap();
    assert!(
        pong.starts_with("pong,5,5,") && pong.contains(",-20.7,14.6,21,18,"),
        "{pong}"
    );
    let agg = std::fs::read_to_string(out.join("aggregates.csv")).unwrap();
    assert_eq!(agg.lines().count(), 5, "{agg}");
    assert!(
        agg.lines().nth(1).unwrap().starts_with("fixture,mean,"),
        "{agg}"
    );
    assert!(
        agg.lines()
            .nth(1)
            .unwrap()
            .ends_with(",130,26,standard,2000,0,0.95"),
        "{agg}"
    );

    assert_eq!(png_size(&out.join("aggregates.png")), (1200, 220));
    assert_eq!(png_size(&out.join("performance_profile.png")), (1000, 600));
    // One panel (pong's three seeds) under the legend.
    assert_eq!(png_size(&out.join("learning_curves.png")), (1200, 64 + 280));

    // Again, into another directory, with another seed: the same points, other intervals,
    // and the first report untouched.
    let first = snapshot(&out);
    let elsewhere = fake._tmp.path().join("elsewhere");
    let opts = ReportOptions {
        out: Some(elsewhere.clone()),
        seed: 1,
        ..ReportOptions::default()
    };
    write_report(&fake.dir, &opts).unwrap();
    assert_eq!(first, snapshot(&out));
    let w = report_json(&elsewhere);
    for a in Aggregate::ALL {
        let (p, q) = (
            &v["suite"]["aggregates"][a.key()],
            &w["suite"]["aggregates"][a.key()],
        );
        assert_eq!(p["point"], q["point"]);
        assert_ne!(p["lower"], q["lower"], "{}", a.key());
    }
}

#[test]
fn the_papers_normalisation_moves_the_aggregates_a_little() {
    let fake = fixture_suite("fixture", "scores_x");
    let opts = |paper: bool, out: &str| ReportOptions {
        out: Some(fake._tmp.path().join(out)),
        paper_normalisation: paper,
        ..ReportOptions::default()
    };
    write_report(&fake.dir, &opts(false, "standard")).unwrap();
    write_report(&fake.dir, &opts(true, "paper")).unwrap();
    let standard = report_json(&fake._tmp.path().join("standard"));
    let paper = report_json(&fake._tmp.path().join("paper"));
    assert_eq!(paper["normalisation"]["table"], "paper");
    let mut moved = Vec::new();
    for a in Aggregate::ALL {
        let s = num(&standard["suite"]["aggregates"][a.key()], "point");
        let p = num(&paper["suite"]["aggregates"][a.key()], "point");
        moved.push(format!("{} {:.5} -> {:.5} ({:+.5})", a.key(), s, p, p - s));
        assert!((p - s).abs() < 0.02, "{}: {s} -> {p}", a.key());
    }
    // The figures docs/statistics.md quotes.
    eprintln!("paper normalisation on the fixture: {}", moved.join(", "));
}

#[test]
fn runs_without_an_evaluation_are_listed_and_the_rest_reported() {
    let fake = Fake::new(
        "partial",
        &[
            ("pong", 0),
            ("pong", 1),
            ("pong", 2),
            ("boxing", 0),
            ("boxing", 1),
            ("catch", 0),
        ],
    );
    fake.eval("pong-s0", 10.0);
    fake.eval("pong-s1", 14.0);
    fake.state("pong-s2", "running", Some("4242_2"));
    fake.eval("boxing-s0", 50.0);
    fake.state("boxing-s1", "failed", None);
    fake.eval("catch-s0", 3.5);
    let outcome = write_report(&fake.dir, &ReportOptions::default()).unwrap();
    assert_eq!(
        outcome.reported,
        ["pong-s0", "pong-s1", "boxing-s0", "catch-s0"]
    );
    let missing: Vec<String> = outcome.missing.iter().map(ToString::to_string).collect();
    assert_eq!(
        missing,
        ["pong-s2 (running, Slurm job 4242_2)", "boxing-s1 (failed)"]
    );
    let summary = outcome.summary();
    assert!(
        summary.contains("reported 4 runs; 2 missing an evaluation"),
        "{summary}"
    );
    assert!(
        summary.contains("missing: pong-s2 (running, Slurm job 4242_2)"),
        "{summary}"
    );

    // Pong over its two evaluated seeds, Boxing over one; catch has no human score.
    let pong = |r: f64| Normalisation::Standard.normalise("pong", r).unwrap();
    let boxing = Normalisation::Standard.normalise("boxing", 50.0).unwrap();
    let expected = Scores::new(vec![vec![pong(10.0), pong(14.0)], vec![boxing]]).unwrap();
    let v = report_json(&fake.dir.join("report"));
    let mean = num(&v["suite"]["aggregates"]["mean"], "point");
    assert!((mean - stats::mean(&expected)).abs() < 1e-12);
    let iqm = num(&v["suite"]["aggregates"]["iqm"], "point");
    assert!((iqm - stats::iqm(&expected)).abs() < 1e-12);
    assert_eq!(v["suite"]["normalised_runs"], 3);
    assert_eq!(v["suite"]["missing"][0]["job"], "4242_2");

    let md = std::fs::read_to_string(fake.dir.join("report/report.md")).unwrap();
    assert!(
        md.contains("6 runs of 3 games from `suites/partial.toml`: 4 evaluated, 2 missing an evaluation (listed below; the report covers the rest)."),
        "{md}"
    );
    assert!(
        md.contains("## Missing an evaluation (2 of 6 runs)"),
        "{md}"
    );
    assert!(
        md.contains("- pong-s2 (running, Slurm job 4242_2)\n- boxing-s1 (failed)"),
        "{md}"
    );
    assert!(md.contains("| pong | 2 of 3 | 12.0 | 2.8 |"), "{md}");
    assert!(md.contains("| boxing | 1 of 2 | 50.0 | – |"), "{md}");
    assert!(
        md.contains("| catch | 1 | 3.5 | – | – | – | – | – | – |"),
        "{md}"
    );
    assert!(md.contains("catch has no random and human scores"), "{md}");
    // No metrics anywhere: no learning curves, and nothing wrong with that.
    assert!(!fake.dir.join("report/learning_curves.png").exists());

    // The whole page, as people read it (OCTORM_BLESS=1 rewrites the expected file).
    let expected = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/suite/partial_report.md");
    if std::env::var_os("OCTORM_BLESS").is_some() {
        std::fs::write(&expected, &md).unwrap();
    }
    let want = std::fs::read_to_string(&expected).unwrap();
    assert_eq!(md, want, "report.md differs from {}", expected.display());
}

#[test]
fn a_suite_of_games_without_human_scores_is_reported_without_aggregates() {
    let fake = Fake::new("toy", &[("catch", 0), ("catch", 1)]);
    fake.eval("catch-s0", 2.0);
    fake.eval("catch-s1", 4.0);
    fake.metrics("catch-s0", &[(100, -3.0), (200, 1.0)]);
    // A foreign metrics file is a note, not a failure of the whole report.
    std::fs::write(
        fake.run("catch-s1").join("metrics.jsonl"),
        "step,return\n1,2\n",
    )
    .unwrap();
    let outcome = write_report(&fake.dir, &ReportOptions::default()).unwrap();
    assert!(outcome.aggregates.is_empty());
    let out = fake.dir.join("report");
    assert!(!out.join("aggregates.png").exists());
    assert!(out.join("learning_curves.png").is_file());
    assert!(
        outcome
            .notes
            .iter()
            .any(|n| n.contains("learning curve of catch-s1 left out")
                && n.contains("not an octorm metrics file")),
        "{:?}",
        outcome.notes
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("no human-normalised aggregates"), "{md}");
    assert!(md.contains("| catch | 2 | 3.0 | 1.4 |"), "{md}");
}

#[test]
fn two_suites_compare_as_rliable_compares_them() {
    let f = fixture();
    let x = fixture_suite("x", "scores_x");
    let y = fixture_suite("y", "scores_y");
    let opts = ReportOptions {
        compare: Some(y.dir.clone()),
        ..ReportOptions::default()
    };
    let outcome = write_report(&x.dir, &opts).unwrap();
    let rec = &f["probability_of_improvement"];
    let p = outcome.probability_of_improvement.unwrap();
    assert!((p.point - num(rec, "point")).abs() < 1e-12, "{p:?}");
    assert_within_mc(p.lower, rec, "lower", num(&f, "seeds"), 0.0, "poi");
    assert_within_mc(p.upper, rec, "upper", num(&f, "seeds"), 0.0, "poi");
    let v = report_json(&x.dir.join("report"));
    assert_eq!(
        v["probability_of_improvement"]["games"]
            .as_array()
            .unwrap()
            .len(),
        26
    );
    assert_eq!(v["compare"]["name"], "y");
    let md = std::fs::read_to_string(x.dir.join("report/report.md")).unwrap();
    assert!(md.contains("| y | 130 | 26 |"), "{md}");
    assert!(
        md.contains(&format!(
            "Probability of improvement of x over y, over the 26 games both evaluated: **{:.3} [",
            p.point
        )),
        "{md}"
    );
    let agg = std::fs::read_to_string(x.dir.join("report/aggregates.csv")).unwrap();
    assert!(
        agg.lines()
            .any(|l| l.starts_with("x over y,probability_of_improvement,")),
        "{agg}"
    );
    assert_eq!(png_size(&x.dir.join("report/aggregates.png")), (1200, 290));

    // A suite compared with itself (same name): two labels, and no improvement either way.
    let opts = ReportOptions {
        compare: Some(x.dir.clone()),
        out: Some(x._tmp.path().join("self")),
        ..ReportOptions::default()
    };
    let outcome = write_report(&x.dir, &opts).unwrap();
    assert_eq!(outcome.probability_of_improvement.unwrap().point, 0.5);
    let md = std::fs::read_to_string(x._tmp.path().join("self/report.md")).unwrap();
    assert!(md.contains("| x (compared) | 130 | 26 |"), "{md}");

    // Games the other suite lacks are left out of the comparison, and said so.
    let z = Fake::new("z", &[("pong", 0), ("catch", 0)]);
    z.eval("pong-s0", 0.0);
    z.eval("catch-s0", 0.0);
    let opts = ReportOptions {
        compare: Some(z.dir.clone()),
        ..ReportOptions::default()
    };
    let outcome = write_report(&x.dir, &opts).unwrap();
    assert!(
        outcome
            .notes
            .iter()
            .any(|n| n.contains("evaluated only in this suite: alien, amidar")),
        "{:?}",
        outcome.notes
    );
    // None in common: an error, and the earlier report stays as it was.
    let before = snapshot(&x.dir);
    let w = Fake::new("w", &[("catch", 0)]);
    w.eval("catch-s0", 0.0);
    let opts = ReportOptions {
        compare: Some(w.dir.clone()),
        ..ReportOptions::default()
    };
    let e = write_report(&x.dir, &opts).unwrap_err();
    assert!(matches!(e, ReportError::NothingShared { .. }), "{e}");
    assert!(e.to_string().starts_with("--compare "), "{e}");
    assert!(
        e.to_string()
            .contains("no evaluated Atari 100k game in common"),
        "{e}"
    );
    assert!(e.is_bad_input());
    assert_eq!(before, snapshot(&x.dir));
}

#[test]
fn bad_suites_are_refused_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = write_report(&empty, &ReportOptions::default()).unwrap_err();
    assert!(matches!(e, ReportError::NotASuite { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("empty is not a suite's directory: it has no suite.json"),
        "{msg}"
    );
    assert!(e.is_bad_input());
    assert!(!empty.join("report").exists());
    let e = write_report(&tmp.path().join("nope"), &ReportOptions::default()).unwrap_err();
    assert!(matches!(e, ReportError::NotASuite { .. }), "{e}");

    // A suite where nothing has been evaluated.
    let fake = Fake::new("fresh", &[("pong", 0), ("pong", 1)]);
    fake.state("pong-s0", "running", Some("7_0"));
    let before = snapshot(&fake.dir);
    let e = write_report(&fake.dir, &ReportOptions::default()).unwrap_err();
    assert!(
        matches!(e, ReportError::NothingEvaluated { runs: 2, .. }),
        "{e}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("none of its 2 runs has runs/<id>/eval.json"),
        "{msg}"
    );
    assert!(msg.contains("octorm suite status"), "{msg}");
    assert_eq!(before, snapshot(&fake.dir));

    // ... or is compared with one.
    let good = Fake::new("good", &[("pong", 0)]);
    good.eval("pong-s0", 1.0);
    let opts = ReportOptions {
        compare: Some(fake.dir.clone()),
        ..ReportOptions::default()
    };
    let e = write_report(&good.dir, &opts).unwrap_err();
    assert!(matches!(e, ReportError::NothingEvaluated { .. }), "{e}");
    assert!(!good.dir.join("report").exists());

    // An eval.json that is not one names its file.
    std::fs::write(
        fake.run("pong-s1").join("eval.json"),
        r#"{"mean_return": "high"}"#,
    )
    .unwrap();
    let e = write_report(&fake.dir, &ReportOptions::default()).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains(
            "runs/pong-s1/eval.json: not an eval.json of `octorm eval` (no finite \"mean_return\")"
        ),
        "{msg}"
    );
    assert!(!fake.dir.join("report").exists());

    // Records that are not a suite's.
    for (text, why) in [
        ("[1, 2]", "no \"runs\" list"),
        ("{\"runs\": [1]", "not JSON"),
        (
            r#"{"format": "something-else", "runs": []}"#,
            "format \"something-else\"",
        ),
        (
            r#"{"runs": [{"id": "pong-s0"}]}"#,
            "run 0 has no \"game\" string",
        ),
        (
            r#"{"runs": [{"id": "../../etc", "game": "pong"}]}"#,
            "is not a run directory's name",
        ),
        (
            r#"{"runs": [{"id": "a", "game": "pong"}, {"id": "a", "game": "pong"}]}"#,
            "run a is listed twice",
        ),
    ] {
        std::fs::write(fake.dir.join("suite.json"), text).unwrap();
        let e = write_report(&fake.dir, &ReportOptions::default()).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, ReportError::Record { .. }), "{msg}");
        assert!(
            msg.contains("suite.json: not an octorm suite record") && msg.contains(why),
            "{msg}"
        );
    }
    assert!(!fake.dir.join("report").exists());

    // No bootstrap samples, and an --out that is a file.
    let opts = ReportOptions {
        bootstrap_samples: 0,
        ..ReportOptions::default()
    };
    let e = write_report(&good.dir, &opts).unwrap_err();
    assert!(matches!(e, ReportError::NoSamples), "{e}");
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "mine").unwrap();
    let opts = ReportOptions {
        out: Some(file.clone()),
        ..ReportOptions::default()
    };
    let e = write_report(&good.dir, &opts).unwrap_err();
    assert!(matches!(e, ReportError::OutNotADirectory { .. }), "{e}");
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "mine");
    assert!(!good.dir.join("report").exists());
}

#[test]
fn the_layouts_first_record_is_read_too() {
    // src/suite/mod.rs's first draft of suite.json: "suite_file", no format or version.
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("draft");
    let record = json!({
        "name": "draft", "suite_file": "suites/smoke.toml",
        "runs": [{"id": "pong-s0", "game": "pong", "config": "atari/pong.toml", "seed": 0, "overrides": []}],
    });
    std::fs::create_dir_all(dir.join("runs/pong-s0")).unwrap();
    std::fs::write(dir.join("suite.json"), record.to_string()).unwrap();
    std::fs::write(
        dir.join("runs/pong-s0/eval.json"),
        r#"{"mean_return": 14.6, "std_return": 0.0, "episodes": 1, "env_steps": 100000}"#,
    )
    .unwrap();
    let outcome = write_report(&dir, &ReportOptions::default()).unwrap();
    assert_eq!(outcome.reported, ["pong-s0"]);
    let (agg, i) = outcome.aggregates[0];
    assert_eq!(agg, Aggregate::Mean);
    assert!((i.point - 1.0).abs() < 1e-12, "{i:?}");
    let md = std::fs::read_to_string(dir.join("report/report.md")).unwrap();
    assert!(
        md.contains("1 run of 1 game from `suites/smoke.toml`"),
        "{md}"
    );
}
