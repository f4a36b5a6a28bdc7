//! Randomised bad input, 10,000 cases each: every loader a user's files reach returns an
//! error value for damaged input and never panics (proptest; a failure prints the case).
//!
//! Each case mutates a valid input: flipped, inserted and deleted bytes, truncation, and
//! oversized numbers where the format has length or count fields.

use octorm::config;
use octorm::objects::AnnotationSet;
use octorm::replay::chunks::{self, ChunkStore, INDEX_FILE, TAIL_FILE, sha256_hex};
use octorm::replay::{Precision, ReplayBuffer, ReplayConfig, Transition};
use proptest::prelude::*;
use std::path::Path;

const CASES: u32 = 10_000;

/// An edit to a byte string.
#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    Truncate(usize),
    /// Overwrite with the decimal digits of a large number (length and count fields).
    Number(usize, u64),
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    let edit = prop_oneof![
        (any::<usize>(), 1..=255u8).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Insert(i, b)),
        any::<usize>().prop_map(Edit::Delete),
        any::<usize>().prop_map(Edit::Truncate),
        (any::<usize>(), any::<u64>()).prop_map(|(i, n)| Edit::Number(i, n)),
    ];
    prop::collection::vec(edit, 1..4)
}

fn apply(bytes: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for e in edits {
        if b.is_empty() {
            break;
        }
        match *e {
            Edit::Flip(i, x) => {
                let n = b.len();
                b[i % n] ^= x;
            }
            Edit::Insert(i, x) => {
                let n = b.len();
                b.insert(i % (n + 1), x);
            }
            Edit::Delete(i) => {
                let n = b.len();
                b.remove(i % n);
            }
            Edit::Truncate(i) => {
                let n = b.len();
                b.truncate(i % n);
            }
            Edit::Number(i, v) => {
                let n = b.len();
                let at = i % n;
                let digits = v.to_string().into_bytes();
                let end = (at + digits.len()).min(n);
                b[at..end].copy_from_slice(&digits[..end - at]);
            }
        }
    }
    b
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: CASES,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

const CONFIG: &str = include_str!("../configs/toy/catch-cpu.toml");

proptest! {
    #![proptest_config(config())]

    #[test]
    fn the_config_loader_never_panics(e in edits()) {
        let text = String::from_utf8_lossy(&apply(CONFIG.as_bytes(), &e)).into_owned();
        let _ = config::parse("fuzz.toml", &text, &[]);
    }

    #[test]
    fn the_set_parser_never_panics(
        key in "[a-z_.]{0,40}",
        value in "\\PC{0,40}",
        e in edits(),
    ) {
        let set = format!("{key}={value}");
        let mutated = String::from_utf8_lossy(&apply(b"train.total_steps=5000", &e)).into_owned();
        let _ = config::parse("catch-cpu.toml", CONFIG, &[set, mutated]);
    }
}

/// The shipped catch annotation set, copied to a temporary directory.
fn annotation_copy() -> tempfile::TempDir {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("annotations/toy/catch");
    let tmp = tempfile::tempdir().unwrap();
    for sub in ["frames", "masks"] {
        std::fs::create_dir_all(tmp.path().join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, tmp.path().join(sub).join(p.file_name().unwrap())).unwrap();
        }
    }
    std::fs::copy(src.join("objects.toml"), tmp.path().join("objects.toml")).unwrap();
    tmp
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn the_annotation_loader_never_panics(which in 0..3usize, e in edits()) {
        thread_local! {
            static DIR: tempfile::TempDir = annotation_copy();
        }
        DIR.with(|dir| {
            let file = match which {
                0 => dir.path().join("objects.toml"),
                1 => dir.path().join("masks/00002.png"),
                _ => dir.path().join("frames/00004.png"),
            };
            let good = std::fs::read(&file).unwrap();
            std::fs::write(&file, apply(&good, &e)).unwrap();
            let _ = AnnotationSet::load(dir.path());
            std::fs::write(&file, &good).unwrap();
        });
    }
}

fn replay_cfg() -> ReplayConfig {
    ReplayConfig {
        capacity: 3000,
        image_size: 2,
        num_objects: 2,
        obj_dim: 3,
        precision: Precision::F16,
        recency_fraction: 0.5,
        recency_base: 1.25,
        recency_mixture: Default::default(),
    }
}

/// A run directory with a checkpoint of a 1,300-step replay (one chunk and a tail).
fn replay_run() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let mut buf = ReplayBuffer::new(replay_cfg());
    for s in 0..1300u64 {
        buf.push(Transition {
            frame: &[(s % 256) as u8; 12],
            objects: &[s as f32; 6],
            presence: &[true, s % 2 == 1],
            action: (s % 5) as u32,
            reward: 1.0,
            terminated: s % 77 == 76,
            life_lost: false,
            first: s % 77 == 0,
        })
        .unwrap();
    }
    let ck = tmp.path().join("checkpoints/step-1");
    std::fs::create_dir_all(&ck).unwrap();
    ChunkStore::new(tmp.path().join("replay"), None)
        .save(&buf, &ck)
        .unwrap();
    tmp
}

proptest! {
    #![proptest_config(config())]

    /// The index and the tail mutated, with the index's checksum fixed up for the mutated tail
    /// (so the decoder itself sees the damage, not only the checksum).
    #[test]
    fn the_replay_loader_never_panics(which in 0..3usize, e in edits()) {
        thread_local! {
            static RUN: tempfile::TempDir = replay_run();
        }
        RUN.with(|run| {
            let ck = run.path().join("checkpoints/step-1");
            let chunks_dir = run.path().join("replay");
            let index = ck.join(INDEX_FILE);
            let tail = ck.join(TAIL_FILE);
            let (good_index, good_tail) = (std::fs::read(&index).unwrap(), std::fs::read(&tail).unwrap());
            match which {
                0 => std::fs::write(&index, apply(&good_index, &e)).unwrap(),
                _ => {
                    let bad = apply(&good_tail, &e);
                    std::fs::write(&tail, &bad).unwrap();
                    if which == 2 {
                        let mut ix: serde_json::Value = serde_json::from_slice(&good_index).unwrap();
                        ix["tail"]["bytes"] = serde_json::json!(bad.len());
                        ix["tail"]["sha256"] = serde_json::json!(sha256_hex(&bad));
                        std::fs::write(&index, serde_json::to_vec(&ix).unwrap()).unwrap();
                    }
                }
            }
            let _ = chunks::load(&ck, &chunks_dir, replay_cfg());
            std::fs::write(&index, &good_index).unwrap();
            std::fs::write(&tail, &good_tail).unwrap();
        });
    }

    /// The whole-buffer format of version-1 checkpoints.
    #[test]
    fn the_old_replay_format_never_panics(e in edits()) {
        thread_local! {
            static FILE: (tempfile::TempDir, Vec<u8>) = {
                let tmp = tempfile::tempdir().unwrap();
                let mut cfg = replay_cfg();
                cfg.capacity = 40;
                let mut buf = ReplayBuffer::new(cfg);
                for s in 0..50u64 {
                    buf.push(Transition {
                        frame: &[1; 12],
                        objects: &[0.5; 6],
                        presence: &[true, false],
                        action: s as u32,
                        reward: 0.0,
                        terminated: false,
                        life_lost: false,
                        first: false,
                    })
                    .unwrap();
                }
                let p = tmp.path().join("replay.bin");
                buf.save(&p).unwrap();
                let bytes = std::fs::read(&p).unwrap();
                (tmp, bytes)
            };
        }
        FILE.with(|(dir, good)| {
            let p = dir.path().join("replay.bin");
            std::fs::write(&p, apply(good, &e)).unwrap();
            let mut cfg = replay_cfg();
            cfg.capacity = 40;
            let _ = ReplayBuffer::load(&p, cfg);
        });
    }
}

/// A real checkpoint's meta.json, mutated: `load_meta` (which also verifies every file) never
/// panics.
#[test]
fn the_checkpoint_loader_never_panics() {
    use octorm::train::checkpoint;
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args([
            "train",
            "--config",
            "toy/catch.toml",
            "--device",
            "flex",
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--set",
            "train.total_steps=40",
            "--set",
            "train.warmup_steps=100",
            "--set",
            "world_model.d_model=32",
            "--set",
            "world_model.ffn_hidden=64",
            "--set",
            "world_model.num_heads=2",
            "--set",
            "world_model.object_hidden=32",
            "--set",
            "world_model.object_embed=16",
            "--set",
            "world_model.visual_channels=4",
            "--set",
            "agent.hidden=32",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ck = run_dir.join("checkpoints/step-000000040");
    let meta = ck.join("meta.json");
    let good = std::fs::read(&meta).unwrap();
    let mut runner = proptest::test_runner::TestRunner::new(config());
    runner
        .run(&edits(), |e| {
            std::fs::write(&meta, apply(&good, &e)).unwrap();
            let _ = checkpoint::load_meta(&ck);
            Ok(())
        })
        .unwrap();
    std::fs::write(&meta, &good).unwrap();
    assert!(checkpoint::load_meta(&ck).is_ok());
}

/// Every numeric key of every section, as `--set` takes them.
const NUMERIC_KEYS: &[&str] = &[
    "env.frame_skip",
    "env.noop_max",
    "env.max_episode_frames",
    "env.image_size",
    "env.repeat_action_probability",
    "world_model.object_categoricals",
    "world_model.object_classes",
    "world_model.object_hidden",
    "world_model.object_embed",
    "world_model.visual_categoricals",
    "world_model.visual_classes",
    "world_model.visual_channels",
    "world_model.visual_stages",
    "world_model.unimix",
    "world_model.d_model",
    "world_model.num_layers",
    "world_model.num_heads",
    "world_model.ffn_hidden",
    "world_model.dropout",
    "world_model.max_seq_len",
    "world_model.reward_bins",
    "world_model.free_bits",
    "world_model.learning_rate",
    "world_model.grad_clip",
    "agent.hidden",
    "agent.layers",
    "agent.critic_bins",
    "agent.gamma",
    "agent.lambda",
    "agent.entropy_coef",
    "agent.learning_rate",
    "train.total_steps",
    "train.train_ratio",
    "train.batch_size",
    "train.batch_length",
    "train.imagine_batch_size",
    "train.imagine_context",
    "train.imagine_horizon",
    "train.imagine_every",
    "train.env_context",
    "train.replay_capacity",
    "train.epsilon",
    "train.checkpoint_every",
    "eval.episodes",
    "logging.log_every",
];

/// The largest value each size may take (docs/configuration.md, "Upper bounds").
fn bound(key: &str) -> Option<f64> {
    Some(match key {
        "world_model.d_model" => 8192.0,
        "world_model.num_layers" | "agent.layers" => 64.0,
        "world_model.object_hidden" | "world_model.object_embed" | "world_model.ffn_hidden" => {
            65_536.0
        }
        "agent.hidden" | "train.imagine_batch_size" => 65_536.0,
        "train.batch_size" => 4096.0,
        "train.batch_length" | "train.imagine_context" | "train.imagine_horizon" => 1024.0,
        "train.replay_capacity" => 1e8,
        "env.image_size" => 512.0,
        _ => return None,
    })
}

fn numbers() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|n| n.to_string()),
        (0u64..5000).prop_map(|n| n.to_string()),
        any::<f64>().prop_map(|x| format!("{x:e}")),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("1e300".to_string()),
        Just("18446744073709551616".to_string()),
    ]
}

proptest! {
    #![proptest_config(config())]

    /// Any value for any numeric key: the validator returns (never panics), and a config it
    /// accepts keeps every size within its bound.
    #[test]
    fn the_validator_bounds_every_numeric_field(
        picks in prop::collection::vec((0..NUMERIC_KEYS.len(), numbers()), 1..4),
    ) {
        let sets: Vec<String> = picks
            .iter()
            .map(|(k, v)| format!("{}={v}", NUMERIC_KEYS[*k]))
            .collect();
        if let Ok(c) = config::parse("catch-cpu.toml", CONFIG, &sets) {
            let t = toml::Value::try_from(&c).unwrap();
            let value = |key: &str| -> f64 {
                let (section, name) = key.split_once('.').unwrap();
                let v = &t[section][name];
                v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).unwrap()
            };
            for key in NUMERIC_KEYS {
                if let Some(max) = bound(key) {
                    prop_assert!(value(key) <= max, "{key} = {} accepted", value(key));
                }
            }
        }
    }

    /// A frame from a peer, of any declared size and encoding and any bytes: decoding returns
    /// (never panics), and what it returns has the declared size.
    #[test]
    fn the_frame_decoder_never_panics(
        width in prop_oneof![1u32..64, any::<u32>()],
        height in prop_oneof![1u32..64, any::<u32>()],
        png in any::<bool>(),
        e in edits(),
    ) {
        use octorm::env::hollow_knight::protocol::{self, FrameEncoding, Observation};
        let source = octorm::env::Frame::new(8, 6);
        let bytes = if png {
            apply(&protocol::encode_png(&source).unwrap(), &e)
        } else {
            apply(&source.data, &e)
        };
        let obs = Observation {
            frame_index: 0,
            width,
            height,
            encoding: if png { FrameEncoding::Png } else { FrameEncoding::Rgb8 },
            events: Vec::new(),
            hp: 0,
            terminated: false,
            truncated: false,
            win: false,
            frame: bytes,
        };
        if let Ok(f) = protocol::decode_frame(&obs) {
            prop_assert_eq!((f.width, f.height), (width as usize, height as usize));
            prop_assert_eq!(f.data.len(), f.width * f.height * 3);
        }
    }
}
