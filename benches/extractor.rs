//! Throughput of the built-in extractor on real ALE frames (210x160), one core.
//!
//! `cargo bench --bench extractor [GAME ...]` (bench profile), or the dev profile's build of the
//! same binary (`cargo build --benches`, then run `target/debug/deps/extractor-*`). Frames are
//! collected first, so only `extract` is timed. Default games: pong, boxing (and any others
//! given on the command line whose annotation sets exist).

use octorm::config::EnvSection;
use octorm::env::{self, Action, ActionSpace};
use octorm::objects::{AnnotationSet, BuiltinConfig, BuiltinExtractor, ObjectExtractor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Instant;

fn main() {
    let games: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let games = if games.is_empty() {
        vec!["pong".to_string(), "boxing".into()]
    } else {
        games
    };
    for game in games {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("annotations/atari/{game}"));
        let set = AnnotationSet::load(&dir).expect("annotation set");
        let mut ex = BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap();
        let cfg = EnvSection {
            game: game.clone(),
            ..EnvSection::default()
        };
        let mut env = env::make(&cfg).unwrap();
        let ActionSpace::Discrete(na) = env.action_space() else {
            unreachable!()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut frames = vec![env.reset(Some(0)).unwrap().frame];
        while frames.len() < 1000 {
            let s = env
                .step(&Action::Discrete(rng.random_range(0..na)))
                .unwrap();
            frames.push(s.observation.frame);
            if s.terminated || s.truncated {
                frames.push(env.reset(None).unwrap().frame);
            }
        }
        // Warm-up pass, then the timed passes.
        for f in &frames {
            std::hint::black_box(ex.extract(f).unwrap());
        }
        let passes = 5;
        let t = Instant::now();
        for _ in 0..passes {
            ex.reset();
            for f in &frames {
                std::hint::black_box(ex.extract(f).unwrap());
            }
        }
        let secs = t.elapsed().as_secs_f64();
        let n = (passes * frames.len()) as f64;
        println!(
            "{game}: K={} {}x{} frames: {:.0} frames/s ({:.1} us/frame) over {} frames",
            set.num_objects(),
            set.resolution().0,
            set.resolution().1,
            n / secs,
            1e6 * secs / n,
            n
        );
    }
}
