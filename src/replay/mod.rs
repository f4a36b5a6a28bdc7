//! The replay buffer: every environment step the agent took, and batches of sequences for the
//! world model.
//!
//! Per step it stores the visual input (S x S RGB, u8), the K object features (f16 by default,
//! f32 optionally) with presence flags, the action taken, the reward received, whether the step
//! ended in a termination or a life loss (stored apart, combined on sampling), and the episode
//! the step belongs to.
//!
//! Memory per step: `3 S^2` bytes for the frame, `K D b` for the features (`b` = 2 for f16, 4 for
//! f32), `K` bytes of presence and 16 bytes of the rest. 100k steps at S = 64 with K = 3
//! Cutie-sized features (D = 2048) in f16: 100,000 x (12,288 + 12,288 + 19) bytes = 2.46 GB
//! (f32: 3.69 GB).
//!
//! Sampling follows the OC-STORM reference: a `recency_fraction` of each batch picks its
//! sequence's episode with weight `recency_base^(episode - latest)` (times the episode's number
//! of start positions), the rest starts uniformly anywhere. Like STORM's buffer, a sequence may
//! run across an episode boundary; the termination flag marks it.

pub mod chunks;

use half::f16;
use rand::Rng;

/// How object features are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// Half the memory; features lose precision past ~3 significant digits.
    #[default]
    F16,
    F32,
}

/// How a batch splits between recency-weighted and uniform samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecencyMixture {
    /// Each sample is recency-weighted with probability `recency_fraction`: one draw from the
    /// mixture distribution, as the reference samples.
    #[default]
    PerSample,
    /// Exactly `round(batch * recency_fraction)` recency-weighted samples a batch.
    FixedSplit,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReplayConfig {
    /// Steps kept; the oldest are dropped past it.
    pub capacity: usize,
    /// Side of the stored square frame.
    pub image_size: usize,
    pub num_objects: usize,
    pub obj_dim: usize,
    pub precision: Precision,
    pub recency_fraction: f64,
    pub recency_base: f64,
    pub recency_mixture: RecencyMixture,
}

impl ReplayConfig {
    /// Bytes one stored step takes.
    pub fn bytes_per_step(&self) -> usize {
        let feature = match self.precision {
            Precision::F16 => 2,
            Precision::F32 => 4,
        };
        3 * self.image_size * self.image_size
            + self.num_objects * self.obj_dim * feature
            + self.num_objects
            + 16
    }
}

/// One environment step, as the buffer takes it.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    /// The S x S RGB visual input the action was chosen from, HWC.
    pub frame: &'a [u8],
    /// `K * obj_dim` features (zeros for absent objects), object-major.
    pub objects: &'a [f32],
    /// `K` presence flags.
    pub presence: &'a [bool],
    pub action: u32,
    pub reward: f32,
    pub terminated: bool,
    pub life_lost: bool,
    /// First step of an episode (starts a new episode id).
    pub first: bool,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ReplayError {
    #[error("{what} has {got} values, expected {expected}")]
    Shape {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("cannot sample sequences of {len} steps from {have} stored steps")]
    TooShort { len: usize, have: usize },
}

enum Features {
    F16(Vec<f16>),
    F32(Vec<f32>),
}

/// A batch of `B` sequences of `T` steps, host-side, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub batch: usize,
    pub len: usize,
    /// `[B, T, 3, S, S]` in [0, 1] (CHW: what the visual encoder takes).
    pub frames: Vec<f32>,
    /// `[B, T, K, D]`.
    pub objects: Vec<f32>,
    /// `[B, T, K]`, 1 = present.
    pub presence: Vec<f32>,
    /// `[B, T]`.
    pub actions: Vec<i64>,
    /// `[B, T]`.
    pub rewards: Vec<f32>,
    /// `[B, T]`, 1 where the step terminated or lost a life (docs/method.md section 1).
    pub terminations: Vec<f32>,
}

/// The buffer itself: a ring over `capacity` steps.
pub struct ReplayBuffer {
    cfg: ReplayConfig,
    frames: Vec<u8>,
    features: Features,
    presence: Vec<bool>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    life_lost: Vec<bool>,
    episode: Vec<u64>,
    /// Physical index of the oldest step.
    oldest: usize,
    len: usize,
    /// Steps ever pushed, and episodes ever started.
    pushed: u64,
    episodes: u64,
}

impl ReplayBuffer {
    pub fn new(cfg: ReplayConfig) -> Self {
        let n = cfg.capacity;
        let feat = n * cfg.num_objects * cfg.obj_dim;
        let features = match cfg.precision {
            Precision::F16 => Features::F16(vec![f16::ZERO; feat]),
            Precision::F32 => Features::F32(vec![0.0; feat]),
        };
        Self {
            frames: vec![0; n * 3 * cfg.image_size * cfg.image_size],
            features,
            presence: vec![false; n * cfg.num_objects],
            actions: vec![0; n],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            life_lost: vec![false; n],
            episode: vec![0; n],
            oldest: 0,
            len: 0,
            pushed: 0,
            episodes: 0,
            cfg,
        }
    }

    pub fn config(&self) -> &ReplayConfig {
        &self.cfg
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Steps pushed over the buffer's life (including dropped ones).
    pub fn total_pushed(&self) -> u64 {
        self.pushed
    }

    fn phys(&self, logical: usize) -> usize {
        (self.oldest + logical) % self.cfg.capacity
    }

    pub fn push(&mut self, t: Transition<'_>) -> Result<(), ReplayError> {
        let c = &self.cfg;
        let check = |what, got, expected| {
            if got == expected {
                Ok(())
            } else {
                Err(ReplayError::Shape {
                    what,
                    got,
                    expected,
                })
            }
        };
        let frame_len = 3 * c.image_size * c.image_size;
        let (k, d) = (c.num_objects, c.obj_dim);
        check("frame", t.frame.len(), frame_len)?;
        check("object features", t.objects.len(), k * d)?;
        check("presence flags", t.presence.len(), k)?;
        if t.first || self.pushed == 0 {
            self.episodes += 1;
        }
        let i = if self.len < c.capacity {
            self.len += 1;
            self.phys(self.len - 1)
        } else {
            let i = self.oldest;
            self.oldest = (self.oldest + 1) % c.capacity;
            i
        };
        self.frames[i * frame_len..(i + 1) * frame_len].copy_from_slice(t.frame);
        match &mut self.features {
            Features::F16(v) => {
                for (o, x) in v[i * k * d..(i + 1) * k * d].iter_mut().zip(t.objects) {
                    *o = f16::from_f32(*x);
                }
            }
            Features::F32(v) => v[i * k * d..(i + 1) * k * d].copy_from_slice(t.objects),
        }
        self.presence[i * k..(i + 1) * k].copy_from_slice(t.presence);
        self.actions[i] = t.action;
        self.rewards[i] = t.reward;
        self.terminated[i] = t.terminated;
        self.life_lost[i] = t.life_lost;
        self.episode[i] = self.episodes;
        self.pushed += 1;
        Ok(())
    }

    /// Logical start indices of `batch` sequences of `len` steps: the recency-weighted share
    /// first, then the uniform share.
    pub fn sample_starts(
        &self,
        batch: usize,
        len: usize,
        rng: &mut impl Rng,
    ) -> Result<Vec<usize>, ReplayError> {
        if len == 0 || self.len < len {
            return Err(ReplayError::TooShort {
                len,
                have: self.len,
            });
        }
        let last_start = self.len - len;
        let recent = match self.cfg.recency_mixture {
            RecencyMixture::FixedSplit => {
                ((batch as f64) * self.cfg.recency_fraction).round() as usize
            }
            // The count of mixture draws that fall on the recency component: the draws are
            // independent, so drawing their number first and the samples after is the same
            // distribution.
            RecencyMixture::PerSample => (0..batch)
                .filter(|_| rng.random::<f64>() < self.cfg.recency_fraction)
                .count(),
        };
        let mut starts = Vec::with_capacity(batch);
        if recent > 0 {
            // Episodes as runs of logical indices, clipped to valid starts, with their weights.
            let latest = self.episode[self.phys(self.len - 1)];
            let mut runs: Vec<(usize, usize, f64)> = Vec::new();
            let mut s = 0;
            while s <= last_start {
                let ep = self.episode[self.phys(s)];
                let mut e = s;
                while e < last_start && self.episode[self.phys(e + 1)] == ep {
                    e += 1;
                }
                let w = self.cfg.recency_base.powf(-((latest - ep) as f64)) * (e - s + 1) as f64;
                runs.push((s, e, w));
                s = e + 1;
            }
            let total: f64 = runs.iter().map(|r| r.2).sum();
            for _ in 0..recent {
                let mut u = rng.random::<f64>() * total;
                let run = runs
                    .iter()
                    .find(|r| {
                        u -= r.2;
                        u < 0.0
                    })
                    .unwrap_or(runs.last().expect("at least one run"));
                starts.push(rng.random_range(run.0..=run.1));
            }
        }
        while starts.len() < batch {
            starts.push(rng.random_range(0..=last_start));
        }
        Ok(starts)
    }

    /// A batch of `batch` sequences of `len` steps.
    pub fn sample(
        &self,
        batch: usize,
        len: usize,
        rng: &mut impl Rng,
    ) -> Result<Batch, ReplayError> {
        let starts = self.sample_starts(batch, len, rng)?;
        Ok(self.gather(&starts, len))
    }

    /// The sequences starting at the given logical indices.
    pub fn gather(&self, starts: &[usize], len: usize) -> Batch {
        let c = &self.cfg;
        let (s, k, d) = (c.image_size, c.num_objects, c.obj_dim);
        let n = starts.len() * len;
        let mut b = Batch {
            batch: starts.len(),
            len,
            frames: Vec::with_capacity(n * 3 * s * s),
            objects: Vec::with_capacity(n * k * d),
            presence: Vec::with_capacity(n * k),
            actions: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            terminations: Vec::with_capacity(n),
        };
        for &start in starts {
            for t in 0..len {
                let i = self.phys(start + t);
                let frame = &self.frames[i * 3 * s * s..(i + 1) * 3 * s * s];
                push_chw(frame, &mut b.frames);
                match &self.features {
                    Features::F16(v) => b
                        .objects
                        .extend(v[i * k * d..(i + 1) * k * d].iter().map(|x| x.to_f32())),
                    Features::F32(v) => b.objects.extend_from_slice(&v[i * k * d..(i + 1) * k * d]),
                }
                b.presence.extend(
                    self.presence[i * k..(i + 1) * k]
                        .iter()
                        .map(|&p| f32::from(u8::from(p))),
                );
                b.actions.push(i64::from(self.actions[i]));
                b.rewards.push(self.rewards[i]);
                b.terminations
                    .push(f32::from(u8::from(self.terminated[i] || self.life_lost[i])));
            }
        }
        b
    }
}

/// Appends an RGB frame stored HWC as u8 to `out` as CHW floats in [0, 1], the layout the
/// visual encoder takes.
pub fn push_chw(hwc: &[u8], out: &mut Vec<f32>) {
    for ch in 0..3 {
        out.extend(hwc[ch..].iter().step_by(3).map(|&v| f32::from(v) / 255.0));
    }
}

const MAGIC: &[u8; 8] = b"OCTRPLY1";

#[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
struct Header {
    capacity: usize,
    image_size: usize,
    num_objects: usize,
    obj_dim: usize,
    precision: Precision,
    oldest: usize,
    len: usize,
    pushed: u64,
    episodes: u64,
}

impl ReplayBuffer {
    /// Writes the buffer to `path` (a header, then the raw arrays).
    pub fn save(&self, path: &std::path::Path) -> std::io::Result<()> {
        use std::io::Write;
        let c = &self.cfg;
        let header = Header {
            capacity: c.capacity,
            image_size: c.image_size,
            num_objects: c.num_objects,
            obj_dim: c.obj_dim,
            precision: c.precision,
            oldest: self.oldest,
            len: self.len,
            pushed: self.pushed,
            episodes: self.episodes,
        };
        let json = serde_json::to_vec(&header).expect("header serialises");
        let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
        w.write_all(MAGIC)?;
        w.write_all(&(json.len() as u64).to_le_bytes())?;
        w.write_all(&json)?;
        w.write_all(&self.frames)?;
        match &self.features {
            Features::F16(v) => v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes()))?,
            Features::F32(v) => v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes()))?,
        }
        let bools = |v: &[bool]| v.iter().map(|&b| u8::from(b)).collect::<Vec<u8>>();
        w.write_all(&bools(&self.presence))?;
        self.actions
            .iter()
            .try_for_each(|x| w.write_all(&x.to_le_bytes()))?;
        self.rewards
            .iter()
            .try_for_each(|x| w.write_all(&x.to_le_bytes()))?;
        w.write_all(&bools(&self.terminated))?;
        w.write_all(&bools(&self.life_lost))?;
        self.episode
            .iter()
            .try_for_each(|x| w.write_all(&x.to_le_bytes()))?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()
    }

    /// Reads a buffer written by [`save`](Self::save); its layout must match `cfg` (sampling
    /// settings may differ).
    pub fn load(path: &std::path::Path, cfg: ReplayConfig) -> std::io::Result<Self> {
        use std::io::{Error, ErrorKind, Read};
        let bad = |why: String| Error::new(ErrorKind::InvalidData, why);
        let mut r = std::io::BufReader::new(std::fs::File::open(path)?);
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)?;
        if &magic != MAGIC {
            return Err(bad("not an octorm replay buffer".into()));
        }
        let mut n = [0u8; 8];
        r.read_exact(&mut n)?;
        let mut json = vec![0u8; u64::from_le_bytes(n).min(1 << 20) as usize];
        r.read_exact(&mut json)?;
        let h: Header = serde_json::from_slice(&json).map_err(|e| bad(e.to_string()))?;
        let expect = (
            cfg.capacity,
            cfg.image_size,
            cfg.num_objects,
            cfg.obj_dim,
            cfg.precision,
        );
        let got = (
            h.capacity,
            h.image_size,
            h.num_objects,
            h.obj_dim,
            h.precision,
        );
        if expect != got {
            return Err(bad(format!(
                "stored layout (capacity, image size, objects, feature dim, precision) {got:?} differs from the config's {expect:?}"
            )));
        }
        let mut buf = Self::new(cfg);
        r.read_exact(&mut buf.frames)?;
        let mut read_vec = |bytes: usize| -> std::io::Result<Vec<u8>> {
            let mut v = vec![0u8; bytes];
            r.read_exact(&mut v)?;
            Ok(v)
        };
        match &mut buf.features {
            Features::F16(v) => {
                let raw = read_vec(v.len() * 2)?;
                for (o, c) in v.iter_mut().zip(raw.chunks_exact(2)) {
                    *o = f16::from_le_bytes([c[0], c[1]]);
                }
            }
            Features::F32(v) => {
                let raw = read_vec(v.len() * 4)?;
                for (o, c) in v.iter_mut().zip(raw.chunks_exact(4)) {
                    *o = f32::from_le_bytes(c.try_into().expect("4 bytes"));
                }
            }
        }
        let n = buf.cfg.capacity;
        let k = buf.cfg.num_objects;
        buf.presence = read_vec(n * k)?.into_iter().map(|b| b != 0).collect();
        buf.actions = read_vec(n * 4)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        buf.rewards = read_vec(n * 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        buf.terminated = read_vec(n)?.into_iter().map(|b| b != 0).collect();
        buf.life_lost = read_vec(n)?.into_iter().map(|b| b != 0).collect();
        buf.episode = read_vec(n * 8)?
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        buf.oldest = h.oldest;
        buf.len = h.len;
        buf.pushed = h.pushed;
        buf.episodes = h.episodes;
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn cfg(capacity: usize) -> ReplayConfig {
        ReplayConfig {
            capacity,
            image_size: 2,
            num_objects: 2,
            obj_dim: 3,
            precision: Precision::F32,
            recency_fraction: 0.5,
            recency_base: 1.25,
            recency_mixture: Default::default(),
        }
    }

    /// Pushes step `n` with every value derived from `n`.
    fn push(buf: &mut ReplayBuffer, n: u32, first: bool) {
        let frame = [n as u8; 12];
        let objects = [n as f32; 6];
        buf.push(Transition {
            frame: &frame,
            objects: &objects,
            presence: &[true, n.is_multiple_of(2)],
            action: n,
            reward: n as f32 * 0.5,
            terminated: false,
            life_lost: n % 5 == 4,
            first,
        })
        .unwrap();
    }

    #[test]
    fn per_sample_mixture_draws_the_recency_share_per_sample() {
        let mut cfg = ReplayConfig {
            capacity: 400,
            image_size: 2,
            num_objects: 0,
            obj_dim: 0,
            precision: Precision::F32,
            recency_fraction: 0.5,
            recency_base: 1.25,
            recency_mixture: RecencyMixture::PerSample,
        };
        // Ten episodes of 40 steps; the recency component puts most of its mass on the last.
        let fill = |cfg: &ReplayConfig| {
            let mut r = ReplayBuffer::new(cfg.clone());
            let frame = vec![0u8; 12];
            for i in 0..400 {
                r.push(Transition {
                    frame: &frame,
                    objects: &[],
                    presence: &[],
                    action: 0,
                    reward: 0.0,
                    terminated: i % 40 == 39,
                    life_lost: false,
                    first: i % 40 == 0,
                })
                .unwrap();
            }
            r
        };
        // Batches of one sample: a fixed split rounds its half up to the recency component
        // every time, a per-sample draw takes it half the time.
        let share_last = |r: &ReplayBuffer, rng: &mut ChaCha8Rng| {
            let n = 4000;
            let hits = (0..n)
                .filter(|_| r.sample_starts(1, 1, rng).unwrap()[0] >= 360)
                .count();
            hits as f64 / n as f64
        };
        // The last episode's share of the recency component, and of the uniform one.
        let recency = 1.0 / (0..10).map(|k| 1.25f64.powi(-k)).sum::<f64>();
        let uniform = 0.1;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mixed = share_last(&fill(&cfg), &mut rng);
        let want = 0.5 * recency + 0.5 * uniform;
        // Four standard errors of a 4000-draw share.
        let tol = 4.0 * (want * (1.0 - want) / 4000.0).sqrt();
        assert!(
            (mixed - want).abs() < tol,
            "per sample: {mixed}, mixture {want}"
        );
        cfg.recency_mixture = RecencyMixture::FixedSplit;
        let split = share_last(&fill(&cfg), &mut rng);
        assert!(
            (split - recency).abs() < tol,
            "fixed split: {split}, recency {recency}"
        );
    }

    #[test]
    fn gather_returns_what_was_pushed_in_order_and_layout() {
        let mut buf = ReplayBuffer::new(cfg(10));
        for n in 0..6 {
            push(&mut buf, n, n == 0);
        }
        let b = buf.gather(&[1, 3], 3);
        assert_eq!(b.actions, [1, 2, 3, 3, 4, 5]);
        assert_eq!(b.rewards, [0.5, 1.0, 1.5, 1.5, 2.0, 2.5]);
        assert_eq!(b.terminations, [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(b.presence[..6], [1.0, 0.0, 1.0, 1.0, 1.0, 0.0]);
        assert_eq!(b.frames.len(), 2 * 3 * 3 * 4);
        assert!((b.frames[0] - 1.0 / 255.0).abs() < 1e-7);
        assert_eq!(b.objects[..6], [1.0; 6]);
    }

    #[test]
    fn ring_drops_the_oldest() {
        let mut buf = ReplayBuffer::new(cfg(4));
        for n in 0..7 {
            push(&mut buf, n, n == 0);
        }
        assert_eq!(buf.len(), 4);
        assert_eq!(buf.gather(&[0], 4).actions, [3, 4, 5, 6]);
        assert_eq!(buf.total_pushed(), 7);
    }

    #[test]
    fn wrong_shapes_are_errors() {
        let mut buf = ReplayBuffer::new(cfg(4));
        let err = buf
            .push(Transition {
                frame: &[0; 11],
                objects: &[0.0; 6],
                presence: &[true, true],
                action: 0,
                reward: 0.0,
                terminated: false,
                life_lost: false,
                first: true,
            })
            .unwrap_err();
        assert_eq!(
            err,
            ReplayError::Shape {
                what: "frame",
                got: 11,
                expected: 12
            }
        );
        assert!(matches!(
            buf.sample(1, 2, &mut ChaCha8Rng::seed_from_u64(0)),
            Err(ReplayError::TooShort { .. })
        ));
    }

    #[test]
    fn f16_storage_rounds_but_keeps_values() {
        let mut c = cfg(4);
        c.precision = Precision::F16;
        let mut buf = ReplayBuffer::new(c);
        buf.push(Transition {
            frame: &[0; 12],
            objects: &[0.1, -2.5, 1000.0, 0.0, 3.0, 1e-3],
            presence: &[true, true],
            action: 0,
            reward: 0.0,
            terminated: false,
            life_lost: false,
            first: true,
        })
        .unwrap();
        let o = buf.gather(&[0], 1).objects;
        for (got, want) in o.iter().zip([0.1, -2.5, 1000.0, 0.0, 3.0, 1e-3]) {
            assert!((got - want).abs() <= want.abs() * 1e-3, "{got} vs {want}");
        }
    }

    #[test]
    fn recency_half_prefers_recent_episodes_uniform_half_does_not() {
        let mut c = cfg(1000);
        c.recency_fraction = 1.0;
        let mut buf = ReplayBuffer::new(c.clone());
        // 10 episodes of 100 steps.
        for n in 0..1000 {
            push(&mut buf, n, n % 100 == 0);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let starts = buf.sample_starts(20_000, 10, &mut rng).unwrap();
        let in_last = starts.iter().filter(|&&s| s >= 900).count() as f64 / 20_000.0;
        // The last episode has 91 valid starts (the sequence length cuts 9), the older ones
        // 100 each, weighted 1.25^-age.
        let older: f64 = (1..10).map(|j| 100.0 * 1.25f64.powi(-j)).sum();
        let expected = 91.0 / (91.0 + older);
        assert!((in_last - expected).abs() < 0.02, "{in_last} vs {expected}");

        c.recency_fraction = 0.0;
        let mut uniform = ReplayBuffer::new(c);
        for n in 0..1000 {
            push(&mut uniform, n, n % 100 == 0);
        }
        let starts = uniform.sample_starts(20_000, 10, &mut rng).unwrap();
        let in_last = starts.iter().filter(|&&s| s >= 900).count() as f64 / 20_000.0;
        assert!((in_last - 91.0 / 991.0).abs() < 0.02, "{in_last}");
        assert!(starts.iter().all(|&s| s <= 990));
    }

    #[test]
    fn save_load_round_trip_and_refuses_other_layouts() {
        let mut buf = ReplayBuffer::new(cfg(4));
        for n in 0..6 {
            push(&mut buf, n, n % 3 == 0);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.bin");
        buf.save(&path).unwrap();
        let back = ReplayBuffer::load(&path, cfg(4)).unwrap();
        assert_eq!(back.gather(&[0], 4), buf.gather(&[0], 4));
        assert_eq!((back.len(), back.total_pushed()), (4, 6));
        assert!(ReplayBuffer::load(&path, cfg(5)).is_err());
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(ReplayBuffer::load(&path, cfg(4)).is_err(), "truncated file");
    }

    #[test]
    fn paper_sized_buffer_fits_the_memory_budget() {
        let c = ReplayConfig {
            capacity: 100_000,
            image_size: 64,
            num_objects: 3,
            obj_dim: 2048,
            precision: Precision::F16,
            recency_fraction: 0.5,
            recency_base: 1.25,
            recency_mixture: Default::default(),
        };
        let bytes = c.bytes_per_step() * c.capacity;
        assert!(bytes < 6 << 30, "{bytes}");
        assert_eq!(c.bytes_per_step(), 12_288 + 12_288 + 3 + 16);
    }
}
