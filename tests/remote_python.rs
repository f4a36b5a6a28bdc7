//! The remote environment against real Gymnasium environments served by the repository's
//! Python package (`python/octorm_env`): MiniGrid, ale-py's Pong and the catch port, each run
//! by the real `octorm` binary (`env`, `train`, `eval` with a video, `annotate`), and ale-py's
//! Pong frame for frame against octorm's native ALE.
//!
//! The Python interpreter is `OCTORM_PYTHON`, else the project's `.venv` (which
//! `scripts/test.sh` makes, with gymnasium, minigrid and ale-py from PyPI); the package is
//! imported from `python/` through `PYTHONPATH`, so it need not be installed.

mod common;

use octorm::config::{EnvKind, EnvSection};
use octorm::env::remote::RemoteEnv;
use octorm::env::{Action, Env};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("OCTORM_PYTHON") {
        return p.into();
    }
    let venv = Path::new(ROOT).join(".venv/bin/python");
    assert!(
        venv.exists(),
        "no Python for the game-server tests: run scripts/test.sh (it makes .venv with gymnasium, minigrid and ale-py), or set OCTORM_PYTHON"
    );
    venv
}

/// A `python -m octorm_env serve` process, killed when dropped.
struct Server {
    child: Child,
    address: String,
}

impl Server {
    fn start(env_id: &str, extra: &[&str]) -> Server {
        let mut child = Command::new(python())
            .args([
                "-m",
                "octorm_env",
                "serve",
                env_id,
                "--address",
                "127.0.0.1:0",
            ])
            .args(extra)
            .env("PYTHONPATH", Path::new(ROOT).join("python"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the Python game server");
        let stdout = child.stdout.take().unwrap();
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line).unwrap();
        let address = line
            .trim()
            .strip_prefix("octorm_env: listening on ")
            .unwrap_or_else(|| panic!("the server said {line:?}"))
            .to_string();
        Server { child, address }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A config for `server`'s game with the Hollow Knight tests' tiny visual-only model (plus
/// `more`, TOML appended as is).
fn tiny_config(dir: &Path, server: &Server, total: u64, more: &str) -> PathBuf {
    let path = dir.join("remote.toml");
    std::fs::write(
        &path,
        format!(
            "[env]\nkind = \"remote\"\naddress = \"{}\"\nimage_size = 16\n\n\
             [world_model]\nmodules = \"visual\"\nvisual_stages = 2\nvisual_channels = 4\nd_model = 32\nffn_hidden = 64\nnum_heads = 2\nmax_seq_len = 16\n\n\
             [agent]\nhidden = 32\nlayers = 1\n\n\
             [train]\ntotal_steps = {total}\nwarmup_steps = 40\nbatch_size = 4\nbatch_length = 8\nimagine_batch_size = 8\nimagine_context = 2\nimagine_horizon = 4\nenv_context = 4\ntrain_ratio = 0.25\nreplay_capacity = 500\ncheckpoint_every = 1000\n\n\
             [logging]\nlog_every = 20\n{more}",
            server.address
        ),
    )
    .unwrap();
    path
}

fn octorm(dir: &Path, args: &[&str]) -> common::Run {
    let run = common::octorm_in(dir, args);
    assert_eq!(
        run.code, 0,
        "octorm {args:?}\nstdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
    run
}

/// Train a few steps, evaluate one episode with a video: the whole path through the protocol.
fn train_and_eval(env_id: &str, serve_args: &[&str], total: u64, more: &str) {
    let server = Server::start(env_id, serve_args);
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), &server, total, more);
    let cfg = cfg.to_str().unwrap();
    let run_dir = dir.path().join("run");
    let run_dir = run_dir.to_str().unwrap();
    let train = octorm(
        dir.path(),
        &[
            "train",
            "--config",
            cfg,
            "--device",
            "flex",
            "--run-dir",
            run_dir,
        ],
    );
    assert!(
        train
            .stdout
            .contains(&format!("finished after {total} env steps")),
        "{}",
        train.stdout
    );
    let log = std::fs::read_to_string(Path::new(run_dir).join("train.log")).unwrap();
    assert!(log.contains(&format!("remote game `{env_id}`")), "{log}");
    let video = dir.path().join("episode.gif");
    octorm(
        dir.path(),
        &[
            "eval",
            "--checkpoint",
            run_dir,
            "--episodes",
            "1",
            "--device",
            "flex",
            "--video",
            video.to_str().unwrap(),
        ],
    );
    let ckpt = Path::new(run_dir)
        .join("checkpoints")
        .join(format!("step-{total:09}"));
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("eval.json")).unwrap()).unwrap();
    assert!(eval["mean_return"].as_f64().unwrap().is_finite(), "{eval}");
    let gif = std::fs::read(&video).unwrap();
    assert!(
        gif.starts_with(b"GIF89a") && gif.len() > 1000,
        "{}",
        gif.len()
    );
}

#[test]
fn minigrid_trains_and_evaluates_through_the_protocol() {
    // MiniGrid's episodes end by reaching the goal (terminated) or at 100 steps (truncated).
    train_and_eval(
        "MiniGrid-Empty-5x5-v0",
        &[],
        120,
        "\n[env.remote]\nactions = 7\nwidth = 160\nheight = 160\n",
    );
}

#[test]
fn ale_pong_trains_and_evaluates_through_the_protocol() {
    // A Pong episode is over 800 agent steps at frame skip 4; the eval plays one whole.
    train_and_eval(
        "ALE/Pong-v5",
        &[
            "--kwargs",
            r#"{"frameskip": 4, "repeat_action_probability": 0.0}"#,
        ],
        60,
        "\n[env.remote]\nactions = 6\nwidth = 160\nheight = 210\n",
    );
}

#[test]
fn env_and_annotate_run_against_the_catch_port() {
    let server = Server::start("octorm_env/Catch-v0", &[]);
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("catch.toml");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nkind = \"remote\"\naddress = \"{}\"\n\n[env.remote]\nactions = 3\n\n\
             [objects]\nnames = [\"ball\", \"paddle\"]\nannotations = \"{ROOT}/annotations/toy/catch\"\n",
            server.address
        ),
    )
    .unwrap();
    let cfg = cfg.to_str().unwrap();
    let env = octorm(dir.path(), &["env", "--config", cfg, "--steps", "200"]);
    assert!(env.stdout.contains("NOOP"), "{}", env.stdout);
    assert!(env.stdout.contains("octorm_env/Catch-v0"), "{}", env.stdout);
    // The Rust game's colour rules, without its frames: annotate proposes masks from them.
    let out = dir.path().join("set");
    std::fs::create_dir(&out).unwrap();
    let rules =
        std::fs::read_to_string(format!("{ROOT}/annotations/toy/catch/objects.toml")).unwrap();
    let rules = &rules[..rules.find("[generated]").unwrap()];
    std::fs::write(out.join("objects.toml"), rules).unwrap();
    octorm(
        dir.path(),
        &[
            "annotate",
            "--config",
            cfg,
            "--out",
            out.to_str().unwrap(),
            "--frames",
            "3",
            "--episodes",
            "1",
            "--stride",
            "5",
        ],
    );
    let set = octorm::objects::annotation::AnnotationSet::load(&out).unwrap();
    assert_eq!(set.frames.len(), 3);
    // The colour rules of the Rust game's set find both objects in the port's frames.
    for f in &set.frames {
        let ids: std::collections::BTreeSet<u8> = f.mask.data.iter().copied().collect();
        assert!(ids.contains(&1) && ids.contains(&2), "{ids:?}");
    }
}

/// ale-py's Pong served over the protocol and octorm's native ALE Pong, both at frame skip 1,
/// no sticky actions, no no-op starts, driven by the same actions from the same seed.
#[test]
fn ale_py_pong_over_the_protocol_matches_native_ale_frame_for_frame() {
    let server = Server::start(
        "ALE/Pong-v5",
        &[
            "--kwargs",
            r#"{"frameskip": 1, "repeat_action_probability": 0.0}"#,
        ],
    );
    let mut remote = RemoteEnv::new(&EnvSection {
        kind: EnvKind::Remote,
        address: server.address.clone(),
        ..EnvSection::default()
    })
    .unwrap();
    let mut native = octorm::env::make(&EnvSection {
        kind: EnvKind::Atari,
        game: "pong".into(),
        frame_skip: 1,
        noop_max: 0,
        repeat_action_probability: 0.0,
        max_episode_frames: 1_000_000,
        ..EnvSection::default()
    })
    .unwrap();
    assert_eq!(remote.action_names(), native.action_names());
    assert_eq!(remote.frame_size(), native.frame_size());
    let (a, b) = (
        remote.reset(Some(0)).unwrap(),
        native.reset(Some(0)).unwrap(),
    );
    let mut report = vec![(0usize, diff(&a.frame.data, &b.frame.data))];
    let mut rng = 7u64;
    let (mut rewards_a, mut rewards_b) = (0.0, 0.0);
    for t in 1..=2000 {
        // Each action held for 8 frames, from a fixed generator.
        if t % 8 == 1 {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
        }
        let action = Action::Discrete((rng >> 33) as usize % 6);
        let (sa, sb) = (remote.step(&action).unwrap(), native.step(&action).unwrap());
        rewards_a += sa.reward;
        rewards_b += sb.reward;
        assert_eq!(
            (sa.terminated, sa.truncated),
            (sb.terminated, sb.truncated),
            "step {t}"
        );
        report.push((
            t,
            diff(&sa.observation.frame.data, &sb.observation.frame.data),
        ));
    }
    let differing: Vec<&(usize, usize)> = report.iter().filter(|(_, d)| *d > 0).collect();
    assert!(
        differing.is_empty(),
        "{} of {} frames differ; first: step {} ({} bytes); rewards {rewards_a} vs {rewards_b}",
        differing.len(),
        report.len(),
        differing[0].0,
        differing[0].1
    );
    assert_eq!(rewards_a, rewards_b);
    assert!(
        rewards_a != 0.0,
        "2,000 frames with no point scored test little"
    );
}

/// Bytes that differ.
fn diff(a: &[u8], b: &[u8]) -> usize {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| x != y).count()
}
