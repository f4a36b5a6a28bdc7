//! Bad input to the real binary: a message naming the file, line/column and key, exit code 2,
//! no panic.

mod common;
use common::octorm_in;
use std::path::Path;

fn run_config(dir: &Path, text: &str, extra: &[&str]) -> common::Run {
    std::fs::write(dir.join("bad.toml"), text).unwrap();
    let mut args = vec!["env", "--config", "bad.toml", "--steps", "1"];
    args.extend_from_slice(extra);
    let run = octorm_in(dir, &args);
    assert_eq!(
        run.code, 2,
        "stdout: {}\nstderr: {}",
        run.stdout, run.stderr
    );
    assert!(!run.stderr.contains("panicked"), "{}", run.stderr);
    assert!(
        !run.stderr.to_lowercase().contains("backtrace"),
        "{}",
        run.stderr
    );
    run
}

const PONG: &str =
    "[env]\ngame = \"pong\"\n\n[objects]\nnames = [\"player\", \"ball\", \"opponent\"]\n";

#[test]
fn unknown_key_message_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(
        dir.path(),
        &format!("{PONG}\n[world_model]\nlerning_rate = 1e-3\n"),
        &[],
    );
    let expected = "error: invalid config bad.toml:\n  bad.toml:8:1: `world_model.lerning_rate`: unknown field `lerning_rate`, expected one of ";
    assert!(run.stderr.starts_with(expected), "got:\n{}", run.stderr);
    assert!(
        run.stderr.contains("`learning_rate`"),
        "lists accepted keys: {}",
        run.stderr
    );
}

#[test]
fn wrong_type() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(
        dir.path(),
        &format!("{PONG}\n[train]\nbatch_size = \"32\"\n"),
        &[],
    );
    assert!(
        run.stderr.contains("bad.toml:8:14: `train.batch_size`"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr.contains("invalid type: string"),
        "{}",
        run.stderr
    );
}

#[test]
fn negative_learning_rate() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(
        dir.path(),
        &format!("{PONG}\n[agent]\nlearning_rate = -3e-5\n"),
        &[],
    );
    assert!(
        run.stderr.contains(
            "bad.toml:8:1: `agent.learning_rate`: must be a positive number (got -0.00003)"
        ),
        "{}",
        run.stderr
    );
}

#[test]
fn zero_objects_with_the_object_module_on() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(
        dir.path(),
        "[env]\ngame = \"pong\"\n[objects]\nnames = []\n",
        &[],
    );
    assert!(
        run.stderr
            .contains("bad.toml:4:1: `objects.names`: the object module is on"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr.contains("world_model.modules = \"visual\""),
        "{}",
        run.stderr
    );
}

#[test]
fn frame_skip_zero_and_several_problems_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(
        dir.path(),
        "[env]\ngame = \"pongg\"\nframe_skip = 0\n[objects]\nnames = [\"a\"]\n",
        &[],
    );
    assert!(
        run.stderr
            .contains("bad.toml:3:1: `env.frame_skip`: must be at least 1 (got 0)"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr
            .contains("bad.toml:2:1: `env.game`: unknown Atari game `pongg`; accepted: "),
        "{}",
        run.stderr
    );
}

#[test]
fn syntax_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(dir.path(), "[env\ngame = \"pong\"\n", &[]);
    assert!(run.stderr.contains("bad.toml:1:"), "{}", run.stderr);
}

#[test]
fn bad_override() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_config(dir.path(), PONG, &["--set", "train.epsilon=2"]);
    assert!(
        run.stderr
            .contains("--set train.epsilon=2: `train.epsilon`: must be in [0, 1] (got 2)"),
        "{}",
        run.stderr
    );
    let run = run_config(dir.path(), PONG, &["--set", "train.epsilonn=0.1"]);
    assert!(
        run.stderr
            .contains("--set train.epsilonn=0.1: in [train]: unknown field `epsilonn`"),
        "{}",
        run.stderr
    );
    let run = run_config(dir.path(), PONG, &["--set", "noequals"]);
    assert!(
        run.stderr.contains("expected section.key=value"),
        "{}",
        run.stderr
    );
}

#[test]
fn missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = octorm_in(dir.path(), &["env", "--config", "nope/missing.toml"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(
        run.stderr.contains("config `nope/missing.toml` not found"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr.contains("atari/pong.toml"),
        "lists shipped configs: {}",
        run.stderr
    );
}

#[test]
fn bad_device_is_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = octorm_in(dir.path(), &["devices", "--device", "tpu"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(
        run.stderr.contains("unknown device `tpu`"),
        "{}",
        run.stderr
    );
}

/// Counts that would make a command report nothing as a figure are refused before it starts.
#[test]
fn zero_episodes_or_repetitions_are_usage_errors() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for args in [
        &["eval", "--checkpoint", "nowhere", "--episodes", "0"][..],
        &["bench", "world-model", "--reps", "0"],
        &["bench", "train-step", "--reps", "0"],
        &[
            "bench",
            "extractor",
            "--config",
            "toy/catch.toml",
            "--timed",
            "0",
        ],
    ] {
        let run = octorm_in(root, args);
        assert_eq!(run.code, 2, "{args:?}: {}", run.stderr);
        assert!(
            run.stderr.contains("0 is not in 1.."),
            "{args:?}: {}",
            run.stderr
        );
    }
}

/// Sizes that could not be allocated are refused before anything is (exit 2): an absurd one by
/// its bound, a replay larger than the machine's memory by its estimate; the refused runs stay
/// small (peak RSS of the children).
#[test]
fn sizes_that_cannot_fit_are_refused_before_they_are_allocated() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let train = |sets: &[&str]| {
        let mut args = vec!["train", "--config", "toy/catch.toml", "--device", "flex"];
        for s in sets {
            args.extend_from_slice(&["--set", s]);
        }
        let dir = tempfile::tempdir().unwrap();
        let rd = dir.path().join("run");
        let rd = rd.to_str().unwrap().to_string();
        args.extend_from_slice(&["--run-dir", &rd]);
        octorm_in(root, &args)
    };
    for (set, says) in [
        ("train.batch_size=1000000000", "train.batch_size"),
        (
            "train.replay_capacity=1000000000000",
            "train.replay_capacity",
        ),
        ("world_model.d_model=1000000", "world_model.d_model"),
    ] {
        let run = train(&[set]);
        assert_eq!(run.code, 2, "{set}: {}", run.stderr);
        assert!(
            run.stderr.contains(says) && run.stderr.contains("at most"),
            "{}",
            run.stderr
        );
    }
    // Within the bound, but 1.2 TB of replay: the estimate refuses it.
    let run = train(&[
        "train.replay_capacity=100000000",
        "train.total_steps=100000000",
    ]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("available"), "{}", run.stderr);
    // SAFETY: getrusage with a valid pointer to a zeroed struct.
    let peak_kb = unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage);
        usage.ru_maxrss
    };
    assert!(peak_kb < 1 << 20, "a refused run peaked at {peak_kb} KB");
}
