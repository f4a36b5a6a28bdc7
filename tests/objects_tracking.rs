//! The built-in extractor on real ALE frames (random policy) against each object's own colour
//! rule from its annotation set.
//!
//! Measures, per object, over 500 frames: coverage = frames where the extractor reports the
//! object present / frames where the rule finds it; position error = Euclidean distance in
//! pixels between the extractor's centroid and the rule mask's centroid, over the frames where
//! both find the object (mean and 95th percentile); and, the other way round, frames where the
//! extractor reports an object its rule does not find (at most 5% of those frames).

use octorm::config::EnvSection;
use octorm::env::{self, Action, ActionSpace, Frame};
use octorm::objects::{AnnotationSet, BuiltinConfig, BuiltinExtractor, ObjectExtractor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

fn annotations(game: &str) -> AnnotationSet {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("annotations/atari/{game}"));
    AnnotationSet::load(&dir).unwrap()
}

/// `n` consecutive observations of a random policy, with episode starts marked.
fn frames(game: &str, n: usize, seed: u64) -> Vec<(Frame, bool)> {
    let cfg = EnvSection {
        game: game.into(),
        ..EnvSection::default()
    };
    let mut env = env::make(&cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ActionSpace::Discrete(na) = env.action_space() else {
        unreachable!("Atari is discrete")
    };
    let mut out = vec![(env.reset(Some(seed)).unwrap().frame, true)];
    while out.len() < n {
        let step = env
            .step(&Action::Discrete(rng.random_range(0..na)))
            .unwrap();
        out.push((step.observation.frame, false));
        if step.terminated || step.truncated {
            out.push((env.reset(None).unwrap().frame, true));
        }
    }
    out.truncate(n);
    out
}

/// How one object's extractor output compares with its rule over a run.
struct Agreement {
    name: String,
    /// Frames in which the rule finds the object.
    found: usize,
    /// Of those, frames in which the extractor reports it present.
    hit: usize,
    /// Centroid distance over the `hit` frames, pixels.
    mean: f64,
    p95: f32,
    /// Frames in which the extractor reports it but the rule finds nothing.
    spurious: usize,
}

fn agreement(game: &str, n: usize) -> Vec<Agreement> {
    let set = annotations(game);
    let mut ex = BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap();
    let rules = set.meta.rules_in_order();
    let k = set.num_objects();
    let (mut found, mut hit, mut spurious) = (vec![0usize; k], vec![0usize; k], vec![0usize; k]);
    let mut errs: Vec<Vec<f32>> = vec![Vec::new(); k];
    for (frame, start) in frames(game, n, 11) {
        if start {
            ex.reset();
        }
        let out = ex.extract(&frame).unwrap();
        for i in 0..k {
            let Some(m) = rules[i].and_then(|r| r.find(&frame)) else {
                spurious[i] += usize::from(out.present[i]);
                continue;
            };
            found[i] += 1;
            if let Some((x, y)) = out.centroids[i] {
                hit[i] += 1;
                let (rx, ry) = m.centroid();
                errs[i].push(((x - rx).powi(2) + (y - ry).powi(2)).sqrt());
            }
        }
    }
    (0..k)
        .map(|i| {
            let e = &mut errs[i];
            e.sort_by(f32::total_cmp);
            let mean = e.iter().map(|&v| v as f64).sum::<f64>() / e.len().max(1) as f64;
            let p95 = e.get(e.len() * 95 / 100).copied().unwrap_or(0.0);
            Agreement {
                name: set.names()[i].clone(),
                found: found[i],
                hit: hit[i],
                mean,
                p95,
                spurious: spurious[i],
            }
        })
        .collect()
}

fn check_against_rules(game: &str, min_coverage: f64, max_mean_err: f64) {
    for a in agreement(game, 500) {
        let Agreement {
            name,
            found,
            hit,
            mean,
            p95,
            spurious,
        } = a;
        let coverage = hit as f64 / found.max(1) as f64;
        println!(
            "{game}/{name}: rule finds it in {}/500 frames, extractor present in {} of those ({:.1}%), centroid error mean {mean:.2} px, p95 {p95:.2} px; present without the rule in {} of {} frames",
            found,
            hit,
            100.0 * coverage,
            spurious,
            500 - found
        );
        assert!(
            spurious * 20 <= (500 - found).max(20),
            "{game}/{name}: reported present in {spurious} frames where its rule finds nothing"
        );
        assert!(found >= 100, "{game}/{name}: the rule should find it often");
        assert!(
            coverage >= min_coverage,
            "{game}/{name}: coverage {coverage:.3}"
        );
        assert!(
            mean <= max_mean_err,
            "{game}/{name}: mean error {mean:.2} px"
        );
    }
}

/// The same measure for every shipped game, as a table (`cargo test --test objects_tracking
/// -- --ignored --nocapture`); it asserts nothing, since several games' rules are weak.
#[test]
#[ignore]
fn survey_of_all_games() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("annotations/atari");
    let mut games: Vec<String> = std::fs::read_dir(root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    games.sort();
    println!("game/object: rule finds | extractor agrees | mean err px | p95 | extra");
    for game in games {
        for a in agreement(&game, 500) {
            let Agreement {
                name,
                found,
                hit,
                mean,
                p95,
                spurious,
            } = a;
            println!(
                "{game}/{name}: {found} | {hit} ({:.0}%) | {mean:.1} | {p95:.1} | {spurious}",
                100.0 * hit as f64 / found.max(1) as f64
            );
        }
    }
}

#[test]
fn pong_tracks_every_object_where_its_rule_finds_it() {
    check_against_rules("pong", 0.95, 3.0);
}

#[test]
fn boxing_tracks_every_object_where_its_rule_finds_it() {
    check_against_rules("boxing", 0.95, 3.0);
}

#[test]
fn a_lost_object_is_all_zeros() {
    let set = annotations("pong");
    let mut ex = BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap();
    let ball = set.names().iter().position(|n| n == "ball").unwrap();
    let rule = set.meta.rules_in_order()[ball].unwrap();
    // A real frame with the ball in it, then the same frame with the ball painted over.
    let (frame, _) = frames("pong", 200, 3)
        .into_iter()
        .find(|(f, _)| rule.find(f).is_some())
        .expect("the ball shows up");
    let out = ex.extract(&frame).unwrap();
    assert!(out.present[ball]);
    assert_eq!(out.feature(ball)[0], 1.0);
    assert!(out.feature(ball)[1..].iter().any(|&v| v != 0.0));

    let mut erased = frame.clone();
    let bg = frame.pixel(80, 100);
    for run in &rule.find(&frame).unwrap().runs {
        for x in run.x0..run.x1 {
            let i = (run.y * frame.width + x) * 3;
            erased.data[i..i + 3].copy_from_slice(&bg);
        }
    }
    let out = ex.extract(&erased).unwrap();
    assert!(!out.present[ball]);
    assert!(out.boxes[ball].is_none());
    assert!(out.feature(ball).iter().all(|&v| v == 0.0));
    // The others are still there.
    assert!(out.present.iter().enumerate().all(|(i, &p)| p || i == ball));
}

#[test]
fn reset_forgets_the_previous_episode_and_runs_are_deterministic() {
    let set = annotations("pong");
    let fs = frames("pong", 120, 5);
    let mut a = BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap();
    let mut b = BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap();
    let mut fresh = BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap();
    assert_eq!(a.feature_dim(), 8 + 3 * 4 * 4 + 2 * 8);

    // Same frames, same features, bit for bit.
    let run = |ex: &mut BuiltinExtractor, fs: &[(Frame, bool)]| -> Vec<Vec<f32>> {
        fs.iter()
            .map(|(f, _)| ex.extract(f).unwrap().features)
            .collect()
    };
    assert_eq!(run(&mut a, &fs[..60]), run(&mut b, &fs[..60]));

    // After a reset, the second half looks exactly as it does to an extractor that never saw
    // the first half (velocities start at zero, no remembered positions).
    a.reset();
    let after_reset = run(&mut a, &fs[60..]);
    assert_eq!(after_reset, run(&mut fresh, &fs[60..]));
    // Without the reset the first frame differs (a velocity is carried over), so the reset
    // is what made them equal.
    let carried = run(&mut b, &fs[60..61]);
    assert_ne!(carried[0], after_reset[0]);
}
