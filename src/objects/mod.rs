//! Object features: K vectors per frame, prompted by a few annotated frames (docs/method.md sections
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

pub mod annotate;
pub mod annotation;
pub mod bounding_box;
pub mod builtin;
pub mod cutie;
pub mod draw;
pub mod extract;
pub mod extractor;
pub mod onnx;
pub mod rules;
pub mod sam2;
pub mod segment;
pub mod shipped;

pub use annotation::{AnnotatedFrame, AnnotationError, AnnotationSet, Mask, ObjectsFile};
pub use bounding_box::BoundingBox;
pub use builtin::{BuiltinConfig, BuiltinExtractor};
pub use extractor::{ExtractError, ObjectExtractor, ObjectFrame};
pub use rules::{ColorRule, Keep};

use crate::config::{ExtractorKind, ObjectsSection};
use std::path::{Path, PathBuf};

/// Errors building an extractor from the `[objects]` config section.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(
        "objects.extractor = \"builtin\" needs an annotation set: set objects.annotations = \"annotations/<domain>/<task>\" (make one with `octorm annotate`)"
    )]
    NoAnnotations,
    #[error(
        "cannot load the annotation set {}: {} is not in the working directory, the source tree or this binary (it ships {shipped}); record one with `octorm annotate --config CONFIG` (docs/objects.md), or point objects.annotations at one",
        path.display(),
        path.join("objects.toml").display()
    )]
    MissingAnnotations { path: PathBuf, shipped: String },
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
/// working directory, then against the source tree octorm was built from, then among the sets
/// shipped in the binary ([`shipped`]), so the shipped configs find their sets from anywhere,
/// after `cargo install` too.
pub fn resolve_annotations(path: &Path) -> PathBuf {
    let found = resolve_path(path);
    if found.exists() || path.is_absolute() {
        return found;
    }
    match shipped::materialise(path) {
        Ok(Some(dir)) => dir,
        Ok(None) => found,
        Err(e) => {
            tracing::warn!("{e}");
            found
        }
    }
}

/// Resolves a config path: the working directory, then the source tree octorm was built from
/// (unless `OCTORM_IGNORE_SOURCE_TREE` is set, as when testing a binary without its checkout).
pub fn resolve_path(path: &Path) -> PathBuf {
    if path.is_absolute() || path.exists() {
        return path.to_path_buf();
    }
    let in_tree = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
    if std::env::var_os("OCTORM_IGNORE_SOURCE_TREE").is_none() && in_tree.exists() {
        in_tree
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
    let given = path;
    let path = resolve_annotations(given);
    if !path.exists() {
        return Err(BuildError::MissingAnnotations {
            path: given.to_path_buf(),
            shipped: shipped::shipped_sets().join(", "),
        });
    }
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
