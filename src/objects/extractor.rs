//! What every extractor implements ([`ObjectExtractor`]) and returns ([`ObjectFrame`]).
//!
//! Apart from the module root, which builds the extractors: the extractors import this file and
//! the root imports the extractors, so neither leads back to the other.

use super::annotation::Mask;
use super::bounding_box::BoundingBox;
use super::onnx;
use crate::env::Frame;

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
