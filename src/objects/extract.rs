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
    #[error(
        "{}: no frames (expected 00000.png, 00001.png, ..., or subfolders holding them, one an episode)",
        dir.display()
    )]
    NoFrames { dir: PathBuf },
    #[error("{}: not a folder", dir.display())]
    NotAFolder { dir: PathBuf },
    #[error("cannot list {}", dir.display())]
    List {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("episode starts {starts:?} for {frames} frames in {}: {why}", dir.display())]
    EpisodeStarts {
        dir: PathBuf,
        starts: Vec<usize>,
        frames: usize,
        why: &'static str,
    },
}

/// The frames of a folder and where its episodes start.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFolder {
    pub files: Vec<PathBuf>,
    /// Indices into `files` of each episode's first frame, ascending, from 0.
    pub starts: Vec<usize>,
}

impl FrameFolder {
    /// `DIR/00000.png, 00001.png, ...` with episodes starting at `starts` (frame indices; 0 is
    /// implied), or, when DIR holds no `00000.png`, its subfolders in name order, each one
    /// episode of `00000.png, ...` (then `starts` must be `None`: the folders say it).
    pub fn open(dir: &Path, starts: Option<&[usize]>) -> Result<Self, RunError> {
        if !dir.is_dir() {
            return Err(RunError::NotAFolder {
                dir: dir.to_path_buf(),
            });
        }
        let files = frame_files(dir)?;
        if !files.is_empty() {
            let starts = episode_starts(dir, starts.unwrap_or(&[]), files.len())?;
            return Ok(Self { files, starts });
        }
        let list = |source| RunError::List {
            dir: dir.to_path_buf(),
            source,
        };
        let mut subs = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(list)? {
            let path = entry.map_err(list)?.path();
            if path.is_dir() {
                subs.push(path);
            }
        }
        subs.sort();
        if subs.is_empty() {
            return Err(RunError::NoFrames {
                dir: dir.to_path_buf(),
            });
        }
        if let Some(s) = starts {
            return Err(RunError::EpisodeStarts {
                dir: dir.to_path_buf(),
                starts: s.to_vec(),
                frames: 0,
                why: "the folder holds one subfolder per episode, which mark the starts already",
            });
        }
        let mut out = Self {
            files: Vec::new(),
            starts: Vec::new(),
        };
        for sub in subs {
            let files = frame_files(&sub)?;
            if files.is_empty() {
                return Err(RunError::NoFrames { dir: sub });
            }
            out.starts.push(out.files.len());
            out.files.extend(files);
        }
        Ok(out)
    }
}

/// `starts` with 0 added, checked: ascending, no repeats, each below `frames`.
fn episode_starts(dir: &Path, starts: &[usize], frames: usize) -> Result<Vec<usize>, RunError> {
    let bad = |why| RunError::EpisodeStarts {
        dir: dir.to_path_buf(),
        starts: starts.to_vec(),
        frames,
        why,
    };
    if starts.windows(2).any(|w| w[0] >= w[1]) {
        return Err(bad("they must be ascending, without repeats"));
    }
    if starts.last().is_some_and(|&s| s >= frames) {
        return Err(bad("each must be the index of a frame"));
    }
    let mut out = vec![0];
    out.extend(starts.iter().copied().filter(|&s| s > 0));
    Ok(out)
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
        folder: FrameFolder,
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

    /// The frames of `folder`, its episodes starting where it says.
    pub fn folder(folder: FrameFolder) -> Self {
        Self::Folder { folder, next: 0 }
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
            Self::Folder { folder, next } => {
                let Some(path) = folder.files.get(*next) else {
                    return Ok(None);
                };
                let frame = annotation::load_frame(path).map_err(|source| RunError::ReadFrame {
                    path: path.clone(),
                    source,
                })?;
                let starts = folder.starts.binary_search(next).is_ok();
                *next += 1;
                Ok(Some((frame, starts)))
            }
        }
    }
}

/// `DIR/00000.png, 00001.png, ...`, consecutive from 0 (empty when there is no `00000.png`).
fn frame_files(dir: &Path) -> Result<Vec<PathBuf>, RunError> {
    let mut files = Vec::new();
    loop {
        let p = dir.join(format!("{}.png", annotation::stem(files.len())));
        if !p.is_file() {
            break;
        }
        files.push(p);
    }
    Ok(files)
}

/// One frame as the extractor saw it.
pub struct Visit<'a> {
    /// Frames before this one.
    pub index: u64,
    /// Episode, from 0.
    pub episode: u64,
    /// Whether the frame starts its episode (the extractor was reset before it).
    pub starts: bool,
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
            starts,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(dir: &Path, n: usize) {
        std::fs::create_dir_all(dir).unwrap();
        for i in 0..n {
            std::fs::write(dir.join(format!("{}.png", annotation::stem(i))), b"").unwrap();
        }
    }

    #[test]
    fn episode_starts_come_from_the_list_or_the_subfolders() {
        let tmp = tempfile::tempdir().unwrap();
        let flat = tmp.path().join("flat");
        touch(&flat, 5);
        let f = FrameFolder::open(&flat, None).unwrap();
        assert_eq!((f.files.len(), f.starts.clone()), (5, vec![0]));
        let f = FrameFolder::open(&flat, Some(&[0, 3])).unwrap();
        assert_eq!(f.starts, [0, 3]);
        assert_eq!(FrameFolder::open(&flat, Some(&[2])).unwrap().starts, [0, 2]);
        for bad in [&[3, 2][..], &[2, 2], &[5]] {
            let e = FrameFolder::open(&flat, Some(bad)).unwrap_err();
            assert!(matches!(e, RunError::EpisodeStarts { .. }), "{e}");
        }
        let nested = tmp.path().join("nested");
        touch(&nested.join("b"), 2);
        touch(&nested.join("a"), 3);
        let f = FrameFolder::open(&nested, None).unwrap();
        assert_eq!(f.starts, [0, 3]);
        assert!(f.files[0].starts_with(nested.join("a")));
        assert!(FrameFolder::open(&nested, Some(&[1])).is_err());
        std::fs::create_dir_all(nested.join("c")).unwrap();
        let e = FrameFolder::open(&nested, None).unwrap_err().to_string();
        assert!(e.contains("nested/c: no frames"), "{e}");
        let e = FrameFolder::open(&tmp.path().join("missing"), None).unwrap_err();
        assert!(e.to_string().contains("not a folder"), "{e}");
    }
}
