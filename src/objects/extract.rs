//! An extractor run over a stream of frames (`octorm extract`): random-policy episodes of an
//! environment, or a folder of frames saved earlier, with how often each object was found —
//! the check a person makes on tracking before training on it.

use super::annotation::{self, AnnotationError};
use super::extractor::{ExtractError, ObjectExtractor, ObjectFrame};
use crate::env::probe::action_rng;
use crate::env::{Env, EnvError, Frame};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Extract(#[from] ExtractError),
    #[error("cannot read the frame {}", path.display())]
    ReadFrame {
        path: PathBuf,
        #[source]
        source: AnnotationError,
    },
    #[error("{}: no frames (expected 00000.png, 00001.png, ...)", dir.display())]
    NoFrames { dir: PathBuf },
}

/// Where the frames come from: the environment under a random policy, or a folder.
pub enum FrameSource {
    Play {
        env: Box<dyn Env>,
        rng: Box<ChaCha8Rng>,
        steps: u64,
        done: u64,
        /// The seeded reset's frame, handed out first.
        first: Option<Frame>,
    },
    Folder {
        files: Vec<PathBuf>,
        next: usize,
    },
}

impl FrameSource {
    /// `env` reset with `seed`, then `steps` random actions (resetting at episode ends).
    pub fn play(mut env: Box<dyn Env>, seed: u64, steps: u64) -> Result<Self, EnvError> {
        let first = env.reset(Some(seed))?.frame;
        Ok(Self::Play {
            env,
            rng: Box::new(action_rng(seed)),
            steps,
            done: 0,
            first: Some(first),
        })
    }

    /// The frames `files`, as one episode.
    pub fn folder(files: Vec<PathBuf>) -> Self {
        Self::Folder { files, next: 0 }
    }

    /// The environment played, if any.
    pub fn env(&self) -> Option<&dyn Env> {
        match self {
            Self::Play { env, .. } => Some(env.as_ref()),
            Self::Folder { .. } => None,
        }
    }

    /// The next frame and whether it starts an episode; `None` at the end.
    pub fn next_frame(&mut self) -> Result<Option<(Frame, bool)>, RunError> {
        match self {
            Self::Play {
                env,
                rng,
                steps,
                done,
                first,
            } => {
                if let Some(frame) = first.take() {
                    return Ok(Some((frame, true)));
                }
                if *done >= *steps {
                    return Ok(None);
                }
                *done += 1;
                let action = env.action_space().random(&mut **rng);
                let step = env.step(&action)?;
                if step.terminated || step.truncated {
                    return Ok(Some((env.reset(None)?.frame, true)));
                }
                Ok(Some((step.observation.frame, false)))
            }
            Self::Folder { files, next } => {
                let Some(path) = files.get(*next) else {
                    return Ok(None);
                };
                let frame = annotation::load_frame(path).map_err(|source| RunError::ReadFrame {
                    path: path.clone(),
                    source,
                })?;
                *next += 1;
                Ok(Some((frame, *next == 1)))
            }
        }
    }
}

/// `DIR/00000.png, 00001.png, ...`, consecutive from 0.
pub fn frame_files(dir: &Path) -> Result<Vec<PathBuf>, RunError> {
    let mut files = Vec::new();
    loop {
        let p = dir.join(format!("{}.png", annotation::stem(files.len())));
        if !p.is_file() {
            break;
        }
        files.push(p);
    }
    if files.is_empty() {
        return Err(RunError::NoFrames {
            dir: dir.to_path_buf(),
        });
    }
    Ok(files)
}

/// One frame as the extractor saw it.
pub struct Visit<'a> {
    /// Frames before this one.
    pub index: u64,
    /// Episode, from 0.
    pub episode: u64,
    pub frame: &'a Frame,
    pub objects: &'a ObjectFrame,
}

/// How often each object was found over a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    pub frames: u64,
    pub episodes: u64,
    /// Frames each object was present in, in id order.
    pub present: Vec<u64>,
    /// Time in `extract` alone.
    pub busy: Duration,
}

/// Runs `extractor` over every frame of `source`, reset at each episode start; every frame and
/// what was found in it go to `visit`.
pub fn extract_frames<E: From<RunError>>(
    extractor: &mut dyn ObjectExtractor,
    source: &mut FrameSource,
    mut visit: impl FnMut(Visit<'_>) -> Result<(), E>,
) -> Result<Coverage, E> {
    let mut coverage = Coverage {
        frames: 0,
        episodes: 0,
        present: vec![0; extractor.names().len()],
        busy: Duration::ZERO,
    };
    while let Some((frame, starts)) = source.next_frame()? {
        if starts {
            extractor.reset();
            coverage.episodes += 1;
        }
        let t = Instant::now();
        let objects = extractor.extract(&frame).map_err(RunError::from)?;
        coverage.busy += t.elapsed();
        visit(Visit {
            index: coverage.frames,
            episode: coverage.episodes - 1,
            frame: &frame,
            objects: &objects,
        })?;
        coverage.frames += 1;
        for (p, &here) in coverage.present.iter_mut().zip(&objects.present) {
            *p += u64::from(here);
        }
    }
    Ok(coverage)
}
