//! An axis-aligned box in frame pixels. Segmentation, colour rules, extractors and overlays all
//! use it; it has a file of its own so that none of them imports another (or the module root)
//! for it.

/// An axis-aligned box in frame pixels, `x1`/`y1` exclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BoundingBox {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}
