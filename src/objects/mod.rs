//! Object features: K vectors per frame, prompted by a few annotated frames (SPEC.md sections
//! 2 and 6).
//!
//! An [`ObjectExtractor`] is built from an [`AnnotationSet`] (frames, masks and `objects.toml`,
//! Cutie's layout), reset at each episode start, and turns every frame into K feature vectors of
//! a dimension known up front, plus presence flags. A lost object's vector is all zeros, which is
//! what the world model is trained to read as "absent".
//!
//! Extractors: [`builtin::BuiltinExtractor`] (pure Rust, no model file, the default), and the
//! paper's segmentation models as ONNX graphs ([`cutie::CutieExtractor`],
//! [`sam2::Sam2Extractor`]; contract in `models/README.md`), all behind the same trait.

pub mod annotation;
pub mod builtin;
pub mod cutie;
pub mod draw;
pub mod onnx;
pub mod rules;
pub mod sam2;
pub mod segment;

pub use annotation::{AnnotatedFrame, AnnotationError, AnnotationSet, Mask, ObjectsFile};
pub use builtin::{BuiltinConfig, BuiltinExtractor};
pub use rules::{ColorRule, Keep};

use crate::config::{ExtractorKind, ObjectsSection};
use crate::env::Frame;
use std::path::{Path, PathBuf};

/// An axis-aligned box in frame pixels, `x1`/`y1` exclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BoundingBox {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

/// What an extractor saw in one frame.
///
/// # Shapes
/// - `features`: `[num_objects, feature_dim]`, row-major; a row is all zeros when the object is
///   absent.
/// - `present`, `boxes`, `centroids`: `[num_objects]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectFrame {
    pub feature_dim: usize,
    pub features: Vec<f32>,
    pub present: Vec<bool>,
    /// Where each present object is, for overlays; `None` when absent.
    pub boxes: Vec<Option<BoundingBox>>,
    /// Each present object's pixel centroid `(x, y)`; `None` when absent.
    pub centroids: Vec<Option<(f32, f32)>>,
    /// The segmentation at the frame's resolution, for extractors that make one (ids as in
    /// annotation masks).
    pub mask: Option<Mask>,
}

impl ObjectFrame {
    pub fn new(num_objects: usize, feature_dim: usize) -> Self {
        Self {
            feature_dim,
            features: vec![0.0; num_objects * feature_dim],
            present: vec![false; num_objects],
            boxes: vec![None; num_objects],
            centroids: vec![None; num_objects],
            mask: None,
        }
    }

    /// Stores a segmentation and takes each present object's box and centroid from it (an
    /// object flagged present whose mask is empty keeps no box).
    pub fn set_mask(&mut self, mask: Mask) {
        let k = self.num_objects();
        let mut sums = vec![(0usize, 0f64, 0f64); k];
        let mut boxes: Vec<Option<BoundingBox>> = vec![None; k];
        for y in 0..mask.height {
            for x in 0..mask.width {
                let id = mask.get(x, y) as usize;
                if id == 0 || id > k {
                    continue;
                }
                let s = &mut sums[id - 1];
                s.0 += 1;
                s.1 += x as f64;
                s.2 += y as f64;
                let b = boxes[id - 1].get_or_insert(BoundingBox {
                    x0: x,
                    y0: y,
                    x1: x + 1,
                    y1: y + 1,
                });
                b.x0 = b.x0.min(x);
                b.y0 = b.y0.min(y);
                b.x1 = b.x1.max(x + 1);
                b.y1 = b.y1.max(y + 1);
            }
        }
        for o in 0..k {
            let (n, sx, sy) = sums[o];
            if self.present[o] && n > 0 {
                self.boxes[o] = boxes[o];
                self.centroids[o] = Some(((sx / n as f64) as f32, (sy / n as f64) as f32));
            }
        }
        self.mask = Some(mask);
    }

    pub fn num_objects(&self) -> usize {
        self.present.len()
    }

    /// Object `k`'s feature vector, `[feature_dim]`.
    pub fn feature(&self, k: usize) -> &[f32] {
        &self.features[k * self.feature_dim..(k + 1) * self.feature_dim]
    }
}

/// Turns frames into K object feature vectors.
pub trait ObjectExtractor {
    /// K, in the annotation set's id order.
    fn names(&self) -> &[String];
    /// Length of every object's feature vector.
    fn feature_dim(&self) -> usize;
    /// Forgets all tracking state; call at every episode start.
    fn reset(&mut self);
    /// Features for `frame`, which must have the annotation set's resolution.
    fn extract(&mut self, frame: &Frame) -> Result<ObjectFrame, ExtractError>;
    /// One line for logs.
    fn describe(&self) -> String;
    /// Time spent per model graph since the last call, `(graph, total, calls)`, and resets
    /// the counters; empty for extractors without graphs.
    fn take_timings(&mut self) -> Vec<(String, std::time::Duration, u64)> {
        Vec::new()
    }
    /// The tracking state as bytes, so a resumed run continues the same episode; `None` where
    /// it is not captured (the ONNX models' memory banks).
    fn save_state(&self) -> Option<Vec<u8>> {
        None
    }
    /// Restores what [`save_state`](Self::save_state) returned on an extractor built from the
    /// same config.
    fn restore_state(&mut self, _state: &[u8]) -> Result<(), ExtractError> {
        Err(ExtractError::State(format!(
            "{} cannot restore a saved state",
            self.describe()
        )))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExtractError {
    #[error(transparent)]
    Onnx(#[from] onnx::OnnxError),
    #[error("saved extractor state: {0}")]
    State(String),
    #[error("frame is {got_w}x{got_h} (WxH) but the annotation set was made at {want_w}x{want_h}")]
    FrameSize {
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
}

/// Errors building an extractor from the `[objects]` config section.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(
        "objects.extractor = \"builtin\" needs an annotation set: set objects.annotations = \"annotations/<domain>/<task>\" (make one with `octorm annotate`)"
    )]
    NoAnnotations,
    #[error("cannot load the annotation set {}", path.display())]
    Annotations {
        path: PathBuf,
        // Boxed, as `Onnx`'s: with Windows' larger `PathBuf` and `io::Error` an unboxed
        // `AnnotationError` makes every `Result<_, BuildError>` over clippy's size limit.
        #[source]
        source: Box<AnnotationError>,
    },
    #[error(transparent)]
    Builtin(#[from] builtin::BuiltinError),
    #[error("cannot load the {model} export in {}", dir.display())]
    Onnx {
        model: &'static str,
        dir: PathBuf,
        #[source]
        source: Box<onnx::OnnxError>,
    },
    #[error(
        "objects.feature_dim = {config} but the export in {} makes {manifest}-d features",
        dir.display()
    )]
    FeatureDim {
        dir: PathBuf,
        config: usize,
        manifest: usize,
    },
    #[error(
        "the config names objects [{}] but the annotation set {} names [{}]; they must be the same, in the same order",
        config.join(", "), path.display(), set.join(", ")
    )]
    NamesDiffer {
        path: PathBuf,
        config: Vec<String>,
        set: Vec<String>,
    },
}

impl BuildError {
    /// Whether the config (not the machine or the files) is at fault: exit code 2.
    pub fn is_config(&self) -> bool {
        matches!(
            self,
            Self::NoAnnotations | Self::NamesDiffer { .. } | Self::FeatureDim { .. }
        ) || matches!(
            self,
            Self::Onnx { source, .. } if matches!(**source, onnx::OnnxError::Manifest { .. })
        )
    }
}

/// Where an annotation set path from a config points: relative paths are tried against the
/// working directory, then against the source tree octorm was built from, so the shipped
/// configs find the shipped annotation sets when run from elsewhere in a checkout or after
/// `cargo install` on the same machine.
pub fn resolve_annotations(path: &Path) -> PathBuf {
    resolve_path(path)
}

/// Resolves a config path the way [`resolve_annotations`] does (working directory, then the
/// source tree).
pub fn resolve_path(path: &Path) -> PathBuf {
    if path.is_absolute() || path.exists() {
        return path.to_path_buf();
    }
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
    if shipped.exists() {
        shipped
    } else {
        path.to_path_buf()
    }
}

/// Builds the extractor the config chooses; `None` for `extractor = "none"`. The annotation set
/// is loaded and validated here (not when the config is parsed), so configs stay loadable on
/// machines without the annotations.
pub fn build(section: &ObjectsSection) -> Result<Option<Box<dyn ObjectExtractor>>, BuildError> {
    match section.extractor {
        ExtractorKind::None => Ok(None),
        ExtractorKind::Builtin => {
            let set = load_for(section)?;
            let extractor = BuiltinExtractor::new(&set, &BuiltinConfig::default())?;
            Ok(Some(Box::new(extractor)))
        }
        ExtractorKind::Cutie | ExtractorKind::Sam2 => {
            let set = load_for(section)?;
            let dir = resolve_path(section.model_dir.as_deref().unwrap_or(Path::new("")));
            let model = if section.extractor == ExtractorKind::Cutie {
                "cutie"
            } else {
                "sam2"
            };
            let wrap = |source| BuildError::Onnx {
                model,
                dir: dir.clone(),
                source: Box::new(source),
            };
            let extractor: Box<dyn ObjectExtractor> = if section.extractor == ExtractorKind::Cutie {
                Box::new(cutie::CutieExtractor::new(&set, &dir, &section.onnx).map_err(wrap)?)
            } else {
                Box::new(sam2::Sam2Extractor::new(&set, &dir, &section.onnx).map_err(wrap)?)
            };
            if let Some(want) = section.feature_dim
                && want != extractor.feature_dim()
            {
                return Err(BuildError::FeatureDim {
                    dir,
                    config: want,
                    manifest: extractor.feature_dim(),
                });
            }
            Ok(Some(extractor))
        }
    }
}

/// Loads the config's annotation set and checks that it names the config's objects.
pub fn load_for(section: &ObjectsSection) -> Result<AnnotationSet, BuildError> {
    let path = section
        .annotations
        .as_deref()
        .ok_or(BuildError::NoAnnotations)?;
    let path = resolve_annotations(path);
    let set = AnnotationSet::load(&path).map_err(|source| BuildError::Annotations {
        path: path.clone(),
        source: Box::new(source),
    })?;
    if !section.names.is_empty() && set.names() != section.names.as_slice() {
        return Err(BuildError::NamesDiffer {
            path,
            config: section.names.clone(),
            set: set.names().to_vec(),
        });
    }
    Ok(set)
}
