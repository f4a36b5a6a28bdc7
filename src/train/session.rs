//! What a run holds between two env steps beyond its models, optimisers and replay: the
//! environment's and the extractor's state, the open episode, the actor's history and the
//! pooled reward probes. A checkpoint keeps it in `session.json`, so `--resume` continues the
//! episode that was being played, step for step, instead of starting a new one.
//!
//! The other half of an exact resume is the device's random stream (VAE samples, dropout),
//! which no backend lets a program read back: the loop reseeds the device at every env step
//! from `(train.seed, step)` ([`device_seed`]), so a run cut at any step and resumed draws
//! what the uncut run draws.
//!
//! An environment that cannot capture its state (a Hollow Knight game on another machine) or
//! an extractor that does not save its memory (Cutie's and SAM2's banks) makes the session
//! *unresumable*: the reason is recorded and a resumed run starts a new episode, as before.

use super::acting::{ActingHistory, Remembered};
use crate::env::Frame;
use crate::model::{Latents, Observation, RewardProbe};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// The checkpoint file holding a [`Session`].
pub const SESSION_FILE: &str = "session.json";
/// Layout version of [`Session`].
pub const SESSION_VERSION: u32 = 1;

/// Bytes stored as a lowercase hex string (JSON has no byte type; the checkpoint's checksums
/// cover it like every other file).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Hex(pub Vec<u8>);

impl Serialize for Hex {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&crate::replay::chunks::hex(&self.0))
    }
}

impl<'de> Deserialize<'de> for Hex {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        if s.len() % 2 != 0 {
            return Err(serde::de::Error::custom("odd number of hex digits"));
        }
        let digit = |c: u8| match c {
            b'0'..=b'9' => Some(c - b'0'),
            b'a'..=b'f' => Some(c - b'a' + 10),
            _ => None,
        };
        s.as_bytes()
            .chunks(2)
            .map(|p| Some(digit(p[0])? << 4 | digit(p[1])?))
            .collect::<Option<Vec<u8>>>()
            .map(Hex)
            .ok_or_else(|| serde::de::Error::custom("not a lowercase hex string"))
    }
}

/// A frame as saved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedFrame {
    pub width: usize,
    pub height: usize,
    pub rgb: Hex,
}

/// A host copy of a tensor: its dims and its f32 values (little-endian), bit for bit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedTensor {
    pub dims: Vec<usize>,
    pub f32_le: Hex,
}

impl SavedTensor {
    fn of<const D: usize>(t: &Tensor<D>) -> Self {
        let values = t
            .clone()
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 values");
        Self {
            dims: t.dims().to_vec(),
            f32_le: Hex(values.iter().flat_map(|v| v.to_le_bytes()).collect()),
        }
    }

    fn tensor<const D: usize>(&self, device: &Device) -> Result<Tensor<D>, String> {
        let dims: [usize; D] = self
            .dims
            .clone()
            .try_into()
            .map_err(|_| format!("{} dims where {D} are expected", self.dims.len()))?;
        let n: usize = dims.iter().product();
        if self.f32_le.0.len() != n * 4 {
            return Err(format!(
                "{} bytes for dims {:?} ({} expected)",
                self.f32_le.0.len(),
                dims,
                n * 4
            ));
        }
        let values: Vec<f32> = self
            .f32_le
            .0
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        Ok(Tensor::from_data(TensorData::new(values, dims), device))
    }
}

/// One step of the actor's history: its posterior sample (`objects`, `visual`, for a caching
/// actor) or its observation (`observed_objects`, `observed_frames`, for a re-encoding one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedStep {
    #[serde(default)]
    pub objects: Option<SavedTensor>,
    #[serde(default)]
    pub visual: Option<SavedTensor>,
    #[serde(default)]
    pub observed_objects: Option<SavedTensor>,
    #[serde(default)]
    pub observed_frames: Option<SavedTensor>,
    pub action: i64,
}

/// The run between two env steps; see the module doc.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Session {
    pub version: u32,
    /// Why the open episode cannot be continued; `None` when it can.
    pub unresumable: Option<String>,
    /// [`crate::env::Env::save_state`].
    pub env: Option<Hex>,
    /// [`crate::objects::ObjectExtractor::save_state`]; `None` also without an extractor.
    pub extractor: Option<Hex>,
    /// The observation the next step acts on.
    pub frame: SavedFrame,
    pub episode_return: f64,
    pub episode_length: u64,
    /// The next step is an episode's first (it takes NOOP).
    pub first: bool,
    /// The last episodes' returns, for the progress line.
    pub recent_returns: Vec<f64>,
    pub history: Vec<SavedStep>,
    /// Reward probes pooled since the last train log line.
    pub probes: Vec<RewardProbe>,
    /// Returns of the episodes that ended during the warm-up (random actions): the progress
    /// line's baseline. Sessions from before the baseline have none.
    #[serde(default)]
    pub random_returns: Vec<f64>,
}

/// The open episode as the training loop keeps it.
#[derive(Debug)]
pub struct Episode {
    pub frame: Frame,
    pub ret: f64,
    pub len: u64,
    pub first: bool,
    pub recent: VecDeque<f64>,
    pub probes: Vec<RewardProbe>,
    /// Returns of the episodes that ended during the warm-up.
    pub random_returns: Vec<f64>,
    /// The reward head's event error at the last train log line (not saved: the next line
    /// after a resume sets it again).
    pub event_error: Option<f32>,
}

impl Session {
    /// Captures the loop's state. `env` and `extractor` are what the environment and the
    /// extractor saved, or why they could not.
    pub fn capture(
        env: Result<Vec<u8>, String>,
        extractor: Result<Option<Vec<u8>>, String>,
        episode: &Episode,
        actor: &ActingHistory,
    ) -> Self {
        let mut why = Vec::new();
        let env = env.map_err(|e| why.push(e)).ok().map(Hex);
        let extractor = extractor.map_err(|e| why.push(e)).ok().flatten().map(Hex);
        Self {
            version: SESSION_VERSION,
            unresumable: (!why.is_empty()).then(|| why.join("; ")),
            env,
            extractor,
            frame: SavedFrame {
                width: episode.frame.width,
                height: episode.frame.height,
                rgb: Hex(episode.frame.data.clone()),
            },
            episode_return: episode.ret,
            episode_length: episode.len,
            first: episode.first,
            recent_returns: episode.recent.iter().copied().collect(),
            random_returns: episode.random_returns.clone(),
            history: actor
                .history
                .iter()
                .map(|(r, a)| match r {
                    Remembered::Latents(l) => SavedStep {
                        objects: l.objects.as_ref().map(SavedTensor::of),
                        visual: l.visual.as_ref().map(SavedTensor::of),
                        observed_objects: None,
                        observed_frames: None,
                        action: *a,
                    },
                    Remembered::Observation(o) => SavedStep {
                        objects: None,
                        visual: None,
                        observed_objects: o.objects.as_ref().map(SavedTensor::of),
                        observed_frames: o.frames.as_ref().map(SavedTensor::of),
                        action: *a,
                    },
                })
                .collect(),
            probes: episode.probes.clone(),
        }
    }

    /// The open episode and the actor's history on `device`, checked for consistency.
    pub fn episode(&self, device: &Device) -> Result<(Episode, Vec<(Remembered, i64)>), String> {
        if self.version != SESSION_VERSION {
            return Err(format!(
                "layout version {} (this octorm reads {SESSION_VERSION})",
                self.version
            ));
        }
        let f = &self.frame;
        if f.rgb.0.len() != f.width * f.height * 3 {
            return Err(format!(
                "the frame has {} bytes for {}x{} RGB",
                f.rgb.0.len(),
                f.width,
                f.height
            ));
        }
        let history = self
            .history
            .iter()
            .map(|s| {
                let observed = s.observed_objects.is_some() || s.observed_frames.is_some();
                let step = if observed {
                    Remembered::Observation(Observation {
                        objects: s
                            .observed_objects
                            .as_ref()
                            .map(|t| t.tensor(device))
                            .transpose()?,
                        frames: s
                            .observed_frames
                            .as_ref()
                            .map(|t| t.tensor(device))
                            .transpose()?,
                    })
                } else {
                    Remembered::Latents(Latents {
                        objects: s.objects.as_ref().map(|t| t.tensor(device)).transpose()?,
                        visual: s.visual.as_ref().map(|t| t.tensor(device)).transpose()?,
                    })
                };
                Ok((step, s.action))
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok((
            Episode {
                frame: Frame {
                    width: f.width,
                    height: f.height,
                    data: f.rgb.0.clone(),
                },
                ret: self.episode_return,
                len: self.episode_length,
                first: self.first,
                recent: self.recent_returns.iter().copied().collect(),
                probes: self.probes.clone(),
                random_returns: self.random_returns.clone(),
                event_error: None,
            },
            history,
        ))
    }
}

/// The device seed for env step `step` of a run seeded `seed` (SplitMix64 of the pair, so
/// neighbouring steps get unrelated streams).
pub fn device_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(step)
        .wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_round_trips_and_refuses_junk() {
        let h = Hex(vec![0, 1, 0xab, 0xff]);
        let json = serde_json::to_string(&h).unwrap();
        assert_eq!(json, "\"0001abff\"");
        assert_eq!(serde_json::from_str::<Hex>(&json).unwrap(), h);
        for bad in ["\"abc\"", "\"zz\"", "\"AB\"", "7"] {
            assert!(serde_json::from_str::<Hex>(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_session_round_trips_its_tensors_bit_for_bit() {
        let device = Device::flex();
        let values = vec![0.0f32, 1.0, -0.0, f32::MIN_POSITIVE, 0.1, 3.5];
        let t = Tensor::<3>::from_data(TensorData::new(values.clone(), [1, 1, 6]), &device);
        let mut actor = ActingHistory::new(4, crate::config::ActingContext::Cached);
        actor.history.push_back((
            Remembered::Latents(Latents {
                objects: None,
                visual: Some(t.clone()),
            }),
            3,
        ));
        actor.history.push_back((
            Remembered::Observation(Observation {
                objects: None,
                frames: Some(t.reshape([1, 1, 1, 2, 3])),
            }),
            1,
        ));
        let episode = Episode {
            frame: Frame::new(2, 1),
            ret: 1.5,
            len: 7,
            first: false,
            recent: [2.0, -1.0].into_iter().collect(),
            probes: Vec::new(),
            random_returns: vec![-3.0],
            event_error: Some(0.5),
        };
        let s = Session::capture(Ok(vec![9]), Ok(None), &episode, &actor);
        assert_eq!(s.unresumable, None);
        let back: Session = serde_json::from_slice(&serde_json::to_vec(&s).unwrap()).unwrap();
        assert_eq!(back, s);
        let (ep, hist) = back.episode(&device).unwrap();
        assert_eq!((ep.ret, ep.len, ep.first), (1.5, 7, false));
        assert_eq!(ep.random_returns, [-3.0]);
        assert_eq!(ep.recent, episode.recent);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let Remembered::Latents(l) = &hist[0].0 else {
            panic!("a sample was saved")
        };
        let got = l.visual.clone().unwrap().into_data().try_to_vec::<f32>();
        assert_eq!(bits(&got.unwrap()), bits(&values));
        assert_eq!(hist[0].1, 3);
        let Remembered::Observation(o) = &hist[1].0 else {
            panic!("an observation was saved")
        };
        let frames = o.frames.clone().unwrap();
        assert_eq!(frames.dims(), [1, 1, 1, 2, 3]);
        assert_eq!(
            bits(&frames.into_data().try_to_vec::<f32>().unwrap()),
            bits(&values)
        );

        // Damaged dims are refused, and a missing state makes the session unresumable.
        let mut bad = s.clone();
        bad.history[0].visual.as_mut().unwrap().dims = vec![1, 2, 6];
        let err = bad.episode(&device).err().unwrap();
        assert!(err.contains("bytes for dims"), "{err}");
        let s = Session::capture(
            Err("the game cannot be saved".into()),
            Ok(None),
            &episode,
            &actor,
        );
        assert_eq!(s.unresumable.as_deref(), Some("the game cannot be saved"));
    }

    #[test]
    fn device_seeds_differ_by_step_and_seed() {
        let a: std::collections::HashSet<u64> = (0..1000).map(|s| device_seed(1, s)).collect();
        assert_eq!(a.len(), 1000);
        assert_ne!(device_seed(1, 5), device_seed(2, 5));
    }
}
