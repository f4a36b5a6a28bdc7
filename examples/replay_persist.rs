//! Checkpoint cost of the replay: the whole-buffer `replay.bin` (checkpoint format 1) against
//! the chunk store (format 2), for a Pong-sized buffer (capacity 100k, 64x64 frames, K = 3
//! Cutie-sized 2048-d features in f16, 24.6 kB a step), after 1k, 10k and 100k steps.
//!
//! `CARGO_TARGET_DIR=target-rel cargo run --release --example replay_persist [STEPS ...]`
//! (writes under a temporary directory on the working directory's disk; the 100k case needs
//! about 2.5 GB of memory and 7.5 GB of disk).

use octorm::replay::chunks::{self, ChunkStore};
use octorm::replay::{Precision, ReplayBuffer, ReplayConfig, Transition};
use std::path::Path;
use std::time::Instant;

fn cfg() -> ReplayConfig {
    ReplayConfig {
        capacity: 100_000,
        image_size: 64,
        num_objects: 3,
        obj_dim: 2048,
        precision: Precision::F16,
        recency_fraction: 0.5,
        recency_base: 1.25,
        recency_mixture: Default::default(),
    }
}

fn push(buf: &mut ReplayBuffer, n: u64) {
    let frame = vec![7u8; 3 * 64 * 64];
    let objects = vec![0.25f32; 3 * 2048];
    for _ in 0..n {
        let s = buf.total_pushed();
        buf.push(Transition {
            frame: &frame,
            objects: &objects,
            presence: &[true, s.is_multiple_of(3), true],
            action: (s % 6) as u32,
            reward: 0.0,
            terminated: false,
            life_lost: false,
            first: s.is_multiple_of(1000),
        })
        .unwrap();
    }
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|es| {
            es.flatten()
                .map(|e| e.metadata().map_or(0, |m| m.len()))
                .sum()
        })
        .unwrap_or(0)
}

fn main() {
    let steps: Vec<u64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let steps = if steps.is_empty() {
        vec![1_000, 10_000, 100_000]
    } else {
        steps
    };
    let root = tempfile::tempdir_in(".").expect("a temporary directory here");
    println!(
        "{:>8} | {:>22} | {:>22} | {:>26} | {:>18}",
        "steps",
        "format 1: write, size",
        "format 2: write, size",
        "format 2: next +1k steps",
        "load 1 / load 2"
    );
    for &n in &steps {
        let mut buf = ReplayBuffer::new(cfg());
        push(&mut buf, n);
        let old = root.path().join(format!("old-{n}.bin"));
        let t = Instant::now();
        buf.save(&old).unwrap();
        let old_write = t.elapsed().as_secs_f64();
        let old_size = std::fs::metadata(&old).unwrap().len();

        let run = root.path().join(format!("run-{n}"));
        let ck = run.join("checkpoints/a");
        std::fs::create_dir_all(&ck).unwrap();
        let mut store = ChunkStore::new(run.join("replay"), None);
        let t = Instant::now();
        store.save(&buf, &ck).unwrap();
        let new_write = t.elapsed().as_secs_f64();
        let new_size = dir_bytes(&ck) + dir_bytes(&run.join("replay"));

        // The next checkpoint, 1,000 steps later: only the new chunk(s) and the tail.
        push(&mut buf, 1000);
        let ck2 = run.join("checkpoints/b");
        std::fs::create_dir_all(&ck2).unwrap();
        let before = dir_bytes(&run.join("replay"));
        let t = Instant::now();
        store.save(&buf, &ck2).unwrap();
        let next_write = t.elapsed().as_secs_f64();
        let next_size = dir_bytes(&ck2) + dir_bytes(&run.join("replay")) - before;

        let t = Instant::now();
        drop(ReplayBuffer::load(&old, cfg()).unwrap());
        let old_load = t.elapsed().as_secs_f64();
        let t = Instant::now();
        drop(chunks::load(&ck2, &run.join("replay"), cfg()).unwrap());
        let new_load = t.elapsed().as_secs_f64();
        let mb = |b: u64| b as f64 / 1e6;
        println!(
            "{n:>8} | {old_write:>7.2} s {:>10.1} MB | {new_write:>7.2} s {:>10.1} MB | {next_write:>10.2} s {:>10.1} MB | {old_load:>6.2} s / {new_load:>5.2} s",
            mb(old_size),
            mb(new_size),
            mb(next_size)
        );
        std::fs::remove_dir_all(&run).unwrap();
        std::fs::remove_file(&old).unwrap();
    }
}
