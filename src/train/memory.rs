//! Memory a run will hold, checked against what the machine has before anything is allocated:
//! the replay buffer takes `train.replay_capacity` steps at once, and an allocation larger than
//! the machine aborts the process (after the warm-up had been spent, before this check).

use crate::replay::ReplayConfig;

/// A run that cannot fit in this machine's memory.
#[derive(Debug, thiserror::Error)]
#[error(
    "train.replay_capacity = {capacity} steps of {per_step} bytes each needs {} of memory, but this machine has {} available; lower train.replay_capacity (or store object features as train.replay_precision = \"f16\")",
    human_bytes(*need),
    human_bytes(*available)
)]
pub struct MemoryError {
    pub capacity: usize,
    pub per_step: usize,
    pub need: u64,
    pub available: u64,
}

/// The memory this machine can give a new process without swapping, where the system says
/// (`MemAvailable` in /proc/meminfo on Linux).
pub fn available_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Refuses a replay buffer larger than `available` bytes (nothing to check where the
/// machine's memory is unknown).
pub fn check_replay(cfg: &ReplayConfig, available: Option<u64>) -> Result<(), MemoryError> {
    let per_step = cfg.bytes_per_step();
    let need = (cfg.capacity as u64).saturating_mul(per_step as u64);
    match available {
        Some(available) if need > available => Err(MemoryError {
            capacity: cfg.capacity,
            per_step,
            need,
            available,
        }),
        _ => Ok(()),
    }
}

/// `12.3 GB`, `512.0 MB`.
fn human_bytes(n: u64) -> String {
    let n = n as f64;
    if n >= 1e9 {
        format!("{:.1} GB", n / 1e9)
    } else {
        format!("{:.1} MB", n / 1e6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::{Precision, RecencyMixture};

    #[test]
    fn a_replay_larger_than_the_memory_is_refused_with_both_figures() {
        let cfg = |capacity| ReplayConfig {
            capacity,
            image_size: 64,
            num_objects: 0,
            obj_dim: 0,
            precision: Precision::F32,
            recency_fraction: 0.0,
            recency_base: 1.0,
            recency_mixture: RecencyMixture::default(),
        };
        assert!(check_replay(&cfg(100_000), Some(8 << 30)).is_ok());
        assert!(check_replay(&cfg(100_000_000), None).is_ok());
        let err = check_replay(&cfg(100_000_000), Some(8 << 30)).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("1230.4 GB") && text.contains("8.6 GB available"),
            "{text}"
        );
        assert!(available_bytes().is_some_and(|b| b > 0));
    }
}
