//! A run of an environment under random actions, as `octorm env` reports it: how fast it steps
//! and a digest of every observation, so two machines (or two builds) can be compared by one
//! line each.

use super::frame::Frame;
use super::interface::{Env, EnvError};
use super::resize::AreaResize;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::time::{Duration, Instant};

/// The random-action stream for environment seed `seed`: a stream of its own, so that changing
/// the policy never changes the environment's draws.
pub fn action_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15)
}

/// What a random run saw.
#[derive(Debug, Clone)]
pub struct RandomRun {
    /// Time in env steps, resets and resizes only: hashing and whatever the caller does with
    /// each frame are reporting overhead.
    pub busy: Duration,
    /// Episodes that ended, and their returns.
    pub returns: Vec<f64>,
    /// Return so far in the episode still open at the end.
    pub open_return: f64,
    pub lives_lost: u64,
    /// Observations, the reset ones included.
    pub observed: u64,
    /// SHA-256 (hex) of every full-size frame, in order.
    pub digest_full: String,
    /// SHA-256 (hex) of every frame resized to the visual input.
    pub digest_small: String,
    /// The last observation, full size and resized.
    pub last: Frame,
    pub last_small: Frame,
}

/// Resets `env` with `seed` and takes `steps` random actions, resetting at every episode end;
/// every observation (full size) goes to `on_frame` as well.
pub fn random_run<E: From<EnvError>>(
    env: &mut dyn Env,
    steps: u64,
    seed: u64,
    side: usize,
    mut on_frame: impl FnMut(&Frame) -> Result<(), E>,
) -> Result<RandomRun, E> {
    let mut resize = AreaResize::new(env.frame_size(), (side, side));
    let space = env.action_space();
    let mut rng = action_rng(seed);
    let mut digest_full = Sha256::new();
    let mut digest_small = Sha256::new();
    let mut small = Frame::new(side, side);
    let mut observed = 0u64;
    let mut record = |frame: &Frame, small: &Frame| -> Result<(), E> {
        digest_full.update(&frame.data);
        digest_small.update(&small.data);
        observed += 1;
        on_frame(frame)
    };

    let mut busy = Duration::ZERO;
    let t = Instant::now();
    let mut frame = env.reset(Some(seed))?.frame;
    resize.apply_into(&frame, &mut small);
    busy += t.elapsed();
    record(&frame, &small)?;

    let (mut ep_return, mut returns, mut lives_lost) = (0f64, Vec::new(), 0u64);
    for _ in 0..steps {
        let action = space.random(&mut rng);
        let t = Instant::now();
        let step = env.step(&action)?;
        frame = step.observation.frame;
        resize.apply_into(&frame, &mut small);
        busy += t.elapsed();
        record(&frame, &small)?;
        ep_return += f64::from(step.reward);
        lives_lost += u64::from(step.life_lost);
        if step.terminated || step.truncated {
            returns.push(ep_return);
            ep_return = 0.0;
            let t = Instant::now();
            frame = env.reset(None)?.frame;
            resize.apply_into(&frame, &mut small);
            busy += t.elapsed();
            record(&frame, &small)?;
        }
    }
    Ok(RandomRun {
        busy,
        returns,
        open_return: ep_return,
        lives_lost,
        observed,
        digest_full: format!("{:x}", digest_full.finalize()),
        digest_small: format!("{:x}", digest_small.finalize()),
        last: frame,
        last_small: small,
    })
}
