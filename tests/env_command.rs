//! `octorm env` end to end, on real ALE.

mod common;
use common::{line_value, octorm};

fn digest(seed: u64, steps: u64) -> String {
    let run = octorm(&[
        "env",
        "--config",
        "atari/pong.toml",
        "--steps",
        &steps.to_string(),
        "--seed",
        &seed.to_string(),
    ]);
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    line_value(&run.stdout, "sha256 of 210x160 frames: ")
        .expect("digest line")
        .to_string()
}

#[test]
fn same_seed_same_digest_different_seed_different_digest() {
    let a = digest(7, 500);
    let b = digest(7, 500);
    let c = digest(8, 500);
    assert_eq!(a.len(), 64);
    assert_eq!(a, b, "same seed must replay the same observations");
    assert_ne!(a, c, "different seeds must differ");
}

#[test]
fn reports_actions_frame_and_speed() {
    let run = octorm(&["env", "--config", "atari/pong.toml", "--steps", "1000"]);
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    let out = &run.stdout;
    assert!(
        out.contains("actions: Discrete(6): NOOP FIRE RIGHT LEFT RIGHTFIRE LEFTFIRE"),
        "{out}"
    );
    assert!(
        out.contains("frame: 210x160 (HxW) RGB; visual input 64x64"),
        "{out}"
    );
    let speed = line_value(out, "ran 1000 steps in ")
        .and_then(|v| v.split_whitespace().nth(2))
        .and_then(|v| v.parse::<f64>().ok())
        .expect("steps/s figure");
    assert!(speed > 0.0, "{out}");
    assert!(out.contains("steps/s"), "{out}");
    assert!(
        out.contains("observations: 100"),
        "1000 steps and resets: {out}"
    );
}

#[test]
fn writes_png_and_gif() {
    let dir = tempfile::tempdir().unwrap();
    let gif = dir.path().join("pong.gif");
    let png = dir.path().join("pong.png");
    let run = octorm(&[
        "env",
        "--config",
        "atari/pong.toml",
        "--steps",
        "20",
        "--gif",
        gif.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (160 + 4 + 64, 210));
    let bytes = std::fs::read(&gif).unwrap();
    assert!(bytes.starts_with(b"GIF89a"));
    let frames = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(bytes)).unwrap();
    use image::AnimationDecoder;
    assert_eq!(frames.into_frames().count(), 21);
}

#[test]
fn config_resolves_from_any_directory() {
    let dir = tempfile::tempdir().unwrap();
    let run = common::octorm_in(
        dir.path(),
        &["env", "--config", "atari/breakout.toml", "--steps", "5"],
    );
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    assert!(
        run.stdout.contains("<shipped>/atari/breakout.toml"),
        "{}",
        run.stdout
    );
    assert!(run.stdout.contains("env: atari breakout"), "{}", run.stdout);
}
