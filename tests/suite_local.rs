//! `octorm suite run --executor local` end to end on a tiny toy suite: two runs at once,
//! Ctrl-C mid-run (each run checkpoints), a rerun that resumes both and finishes, `suite
//! status`; and the suite's bad inputs, each a clear message, exit code 2 and nothing
//! overwritten.

mod common;
use common::{Run, octorm_env, octorm_in};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A suite of the toy game with the tiny model, `seeds` seeds of `steps` steps each,
/// checkpointing every 300 steps and scored over one episode.
fn tiny_suite(dir: &Path, name: &str, steps: u64, seeds: &str) -> std::path::PathBuf {
    let sets: Vec<String> = common::TINY_TOY
        .iter()
        .filter(|a| **a != "--set")
        .map(|a| format!("  \"{a}\",\n"))
        .collect();
    let text = format!(
        "name = \"{name}\"\ngames = [\"toy/catch.toml\"]\nseeds = [{seeds}]\noverrides = [\n  \"train.total_steps={steps}\",\n  \"train.checkpoint_every=300\",\n  \"logging.log_every=10\",\n{}]\n[eval]\nepisodes = 1\n",
        sets.concat()
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn ok(run: &Run) {
    assert_eq!(
        run.code, 0,
        "stdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
}

fn refused(run: &Run, expect: &[&str]) {
    assert_eq!(
        run.code, 2,
        "stdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
    for e in expect {
        assert!(run.stderr.contains(e), "expected `{e}` in:\n{}", run.stderr);
    }
}

fn state(run_dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(run_dir.join("state.json")).unwrap()).unwrap()
}

#[test]
fn a_local_suite_stops_on_ctrl_c_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let suite = tiny_suite(dir.path(), "tiny", 1500, "1, 2");
    let root = dir.path().join("root");
    let started = Instant::now();
    let child = Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args(["suite", "run", suite.to_str().unwrap(), "--root"])
        .arg(&root)
        .args(["--jobs", "2", "--threads", "1", "--device", "flex"])
        .current_dir(dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Both runs past their first checkpoint, then Ctrl-C to the suite alone (its children run
    // in process groups of their own, as they would under a terminal).
    let runs = [root.join("runs/catch-s1"), root.join("runs/catch-s2")];
    let deadline = Instant::now() + Duration::from_secs(120);
    while !runs.iter().all(|r| r.join("checkpoints/latest").is_file()) {
        assert!(Instant::now() < deadline, "the runs never checkpointed");
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(130), "{stdout}");
    assert!(stdout.contains("catch-s1: stopped"), "{stdout}");
    assert!(stdout.contains("catch-s2: stopped"), "{stdout}");
    let mut stopped_at = Vec::new();
    for r in &runs {
        assert_eq!(state(r)["state"], "stopped");
        // The checkpoint a stopped run wrote on the signal is whole and newer than the first.
        let latest = std::fs::read_to_string(r.join("checkpoints/latest")).unwrap();
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(r.join("checkpoints").join(latest.trim()).join("meta.json"))
                .unwrap(),
        )
        .unwrap();
        let steps = meta["env_steps"].as_u64().unwrap();
        assert!((300..1500).contains(&steps), "stopped at {steps}");
        stopped_at.push(steps);
        assert!(!r.join("eval.json").exists());
    }
    let status = octorm_in(dir.path(), &["suite", "status", root.to_str().unwrap()]);
    ok(&status);
    assert!(status.stdout.contains("2 stopped"), "{}", status.stdout);

    // Again: both resume from their checkpoints and finish.
    let run = octorm_in(
        dir.path(),
        &[
            "suite",
            "run",
            suite.to_str().unwrap(),
            "--root",
            root.to_str().unwrap(),
            "--jobs",
            "2",
            "--threads",
            "1",
            "--device",
            "flex",
        ],
    );
    ok(&run);
    for (r, steps) in runs.iter().zip(&stopped_at) {
        let id = r.file_name().unwrap().to_str().unwrap();
        assert!(
            run.stdout
                .contains(&format!("{id}: resuming at env step {steps} of 1500")),
            "{}",
            run.stdout
        );
        assert!(
            run.stdout.contains(&format!("{id}: done: mean return")),
            "{}",
            run.stdout
        );
        let log = std::fs::read_to_string(r.join("train.log")).unwrap();
        assert!(log.contains(&format!("resume at step {steps}")), "{log}");
        let eval: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(r.join("eval.json")).unwrap()).unwrap();
        assert_eq!(eval["env_steps"], 1500);
        assert_eq!(eval["episodes"], 1);
        assert_eq!(state(r)["state"], "done");
    }
    let status = octorm_in(dir.path(), &["suite", "status", root.to_str().unwrap()]);
    ok(&status);
    assert!(status.stdout.contains("2 done"), "{}", status.stdout);
    assert!(status.stdout.contains("1500/1500"), "{}", status.stdout);
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("suite.json")).unwrap()).unwrap();
    assert_eq!(record["name"], "tiny");
    assert_eq!(record["runs"][1]["id"], "catch-s2");
    assert_eq!(record["runs"][1]["game"], "catch");
    assert!(root.join("suite.toml").is_file());

    // A third time there is nothing to do.
    let run = octorm_in(
        dir.path(),
        &[
            "suite",
            "run",
            suite.to_str().unwrap(),
            "--root",
            root.to_str().unwrap(),
        ],
    );
    ok(&run);
    assert!(run.stdout.contains("2 runs: 2 done"), "{}", run.stdout);
    eprintln!("local suite test: {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn bad_suites_and_directories_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = |args: &[&str]| octorm_in(d, args);
    // An unknown game and an empty seed list, located in the file.
    std::fs::write(
        d.join("bad.toml"),
        "games = [\"toy/catch.toml\", \"atari/pongg.toml\"]\nseeds = []\n",
    )
    .unwrap();
    refused(
        &run(&["suite", "run", "bad.toml", "--root", "r"]),
        &[
            "invalid suite bad.toml",
            "bad.toml:1:28: `games`: unknown game `atari/pongg.toml`",
            "atari/pong.toml",
            "bad.toml:2:9: `seeds`: no seeds",
        ],
    );
    // A config file that is not there, and a bad override.
    std::fs::write(
        d.join("bad2.toml"),
        "games = [\"mine/nothere.toml\"]\nseeds = [1]\n",
    )
    .unwrap();
    refused(
        &run(&["suite", "run", "bad2.toml", "--root", "r"]),
        &[
            "bad2.toml:1:10",
            "unknown game `mine/nothere.toml`: no such config file",
        ],
    );
    std::fs::write(
        d.join("bad3.toml"),
        "games = [\"toy/catch.toml\"]\nseeds = [1]\noverrides = [\"train.batch_size=0\"]\n",
    )
    .unwrap();
    refused(
        &run(&["suite", "run", "bad3.toml", "--root", "r"]),
        &["bad3.toml:3:14: `train.batch_size`"],
    );
    refused(
        &run(&["suite", "run", "nosuch.toml", "--root", "r"]),
        &["suite `nosuch.toml` not found", "smoke.toml"],
    );
    assert!(!d.join("r").exists(), "a refused suite writes nothing");

    // A directory that is not a suite's, and one of another suite.
    let tiny = tiny_suite(d, "tiny", 300, "1");
    std::fs::create_dir(d.join("busy")).unwrap();
    std::fs::write(d.join("busy/notes.txt"), "mine").unwrap();
    refused(
        &run(&["suite", "run", tiny.to_str().unwrap(), "--root", "busy"]),
        &["busy is not empty and holds no suite.json"],
    );
    let other = d.join("other");
    std::fs::create_dir_all(&other).unwrap();
    let record = r#"{"format": "octorm-suite", "version": 1, "name": "another", "source": "x.toml",
        "eval": {"episodes": 1, "mode": "greedy"}, "runs": []}"#;
    std::fs::write(other.join("suite.json"), record).unwrap();
    refused(
        &run(&["suite", "run", tiny.to_str().unwrap(), "--root", "other"]),
        &["belongs to another suite, `another` (from x.toml)"],
    );
    assert_eq!(
        std::fs::read_to_string(other.join("suite.json")).unwrap(),
        record
    );

    // A run directory whose run used another config (as when the defaults changed between
    // octorm versions): refused, nothing touched.
    ok(&run(&[
        "suite",
        "run",
        tiny.to_str().unwrap(),
        "--root",
        "root",
        "--device",
        "flex",
    ]));
    let config = d.join("root/runs/catch-s1/config.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(text.contains("batch_size = 4"), "{text}");
    std::fs::write(&config, text.replace("batch_size = 4", "batch_size = 3")).unwrap();
    let before = std::fs::read_to_string(d.join("root/suite.json")).unwrap();
    refused(
        &run(&["suite", "run", tiny.to_str().unwrap(), "--root", "root"]),
        &[
            "runs/catch-s1 was trained with another config",
            "train.batch_size",
        ],
    );
    assert_eq!(
        std::fs::read_to_string(d.join("root/suite.json")).unwrap(),
        before
    );
    assert!(
        std::fs::read_to_string(&config)
            .unwrap()
            .contains("batch_size = 3")
    );

    // Slurm where there is none: says which tool is missing and how to check.
    let empty = d.join("empty-path");
    std::fs::create_dir(&empty).unwrap();
    let r = octorm_env(
        d,
        &[
            "suite",
            "run",
            tiny.to_str().unwrap(),
            "--root",
            "slurm-root",
            "--executor",
            "slurm",
        ],
        &[("PATH", empty.to_str().unwrap())],
    );
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(r.stderr.contains("`sbatch` is not on PATH"), "{}", r.stderr);
    assert!(r.stderr.contains("command -v sbatch"), "{}", r.stderr);
    assert!(!d.join("slurm-root").exists());
    // --dry-run needs no Slurm and writes nothing.
    let r = octorm_env(
        d,
        &[
            "suite",
            "run",
            tiny.to_str().unwrap(),
            "--root",
            "slurm-root",
            "--executor",
            "slurm",
            "--dry-run",
            "--gres",
            "gpu:1",
            "--time",
            "1:00:00",
            "--partition",
            "gpu",
            "--sbatch-line=--qos=high",
        ],
        &[("PATH", empty.to_str().unwrap())],
    );
    ok(&r);
    for line in [
        "#SBATCH --array=0",
        "#SBATCH --gres=gpu:1",
        "#SBATCH --time=1:00:00",
        "#SBATCH --partition=gpu",
        "#SBATCH --qos=high",
        "#SBATCH --requeue",
        "#SBATCH --signal=B:USR1@120",
        "0) ID=catch-s1 TOTAL=300",
    ] {
        assert!(
            r.stdout.contains(line),
            "expected `{line}` in:\n{}",
            r.stdout
        );
    }
    assert!(!d.join("slurm-root").exists());
    // Status of a directory that is not a suite's.
    let r = run(&["suite", "status", "busy"]);
    assert_ne!(r.code, 0);
    assert!(r.stderr.contains("holds no suite.json"), "{}", r.stderr);
}
