//! `octorm plot` end to end: a tiny toy run's learning curves and eval histogram as PNG, and
//! the metrics files it refuses.

mod common;
use common::{Run, octorm};
use std::path::Path;

/// 300 steps of the tiny model, one checkpoint at the end, a train line every 5 train steps.
const TINY: &[&str] = &[
    "--set",
    "train.checkpoint_every=300",
    "--set",
    "logging.log_every=5",
    "--set",
    "train.total_steps=300",
];

fn ok(run: &Run) {
    assert_eq!(
        run.code, 0,
        "stdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
}

/// The PNG's size from its header, after checking the signature; and how many pixels are not
/// white (a sheet with only its background is a failure too).
fn png_size_and_ink(path: &Path) -> ((u32, u32), usize) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
        "{} is not a PNG",
        path.display()
    );
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .unwrap()
        .to_rgb8();
    let ink = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    (img.dimensions(), ink)
}

/// How many pixels of the PNG have exactly each of `colours`.
fn colour_pixels(path: &Path, colours: &[[u8; 3]]) -> Vec<usize> {
    let img = image::open(path).unwrap().to_rgb8();
    colours
        .iter()
        .map(|c| img.pixels().filter(|p| p.0 == *c).count())
        .collect()
}

/// Losses `octorm plot` draws a panel for: every `*_loss` and diagnostic with a value other
/// than 0.
fn loss_panels(metrics: &Path) -> usize {
    let mut names = std::collections::BTreeSet::new();
    for line in std::fs::read_to_string(metrics).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        for (k, x) in v.as_object().unwrap() {
            let drawn = k.ends_with("_loss") || octorm::plot::DIAGNOSTICS.contains(&k.as_str());
            if drawn && x.as_f64().is_some_and(|x| x != 0.0) {
                names.insert(k.clone());
            }
        }
    }
    names.len()
}

#[test]
fn train_then_plot_and_eval_histogram() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("seed0");
    let rd = run_dir.to_str().unwrap();
    let mut args = vec![
        "train",
        "--config",
        "toy/catch.toml",
        "--device",
        "flex",
        "--run-dir",
        rd,
    ];
    args.extend_from_slice(common::TINY_TOY);
    args.extend_from_slice(TINY);
    ok(&octorm(&args));

    // One run: both sheets go into its directory.
    let run = octorm(&["plot", rd]);
    ok(&run);
    let returns = run_dir.join("returns.png");
    let losses = run_dir.join("losses.png");
    assert!(
        run.stdout.contains(&format!("wrote {}", returns.display())),
        "{}",
        run.stdout
    );
    let (size, ink) = png_size_and_ink(&returns);
    assert_eq!(size, (1000, 600));
    assert!(ink > 10_000, "returns.png has {ink} non-white pixels");
    let panels = loss_panels(&run_dir.join("metrics.jsonl"));
    assert!(panels >= 8, "{panels} losses");
    let (size, ink) = png_size_and_ink(&losses);
    assert_eq!(size, (1200, 64 + 280 * panels.div_ceil(3) as u32));
    assert!(ink > 20_000, "losses.png has {ink} non-white pixels");
    assert!(
        run.stdout.contains(&format!("{panels} losses")),
        "{}",
        run.stdout
    );

    // A group (here the run and a copy of it, as two seeds) beside a single run, elsewhere.
    let copy = dir.path().join("seed1");
    std::fs::create_dir(&copy).unwrap();
    std::fs::copy(run_dir.join("metrics.jsonl"), copy.join("metrics.jsonl")).unwrap();
    let out = dir.path().join("sheets");
    let group = format!("both={rd},{}", copy.display());
    let run = octorm(&[
        "plot",
        "--group",
        &group,
        rd,
        "-o",
        out.to_str().unwrap(),
        "--window",
        "3",
    ]);
    ok(&run);
    assert_eq!(png_size_and_ink(&out.join("returns.png")).0, (1000, 600));
    assert_eq!(
        png_size_and_ink(&out.join("losses.png")).0,
        (1200, 64 + 280 * panels.div_ceil(3) as u32)
    );

    // Eval writes its return histogram beside eval.json.
    let run = octorm(&[
        "eval",
        "--checkpoint",
        rd,
        "--episodes",
        "2",
        "--device",
        "flex",
    ]);
    ok(&run);
    let ckpt = run_dir.join("checkpoints/step-000000300");
    assert!(ckpt.join("eval.json").is_file());
    let hist = ckpt.join("eval-returns.png");
    assert!(
        run.stdout.contains(&format!("wrote {}", hist.display())),
        "{}",
        run.stdout
    );
    let (size, ink) = png_size_and_ink(&hist);
    assert_eq!(size, (800, 500));
    assert!(ink > 5_000, "eval-returns.png has {ink} non-white pixels");

    // A copy of the checkpoint with only its meta.json and weights (no replay, optimisers or
    // session: what outlives pruning when a run's checkpoints are copied as they are written)
    // evaluates; one with damaged weights is refused.
    let copy_weights = |copy: &Path| {
        std::fs::create_dir_all(copy).unwrap();
        for f in ["meta.json", "world_model.safetensors", "agent.safetensors"] {
            std::fs::copy(ckpt.join(f), copy.join(f)).unwrap();
        }
    };
    let eval_copy = |copy: &Path| {
        octorm(&[
            "eval",
            "--checkpoint",
            copy.to_str().unwrap(),
            "--episodes",
            "1",
            "--device",
            "flex",
        ])
    };
    let copies = dir.path().join("copies");
    let copy = copies.join("step-000000300");
    copy_weights(&copy);
    ok(&eval_copy(&copy));
    assert!(copy.join("eval.json").is_file());
    let damaged = dir.path().join("damaged");
    copy_weights(&damaged);
    std::fs::write(damaged.join("agent.safetensors"), b"not the weights").unwrap();
    let run = eval_copy(&damaged);
    assert_ne!(run.code, 0, "{}", run.stdout);
    assert!(
        run.stderr.contains("agent.safetensors") && run.stderr.contains("damaged"),
        "{}",
        run.stderr
    );

    // The eval result and a baseline over the training returns.
    let out = dir.path().join("with-evals");
    let evals = format!("greedy={}", copies.display());
    let run = octorm(&[
        "plot",
        rd,
        "--evals",
        &evals,
        "--baseline",
        "random=-6.2",
        "-o",
        out.to_str().unwrap(),
    ]);
    ok(&run);
    assert_eq!(png_size_and_ink(&out.join("returns.png")).0, (1000, 600));
    // The run is drawn in the first colour, the evals in the second, the baseline in the third
    // (matplotlib's tab10): the second and third appear only once there is something to draw.
    let (orange, green) = ([255, 127, 14], [44, 160, 44]);
    let with = colour_pixels(&out.join("returns.png"), &[orange, green]);
    let without = colour_pixels(&returns, &[orange, green]);
    assert!(
        with[0] > 100 && with[1] > 100 && without == [0, 0],
        "eval and baseline pixels {with:?} with them, {without:?} without"
    );
    // Evals alone make a returns sheet and no loss sheet.
    let out = dir.path().join("evals-only");
    let run = octorm(&["plot", "--evals", &evals, "-o", out.to_str().unwrap()]);
    ok(&run);
    let (size, ink) = png_size_and_ink(&out.join("returns.png"));
    assert_eq!(size, (1000, 600));
    assert!(ink > 5_000, "{ink} non-white pixels");
    assert!(!out.join("losses.png").exists());
    assert!(
        run.stdout.contains("no train step is logged"),
        "{}",
        run.stdout
    );
}

#[test]
fn empty_missing_and_foreign_metrics_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let refused = |name: &str, contents: Option<&[u8]>, says: &str| {
        let run_dir = dir.path().join(name);
        let metrics = run_dir.join("metrics.jsonl");
        if let Some(c) = contents {
            std::fs::create_dir_all(&run_dir).unwrap();
            std::fs::write(&metrics, c).unwrap();
        }
        let run = octorm(&[
            "plot",
            run_dir.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        assert_eq!(run.code, 2, "{name}: {}{}", run.stdout, run.stderr);
        let first = run.stderr.lines().next().unwrap_or_default();
        assert!(
            first.starts_with("error: ") && first.contains(&metrics.display().to_string()),
            "{name}: the message names the file: {}",
            run.stderr
        );
        assert!(run.stderr.contains(says), "{name}: {}", run.stderr);
        assert!(!out.join("returns.png").exists() && !out.join("losses.png").exists());
    };
    refused("empty", Some(b""), "is empty");
    refused("blank", Some(b"\n\n"), "is empty");
    refused("missing", None, "cannot read");
    refused(
        "csv",
        Some(b"step,return\n1,2\n"),
        "1: not an octorm metrics file (not JSON",
    );
    refused(
        "other-tool",
        Some(b"{\"epoch\": 1, \"loss\": 0.5}\n"),
        "1: not an octorm metrics file (no \"step\"",
    );
    refused(
        "binary",
        Some(b"\x00\xff\xfe\x01"),
        "1: not an octorm metrics file (not UTF-8",
    );
    // Ours, but with nothing to draw yet.
    refused(
        "warming-up",
        Some(b"{\"step\": 3, \"kind\": \"later\"}\n"),
        "nothing to plot",
    );

    // --evals on a folder without eval results is refused, naming it.
    let bare = dir.path().join("csv");
    let evals = format!("greedy={}", bare.display());
    let run = octorm(&["plot", "--evals", &evals, "-o", out.to_str().unwrap()]);
    assert_eq!(run.code, 2, "{}{}", run.stdout, run.stderr);
    assert!(
        run.stderr
            .contains(&format!("no eval.json in {}", bare.display())),
        "{}",
        run.stderr
    );
    // A baseline that is not a number is a usage error.
    let run = octorm(&["plot", "--evals", &evals, "--baseline", "random=low"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("NAME=VALUE"), "{}", run.stderr);

    // A malformed --group is a usage error.
    let run = octorm(&["plot", "--group", "no-equals-sign"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("NAME=DIR"), "{}", run.stderr);
}
