//! `octorm annotate` and `octorm extract` end to end, on real ALE.

mod common;
use common::{line_value, octorm, octorm_in};
use octorm::objects::{AnnotationSet, Mask};

#[test]
fn annotate_writes_a_valid_set_and_keeps_hand_edited_masks() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pong");
    std::fs::create_dir_all(&out).unwrap();
    // The shipped Pong rules, without the frames.
    let shipped = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/annotations/atari/pong/objects.toml"
    );
    std::fs::copy(shipped, out.join("objects.toml")).unwrap();
    let out_s = out.to_str().unwrap();
    let args = [
        "annotate",
        "--config",
        "atari/pong.toml",
        "--out",
        out_s,
        "--frames",
        "4",
        "--stride",
        "20",
    ];
    let run = octorm(&args);
    assert_eq!(
        run.code, 0,
        "stdout: {}\nstderr: {}",
        run.stdout, run.stderr
    );
    assert!(run.stdout.contains("wrote 4 frames"), "{}", run.stdout);
    let set = AnnotationSet::load(&out).unwrap();
    assert_eq!(set.frames.len(), 4);
    assert_eq!(set.names(), ["player", "ball", "opponent"]);
    for i in 0..4 {
        assert!(out.join(format!("overlays/{i:05}.png")).is_file());
    }

    // A person paints a square of "ball" into mask 2; a re-run must keep it (and its frame).
    let mask_path = out.join("masks/00002.png");
    let mut edited = Mask::load_png(&mask_path).unwrap();
    for y in 100..104 {
        for x in 10..14 {
            edited.data[y * edited.width + x] = 2;
        }
    }
    edited.save_png(&mask_path).unwrap();
    let frame_before = std::fs::read(out.join("frames/00002.png")).unwrap();
    let untouched_before = std::fs::read(out.join("masks/00001.png")).unwrap();

    let run = octorm(&[&args[..], &["--recollect", "--seed", "5"]].concat());
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    assert!(
        run.stdout.contains("kept 1 hand-edited masks"),
        "{}",
        run.stdout
    );
    assert_eq!(Mask::load_png(&mask_path).unwrap(), edited);
    assert_eq!(
        std::fs::read(out.join("frames/00002.png")).unwrap(),
        frame_before
    );
    // The untouched ones were re-collected from another seed.
    assert_ne!(
        std::fs::read(out.join("masks/00001.png")).unwrap(),
        untouched_before
    );
    AnnotationSet::load(&out).unwrap();
}

#[test]
fn annotate_without_rules_proposes_colour_clusters() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("boxing");
    let run = octorm(&[
        "annotate",
        "--config",
        "atari/boxing.toml",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "2",
        "--colors",
    ]);
    assert!(
        run.stdout
            .contains("proposed one colour cluster per object"),
        "{}",
        run.stdout
    );
    assert!(run.stdout.contains("colours (pixels"), "{}", run.stdout);
    let text = std::fs::read_to_string(out.join("objects.toml")).unwrap();
    assert!(
        text.contains("[rules.white_boxer]") && text.contains("[rules.black_boxer]"),
        "{text}"
    );
}

#[test]
fn extract_reports_coverage_and_writes_a_gif() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ex");
    let run = octorm(&[
        "extract",
        "--config",
        "atari/pong.toml",
        "--steps",
        "120",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    let s = &run.stdout;
    assert!(s.contains("extractor: builtin: 3 objects"), "{s}");
    assert!(s.contains("feature dim 72"), "{s}");
    let player: f64 = line_value(s, "  player: ")
        .and_then(|v| v.split('%').next())
        .and_then(|v| v.parse().ok())
        .expect("player coverage");
    assert!(player > 90.0, "{s}");
    // 120 steps plus the first observation.
    assert!(s.contains("/121)"), "{s}");
    let gif = std::fs::read(out.join("extract.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
}

#[test]
fn shipped_configs_find_their_annotations_from_any_directory() {
    // The working directory has no annotations/: the set is found in the source tree.
    let dir = tempfile::tempdir().unwrap();
    let run = octorm_in(
        dir.path(),
        &[
            "extract",
            "--config",
            "atari/boxing.toml",
            "--steps",
            "5",
            "--out",
            "ex",
        ],
    );
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    assert!(
        run.stdout.contains("white_boxer: 100.0% (6/6)"),
        "{}",
        run.stdout
    );
    assert!(dir.path().join("ex/extract.gif").is_file());
}

/// Without the checkout (the source tree hidden), the shipped set inside the binary is used; a
/// config whose set exists nowhere says how to record one.
#[test]
fn shipped_configs_need_no_checkout_and_a_missing_set_says_how_to_record_one() {
    let dir = tempfile::tempdir().unwrap();
    let run = common::octorm_env(
        dir.path(),
        &[
            "extract",
            "--config",
            "atari/pong.toml",
            "--steps",
            "5",
            "--out",
            "ex",
        ],
        &[("OCTORM_IGNORE_SOURCE_TREE", "1")],
    );
    assert_eq!(run.code, 0, "stderr: {}", run.stderr);
    assert!(dir.path().join("ex/extract.gif").is_file());
    // A real frame folder: extract checks it before it builds the extractor.
    std::fs::create_dir_all(dir.path().join("frames")).unwrap();
    std::fs::copy(
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/onnx/sequence/00000.png"
        ),
        dir.path().join("frames/00000.png"),
    )
    .unwrap();
    let run = common::octorm_env(
        dir.path(),
        &[
            "extract",
            "--config",
            "hollow_knight/mawlek.toml",
            "--frames",
            "frames",
            "--out",
            "hk",
        ],
        &[("OCTORM_IGNORE_SOURCE_TREE", "1")],
    );
    assert_ne!(run.code, 0);
    assert!(
        run.stderr.contains("record one with `octorm annotate"),
        "{}",
        run.stderr
    );
}

#[test]
fn a_missing_annotation_set_is_an_error_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let run = octorm_in(
        dir.path(),
        &[
            "extract",
            "--config",
            "atari/pong.toml",
            "--out",
            "x",
            "--set",
            "objects.annotations=\"nowhere/pong\"",
        ],
    );
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr
            .contains("cannot load the annotation set nowhere/pong"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr.contains("nowhere/pong/objects.toml"),
        "{}",
        run.stderr
    );

    let run = octorm(&[
        "extract",
        "--config",
        "atari/pong.toml",
        "--out",
        "x",
        "--set",
        "objects.extractor=\"none\"",
        "--set",
        "world_model.modules=\"visual\"",
    ]);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(run.stderr.contains("nothing to extract"), "{}", run.stderr);
}

#[test]
fn every_shipped_game_config_has_a_valid_annotation_set() {
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/atari")).unwrap() {
        let path = entry.unwrap().path();
        let game = path.file_stem().unwrap().to_string_lossy().into_owned();
        let loaded = octorm::config::load(path.to_str().unwrap(), &[]).unwrap();
        let set = octorm::objects::load_for(&loaded.config.objects)
            .unwrap_or_else(|e| panic!("{game}: {e}"));
        assert_eq!(set.frames.len(), 6, "{game}");
        assert_eq!(
            set.names(),
            loaded.config.objects.names.as_slice(),
            "{game}"
        );
        octorm::objects::build(&loaded.config.objects)
            .unwrap_or_else(|e| panic!("{game}: {e}"))
            .expect("builtin by default");
    }
}
