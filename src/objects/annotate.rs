//! Making an annotation set (`octorm annotate`): frames collected from an environment, a mask
//! proposed per frame from the task's colour rules (or from colour clusters while it has none),
//! and the masks a person edited since the last run kept, with their frames.
//!
//! A mask counts as hand-edited when its digest differs from the one `objects.toml` recorded
//! when the mask was proposed, so re-running after editing the rules never loses a person's
//! work, and re-running after editing a mask never overwrites it.

use super::annotation::{self, AnnotatedFrame, AnnotationError, AnnotationSet, Mask, ObjectsFile};
use super::draw;
use super::rules::{self, ColorRule};
use crate::env::{Action, ActionSpace, Env, EnvError, Frame};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// How actions are chosen while frames are collected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// Uniformly random actions.
    Random,
    /// Every action in turn, each held for 8 steps (reproducible sweeps of the action set).
    Cycle,
}

/// How frames are collected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Collect {
    /// Episodes to spread the frames over.
    pub episodes: usize,
    /// Agent steps between collected frames.
    pub stride: usize,
    /// Seed for the environment and the policy.
    pub seed: u64,
    pub policy: Policy,
}

#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    #[error(transparent)]
    Annotation(#[from] AnnotationError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(
        "{} names [{}] but the config names [{}]; fix one of them",
        path.display(), file.join(", "), config.join(", ")
    )]
    NamesDiffer {
        path: PathBuf,
        file: Vec<String>,
        config: Vec<String>,
    },
    #[error("cannot create {}", path.display())]
    CreateDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {}", path.display())]
    WriteOverlay {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
}

/// A frame of the set being made, with its mask where a person edited it.
type Slot = (Frame, Option<Mask>);

/// An annotation set being made: its `objects.toml` and its frames, kept or newly collected.
#[derive(Debug)]
pub struct Draft {
    pub meta: ObjectsFile,
    /// `None` until [`collect`](Self::collect) fills it.
    slots: Vec<Option<Slot>>,
    /// Frames kept because their masks were edited by hand.
    pub kept_edited: usize,
}

impl Draft {
    /// Opens the set in `dir` for `frames` frames of `frame_size` (`(width, height)`): its
    /// `objects.toml` (a new one where there is none) must name `names`; frames with
    /// hand-edited masks are kept, the others too unless `recollect`.
    pub fn open(
        dir: &Path,
        names: &[String],
        frame_size: (usize, usize),
        frames: usize,
        recollect: bool,
    ) -> Result<Self, AnnotateError> {
        let mut meta = open_meta(&dir.join("objects.toml"), names, frame_size)?;
        (meta.width, meta.height) = frame_size;
        let mut slots: Vec<Option<Slot>> = vec![None; frames];
        let mut kept_edited = 0;
        for (i, slot) in slots.iter_mut().enumerate() {
            let stem = annotation::stem(i);
            let fp = dir.join("frames").join(format!("{stem}.png"));
            let mp = dir.join("masks").join(format!("{stem}.png"));
            if !fp.is_file() {
                continue;
            }
            let edited = if mp.is_file() {
                let mask = Mask::load_png(&mp)?;
                (meta.generated.get(&stem) != Some(&mask_digest(&mask))).then_some(mask)
            } else {
                None
            };
            if let Some(mask) = edited {
                *slot = Some((annotation::load_frame(&fp)?, Some(mask)));
                kept_edited += 1;
            } else if !recollect {
                *slot = Some((annotation::load_frame(&fp)?, None));
            }
        }
        Ok(Self {
            meta,
            slots,
            kept_edited,
        })
    }

    /// Plays `env` for the frames not kept (it is not touched when every frame was).
    pub fn collect(&mut self, env: &mut dyn Env, how: &Collect) -> Result<(), AnnotateError> {
        let missing = self.slots.iter().filter(|f| f.is_none()).count();
        if missing == 0 {
            return Ok(());
        }
        let rules = self.meta.rules_in_order();
        let mut new = collect_frames(env, how, missing, &rules)?.into_iter();
        for slot in self.slots.iter_mut().filter(|f| f.is_none()) {
            *slot = Some((new.next().expect("collected enough"), None));
        }
        Ok(())
    }

    /// The collected frames, in order.
    pub fn frames(&self) -> Vec<&Frame> {
        self.slots.iter().flatten().map(|(f, _)| f).collect()
    }

    /// Where `objects.toml` has no rules yet, proposes one colour cluster per object (after
    /// [`collect`](Self::collect)); returns whether it did.
    pub fn propose_rules(&mut self) -> bool {
        if !self.meta.rules.is_empty() {
            return false;
        }
        let proposed = rules::cluster_rules(&self.frames(), self.meta.names.len());
        for (name, rule) in self.meta.names.iter().zip(proposed) {
            self.meta.rules.insert(name.clone(), rule);
        }
        true
    }

    /// The set to write to `dir`: every frame not edited by hand gets the mask its rules
    /// propose, recorded by digest so the next run can tell an edit.
    pub fn into_set(self, dir: PathBuf) -> AnnotationSet {
        let Self {
            mut meta, slots, ..
        } = self;
        let rules = meta.rules_in_order();
        let mut frames = Vec::with_capacity(slots.len());
        let mut generated = BTreeMap::new();
        for (i, slot) in slots.into_iter().enumerate() {
            let (frame, kept) = slot.expect("collect fills every frame");
            let stem = annotation::stem(i);
            let mask = match kept {
                Some(m) => {
                    if let Some(d) = meta.generated.get(&stem) {
                        generated.insert(stem.clone(), d.clone());
                    }
                    m
                }
                None => {
                    let m = propose_mask(&frame, &rules);
                    generated.insert(stem.clone(), mask_digest(&m));
                    m
                }
            };
            frames.push(AnnotatedFrame {
                name: stem,
                frame,
                mask,
            });
        }
        meta.generated = generated;
        AnnotationSet { dir, meta, frames }
    }
}

/// The set's `objects.toml`, or a new one for `names` where there is none yet.
fn open_meta(
    path: &Path,
    names: &[String],
    (width, height): (usize, usize),
) -> Result<ObjectsFile, AnnotateError> {
    if !path.is_file() {
        return Ok(ObjectsFile {
            names: names.to_vec(),
            width,
            height,
            made_with: String::new(),
            notes: String::new(),
            rules: Default::default(),
            generated: Default::default(),
        });
    }
    let meta = ObjectsFile::load(path)?;
    if meta.names != names {
        return Err(AnnotateError::NamesDiffer {
            path: path.to_path_buf(),
            file: meta.names,
            config: names.to_vec(),
        });
    }
    Ok(meta)
}

/// A mask for `frame` from per-object rules (`rules[k]` for object id `k + 1`); objects without
/// a rule stay out. A pixel two rules claim goes to the lower id.
pub fn propose_mask(frame: &Frame, rules: &[Option<&ColorRule>]) -> Mask {
    let mut mask = Mask::new(frame.width, frame.height);
    for (k, rule) in rules.iter().enumerate() {
        let Some(found) = rule.and_then(|r| r.find(frame)) else {
            continue;
        };
        for run in &found.runs {
            for x in run.x0..run.x1 {
                let v = &mut mask.data[run.y * frame.width + x];
                if *v == 0 {
                    *v = (k + 1) as u8;
                }
            }
        }
    }
    mask
}

fn mask_digest(mask: &Mask) -> String {
    let mut h = Sha256::new();
    h.update((mask.width as u64).to_le_bytes());
    h.update((mask.height as u64).to_le_bytes());
    h.update(&mask.data);
    format!("{:x}", h.finalize())
}

/// Writes `dir/overlays/<frame>.png`: each frame with its mask drawn over it, for a person to
/// check before the set is used.
pub fn write_overlays(set: &AnnotationSet, dir: &Path) -> Result<(), AnnotateError> {
    let dir = dir.join("overlays");
    std::fs::create_dir_all(&dir).map_err(|source| AnnotateError::CreateDir {
        path: dir.clone(),
        source,
    })?;
    for f in &set.frames {
        let path = dir.join(format!("{}.png", f.name));
        draw::annotation_overlay(&f.frame, &f.mask, set.names())
            .save_png(&path)
            .map_err(|source| AnnotateError::WriteOverlay { path, source })?;
    }
    Ok(())
}

/// Plays the environment and picks `n` frames spread over `how.episodes` episodes: after
/// every `stride` steps the next frame in which every rule finds its object is taken, or, when
/// none does within another `stride` steps, the one in which the most objects were found.
fn collect_frames(
    env: &mut dyn Env,
    how: &Collect,
    n: usize,
    rules: &[Option<&ColorRule>],
) -> Result<Vec<Frame>, EnvError> {
    let space = env.action_space();
    let mut rng = ChaCha8Rng::seed_from_u64(how.seed ^ 0x5eed_a11a_7e00_0001);
    let per_episode = n.div_ceil(how.episodes.max(1));
    let found = |f: &Frame| {
        rules
            .iter()
            .filter(|r| r.is_some_and(|r| r.find(f).is_some()))
            .count()
    };
    let want = rules.iter().filter(|r| r.is_some()).count();
    let mut out = Vec::with_capacity(n);
    env.reset(Some(how.seed))?;
    let mut t = 0u64;
    let mut since = 0usize;
    let mut taken_in_episode = 0;
    let mut best: Option<(usize, Frame)> = None;
    while out.len() < n {
        let action = policy_action(how.policy, space, t, &mut rng);
        t += 1;
        let step = env.step(&action)?;
        let frame = step.observation.frame;
        since += 1;
        if since >= how.stride {
            let got = found(&frame);
            if got == want {
                out.push(frame);
                best = None;
                since = 0;
                taken_in_episode += 1;
            } else {
                if best.as_ref().is_none_or(|(b, _)| got > *b) {
                    best = Some((got, frame));
                }
                if since >= 2 * how.stride {
                    out.push(best.take().expect("a best frame").1);
                    since = 0;
                    taken_in_episode += 1;
                }
            }
        }
        if step.terminated || step.truncated || taken_in_episode >= per_episode {
            env.reset(None)?;
            taken_in_episode = 0;
            since = 0;
            best = None;
        }
    }
    Ok(out)
}

/// The action `policy` takes at step `t`.
fn policy_action(policy: Policy, space: ActionSpace, t: u64, rng: &mut ChaCha8Rng) -> Action {
    match (policy, space) {
        (Policy::Random, _) => space.random(rng),
        (Policy::Cycle, ActionSpace::Discrete(a)) => Action::Discrete((t as usize / 8) % a),
        (Policy::Cycle, ActionSpace::MultiBinary(a)) => {
            Action::MultiBinary(1 << ((t as usize / 8) % a))
        }
    }
}
