//! `octorm bench world-model` on the small case.

mod common;
use common::octorm;

#[test]
fn world_model_bench_prints_the_runtime_table() {
    let run = octorm(&[
        "bench",
        "world-model",
        "small",
        "--reps",
        "1",
        "--warmup",
        "0",
        "--device",
        "flex",
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    for part in [
        "world_model_gradient_step,",
        "world_model_imagination,",
        "first_step_imagination,",
    ] {
        let line = run
            .stdout
            .lines()
            .find(|l| l.starts_with(part))
            .unwrap_or_else(|| panic!("{part} missing: {}", run.stdout));
        let ms: f64 = line[part.len()..].trim().parse().unwrap();
        assert!(ms > 0.0, "{line}");
    }
    let run = octorm(&["bench", "world-model", "nope", "--device", "flex"]);
    assert_eq!(run.code, 1);
    assert!(run.stderr.contains("unknown bench case"), "{}", run.stderr);
}

#[test]
fn train_step_bench_prints_every_part() {
    let run = octorm(&[
        "bench",
        "train-step",
        "small",
        "--reps",
        "1",
        "--warmup",
        "0",
        "--device",
        "flex",
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    for part in [
        "world_model_update,",
        "imagination,",
        "actor_critic_update,",
        "amortised_train_step,",
        "policy_sample_step,",
    ] {
        let line = run
            .stdout
            .lines()
            .find(|l| l.starts_with(part))
            .unwrap_or_else(|| panic!("{part} missing: {}", run.stdout));
        let ms: f64 = line[part.len()..].trim().parse().unwrap();
        assert!(ms > 0.0, "{line}");
    }
    let run = octorm(&["bench", "train-step", "nope", "--device", "flex"]);
    assert_eq!(run.code, 1);
    assert!(run.stderr.contains("unknown bench case"), "{}", run.stderr);
}
