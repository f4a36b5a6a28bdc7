//! The Cutie and SAM2 hosts on the fixture graphs (`tests/fixtures/onnx/`): features and
//! presence against goldens from the independent Python host (`reference_host.py`), and the
//! errors a user gets for a broken export, through the real binary.
//!
//! These need ONNX Runtime: `scripts/test.sh` installs it into `.venv` and sets
//! `ORT_DYLIB_PATH`.

mod common;

use octorm::config::OnnxSection;
use octorm::objects::annotation::load_frame;
use octorm::objects::cutie::CutieExtractor;
use octorm::objects::sam2::Sam2Extractor;
use octorm::objects::{AnnotationSet, ObjectExtractor};
use serde::Deserialize;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx")
}

#[derive(Deserialize)]
struct Golden {
    frames: Vec<GoldenFrame>,
}

#[derive(Deserialize)]
struct GoldenFrame {
    present: Vec<bool>,
    features: Vec<Vec<f32>>,
    #[serde(default)]
    debug: serde_json::Value,
}

#[derive(Deserialize)]
struct Episodes {
    reset_before: Vec<usize>,
}

/// Runs `extractor` over the fixture sequence and compares every frame with the golden.
fn check_against_golden(extractor: &mut dyn ObjectExtractor, model: &str) {
    let dir = fixture();
    let golden: Golden = serde_json::from_str(
        &std::fs::read_to_string(dir.join(model).join("golden.json")).unwrap(),
    )
    .unwrap();
    let episodes: Episodes =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sequence/episodes.json")).unwrap())
            .unwrap();
    assert!(golden.frames.len() >= 40);
    let mut worst = 0.0f32;
    let (mut seen_present, mut seen_absent) = (false, false);
    for (i, want) in golden.frames.iter().enumerate() {
        if episodes.reset_before.contains(&i) {
            extractor.reset();
        }
        let frame = load_frame(&dir.join(format!("sequence/{i:05}.png"))).unwrap();
        let got = extractor.extract(&frame).unwrap();
        assert_eq!(
            got.present, want.present,
            "{model} frame {i}: presence differs (golden debug: {})",
            want.debug
        );
        for (k, feature) in want.features.iter().enumerate() {
            let diff = got
                .feature(k)
                .iter()
                .zip(feature)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert_eq!(got.feature(k).len(), feature.len());
            assert!(
                diff < 1e-4,
                "{model} frame {i} object {k}: max abs diff {diff} (golden debug: {})",
                want.debug
            );
            worst = worst.max(diff);
        }
        seen_present |= want.present.iter().any(|&p| p);
        seen_absent |= want.present.iter().any(|&p| !p);
    }
    // The sequence must exercise both branches, or the comparison proves little.
    assert!(seen_present && seen_absent);
    eprintln!(
        "{model}: {} frames, max abs diff {worst:e}",
        golden.frames.len()
    );
}

fn annotations() -> AnnotationSet {
    AnnotationSet::load(&fixture().join("annotations")).unwrap()
}

#[test]
fn cutie_host_reproduces_the_python_reference() {
    let set = annotations();
    let mut e = CutieExtractor::new(&set, &fixture().join("cutie"), &OnnxSection::default())
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    assert_eq!(e.feature_dim(), 64);
    check_against_golden(&mut e, "cutie");
}

#[test]
fn sam2_host_reproduces_the_python_reference() {
    let set = annotations();
    let mut e = Sam2Extractor::new(&set, &fixture().join("sam2"), &OnnxSection::default())
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    assert_eq!(e.feature_dim(), 16);
    check_against_golden(&mut e, "sam2");
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// A copy of the fixture export (and nothing else) to break.
fn export_copy(model: &str) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(fixture().join(model)).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, tmp.path().join(p.file_name().unwrap())).unwrap();
    }
    tmp
}

/// `octorm extract` on catch with `extractor` from `model_dir`.
fn extract_with(extractor: &str, model_dir: &Path, extra: &[&str]) -> common::Run {
    let out = tempfile::tempdir().unwrap();
    let mut args = vec![
        "extract".to_string(),
        "--config".into(),
        "toy/catch.toml".into(),
        "--steps".into(),
        "3".into(),
        "--out".into(),
        out.path().to_str().unwrap().into(),
        "--set".into(),
        format!("objects.extractor={extractor}"),
        "--set".into(),
        format!("objects.model_dir={}", model_dir.display()),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    common::octorm(&refs)
}

#[test]
fn extract_runs_with_both_fixtures() {
    for model in ["cutie", "sam2"] {
        let run = extract_with(model, &fixture().join(model), &[]);
        assert_eq!(run.code, 0, "{model}: {}", run.stderr);
        assert!(run.stdout.contains("coverage"), "{}", run.stdout);
    }
}

#[test]
fn a_broken_export_is_an_error_naming_what_is_wrong() {
    // A graph missing from the folder: runtime error naming the file.
    let tmp = export_copy("cutie");
    std::fs::remove_file(tmp.path().join("decode.onnx")).unwrap();
    let run = extract_with("cutie", tmp.path(), &[]);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(run.stderr.contains("decode.onnx"), "{}", run.stderr);

    // A foreign graph under a contract name: the message names the tensor the contract wants.
    let tmp = export_copy("cutie");
    std::fs::copy(
        tmp.path().join("decode.onnx"),
        tmp.path().join("readout.onnx"),
    )
    .unwrap();
    let run = extract_with("cutie", tmp.path(), &[]);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("readout.onnx") && run.stderr.contains("`key`"),
        "{}",
        run.stderr
    );

    // A SAM2 export where Cutie is configured: config error (exit 2) naming the manifest.
    let run = extract_with("cutie", &fixture().join("sam2"), &[]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(
        run.stderr.contains("manifest.json") && run.stderr.contains("`sam2`"),
        "{}",
        run.stderr
    );

    // A feature size other than the config's.
    let run = extract_with(
        "cutie",
        &fixture().join("cutie"),
        &["--set", "objects.feature_dim=2048"],
    );
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("2048"), "{}", run.stderr);

    // No model_dir at all.
    let out = tempfile::tempdir().unwrap();
    let run = common::octorm(&[
        "extract",
        "--config",
        "toy/catch.toml",
        "--out",
        out.path().to_str().unwrap(),
        "--set",
        "objects.extractor=cutie",
    ]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("objects.model_dir"), "{}", run.stderr);

    // No runtime library: the message says how to get one.
    let run = extract_with(
        "sam2",
        &fixture().join("sam2"),
        &[
            "--set",
            "objects.onnx.library=/nonexistent/libonnxruntime.so",
        ],
    );
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("pip install onnxruntime"),
        "{}",
        run.stderr
    );

    // An annotation set whose objects differ from the config's.
    let run = extract_with(
        "cutie",
        &fixture().join("cutie"),
        &["--set", "objects.names=[\"ball\"]"],
    );
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("annotation set"), "{}", run.stderr);
}

/// `octorm extract --frames --features` (what `models/*/check.py` compares against upstream)
/// writes what the host computes: the golden features of the first episode.
#[test]
fn extract_writes_the_features_of_a_frame_folder() {
    let dir = fixture();
    let out = tempfile::tempdir().unwrap();
    let features = out.path().join("features.jsonl");
    let run = extract_with(
        "cutie",
        &dir.join("cutie"),
        &[
            "--frames",
            dir.join("sequence").to_str().unwrap(),
            "--features",
            features.to_str().unwrap(),
            "--set",
            "objects.names=[\"red_disc\", \"blue_square\", \"green_diamond\"]",
            "--set",
            &format!("objects.annotations={}", dir.join("annotations").display()),
        ],
    );
    assert_eq!(run.code, 0, "{}", run.stderr);
    let golden: Golden =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cutie/golden.json")).unwrap())
            .unwrap();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&features)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), golden.frames.len());
    // The folder is one episode; the golden resets before frame 30.
    for (i, (line, want)) in lines.iter().zip(&golden.frames).take(30).enumerate() {
        assert_eq!(line["frame"], i);
        let present: Vec<bool> = serde_json::from_value(line["present"].clone()).unwrap();
        assert_eq!(present, want.present, "frame {i}");
        let got: Vec<Vec<f32>> = serde_json::from_value(line["features"].clone()).unwrap();
        for (g, w) in got.iter().flatten().zip(want.features.iter().flatten()) {
            assert!((g - w).abs() < 1e-4, "frame {i}: {g} vs {w}");
        }
    }
}

#[test]
fn bench_extractor_reports_every_graph() {
    let run = common::octorm(&[
        "bench",
        "extractor",
        "--config",
        "toy/catch.toml",
        "--frames",
        "6",
        "--warmup",
        "6",
        "--set",
        "objects.extractor=sam2",
        "--set",
        &format!("objects.model_dir={}", fixture().join("sam2").display()),
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(run.stdout.contains("ms/frame mean"), "{}", run.stdout);
    for graph in [
        "encode_image",
        "memory_attention",
        "decode",
        "encode_memory",
    ] {
        let line = common::line_value(&run.stdout, graph)
            .unwrap_or_else(|| panic!("{graph}: {}", run.stdout));
        // Every graph but the prompt runs once per timed frame.
        assert!(line.contains("(6 calls"), "{graph}: {line}");
    }
}
