//! `octorm train` and `octorm eval` end to end on the toy game, with a tiny model on flex.

mod common;
use common::{Run, octorm};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The tiny model, checkpointing every 150 steps and logging every 10 train steps.
const TINY: &[&str] = &[
    "--set",
    "train.checkpoint_every=150",
    "--set",
    "logging.log_every=10",
];

fn train_args<'a>(run_dir: &'a str, steps: &'a str) -> Vec<&'a str> {
    let mut a = vec![
        "train",
        "--config",
        "toy/catch.toml",
        "--device",
        "flex",
        "--run-dir",
        run_dir,
        "--set",
        steps,
    ];
    a.extend_from_slice(common::TINY_TOY);
    a.extend_from_slice(TINY);
    a
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `octorm train --resume` of the run in `rd` on flex, to `total_steps` (`train.total_steps=N`).
fn resume(rd: &str, total_steps: &str) -> Run {
    octorm(&[
        "train",
        "--resume",
        rd,
        "--set",
        total_steps,
        "--device",
        "flex",
    ])
}

/// `octorm eval` of one episode on flex.
fn eval_one(path: &Path) -> Run {
    octorm(&[
        "eval",
        "--checkpoint",
        path.to_str().unwrap(),
        "--episodes",
        "1",
        "--device",
        "flex",
    ])
}

fn ok(run: &Run) {
    assert_eq!(
        run.code, 0,
        "stdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
}

#[test]
fn train_resume_eval() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let rd = run_dir.to_str().unwrap();
    ok(&octorm(&train_args(rd, "train.total_steps=300")));

    let m = metrics(&run_dir);
    let episodes: Vec<_> = m.iter().filter(|v| v["kind"] == "episode").collect();
    let trains: Vec<_> = m.iter().filter(|v| v["kind"] == "train").collect();
    assert!(!episodes.is_empty(), "no episode lines");
    assert!(!trains.is_empty(), "no train lines");
    for key in [
        "world_model/total_loss",
        "world_model/reward_loss",
        "world_model/kl_visual",
        "actor/entropy",
        "critic/value_loss",
        "actor_critic/return_scale",
        "env/steps_per_second",
        "train/steps_per_second",
    ] {
        assert!(trains[0][key].is_number(), "{key} missing in {}", trains[0]);
    }
    assert!(run_dir.join("config.toml").is_file());
    assert!(run_dir.join("train.log").is_file());
    let latest = std::fs::read_to_string(run_dir.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step-000000300");

    // Resume, extending the run: it continues from step 300, it does not start over.
    let run = resume(rd, "train.total_steps=400");
    ok(&run);
    assert!(
        run.stdout.contains("finished after 400 env steps"),
        "{}",
        run.stdout
    );
    let m = metrics(&run_dir);
    let last = m.iter().map(|v| v["step"].as_u64().unwrap()).max().unwrap();
    assert!(last > 300, "{last}");
    let resumed_train = m.iter().filter(|v| v["kind"] == "train").count();
    assert!(resumed_train > trains.len());
    // Anything but total_steps is refused on resume.
    let run = octorm(&["train", "--resume", rd, "--set", "agent.hidden=64"]);
    assert_ne!(run.code, 0);
    assert!(
        run.stderr.contains("only --set train.total_steps"),
        "{}",
        run.stderr
    );
    // Eval reads the checkpoint back and writes eval.json and the video.
    let gif = dir.path().join("eval.gif");
    let run = octorm(&[
        "eval",
        "--checkpoint",
        rd,
        "--episodes",
        "2",
        "--device",
        "flex",
        "--video",
        gif.to_str().unwrap(),
    ]);
    ok(&run);
    assert!(run.stdout.contains("mean return"), "{}", run.stdout);
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("checkpoints/step-000000400/eval.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["episodes"], 2);
    // Greedy by default, as the reference evaluates; --sampled samples.
    assert_eq!(report["greedy"], true);
    assert!(run.stdout.contains("(greedy)"), "{}", run.stdout);
    let sampled = octorm(&[
        "eval",
        "--checkpoint",
        rd,
        "--episodes",
        "1",
        "--device",
        "flex",
        "--sampled",
    ]);
    ok(&sampled);
    assert!(
        sampled.stdout.contains("(sampled actions)"),
        "{}",
        sampled.stdout
    );
    // The same checkpoint and seed score the same, sampled latents and actions included.
    let eval_json = run_dir.join("checkpoints/step-000000400/eval.json");
    let returns = || {
        let run = octorm(&[
            "eval",
            "--checkpoint",
            rd,
            "--episodes",
            "3",
            "--device",
            "flex",
            "--sampled",
        ]);
        ok(&run);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&eval_json).unwrap()).unwrap();
        v["returns"].clone()
    };
    assert_eq!(returns(), returns());
    assert_eq!(report["returns"].as_array().unwrap().len(), 2);
    assert!(
        report["human_normalised_score"].is_null(),
        "no HNS for the toy game"
    );
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));
    // Nor may a resume shorten the run.
    let run = resume(rd, "train.total_steps=350");
    assert_ne!(run.code, 0);
    assert!(run.stderr.contains("is below the run's"), "{}", run.stderr);
    // A hand edit of config.toml is named and not applied; the file then says what the
    // resume trained with.
    let config = run_dir.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(text.contains("total_steps = 400"), "{text}");
    std::fs::write(&config, text.replace("log_every = 10", "log_every = 11")).unwrap();
    let run = resume(rd, "train.total_steps=450");
    ok(&run);
    assert!(
        run.stderr.contains("differ from the run's recorded config"),
        "{}",
        run.stderr
    );
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(
        text.contains("log_every = 10") && text.contains("total_steps = 450"),
        "{text}"
    );
}

/// The metrics lines of a run that do not measure time.
fn untimed(run: &Path) -> Vec<serde_json::Value> {
    metrics(run)
        .into_iter()
        .filter(|v| v["kind"] == "train" || v["kind"] == "episode")
        .map(|mut v| {
            v.as_object_mut()
                .unwrap()
                .retain(|k, _| !k.contains("second"));
            v
        })
        .collect()
}

/// Visual only trains STORM, the reference's visual-only model, and says so; a visual-only
/// checkpoint from before `world_model.backbone` existed (its meta.json and config without the
/// key) resumes and evaluates with the spatial-temporal model it holds.
#[test]
fn visual_only_is_storm_and_older_checkpoints_keep_their_backbone() {
    use sha2::Digest;
    let dir = tempfile::tempdir().unwrap();
    let visual = ["--set", "world_model.modules=visual"];
    let train = |name: &str, extra: &[&str]| {
        let run_dir = dir.path().join(name);
        let mut args = train_args(run_dir.to_str().unwrap(), "train.total_steps=150");
        args.extend_from_slice(&visual);
        args.extend_from_slice(extra);
        let run = octorm(&args);
        ok(&run);
        (run_dir, run)
    };
    let (storm, run) = train("storm", &[]);
    assert!(
        run.stdout.contains("visual-only (STORM) world model"),
        "{}",
        run.stdout
    );
    let config = std::fs::read_to_string(storm.join("config.toml")).unwrap();
    assert!(config.contains("backbone = \"storm\""), "{config}");
    let log = std::fs::read_to_string(storm.join("train.log")).unwrap();
    assert!(log.contains("world model Visual, Storm backbone"), "{log}");

    // An older checkpoint: the spatial-temporal model, the key taken out of meta.json (which
    // is signed again, as octorm signs it) and out of the run's recorded config.
    let (old, _) = train("old", &["--set", "world_model.backbone=spatial_temporal"]);
    let ckpt = old.join("checkpoints/step-000000150");
    let meta_path = ckpt.join("meta.json");
    let meta = std::fs::read_to_string(&meta_path).unwrap();
    let key = "\"backbone\": \"spatial_temporal\",";
    assert_eq!(meta.matches(key).count(), 1, "{meta}");
    let line = "backbone = \\\"spatial_temporal\\\"\\n";
    assert_eq!(meta.matches(line).count(), 1, "{meta}");
    let meta = meta.replace(key, "").replace(line, "");
    let self_key = "\"self_sha256\": \"";
    let at = meta.rfind(self_key).unwrap() + self_key.len();
    let mut bytes = meta.into_bytes();
    bytes[at..at + 64].fill(b'0');
    let sum = format!("{:x}", sha2::Sha256::digest(&bytes));
    bytes[at..at + 64].copy_from_slice(sum.as_bytes());
    std::fs::write(&meta_path, &bytes).unwrap();

    ok(&eval_one(&ckpt));
    let rd = old.to_str().unwrap();
    let run = resume(rd, "train.total_steps=200");
    ok(&run);
    assert!(
        run.stdout
            .contains("visual-only spatial-temporal world model"),
        "{}",
        run.stdout
    );
    let log = std::fs::read_to_string(old.join("train.log")).unwrap();
    assert!(
        log.lines()
            .any(|l| l.contains("resume ") && l.contains("Visual, SpatialTemporal backbone")),
        "{log}"
    );
}

/// Trains `config` for `total` steps in one go and, in another run directory, for `total / 2`
/// steps then resumed to `total`; asserts the two runs are the same run: the same train and
/// episode lines (timings aside), the same weights, replay and open episode at the end.
/// Returns the resumed run's train.log.
fn assert_resume_is_exact(config: &str, total: u64, extra: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let (uncut, cut) = (dir.path().join("uncut"), dir.path().join("cut"));
    let half = total / 2;
    let (steps, half_steps, every) = (
        format!("train.total_steps={total}"),
        format!("train.total_steps={half}"),
        format!("train.checkpoint_every={half}"),
    );
    let run = |args: &[&str]| {
        let r = common::octorm_env(root, args, &[("RAYON_NUM_THREADS", "1")]);
        ok(&r);
        r
    };
    let train = |rd: &Path, steps: &str| {
        let mut a = vec![
            "train",
            "--config",
            config,
            "--device",
            "flex",
            "--run-dir",
            rd.to_str().unwrap(),
            "--set",
            steps,
        ];
        a.extend_from_slice(common::TINY_TOY);
        a.extend_from_slice(TINY);
        // Every train step logged, so each one's losses are compared.
        a.extend(["--set", &every, "--set", "logging.log_every=1"]);
        a.extend_from_slice(extra);
        run(&a);
    };
    train(&uncut, &steps);
    train(&cut, &half_steps);
    let resumed = run(&[
        "train",
        "--resume",
        cut.to_str().unwrap(),
        "--device",
        "flex",
        "--set",
        &steps,
    ]);
    assert!(
        resumed
            .stdout
            .contains(&format!("finished after {total} env steps")),
        "{}",
        resumed.stdout
    );

    let (mu, mc) = (untimed(&uncut), untimed(&cut));
    assert!(mu.iter().filter(|v| v["kind"] == "train").count() > 20);
    assert_eq!(mu.len(), mc.len());
    for (a, b) in mu.iter().zip(&mc) {
        assert_eq!(a, b);
    }
    // The end state. (The optimisers' files hold their tensors in hash-map order, so they are
    // not compared as bytes; the train lines after the cut would differ without their state,
    // and the library test `a_reloaded_optimiser_continues_its_moments` checks them.)
    let end = format!("checkpoints/step-{total:09}");
    for file in ["world_model.safetensors", "agent.safetensors"] {
        assert_eq!(
            tensors(&uncut.join(&end).join(file)),
            tensors(&cut.join(&end).join(file)),
            "{file} differs"
        );
    }
    for file in ["replay.json", "replay-tail.bin", "session.json"] {
        let (a, b) = (
            std::fs::read(uncut.join(&end).join(file)).unwrap(),
            std::fs::read(cut.join(&end).join(file)).unwrap(),
        );
        assert!(a == b, "{file} differs");
    }
    std::fs::read_to_string(cut.join("train.log")).unwrap()
}

/// Cut mid-episode (after training has started) and resumed, a toy run is the run that was
/// not cut. One thread, as flex's kernels are only promised to be deterministic for a fixed
/// thread count (two threads gave the same lines here too).
#[test]
fn a_resumed_run_is_the_uncut_run() {
    let log = assert_resume_is_exact("toy/catch.toml", 260, &[]);
    assert!(
        log.contains("resume at step 130: the episode goes on from its step 130"),
        "{log}"
    );
}

/// The same for Pong (ALE's state, the built-in extractor's tracks, objects + visual).
#[test]
fn a_resumed_atari_run_is_the_uncut_run() {
    let log = assert_resume_is_exact(
        "atari/pong.toml",
        120,
        &[
            "--set",
            "train.warmup_steps=30",
            "--set",
            "train.train_ratio=0.5",
            "--set",
            "env.image_size=32",
        ],
    );
    assert!(
        log.contains("resume at step 60: the episode goes on from its step 60"),
        "{log}"
    );
}

/// A safetensors file's tensors by name: dtype, shape and bytes (the header's metadata map is
/// written in hash-map order, so files are not compared whole).
fn tensors(path: &Path) -> std::collections::BTreeMap<String, (String, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .into_iter()
        .filter(|(k, _)| k != "__metadata__")
        .map(|(k, v)| {
            let off = v["data_offsets"].as_array().unwrap();
            let (a, b) = (
                off[0].as_u64().unwrap() as usize,
                off[1].as_u64().unwrap() as usize,
            );
            let meta = format!("{} {}", v["dtype"], v["shape"]);
            (k, (meta, data[a..b].to_vec()))
        })
        .collect()
}

#[test]
fn nan_loss_stops_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut args = train_args(run_dir.to_str().unwrap(), "train.total_steps=300");
    args.extend_from_slice(&["--inject-nan-at", "20"]);
    let run = octorm(&args);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("is not finite (NaN or inf)"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr.contains("the last good checkpoint is"),
        "{}",
        run.stderr
    );
    assert!(!run.stderr.contains("panicked"), "{}", run.stderr);
    // The checkpoint it names is still the latest, and loads.
    let run = eval_one(&run_dir);
    ok(&run);
    assert!(run.stdout.contains("step-000000150"), "{}", run.stdout);
}

/// A checkpoint that cannot be written (here a file sits where its directory goes, as real an
/// I/O error as a full disk) leaves the previous one as `latest`: at an interval the run warns
/// and goes on, at the end it stops with a message naming the last good checkpoint.
#[test]
fn a_failed_checkpoint_write_keeps_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let rd = run_dir.to_str().unwrap();
    ok(&octorm(&train_args(rd, "train.total_steps=150")));
    let ckpts = run_dir.join("checkpoints");
    for blocked in ["step-000000300", "step-000000450"] {
        std::fs::write(ckpts.join(blocked), "in the way").unwrap();
    }
    let resume =
        |total: &str| octorm(&["train", "--resume", rd, "--device", "flex", "--set", total]);
    let run = resume("train.total_steps=450");
    assert_eq!(
        run.code, 1,
        "stdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
    assert!(
        run.stderr
            .contains("checkpoint at step 300 failed; training goes on"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr
            .contains("the final checkpoint at step 450 could not be written")
            && run.stderr.contains("step-000000150"),
        "{}",
        run.stderr
    );
    let latest = std::fs::read_to_string(ckpts.join("latest")).unwrap();
    assert_eq!(latest.trim(), "step-000000150");
    let leftovers: Vec<_> = std::fs::read_dir(&ckpts)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    // The previous checkpoint still resumes once the way is clear.
    for blocked in ["step-000000300", "step-000000450"] {
        std::fs::remove_file(ckpts.join(blocked)).unwrap();
    }
    ok(&resume("train.total_steps=300"));
    let latest = std::fs::read_to_string(ckpts.join("latest")).unwrap();
    assert_eq!(latest.trim(), "step-000000300");
}

#[test]
fn sigkill_during_a_checkpoint_keeps_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args(train_args(
            run_dir.to_str().unwrap(),
            "train.total_steps=300",
        ))
        .env("OCTORM_TEST_CHECKPOINT_PAUSE_MS", "3000")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let ckpts = run_dir.join("checkpoints");
    let deadline = Instant::now() + Duration::from_secs(240);
    let half_written = loop {
        assert!(Instant::now() < deadline, "second checkpoint never started");
        let tmp = std::fs::read_dir(&ckpts).ok().and_then(|d| {
            d.flatten()
                .map(|e| e.path())
                .find(|p| p.to_string_lossy().contains(".tmp-step-000000300"))
        });
        if let Some(tmp) = tmp {
            break tmp;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(half_written.exists(), "the kill landed mid-write");
    assert_eq!(
        std::fs::read_to_string(ckpts.join("latest"))
            .unwrap()
            .trim(),
        "step-000000150"
    );
    let run = eval_one(&run_dir);
    ok(&run);
    // And training resumes from it.
    let run = octorm(&[
        "train",
        "--resume",
        run_dir.to_str().unwrap(),
        "--device",
        "flex",
    ]);
    ok(&run);
    assert!(
        run.stdout.contains("finished after 300 env steps"),
        "{}",
        run.stdout
    );
    // The lines written after step 150 before the kill are not there twice.
    let m = metrics(&run_dir);
    let mut seen = std::collections::BTreeSet::new();
    for v in &m {
        let key = match v["kind"].as_str().unwrap() {
            "episode" => format!("episode {}", v["episode/index"]),
            kind => format!("{kind} at {}", v["step"]),
        };
        assert!(seen.insert(key.clone()), "{key} twice in metrics.jsonl");
    }
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(log.contains("lines of metrics.jsonl after it"), "{log}");
}

#[test]
fn broken_checkpoints_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    ok(&octorm(&train_args(
        run_dir.to_str().unwrap(),
        "train.total_steps=150",
    )));
    let ckpt = run_dir.join("checkpoints/step-000000150");

    // Truncated weights.
    let w = ckpt.join("world_model.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 3]).unwrap();
    let run = eval_one(&ckpt);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("world_model.safetensors"),
        "{}",
        run.stderr
    );
    assert!(!run.stderr.contains("panicked"), "{}", run.stderr);
    std::fs::write(&w, &bytes).unwrap();

    // A foreign meta.json.
    let meta = ckpt.join("meta.json");
    let good = std::fs::read(&meta).unwrap();
    std::fs::write(&meta, br#"{"format": "something-else"}"#).unwrap();
    let run = eval_one(&ckpt);
    assert!(
        run.stderr.contains("is not an octorm checkpoint"),
        "{}",
        run.stderr
    );
    // A truncated one.
    std::fs::write(&meta, &good[..good.len() / 2]).unwrap();
    let run = eval_one(&ckpt);
    assert!(run.stderr.contains("may be truncated"), "{}", run.stderr);
    // Nothing there at all.
    let run = eval_one(&dir.path().join("nothing"));
    assert!(run.stderr.contains("no checkpoint at"), "{}", run.stderr);
}

#[test]
fn ctrl_c_checkpoints_and_exits_130() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut args = train_args(run_dir.to_str().unwrap(), "train.total_steps=100000");
    args.extend_from_slice(&["--set", "train.checkpoint_every=100000"]);
    let child = Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until it is training, then interrupt it as a terminal's Ctrl-C would.
    let metrics = run_dir.join("metrics.jsonl");
    let deadline = Instant::now() + Duration::from_secs(240);
    while !std::fs::read_to_string(&metrics).is_ok_and(|m| m.contains("\"train\"")) {
        assert!(Instant::now() < deadline, "training never started");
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
    assert!(stdout.contains("interrupted after"), "{stdout}");
    let latest = std::fs::read_to_string(run_dir.join("checkpoints/latest")).unwrap();
    assert!(
        run_dir
            .join("checkpoints")
            .join(latest.trim())
            .join("meta.json")
            .is_file()
    );
}

/// The paper's extractor in the loop: a 60-step run whose object features come from the Cutie
/// fixture graphs (catch frames resized to the fixture's 120x160) writes a checkpoint that
/// `eval` reads back with the same extractor.
#[test]
fn train_and_eval_with_the_cutie_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let rd = run_dir.to_str().unwrap();
    let mut args = train_args(rd, "train.total_steps=60");
    args.extend_from_slice(&[
        "--set",
        "train.warmup_steps=30",
        "--set",
        "objects.extractor=cutie",
        "--set",
        "objects.model_dir=tests/fixtures/onnx/cutie",
        "--set",
        "objects.onnx.threads=1",
    ]);
    let run = octorm(&args);
    ok(&run);
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(log.contains("objects: cutie ("), "{log}");
    let latest = std::fs::read_to_string(run_dir.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step-000000060");
    let m = metrics(&run_dir);
    assert!(m.iter().any(|v| v["kind"] == "train"), "no train lines");
    ok(&eval_one(&run_dir));
}

/// Multi-binary actions end to end: the toy game with two held keys trains (the world model
/// reads key bitmasks as multi-hot vectors, the actor has a Bernoulli head per key) and eval
/// plays key states.
#[test]
fn train_and_eval_with_multi_binary_keys() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let rd = run_dir.to_str().unwrap();
    let mut args = train_args(rd, "train.total_steps=150");
    args.extend_from_slice(&["--set", "env.catch.keys=true", "--verbose"]);
    let run = octorm(&args);
    ok(&run);
    // The run's log lines go through tracing: into train.log, and on stderr with --verbose.
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(log.contains("INFO") && log.contains("start "), "{log}");
    assert!(run.stderr.contains("start "), "{}", run.stderr);
    let m = metrics(&run_dir);
    let train = m
        .iter()
        .find(|v| v["kind"] == "train")
        .expect("a train line");
    // Two Bernoulli keys: entropy is at most 2 ln 2, above one key's ln 2 while both are open.
    let entropy = train["actor/entropy"].as_f64().unwrap();
    assert!(
        entropy > 0.7 && entropy <= 2.0 * 2f64.ln() + 1e-6,
        "{entropy}"
    );
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(config.contains("keys = true"), "{config}");
    ok(&eval_one(&run_dir));
}

/// Every file of a checkpoint is checked: a flipped byte anywhere (weights, optimiser state,
/// the replay's index and tail, meta.json itself) is an error naming the file, and the replay
/// costs what was pushed, not the buffer's capacity.
#[test]
fn a_flipped_byte_anywhere_in_a_checkpoint_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let rd = run_dir.to_str().unwrap();
    ok(&octorm(&train_args(rd, "train.total_steps=150")));
    let ckpt = run_dir.join("checkpoints/step-000000150");
    let tail = std::fs::metadata(ckpt.join("replay-tail.bin"))
        .unwrap()
        .len();
    // 150 steps of 64x64 frames and two 72-d f32 features, plus a small header.
    let per_step = 3 * 64 * 64 + 2 * 72 * 4 + 2 + 18;
    assert!(
        tail >= 150 * per_step && tail < 150 * per_step + 4096,
        "{tail}"
    );
    let mut names: Vec<String> = std::fs::read_dir(&ckpt)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    for f in [
        "meta.json",
        "world_model.safetensors",
        "agent.safetensors",
        "world_model_optim.bpk",
        "agent_optim.bpk",
        "replay.json",
        "replay-tail.bin",
    ] {
        assert!(names.iter().any(|n| n == f), "{f} missing from {names:?}");
    }
    for name in &names {
        let p = ckpt.join(name);
        let good = std::fs::read(&p).unwrap();
        let mut bad = good.clone();
        // A digit in meta.json (still valid JSON), a byte in the middle elsewhere.
        let at = if name == "meta.json" {
            let text = String::from_utf8(good.clone()).unwrap();
            text.find("\"env_steps\": ").unwrap() + "\"env_steps\": ".len()
        } else {
            good.len() / 2
        };
        bad[at] = if name == "meta.json" {
            b'7'
        } else {
            bad[at] ^ 0x10
        };
        std::fs::write(&p, &bad).unwrap();
        let run = resume(rd, "train.total_steps=200");
        assert_eq!(run.code, 1, "{name}: {}", run.stderr);
        assert!(
            run.stderr.contains(name.as_str()) && run.stderr.contains("damaged"),
            "{name}: {}",
            run.stderr
        );
        assert!(!run.stderr.contains("panicked"), "{}", run.stderr);
        std::fs::write(&p, &good).unwrap();
    }
    // Restored, it resumes.
    ok(&resume(rd, "train.total_steps=200"));
}

/// Killed with SIGKILL at 10 random moments and resumed each time, a tiny run finishes; after
/// every kill each checkpoint on disk loads (files verified) and its replay holds every step up
/// to it.
#[test]
fn sigkill_at_random_moments_loses_nothing_checkpointed() {
    use octorm::replay::ReplayConfig;
    use octorm::replay::chunks;
    use octorm::train::checkpoint;
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let rd = run_dir.to_str().unwrap();
    let ckpts = run_dir.join("checkpoints");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let total = "train.total_steps=600";
    let check_all = || {
        let Ok(entries) = std::fs::read_dir(&ckpts) else {
            return 0;
        };
        let mut n = 0;
        for e in entries.flatten() {
            let p = e.path();
            if !p
                .file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("step-")
            {
                continue;
            }
            let meta = checkpoint::load_meta(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            let ix = chunks::read_index(&p).unwrap();
            let cfg = ReplayConfig {
                capacity: ix.capacity,
                image_size: ix.image_size,
                num_objects: ix.num_objects,
                obj_dim: ix.obj_dim,
                precision: ix.precision,
                recency_fraction: 0.5,
                recency_base: 1.25,
                recency_mixture: Default::default(),
            };
            let (buf, _) = chunks::load(&p, &checkpoint::chunks_dir(&p), cfg)
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(buf.total_pushed(), meta.env_steps, "{}", p.display());
            assert_eq!(buf.len() as u64, meta.env_steps.min(ix.capacity as u64));
            n += 1;
        }
        n
    };
    for kill in 0..10 {
        let resume = ckpts.join("latest").is_file();
        if !resume {
            // Killed before its first checkpoint: nothing to resume, start again.
            let _ = std::fs::remove_dir_all(&run_dir);
        }
        let args: Vec<&str> = if resume {
            vec!["train", "--resume", rd, "--device", "flex", "--set", total]
        } else {
            let mut a = train_args(rd, total);
            a.extend_from_slice(&["--set", "train.checkpoint_every=50"]);
            a
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_octorm"))
            .args(&args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(rng.random_range(300..2500)));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let n = check_all();
        eprintln!("kill {kill}: {n} checkpoints on disk, all load");
    }
    // The last resume runs to the end.
    let run = if ckpts.join("latest").is_file() {
        octorm(&["train", "--resume", rd, "--device", "flex", "--set", total])
    } else {
        let _ = std::fs::remove_dir_all(&run_dir);
        let mut a = train_args(rd, total);
        a.extend_from_slice(&["--set", "train.checkpoint_every=50"]);
        octorm(&a)
    };
    ok(&run);
    assert!(
        run.stdout.contains("finished after 600 env steps"),
        "{}",
        run.stdout
    );
    assert!(check_all() >= 1);
}

/// The actor-critic schedule's counts on a tiny run: 200 warm steps at a train ratio of 0.25
/// are 50 world-model updates; every 4th imagines once and updates the actor-critic 4 times
/// (the default), or every one does both once (`train.imagine_every=1`).
#[test]
fn the_schedule_counts_updates_and_imaginations() {
    use octorm::train::checkpoint;
    for (every, imaginations, ac_steps) in [("4", 12, 48), ("1", 50, 50)] {
        let dir = tempfile::tempdir().unwrap();
        let run_dir = dir.path().join("run");
        let rd = run_dir.to_str().unwrap();
        let set = format!("train.imagine_every={every}");
        let mut args = train_args(rd, "train.total_steps=300");
        args.extend_from_slice(&["--set", &set]);
        ok(&octorm(&args));
        let ckpt = checkpoint::resolve(&run_dir).unwrap();
        let meta = checkpoint::load_meta(&ckpt).unwrap();
        assert_eq!(meta.train_steps, 50, "imagine_every={every}");
        assert_eq!(meta.imaginations, imaginations, "imagine_every={every}");
        assert_eq!(meta.actor_critic_steps, ac_steps, "imagine_every={every}");
        let last = metrics(&run_dir)
            .into_iter()
            .rfind(|v| v["kind"] == "train")
            .unwrap();
        assert_eq!(last["step"], 300);
        assert_eq!(last["train/imaginations"], imaginations as f64);
    }
}

/// Two seeds started at once with the default run directory get a directory each.
#[test]
fn runs_started_together_never_share_a_run_directory() {
    let dir = tempfile::tempdir().unwrap();
    let root = format!("logging.run_root={}", dir.path().display());
    let children: Vec<_> = ["0", "0", "1"]
        .iter()
        .map(|seed| {
            let seed = format!("train.seed={seed}");
            let mut args = vec![
                "train",
                "--config",
                "toy/catch.toml",
                "--device",
                "flex",
                "--set",
                "train.total_steps=10",
                "--set",
                &root,
                "--set",
                &seed,
            ];
            args.extend_from_slice(common::TINY_TOY);
            Command::new(env!("CARGO_BIN_EXE_octorm"))
                .args(&args)
                .current_dir(env!("CARGO_MANIFEST_DIR"))
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for child in children {
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("config.toml").is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), 3, "{names:?}");
    assert_eq!(
        names.iter().filter(|n| n.starts_with("catch-s0-")).count(),
        2
    );
    assert_eq!(
        names.iter().filter(|n| n.starts_with("catch-s1-")).count(),
        1
    );
}

/// Starts `octorm train` on the tiny toy model with `extra` settings, stdout and stderr piped.
fn spawn_train(run_dir: &Path, extra: &[&str]) -> std::process::Child {
    let mut args = train_args(run_dir.to_str().unwrap(), "train.total_steps=100000");
    args.extend_from_slice(&["--set", "train.checkpoint_every=100000"]);
    args.extend_from_slice(extra);
    Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn send(signal: &str, child: &std::process::Child) {
    let status = Command::new("kill")
        .args([signal, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
}

/// The checkpoint `latest` names, which must be whole (its meta.json read back).
fn latest_meta(run_dir: &Path) -> serde_json::Value {
    let latest = std::fs::read_to_string(run_dir.join("checkpoints/latest")).unwrap();
    let meta = run_dir
        .join("checkpoints")
        .join(latest.trim())
        .join("meta.json");
    serde_json::from_str(&std::fs::read_to_string(meta).unwrap()).unwrap()
}

#[test]
fn sigterm_checkpoints_and_exits_143() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let child = spawn_train(&run_dir, &[]);
    let metrics = run_dir.join("metrics.jsonl");
    let deadline = Instant::now() + Duration::from_secs(240);
    while !std::fs::read_to_string(&metrics).is_ok_and(|m| m.contains("\"episode\"")) {
        assert!(Instant::now() < deadline, "no episode ended");
        std::thread::sleep(Duration::from_millis(50));
    }
    send("-TERM", &child);
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_eq!(out.status.code(), Some(143), "{stdout}\n{stderr}");
    assert!(stderr.contains("stopping after this step"), "{stderr}");
    assert!(stdout.contains("interrupted after"), "{stdout}");
    let stopped_at = latest_meta(&run_dir)["env_steps"].as_u64().unwrap();
    assert!(stopped_at > 0);
    // The checkpoint resumes: the run goes on past it (and is stopped again).
    let child = Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args([
            "train",
            "--resume",
            run_dir.to_str().unwrap(),
            "--device",
            "flex",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let past = |m: &str| {
        m.lines().any(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s > stopped_at)
        })
    };
    let deadline = Instant::now() + Duration::from_secs(240);
    while !std::fs::read_to_string(&metrics).is_ok_and(|m| past(&m)) {
        assert!(
            Instant::now() < deadline,
            "the resumed run never went past {stopped_at}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    send("-INT", &child);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130));
    assert!(latest_meta(&run_dir)["env_steps"].as_u64().unwrap() > stopped_at);
}

/// With a large train ratio one env step owes a long burst of train steps; a signal inside it
/// is seen at the next train step, and the steps not taken stay owed in the checkpoint.
#[test]
fn a_signal_inside_a_burst_of_train_steps_stops_at_the_next_one() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let child = spawn_train(&run_dir, &["--set", "train.train_ratio=500"]);
    let metrics = run_dir.join("metrics.jsonl");
    let deadline = Instant::now() + Duration::from_secs(240);
    while !std::fs::read_to_string(&metrics).is_ok_and(|m| m.contains("\"train\"")) {
        assert!(Instant::now() < deadline, "training never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    let sent = Instant::now();
    send("-INT", &child);
    let out = child.wait_with_output().unwrap();
    let took = sent.elapsed();
    assert_eq!(out.status.code(), Some(130));
    // The burst is 500 train steps; the stop came within a few.
    assert!(took < Duration::from_secs(60), "{took:?}");
    let meta = latest_meta(&run_dir);
    let (trained, debt) = (
        meta["train_steps"].as_u64().unwrap(),
        meta["train_debt"].as_f64().unwrap(),
    );
    assert!(
        trained < 500 && debt >= 1.0,
        "{trained} steps taken, {debt} owed"
    );
}

/// A signal while the models are still being built is seen as the loop starts: a checkpoint of
/// step 0 is written, which evaluates.
#[test]
fn a_signal_during_start_up_still_leaves_a_checkpoint() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut child = spawn_train(&run_dir, &[]);
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut first = String::new();
    stdout.read_line(&mut first).unwrap();
    assert!(first.starts_with("training on"), "{first}");
    send("-INT", &child);
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130));
    let steps = latest_meta(&run_dir)["env_steps"].as_u64().unwrap();
    assert!(steps <= 1, "{steps}");
    ok(&eval_one(&run_dir));
}
