//! The Cutie and SAM2 hosts on the fixture graphs (`tests/fixtures/onnx/`): features and
//! presence against goldens from the independent Python host (`reference_host.py`), and the
//! errors a user gets for a broken export, through the real binary.
//!
//! These need ONNX Runtime: `scripts/test.sh` installs it into `.venv` and sets
//! `ORT_DYLIB_PATH`.

mod common;

use octorm::config::{OnnxProvider, OnnxSection};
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

/// Runs `extractor` over the fixture sequence and compares every frame with the golden
/// `model/golden_file`.
fn check_against_golden(extractor: &mut dyn ObjectExtractor, model: &str, golden_file: &str) {
    let dir = fixture();
    let golden: Golden =
        serde_json::from_str(&std::fs::read_to_string(dir.join(model).join(golden_file)).unwrap())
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
    check_against_golden(&mut e, "cutie", "golden.json");
}

/// The option restarts the counters before the first episode as before every other one.
#[test]
fn cutie_host_resets_after_the_prompt_when_asked() {
    let set = annotations();
    let section = OnnxSection {
        cutie_reset_after_prompt: true,
        ..OnnxSection::default()
    };
    let mut e = CutieExtractor::new(&set, &fixture().join("cutie"), &section)
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    check_against_golden(&mut e, "cutie", "golden-reset-after-prompt.json");
}

#[test]
fn sam2_host_reproduces_the_python_reference() {
    let set = annotations();
    let mut e = Sam2Extractor::new(&set, &fixture().join("sam2"), &OnnxSection::default())
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    assert_eq!(e.feature_dim(), 16);
    check_against_golden(&mut e, "sam2", "golden.json");
}

/// float32 memory and binary prompt masks, the options, against their own golden.
#[test]
fn sam2_host_keeps_fp32_memory_and_binary_prompt_masks_when_asked() {
    let set = annotations();
    let section = OnnxSection {
        sam2_fp32_memory: true,
        sam2_binary_prompt_mask: true,
        ..OnnxSection::default()
    };
    let mut e = Sam2Extractor::new(&set, &fixture().join("sam2"), &section)
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    check_against_golden(&mut e, "sam2", "golden-fp32-binary.json");
}

/// Runs the host over the fixture sequence and returns, after each frame, how often its memory
/// inputs had been rebuilt (`rebuilds`).
fn rebuilds_per_frame<E: ObjectExtractor>(e: &mut E, rebuilds: impl Fn(&E) -> usize) -> Vec<usize> {
    let dir = fixture();
    let episodes: Episodes =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sequence/episodes.json")).unwrap())
            .unwrap();
    (0..40)
        .map(|i| {
            if episodes.reset_before.contains(&i) {
                e.reset();
            }
            let frame = load_frame(&dir.join(format!("sequence/{i:05}.png"))).unwrap();
            e.extract(&frame).unwrap();
            rebuilds(e)
        })
        .collect()
}

/// The memory bank stays bound to `readout` between memory changes: a host that rebuilt it
/// every frame (40 rebuilds) fails here.
#[test]
fn cutie_rebuilds_its_memory_bank_only_when_the_memory_changes() {
    let set = annotations();
    let mut e = CutieExtractor::new(&set, &fixture().join("cutie"), &OnnxSection::default())
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    // The annotation frames are memorised when the extractor is built; the bank is built at
    // the first readout.
    assert_eq!(e.bank_rebuilds(), 0);
    let got = rebuilds_per_frame(&mut e, CutieExtractor::bank_rebuilds);

    // Expected from the schedule alone (mem_every 5 in the fixture's manifest): the first
    // frame reads the prompt's bank; a frame 5 steps after the last memory frame joins the
    // working memory, so the next frame rebuilds; so does the first frame after a reset that
    // empties a non-empty working memory.
    let episodes: Episodes = serde_json::from_str(
        &std::fs::read_to_string(fixture().join("sequence/episodes.json")).unwrap(),
    )
    .unwrap();
    let (mut expected, mut want) = (0, Vec::new());
    // The first episode continues from the prompt (OC-STORM's default): its counters stand at
    // the last annotation frame, a memory frame.
    let n = set.frames.len() as i64;
    let (mut changed, mut working, mut t, mut last_mem_t) = (true, 0, n - 1, n - 1);
    for i in 0..40 {
        if i > 0 && episodes.reset_before.contains(&i) {
            (t, last_mem_t) = (-1, 0);
            changed |= working > 0;
            working = 0;
        }
        t += 1;
        if changed {
            expected += 1;
            changed = false;
        }
        if t - last_mem_t >= 5 {
            working += 1;
            changed = true;
            last_mem_t = t;
        }
        want.push(expected);
    }
    assert_eq!(got, want);
    // The sequence memorises seven frames (4, 9, ..., 29, 35) and resets once with a
    // non-empty working memory (before frame 30, right after 29 joined it).
    assert_eq!(got.last(), Some(&8));
}

/// Every SAM2 frame adds a memory, so the memory inputs are rebuilt once a frame, and only once.
#[test]
fn sam2_rebuilds_its_memory_inputs_once_a_frame() {
    let set = annotations();
    let mut e = Sam2Extractor::new(&set, &fixture().join("sam2"), &OnnxSection::default())
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    let got = rebuilds_per_frame(&mut e, Sam2Extractor::memory_rebuilds);
    assert_eq!(got, (1..=40).collect::<Vec<_>>());
}

/// `provider = "auto"` (the default) takes the CPU when the library has no CUDA provider, as
/// the CPU-only wheel of `scripts/test.sh` has not, and says so; `"cuda"` is then an error
/// that says how to get the provider, not a silent CPU run.
#[test]
fn the_provider_follows_the_runtime_library() {
    let set = annotations();
    let e = CutieExtractor::new(&set, &fixture().join("cutie"), &OnnxSection::default())
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    let cpu = OnnxSection {
        provider: OnnxProvider::Cpu,
        ..OnnxSection::default()
    };
    let explicit = Sam2Extractor::new(&set, &fixture().join("sam2"), &cpu)
        .unwrap_or_else(|e| panic!("{}", error_chain(&e)));
    assert!(
        explicit.describe().ends_with(", provider cpu)"),
        "{}",
        explicit.describe()
    );
    // The extractor loaded the library, so its providers can be listed.
    if <ort::ep::CUDA as ort::ep::ExecutionProvider>::is_available().unwrap() {
        // A GPU build of ONNX Runtime: auto takes CUDA, or says why it fell back.
        assert!(e.describe().contains("(auto"), "{}", e.describe());
        eprintln!("the runtime library has a CUDA provider: {}", e.describe());
        return;
    }
    assert!(
        e.describe()
            .ends_with(", provider cpu (auto: the ONNX Runtime library has no CUDA provider))"),
        "{}",
        e.describe()
    );
    let run = extract_with(
        "cutie",
        &fixture().join("cutie"),
        &["--set", "objects.onnx.provider=cuda"],
    );
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("has no CUDA execution provider")
            && run.stderr.contains("pip install onnxruntime-gpu")
            && run.stderr.contains("libonnxruntime"),
        "{}",
        run.stderr
    );
}

/// A graph the manifest marks fp16 runs only on CUDA: on the CPU it is refused, naming the
/// graph and the manifest.
#[test]
fn an_fp16_graph_is_refused_on_the_cpu() {
    let tmp = export_copy("cutie");
    let path = tmp.path().join("manifest.json");
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    manifest["precision"] = serde_json::json!({ "readout": "fp16" });
    std::fs::write(&path, manifest.to_string()).unwrap();
    let run = extract_with("cutie", tmp.path(), &["--set", "objects.onnx.provider=cpu"]);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("manifest.json")
            && run.stderr.contains("`readout` is marked fp16")
            && run.stderr.contains("provider cpu"),
        "{}",
        run.stderr
    );

    // A precision for a graph the export does not have is a broken manifest (exit 2).
    manifest["precision"] = serde_json::json!({ "readout_fp16": "fp16" });
    std::fs::write(&path, manifest.to_string()).unwrap();
    let run = extract_with("cutie", tmp.path(), &[]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("readout_fp16"), "{}", run.stderr);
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

/// Runs `octorm extract` with the Cutie fixture on the frames `frames_args` name and checks
/// that it writes the golden features of both episodes.
fn extract_matches_the_golden(frames_args: &[&str]) -> common::Run {
    let dir = fixture();
    let out = tempfile::tempdir().unwrap();
    let features = out.path().join("features.jsonl");
    let annotations = format!("objects.annotations={}", dir.join("annotations").display());
    let mut args = frames_args.to_vec();
    args.extend([
        "--features",
        features.to_str().unwrap(),
        "--set",
        "objects.names=[\"red_disc\", \"blue_square\", \"green_diamond\"]",
        "--set",
        &annotations,
    ]);
    let run = extract_with("cutie", &dir.join("cutie"), &args);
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
    // The golden resets before frame 30.
    for (i, (line, want)) in lines.iter().zip(&golden.frames).enumerate() {
        assert_eq!(line["frame"], i);
        assert_eq!(line["episode"], u64::from(i >= 30), "frame {i}");
        let present: Vec<bool> = serde_json::from_value(line["present"].clone()).unwrap();
        assert_eq!(present, want.present, "frame {i}");
        let got: Vec<Vec<f32>> = serde_json::from_value(line["features"].clone()).unwrap();
        for (g, w) in got.iter().flatten().zip(want.features.iter().flatten()) {
            assert!((g - w).abs() < 1e-4, "frame {i}: {g} vs {w}");
        }
    }
    run
}

/// `octorm extract --frames --episode-starts --features` (what `models/*/check.py` compares
/// against upstream) writes what the host computes, the reset included.
#[test]
fn extract_writes_the_features_of_a_frame_folder() {
    let seq = fixture().join("sequence");
    let run = extract_matches_the_golden(&[
        "--frames",
        seq.to_str().unwrap(),
        "--episode-starts",
        "0,30",
    ]);
    assert!(
        run.stdout.contains("2 episode(s) starting at 0,30"),
        "{}",
        run.stdout
    );
    // Frames per second with a decimal, so a slow extractor does not print 0.
    let line = run
        .stdout
        .lines()
        .find(|l| l.starts_with("extracted"))
        .unwrap();
    let fps = line.rsplit(": ").next().unwrap().split(' ').next().unwrap();
    assert!(fps.contains('.'), "{line}");
}

/// A folder of subfolders is one episode per subfolder, in name order.
#[test]
fn extract_takes_one_episode_per_subfolder() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = fixture().join("sequence");
    for i in 0..40 {
        let (sub, j) = if i < 30 { ("a", i) } else { ("b", i - 30) };
        let d = tmp.path().join(sub);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::copy(
            seq.join(format!("{i:05}.png")),
            d.join(format!("{j:05}.png")),
        )
        .unwrap();
    }
    extract_matches_the_golden(&["--frames", tmp.path().to_str().unwrap()]);
}

/// The frame folder is checked before the model is built: a missing one is named at once, not
/// after the export's error (here the export does not exist either).
#[test]
fn extract_checks_its_frame_folder_first() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-such-frames");
    let run = extract_with(
        "cutie",
        &tmp.path().join("no-such-export"),
        &["--frames", missing.to_str().unwrap()],
    );
    assert_ne!(run.code, 0);
    assert!(
        run.stderr.contains("--frames folder") && run.stderr.contains("not a folder"),
        "{}",
        run.stderr
    );
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let run = extract_with(
        "cutie",
        &tmp.path().join("no-such-export"),
        &["--frames", empty.to_str().unwrap()],
    );
    assert!(run.stderr.contains("no frames"), "{}", run.stderr);
    let seq = fixture().join("sequence");
    let run = extract_with(
        "cutie",
        &tmp.path().join("no-such-export"),
        &[
            "--frames",
            seq.to_str().unwrap(),
            "--episode-starts",
            "30,10",
        ],
    );
    assert!(run.stderr.contains("ascending"), "{}", run.stderr);
}

#[test]
fn bench_extractor_reports_every_graph() {
    let run = common::octorm(&[
        "bench",
        "extractor",
        "--config",
        "toy/catch.toml",
        "--timed",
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

/// `bench extractor --frames DIR` times the folder's frames (what is left after the warm-up).
#[test]
fn bench_extractor_reads_a_frame_folder() {
    let seq = fixture().join("sequence");
    let run = common::octorm(&[
        "bench",
        "extractor",
        "--config",
        "toy/catch.toml",
        "--frames",
        seq.to_str().unwrap(),
        "--episode-starts",
        "0,30",
        "--warmup",
        "35",
        "--set",
        "objects.extractor=cutie",
        "--set",
        &format!("objects.model_dir={}", fixture().join("cutie").display()),
        "--set",
        "objects.names=[\"red_disc\", \"blue_square\", \"green_diamond\"]",
        "--set",
        &format!(
            "objects.annotations={}",
            fixture().join("annotations").display()
        ),
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(
        run.stdout
            .contains("5 timed frames after 35 warm-up frames"),
        "{}",
        run.stdout
    );
}
