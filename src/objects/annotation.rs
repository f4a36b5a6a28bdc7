//! Annotation sets, in Cutie's layout so one set prompts every extractor:
//!
//! ```text
//! annotations/<domain>/<task>/
//!   frames/00000.png   RGB frame at the environment's full resolution
//!   masks/00000.png    indexed (palette) PNG: 0 = background, i = object i (1-based)
//!   objects.toml       object names in id order, source resolution, how the set was made,
//!                      and the colour rules `octorm annotate` proposed the masks from
//!   overlays/          pictures for a person to check (not read back)
//! ```

use super::rules::ColorRule;
use crate::env::Frame;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

/// An object-id image: 0 = background, `k` = object `k` (1-based, K at most 255).
///
/// # Shapes
/// - `data`: `[height, width]`, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Mask {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height],
        }
    }

    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }

    /// Pixels of object `id`.
    pub fn count(&self, id: u8) -> usize {
        self.data.iter().filter(|&&v| v == id).count()
    }

    /// Writes an 8-bit indexed PNG with a fixed palette (the colours overlays use).
    pub fn save_png(&self, path: &Path) -> Result<(), AnnotationError> {
        let io = |source: std::io::Error| AnnotationError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = BufWriter::new(File::create(path).map_err(io)?);
        let mut enc = png::Encoder::new(file, self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Indexed);
        enc.set_depth(png::BitDepth::Eight);
        let palette: Vec<u8> = (0..=255u8).flat_map(palette_color).collect();
        enc.set_palette(palette);
        let enc_err = |e: png::EncodingError| AnnotationError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e),
        };
        let mut writer = enc.write_header().map_err(enc_err)?;
        writer.write_image_data(&self.data).map_err(enc_err)?;
        writer.finish().map_err(enc_err)
    }

    /// Reads an indexed PNG; the palette indices are the object ids.
    pub fn load_png(path: &Path) -> Result<Self, AnnotationError> {
        let file = File::open(path).map_err(|source| AnnotationError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let png_err = |e: png::DecodingError| AnnotationError::Png {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let mut dec = png::Decoder::new(BufReader::new(file));
        // No expansion: the raw palette indices are the ids.
        dec.set_transformations(png::Transformations::IDENTITY);
        let mut reader = dec.read_info().map_err(png_err)?;
        let (color, depth) = {
            let info = reader.info();
            (info.color_type, info.bit_depth)
        };
        if color != png::ColorType::Indexed {
            return Err(AnnotationError::NotIndexed {
                path: path.to_path_buf(),
                color_type: format!("{color:?}"),
            });
        }
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| AnnotationError::Png {
                path: path.to_path_buf(),
                message: "image too large".into(),
            })?;
        let mut buf = vec![0; size];
        let info = reader.next_frame(&mut buf).map_err(png_err)?;
        let (w, h) = (info.width as usize, info.height as usize);
        let bits = depth as usize;
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            let row = &buf[y * info.line_size..(y + 1) * info.line_size];
            for x in 0..w {
                let bit = x * bits;
                let byte = row[bit / 8];
                let shift = 8 - bits - bit % 8;
                data.push((byte >> shift) & ((1u16 << bits) - 1) as u8);
            }
        }
        Ok(Self {
            width: w,
            height: h,
            data,
        })
    }
}

/// The display colour of object id `i` in masks and overlays (0 is black).
pub fn palette_color(i: u8) -> [u8; 3] {
    const COLORS: [[u8; 3]; 9] = [
        [0, 0, 0],
        [255, 40, 40],
        [40, 120, 255],
        [255, 220, 0],
        [255, 0, 255],
        [0, 255, 255],
        [255, 140, 0],
        [140, 255, 140],
        [180, 120, 255],
    ];
    COLORS
        .get(i as usize)
        .copied()
        .unwrap_or([128 + i / 2, 128 + i / 2, 128 + i / 2])
}

/// `objects.toml`: what the masks' ids mean and how the set was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectsFile {
    /// Object names in id order: `names[0]` is id 1.
    pub names: Vec<String>,
    /// Source resolution of frames and masks.
    pub width: usize,
    pub height: usize,
    /// The command that made the set.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub made_with: String,
    /// What the annotation catches and misses, for people.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub notes: String,
    /// Per-object colour rules (by name) that `octorm annotate` proposes masks from; the
    /// built-in extractor also takes a rule's `region` as where to look for the object.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rules: BTreeMap<String, ColorRule>,
    /// SHA-256 of each mask as `octorm annotate` proposed it, by file stem: a mask whose
    /// digest differs was edited by hand, and a re-run keeps it.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub generated: BTreeMap<String, String>,
}

impl ObjectsFile {
    pub fn load(path: &Path) -> Result<Self, AnnotationError> {
        let text = std::fs::read_to_string(path).map_err(|source| AnnotationError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let file: Self = toml::from_str(&text).map_err(|e| AnnotationError::Toml {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        if file.names.is_empty() {
            return Err(AnnotationError::NoNames {
                path: path.to_path_buf(),
            });
        }
        if file.names.len() > 255 {
            return Err(AnnotationError::TooManyObjects {
                path: path.to_path_buf(),
                k: file.names.len(),
            });
        }
        for (i, n) in file.names.iter().enumerate() {
            if file.names[..i].contains(n) {
                return Err(AnnotationError::DuplicateName {
                    path: path.to_path_buf(),
                    name: n.clone(),
                });
            }
        }
        if let Some(name) = file.rules.keys().find(|k| !file.names.contains(k)) {
            return Err(AnnotationError::RuleForUnknown {
                path: path.to_path_buf(),
                name: name.clone(),
            });
        }
        Ok(file)
    }

    pub fn save(&self, path: &Path) -> Result<(), AnnotationError> {
        let text = toml::to_string(self).map_err(|e| AnnotationError::Toml {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        std::fs::write(path, text).map_err(|source| AnnotationError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// The rule for each object id, in id order.
    pub fn rules_in_order(&self) -> Vec<Option<&ColorRule>> {
        self.names.iter().map(|n| self.rules.get(n)).collect()
    }
}

/// One annotated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotatedFrame {
    /// File stem, `00000`.
    pub name: String,
    pub frame: Frame,
    pub mask: Mask,
}

/// A validated annotation set.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotationSet {
    pub dir: PathBuf,
    pub meta: ObjectsFile,
    pub frames: Vec<AnnotatedFrame>,
}

#[derive(Debug, thiserror::Error)]
pub enum AnnotationError {
    #[error("cannot access {}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Toml { path: PathBuf, message: String },
    #[error("{}: cannot decode the PNG: {message}", path.display())]
    Png { path: PathBuf, message: String },
    #[error("{}: names no objects; `names = [...]` lists them in id order", path.display())]
    NoNames { path: PathBuf },
    #[error("{}: {k} objects; masks hold at most 255", path.display())]
    TooManyObjects { path: PathBuf, k: usize },
    #[error("{}: object name `{name}` appears twice", path.display())]
    DuplicateName { path: PathBuf, name: String },
    #[error("{}: a rule for `{name}`, which is not in `names`", path.display())]
    RuleForUnknown { path: PathBuf, name: String },
    #[error("{}: the set is empty: no frames/NNNNN.png", dir.display())]
    Empty { dir: PathBuf },
    #[error("{}: frame has no mask (expected {})", frame.display(), mask.display())]
    MissingMask { frame: PathBuf, mask: PathBuf },
    #[error("{}: mask has no frame (expected {})", mask.display(), frame.display())]
    MissingFrame { mask: PathBuf, frame: PathBuf },
    #[error("{}: {got_w}x{got_h} (WxH), but {} says {want_w}x{want_h}", path.display(), objects.display())]
    Resolution {
        path: PathBuf,
        objects: PathBuf,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("{}: mask is {mask_w}x{mask_h} (WxH) but its frame {} is {frame_w}x{frame_h}", mask.display(), frame.display())]
    SizeMismatch {
        mask: PathBuf,
        frame: PathBuf,
        mask_w: usize,
        mask_h: usize,
        frame_w: usize,
        frame_h: usize,
    },
    #[error("{}: mask is not an indexed (palette) PNG but {color_type}; object ids must be palette indices", path.display())]
    NotIndexed { path: PathBuf, color_type: String },
    #[error("{}: pixel ({x}, {y}) has object id {id}, but only {k} objects are named (ids 1..={k})", path.display())]
    IdBeyondK {
        path: PathBuf,
        id: u8,
        k: usize,
        x: usize,
        y: usize,
    },
    #[error("{}: object {id} `{name}` is absent from every mask; each object needs at least one annotated pixel", dir.display())]
    ObjectAbsent {
        dir: PathBuf,
        id: usize,
        name: String,
    },
}

fn png_stems(dir: &Path) -> Result<Vec<String>, AnnotationError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(AnnotationError::Io {
                path: dir.to_path_buf(),
                source,
            });
        }
    };
    let mut stems: Vec<String> = entries
        .flatten()
        .filter_map(|e| {
            let p = e.path();
            (p.extension().is_some_and(|x| x == "png"))
                .then(|| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
                .flatten()
        })
        .collect();
    stems.sort();
    Ok(stems)
}

/// Reads an RGB(A) PNG as a frame.
pub fn load_frame(path: &Path) -> Result<Frame, AnnotationError> {
    let img = image::open(path)
        .map_err(|e| AnnotationError::Png {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .to_rgb8();
    Ok(Frame {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    })
}

impl AnnotationSet {
    pub fn names(&self) -> &[String] {
        &self.meta.names
    }

    pub fn num_objects(&self) -> usize {
        self.meta.names.len()
    }

    /// `(width, height)` of the frames.
    pub fn resolution(&self) -> (usize, usize) {
        (self.meta.width, self.meta.height)
    }

    /// Loads and validates the set in `dir`; errors name the file at fault.
    pub fn load(dir: &Path) -> Result<Self, AnnotationError> {
        let objects_path = dir.join("objects.toml");
        let meta = ObjectsFile::load(&objects_path)?;
        let k = meta.names.len();
        let frame_stems = png_stems(&dir.join("frames"))?;
        let mask_stems = png_stems(&dir.join("masks"))?;
        if frame_stems.is_empty() {
            return Err(AnnotationError::Empty {
                dir: dir.to_path_buf(),
            });
        }
        if let Some(s) = mask_stems.iter().find(|s| !frame_stems.contains(s)) {
            return Err(AnnotationError::MissingFrame {
                mask: dir.join("masks").join(format!("{s}.png")),
                frame: dir.join("frames").join(format!("{s}.png")),
            });
        }
        let mut frames = Vec::with_capacity(frame_stems.len());
        let mut seen = vec![false; k];
        for stem in frame_stems {
            let frame_path = dir.join("frames").join(format!("{stem}.png"));
            let mask_path = dir.join("masks").join(format!("{stem}.png"));
            if !mask_path.is_file() {
                return Err(AnnotationError::MissingMask {
                    frame: frame_path,
                    mask: mask_path,
                });
            }
            let frame = load_frame(&frame_path)?;
            if (frame.width, frame.height) != (meta.width, meta.height) {
                return Err(AnnotationError::Resolution {
                    path: frame_path,
                    objects: objects_path,
                    got_w: frame.width,
                    got_h: frame.height,
                    want_w: meta.width,
                    want_h: meta.height,
                });
            }
            let mask = Mask::load_png(&mask_path)?;
            if (mask.width, mask.height) != (frame.width, frame.height) {
                return Err(AnnotationError::SizeMismatch {
                    mask: mask_path,
                    frame: frame_path,
                    mask_w: mask.width,
                    mask_h: mask.height,
                    frame_w: frame.width,
                    frame_h: frame.height,
                });
            }
            for (i, &id) in mask.data.iter().enumerate() {
                if id as usize > k {
                    return Err(AnnotationError::IdBeyondK {
                        path: mask_path,
                        id,
                        k,
                        x: i % mask.width,
                        y: i / mask.width,
                    });
                }
                if id > 0 {
                    seen[id as usize - 1] = true;
                }
            }
            frames.push(AnnotatedFrame {
                name: stem,
                frame,
                mask,
            });
        }
        if let Some(id) = seen.iter().position(|s| !s) {
            return Err(AnnotationError::ObjectAbsent {
                dir: dir.to_path_buf(),
                id: id + 1,
                name: meta.names[id].clone(),
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            meta,
            frames,
        })
    }

    /// Writes frames, masks and `objects.toml` into `dir` (overlays are the annotate
    /// command's business).
    pub fn save(&self, dir: &Path) -> Result<(), AnnotationError> {
        for sub in ["frames", "masks"] {
            let p = dir.join(sub);
            std::fs::create_dir_all(&p)
                .map_err(|source| AnnotationError::Io { path: p, source })?;
        }
        for f in &self.frames {
            let fp = dir.join("frames").join(format!("{}.png", f.name));
            f.frame.save_png(&fp).map_err(|e| AnnotationError::Png {
                path: fp.clone(),
                message: e.to_string(),
            })?;
            f.mask
                .save_png(&dir.join("masks").join(format!("{}.png", f.name)))?;
        }
        self.meta.save(&dir.join("objects.toml"))
    }
}

/// The file stem of annotated frame `i`: `00000`, `00001`, ...
pub fn stem(i: usize) -> String {
    format!("{i:05}")
}
