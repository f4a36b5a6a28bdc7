//! The built-in extractor: pure Rust, no model file, prompted by the annotation set.
//!
//! **Learning** (once, from the annotated frames): each object's palette (the colours covering
//! at least `min_color_share` of its annotated pixels, the frame's background colour excluded,
//! plus its rule's colours when `objects.toml` has one),
//! where to look (its rule's `region` in `objects.toml`, else the whole frame), and its size
//! range (area and box of the components its palette forms inside its masks, widened by
//! `size_slack` and by the rule's `min_area`/`max_area`). Its "home" is the mean annotated
//! centroid.
//!
//! **Per frame**: one pass over the pixels through a colour → objects lookup table yields, per
//! object, the runs of its palette inside its region; runs group into components (pixels at
//! most `gap` apart join) and components of a plausible size are the object's candidates.
//!
//! **Identity rule** (several identical objects, a row of enemies): every candidate goes to at
//! most one object among those that share a palette colour. Objects seen in the previous frame
//! are matched first, globally nearest pair first, each to the candidate nearest its predicted
//! position (last centroid plus last velocity) within `max_jump` pixels; then the others (and
//! tracked ones with nothing in reach), in id order, each take the free candidate nearest to
//! where they were last seen this episode (or to their home). So a
//! tracked object keeps its identity while it stays nearer to its own prediction than to a
//! twin's, a lost one re-appears where it was last seen, and ties go to the lower id and the
//! earlier candidate in reading order. No candidate: the object is absent and its vector zero.
//!
//! **Feature** per object (`feature_dim = 8 + 3 * crop_side² + 2 * place_bins`): presence (1), centre x / W,
//! centre y / H, box width / W, box height / H, fill (area / box area), velocity x and y in
//! pixels per step / 16 (0 on the first frame it is seen or re-acquired), then the object's pixels averaged
//! over a `crop_side x crop_side` grid on its box, RGB in [0, 1] minus the object's main palette
//! colour (cells without object pixels 0),
//! then a place code of the centre: `place_bins` anchors for x, then for y (see [`place_code`]).

use super::annotation::AnnotationSet;
use super::bounding_box::BoundingBox;
use super::extractor::{ExtractError, ObjectExtractor, ObjectFrame};
use super::rules::ColorRule;
use super::segment::{Component, Run, Segmenter};
use crate::env::Frame;
use std::collections::HashMap;

/// Settings of the built-in extractor; the defaults are what the shipped annotation sets were
/// checked with.
#[derive(Debug, Clone, PartialEq)]
pub struct BuiltinConfig {
    /// Side of the appearance grid.
    pub crop_side: usize,
    /// A colour joins an object's palette when it covers this share of its annotated pixels.
    pub min_color_share: f64,
    /// At most this many colours per palette (the most common first).
    pub max_colors: usize,
    /// Component gap when the object has no rule that sets one.
    pub gap: usize,
    /// Plausible sizes run from (1 - slack) x the smallest to (1 + slack) x the largest seen.
    pub size_slack: f64,
    /// Farthest (pixels) a tracked object may move between frames and stay tracked; beyond it
    /// the object is re-acquired like a lost one, which stops a twin that vanished from
    /// stealing a neighbour's candidate across the screen.
    pub max_jump: f32,
    /// Anchors of the place code of each centre coordinate (0: no place code).
    pub place_bins: usize,
}

impl Default for BuiltinConfig {
    fn default() -> Self {
        Self {
            crop_side: 4,
            min_color_share: 0.05,
            max_colors: 4,
            gap: 1,
            size_slack: 0.5,
            max_jump: 32.0,
            place_bins: 8,
        }
    }
}

/// What the extractor learned about one object.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectModel {
    pub name: String,
    pub palette: Vec<[u8; 3]>,
    pub region: BoundingBox,
    pub gap: usize,
    pub min_area: usize,
    pub max_area: usize,
    pub max_w: usize,
    pub max_h: usize,
    /// Mean annotated centroid `(x, y)`.
    pub home: (f32, f32),
}

#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Track {
    /// Seen in the previous frame.
    present: bool,
    /// Last centroid seen this episode.
    last: Option<(f32, f32)>,
    velocity: (f32, f32),
}

/// The built-in colour-and-tracking extractor. At most 32 objects.
pub struct BuiltinExtractor {
    config: BuiltinConfig,
    names: Vec<String>,
    models: Vec<ObjectModel>,
    width: usize,
    height: usize,
    /// `[2^24]`: bit `k` set when the 24-bit colour is in object `k`'s palette. Only the few
    /// entries of real palette colours are ever touched, so the table costs a few cache lines.
    table: Vec<u32>,
    /// `[width]` / `[height]`: bit `k` set where object `k`'s region covers the column / row.
    col_allow: Vec<u32>,
    row_allow: Vec<u32>,
    /// `shares[k]`: bit `j` set when objects `k` and `j` share a palette colour.
    shares: Vec<u32>,
    tracks: Vec<Track>,
    segmenter: Segmenter,
    runs: Vec<Vec<Run>>,
    candidates: Vec<Vec<Component>>,
}

#[derive(Debug, thiserror::Error)]
pub enum BuiltinError {
    #[error("the built-in extractor tracks at most 32 objects; the set names {0}")]
    TooManyObjects(usize),
}

impl BuiltinExtractor {
    pub fn new(set: &AnnotationSet, config: &BuiltinConfig) -> Result<Self, BuiltinError> {
        let k = set.num_objects();
        if k > 32 {
            return Err(BuiltinError::TooManyObjects(k));
        }
        let (width, height) = set.resolution();
        let rules = set.meta.rules_in_order();
        let mut segmenter = Segmenter::default();
        let models: Vec<ObjectModel> = set
            .names()
            .iter()
            .enumerate()
            .map(|(i, name)| learn_model(set, i, name, rules[i], config, &mut segmenter))
            .collect();
        let (table, col_allow, row_allow) = lookup_tables(&models, width, height);
        Ok(Self {
            config: config.clone(),
            names: set.names().to_vec(),
            shares: shared_palettes(&models),
            models,
            width,
            height,
            table,
            col_allow,
            row_allow,
            tracks: vec![Track::default(); k],
            segmenter,
            runs: vec![Vec::new(); k],
            candidates: vec![Vec::new(); k],
        })
    }

    /// What was learned per object, in id order.
    pub fn models(&self) -> &[ObjectModel] {
        &self.models
    }

    fn plausible(m: &ObjectModel, c: &Component) -> bool {
        c.area >= m.min_area
            && c.area <= m.max_area
            && c.bbox.x1 - c.bbox.x0 <= m.max_w
            && c.bbox.y1 - c.bbox.y0 <= m.max_h
    }

    /// Fills `self.runs[k]` with object `k`'s palette runs inside its region, in one pass.
    fn scan(&mut self, frame: &Frame) {
        for r in &mut self.runs {
            r.clear();
        }
        let w = self.width;
        let mut open = [0usize; 32];
        for y in 0..self.height {
            let row_bits = self.row_allow[y];
            if row_bits == 0 {
                continue;
            }
            let row = &frame.data[y * w * 3..(y + 1) * w * 3];
            let mut prev = 0u32;
            for (x, p) in row.chunks_exact(3).enumerate() {
                let key = (p[0] as usize) << 16 | (p[1] as usize) << 8 | p[2] as usize;
                let bits = self.table[key] & self.col_allow[x] & row_bits;
                if bits != prev {
                    let mut changed = bits ^ prev;
                    while changed != 0 {
                        let k = changed.trailing_zeros() as usize;
                        changed &= changed - 1;
                        if bits & (1 << k) != 0 {
                            open[k] = x;
                        } else {
                            self.runs[k].push(Run {
                                y,
                                x0: open[k],
                                x1: x,
                            });
                        }
                    }
                    prev = bits;
                }
            }
            while prev != 0 {
                let k = prev.trailing_zeros() as usize;
                prev &= prev - 1;
                self.runs[k].push(Run {
                    y,
                    x0: open[k],
                    x1: w,
                });
            }
        }
    }

    fn write_feature(
        &self,
        frame: &Frame,
        k: usize,
        c: &Component,
        vel: (f32, f32),
        out: &mut [f32],
    ) {
        let (w, h) = (self.width as f32, self.height as f32);
        let b = c.bbox;
        let (bw, bh) = (b.x1 - b.x0, b.y1 - b.y0);
        let (cx, cy) = c.centroid();
        out[0] = 1.0;
        out[1] = cx / w;
        out[2] = cy / h;
        out[3] = bw as f32 / w;
        out[4] = bh as f32 / h;
        out[5] = c.area as f32 / (bw * bh) as f32;
        out[6] = vel.0 / 16.0;
        out[7] = vel.1 / 16.0;
        let s = self.config.crop_side;
        let grid = &mut out[8..8 + 3 * s * s];
        let mut counts = [0u32; 256];
        let counts = &mut counts[..s * s];
        for &ri in &c.runs {
            let r = self.runs[k][ri];
            let gy = (r.y - b.y0) * s / bh;
            for x in r.x0..r.x1 {
                let gx = (x - b.x0) * s / bw;
                let cell = gy * s + gx;
                let p = frame.pixel(x, r.y);
                for ch in 0..3 {
                    grid[cell * 3 + ch] += p[ch] as f32;
                }
                counts[cell] += 1;
            }
        }
        // Relative to the object's main colour: a rigid one-colour sprite gives zeros, so the
        // features vary where the object does (position) instead of carrying a large constant
        // block, which kept the object VAE from encoding positions (README, "Objects").
        let main = self.models[k].palette.first().copied().unwrap_or([0; 3]);
        for (cell, &n) in counts.iter().enumerate() {
            if n > 0 {
                for ch in 0..3 {
                    grid[cell * 3 + ch] =
                        grid[cell * 3 + ch] / (n as f32 * 255.0) - f32::from(main[ch]) / 255.0;
                }
            }
        }
        let p = self.config.place_bins;
        let place = &mut out[8 + 3 * s * s..];
        place_code(cx / w, &mut place[..p]);
        place_code(cy / h, &mut place[p..2 * p]);
    }
}

/// Spreads `v` in [0, 1] over `out.len()` evenly spaced anchors by linear interpolation: one
/// or two neighbouring entries are non-zero and they sum to one. The scalar centre moves a
/// few hundredths when an object moves a few pixels, which a layer-normalised encoder barely
/// sees among the larger appearance values; the place code changes by up to 2 x that move in
/// units of the anchor spacing, so object latents learn where things are sooner (fitted to a
/// catch replay, the object VAE had not begun to reconstruct scalar centres after 1,500
/// updates without it; with it, it had; README, "Objects").
fn place_code(v: f32, out: &mut [f32]) {
    let n = out.len();
    if n == 0 {
        return;
    }
    out.fill(0.0);
    if n == 1 {
        out[0] = 1.0;
        return;
    }
    let x = v.clamp(0.0, 1.0) * (n - 1) as f32;
    let i = (x.floor() as usize).min(n - 2);
    let f = x - i as f32;
    out[i] = 1.0 - f;
    out[i + 1] = f;
}

fn color_key(c: [u8; 3]) -> usize {
    (c[0] as usize) << 16 | (c[1] as usize) << 8 | c[2] as usize
}

/// Runs of `model`'s palette inside its region (the slow, obvious version, for learning).
fn palette_runs(frame: &Frame, model: &ObjectModel, out: &mut Vec<Run>) {
    out.clear();
    let r = model.region;
    for y in r.y0..r.y1 {
        let mut x = r.x0;
        while x < r.x1 {
            if model.palette.contains(&frame.pixel(x, y)) {
                let x0 = x;
                while x < r.x1 && model.palette.contains(&frame.pixel(x, y)) {
                    x += 1;
                }
                out.push(Run { y, x0, x1: x });
            } else {
                x += 1;
            }
        }
    }
}

/// What the extractor learns about object `i` (id `i + 1`) from the annotated frames and its
/// rule.
fn learn_model(
    set: &AnnotationSet,
    i: usize,
    name: &str,
    rule: Option<&ColorRule>,
    config: &BuiltinConfig,
    segmenter: &mut Segmenter,
) -> ObjectModel {
    let id = (i + 1) as u8;
    let (width, height) = set.resolution();
    let mut palette = learn_palette(set, id, config);
    // A rule's colours join the palette: the person who wrote it saw the object over
    // more than the annotated frames (colour cycles, damage flashes).
    for c in rule.map(|r| r.colors.as_slice()).unwrap_or_default() {
        if !palette.contains(c) {
            palette.push(*c);
        }
    }
    let region = rule
        .and_then(|r| r.region)
        .map(|[x0, y0, x1, y1]| BoundingBox {
            x0: x0.min(width),
            y0: y0.min(height),
            x1: x1.min(width),
            y1: y1.min(height),
        })
        .unwrap_or(BoundingBox {
            x0: 0,
            y0: 0,
            x1: width,
            y1: height,
        });
    let gap = rule.map(|r| r.gap).unwrap_or(config.gap);
    let mut model = ObjectModel {
        name: name.to_string(),
        palette,
        region,
        gap,
        min_area: usize::MAX,
        max_area: 0,
        max_w: 0,
        max_h: 0,
        home: (0.0, 0.0),
    };
    measure_bodies(set, id, &mut model, segmenter);
    widen_sizes(&mut model, rule, config.size_slack);
    model
}

/// Sets `model`'s size range (not yet widened) and home from the object's body in each
/// annotated frame.
fn measure_bodies(set: &AnnotationSet, id: u8, model: &mut ObjectModel, segmenter: &mut Segmenter) {
    let (width, height) = set.resolution();
    let (mut sx, mut sy, mut n) = (0.0f32, 0.0f32, 0usize);
    let mut runs = Vec::new();
    let mut comps = Vec::new();
    for f in &set.frames {
        palette_runs(&f.frame, model, &mut runs);
        segmenter.components(&runs, model.gap, &mut comps);
        // The object's body in this frame: its largest component lying mostly inside
        // its mask.
        let body = comps
            .iter()
            .filter(|c| {
                let inside: usize = c
                    .runs
                    .iter()
                    .map(|&r| {
                        let r = runs[r];
                        (r.x0..r.x1).filter(|&x| f.mask.get(x, r.y) == id).count()
                    })
                    .sum();
                2 * inside >= c.area
            })
            .max_by_key(|c| c.area);
        if let Some(c) = body {
            model.min_area = model.min_area.min(c.area);
            model.max_area = model.max_area.max(c.area);
            model.max_w = model.max_w.max(c.bbox.x1 - c.bbox.x0);
            model.max_h = model.max_h.max(c.bbox.y1 - c.bbox.y0);
            let (cx, cy) = c.centroid();
            sx += cx;
            sy += cy;
            n += 1;
        }
    }
    if n == 0 {
        // The palette never forms a component inside the masks (a mask drawn loosely
        // over a different colour): fall back to the masks' own extent.
        for f in &set.frames {
            let count = f.mask.count(id);
            if count > 0 {
                model.min_area = model.min_area.min(count);
                model.max_area = model.max_area.max(count);
            }
        }
        model.max_w = width;
        model.max_h = height;
        model.home = (width as f32 / 2.0, height as f32 / 2.0);
    } else {
        model.home = (sx / n as f32, sy / n as f32);
    }
}

/// Widens the measured size range by `slack` and by the rule's own bounds.
fn widen_sizes(model: &mut ObjectModel, rule: Option<&ColorRule>, slack: f64) {
    model.min_area = ((model.min_area as f64 * (1.0 - slack)).floor() as usize).max(1);
    model.max_area = (model.max_area as f64 * (1.0 + slack)).ceil() as usize + 4;
    model.max_w = (model.max_w as f64 * (1.0 + slack)).ceil() as usize + 2;
    model.max_h = (model.max_h as f64 * (1.0 + slack)).ceil() as usize + 2;
    if let Some(r) = rule {
        model.min_area = model.min_area.min(r.min_area.max(1));
        if let Some(m) = r.max_area {
            model.max_area = model.max_area.max(m);
        }
        // The rule bounds only the area, so its extremes may take any shape.
        let side = r
            .max_area
            .map_or(0, |m| (m as f64).sqrt().ceil() as usize * 2);
        model.max_w = model.max_w.max(side);
        model.max_h = model.max_h.max(side);
    }
}

/// The colour → objects table and the column and row masks of the objects' regions (see
/// [`BuiltinExtractor`]'s fields).
fn lookup_tables(
    models: &[ObjectModel],
    width: usize,
    height: usize,
) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let mut table = vec![0u32; 1 << 24];
    let mut col_allow = vec![0u32; width];
    let mut row_allow = vec![0u32; height];
    for (i, m) in models.iter().enumerate() {
        for c in &m.palette {
            table[color_key(*c)] |= 1 << i;
        }
        for v in &mut col_allow[m.region.x0..m.region.x1] {
            *v |= 1 << i;
        }
        for v in &mut row_allow[m.region.y0..m.region.y1] {
            *v |= 1 << i;
        }
    }
    (table, col_allow, row_allow)
}

/// Per object, bit `j` set when it shares a palette colour with object `j`.
fn shared_palettes(models: &[ObjectModel]) -> Vec<u32> {
    let k = models.len();
    (0..k)
        .map(|i| {
            (0..k)
                .filter(|&j| {
                    j != i
                        && models[i]
                            .palette
                            .iter()
                            .any(|c| models[j].palette.contains(c))
                })
                .fold(0u32, |acc, j| acc | 1 << j)
        })
        .collect()
}

fn learn_palette(set: &AnnotationSet, id: u8, config: &BuiltinConfig) -> Vec<[u8; 3]> {
    let mut counts: HashMap<[u8; 3], usize> = HashMap::new();
    let mut total = 0usize;
    for f in &set.frames {
        let background = most_common_color(&f.frame);
        for (i, &m) in f.mask.data.iter().enumerate() {
            if m == id {
                let p = [
                    f.frame.data[i * 3],
                    f.frame.data[i * 3 + 1],
                    f.frame.data[i * 3 + 2],
                ];
                total += 1;
                if p != background {
                    *counts.entry(p).or_default() += 1;
                }
            }
        }
    }
    let mut colors: Vec<([u8; 3], usize)> = counts.into_iter().collect();
    colors.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let min = (total as f64 * config.min_color_share).ceil() as usize;
    let mut palette: Vec<[u8; 3]> = colors
        .iter()
        .filter(|(_, n)| *n >= min.max(1))
        .take(config.max_colors)
        .map(|(c, _)| *c)
        .collect();
    if palette.is_empty() {
        // Every annotated pixel is background-coloured: the object is the background's colour
        // (rare; the size filter then has to do the work).
        if let Some((c, _)) = colors.first() {
            palette.push(*c);
        } else if let Some(f) = set.frames.first() {
            palette.push(most_common_color(&f.frame));
        }
    }
    palette
}

fn most_common_color(frame: &Frame) -> [u8; 3] {
    let mut counts: HashMap<[u8; 3], usize> = HashMap::new();
    for p in frame.data.chunks_exact(3) {
        *counts.entry([p[0], p[1], p[2]]).or_default() += 1;
    }
    counts
        .into_iter()
        .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
        .map(|(c, _)| c)
        .unwrap_or([0, 0, 0])
}

fn overlaps(a: &BoundingBox, b: &BoundingBox) -> bool {
    a.x0 < b.x1 && b.x0 < a.x1 && a.y0 < b.y1 && b.y0 < a.y1
}

fn dist2(a: (f32, f32), b: (f32, f32)) -> f32 {
    (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)
}

impl ObjectExtractor for BuiltinExtractor {
    fn names(&self) -> &[String] {
        &self.names
    }

    fn feature_dim(&self) -> usize {
        8 + 3 * self.config.crop_side * self.config.crop_side + 2 * self.config.place_bins
    }

    fn reset(&mut self) {
        for t in &mut self.tracks {
            *t = Track::default();
        }
    }

    fn save_state(&self) -> Option<Vec<u8>> {
        Some(serde_json::to_vec(&(&self.names, &self.tracks)).expect("tracks serialise"))
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<(), ExtractError> {
        let (names, tracks): (Vec<String>, Vec<Track>) = serde_json::from_slice(state)
            .map_err(|e| ExtractError::State(format!("not a built-in extractor state ({e})")))?;
        if names != self.names {
            return Err(ExtractError::State(format!(
                "tracks of objects {names:?}, this extractor tracks {:?}",
                self.names
            )));
        }
        self.tracks = tracks;
        Ok(())
    }

    fn extract(&mut self, frame: &Frame) -> Result<ObjectFrame, ExtractError> {
        if (frame.width, frame.height) != (self.width, self.height) {
            return Err(ExtractError::FrameSize {
                got_w: frame.width,
                got_h: frame.height,
                want_w: self.width,
                want_h: self.height,
            });
        }
        let k = self.models.len();
        self.scan(frame);
        for i in 0..k {
            let mut comps = std::mem::take(&mut self.candidates[i]);
            self.segmenter
                .components(&self.runs[i], self.models[i].gap, &mut comps);
            comps.retain(|c| Self::plausible(&self.models[i], c));
            self.candidates[i] = comps;
        }

        let mut chosen: Vec<Option<usize>> = vec![None; k];
        let taken = |chosen: &[Option<usize>],
                     cands: &[Vec<Component>],
                     shares: &[u32],
                     i: usize,
                     c: &Component| {
            (0..chosen.len()).any(|j| {
                shares[i] & (1 << j) != 0
                    && chosen[j].is_some_and(|cj| overlaps(&cands[j][cj].bbox, &c.bbox))
            })
        };
        // Tracked objects first, globally nearest (object, candidate) pair first, within reach.
        let reach = self.config.max_jump * self.config.max_jump;
        let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
        for (i, t) in self.tracks.iter().enumerate() {
            if !t.present {
                continue;
            }
            let last = t.last.expect("a present track has a position");
            let predicted = (last.0 + t.velocity.0, last.1 + t.velocity.1);
            for (ci, c) in self.candidates[i].iter().enumerate() {
                let d = dist2(predicted, c.centroid());
                if d <= reach {
                    pairs.push((d, i, ci));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        for &(_, i, ci) in &pairs {
            if chosen[i].is_none()
                && !taken(
                    &chosen,
                    &self.candidates,
                    &self.shares,
                    i,
                    &self.candidates[i][ci],
                )
            {
                chosen[i] = Some(ci);
            }
        }
        // Then everyone else, in id order, nearest to where it was last seen (or home); a jump
        // is not a velocity.
        let mut reacquired = vec![false; k];
        for i in 0..k {
            if chosen[i].is_some() {
                continue;
            }
            let anchor = self.tracks[i].last.unwrap_or(self.models[i].home);
            let best = self.candidates[i]
                .iter()
                .enumerate()
                .filter(|(_, c)| !taken(&chosen, &self.candidates, &self.shares, i, c))
                .map(|(ci, c)| (dist2(anchor, c.centroid()), ci))
                .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            chosen[i] = best.map(|(_, ci)| ci);
            reacquired[i] = true;
        }

        let dim = self.feature_dim();
        let mut out = ObjectFrame::new(k, dim);
        for (i, &pick) in chosen.iter().enumerate() {
            let Some(ci) = pick else {
                self.tracks[i].present = false;
                self.tracks[i].velocity = (0.0, 0.0);
                continue;
            };
            let c = &self.candidates[i][ci];
            let centroid = c.centroid();
            let t = self.tracks[i];
            let vel = match (t.present && !reacquired[i], t.last) {
                (true, Some(l)) => (centroid.0 - l.0, centroid.1 - l.1),
                _ => (0.0, 0.0),
            };
            self.write_feature(frame, i, c, vel, &mut out.features[i * dim..(i + 1) * dim]);
            out.present[i] = true;
            out.boxes[i] = Some(c.bbox);
            out.centroids[i] = Some(centroid);
            self.tracks[i] = Track {
                present: true,
                last: Some(centroid),
                velocity: vel,
            };
        }
        Ok(out)
    }

    fn describe(&self) -> String {
        let per: Vec<String> = self
            .models
            .iter()
            .map(|m| format!("{} ({} colours)", m.name, m.palette.len()))
            .collect();
        format!(
            "builtin: {} objects [{}], feature dim {}",
            self.models.len(),
            per.join(", "),
            self.feature_dim()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::annotation::{AnnotatedFrame, Mask, ObjectsFile};

    const W: usize = 64;
    const H: usize = 48;

    /// White 4x4 squares with top-left corners `at`, on black; mask ids in order.
    fn scene(at: &[(usize, usize)]) -> (Frame, Mask) {
        let mut f = Frame::new(W, H);
        let mut m = Mask::new(W, H);
        for (i, &(x0, y0)) in at.iter().enumerate() {
            for y in y0..y0 + 4 {
                for x in x0..x0 + 4 {
                    f.data[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&[255; 3]);
                    m.data[y * W + x] = (i + 1) as u8;
                }
            }
        }
        (f, m)
    }

    fn twins() -> BuiltinExtractor {
        let (frame, mask) = scene(&[(10, 20), (50, 20)]);
        let set = AnnotationSet {
            dir: Default::default(),
            meta: ObjectsFile {
                names: vec!["left".into(), "right".into()],
                width: W,
                height: H,
                made_with: String::new(),
                notes: String::new(),
                rules: Default::default(),
                generated: Default::default(),
            },
            frames: vec![AnnotatedFrame {
                name: "00000".into(),
                frame,
                mask,
            }],
        };
        BuiltinExtractor::new(&set, &BuiltinConfig::default()).unwrap()
    }

    fn x_of(out: &ObjectFrame, k: usize) -> Option<f32> {
        out.centroids[k].map(|c| c.0)
    }

    #[test]
    fn place_code_interpolates_between_anchors() {
        let mut out = [0f32; 5];
        place_code(0.0, &mut out);
        assert_eq!(out, [1.0, 0.0, 0.0, 0.0, 0.0]);
        place_code(1.0, &mut out);
        assert_eq!(out, [0.0, 0.0, 0.0, 0.0, 1.0]);
        place_code(0.375, &mut out);
        assert_eq!(out, [0.0, 0.5, 0.5, 0.0, 0.0]);
        // The anchors' weighted mean gives the value back.
        place_code(0.61, &mut out);
        let back: f32 = out
            .iter()
            .enumerate()
            .map(|(i, w)| i as f32 * w)
            .sum::<f32>()
            / 4.0;
        assert!((back - 0.61).abs() < 1e-6, "{back}");
        assert!((out.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn identical_objects_keep_their_identities() {
        let mut ex = twins();
        // They approach each other (without crossing), one vanishes and comes back: each
        // object stays on its own square.
        let mut lx = 10;
        let mut rx = 50;
        for t in 0..9 {
            let shown: Vec<(usize, usize)> = if (5..8).contains(&t) {
                vec![(lx, 20)]
            } else {
                vec![(lx, 20), (rx, 20)]
            };
            let (f, _) = scene(&shown);
            let out = ex.extract(&f).unwrap();
            assert_eq!(x_of(&out, 0), Some(lx as f32 + 1.5), "t={t}");
            if (5..8).contains(&t) {
                assert!(!out.present[1], "t={t}");
                assert!(out.feature(1).iter().all(|&v| v == 0.0));
            } else {
                assert_eq!(x_of(&out, 1), Some(rx as f32 + 1.5), "t={t}");
            }
            lx += 2;
            rx -= 2;
        }
    }

    #[test]
    fn a_restored_state_tracks_on_as_the_original() {
        let mut a = twins();
        for t in 0..4 {
            a.extract(&scene(&[(10 + 2 * t, 20), (50 - 2 * t, 20)]).0)
                .unwrap();
        }
        let saved = a.save_state().unwrap();
        let mut b = twins();
        assert_ne!(b.tracks, a.tracks);
        b.restore_state(&saved).unwrap();
        assert_eq!(b.tracks, a.tracks);
        for t in 4..9 {
            let f = scene(&[(10 + 2 * t, 20), (50 - 2 * t, 20)]).0;
            let (oa, ob) = (a.extract(&f).unwrap(), b.extract(&f).unwrap());
            assert_eq!(oa.features, ob.features, "t={t}");
            assert_eq!(oa.present, ob.present, "t={t}");
        }
        b.names[0] = "other".into();
        let err = b.restore_state(&saved).unwrap_err().to_string();
        assert!(err.contains("this extractor tracks"), "{err}");
        assert!(b.restore_state(b"[1]").is_err());
    }

    #[test]
    fn a_row_of_more_identical_objects_than_names() {
        let mut ex = twins();
        // Five identical squares marching right by 3 pixels a frame: each object follows the
        // square it started on and the rest are ignored.
        let mut first = None;
        for t in 0..8 {
            let row: Vec<(usize, usize)> = (0..5).map(|i| (2 + 3 * t + i * 8, 20)).collect();
            let (f, _) = scene(&row);
            let out = ex.extract(&f).unwrap();
            let pos = (x_of(&out, 0).unwrap(), x_of(&out, 1).unwrap());
            let first = *first.get_or_insert(pos);
            let shift = 3.0 * t as f32;
            assert_eq!(pos, (first.0 + shift, first.1 + shift), "t={t}");
        }
        assert_ne!(first.unwrap().0, first.unwrap().1);
    }
}
