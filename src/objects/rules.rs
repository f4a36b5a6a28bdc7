//! Colour/region rules: how `octorm annotate` proposes masks, written per object in a task's
//! `objects.toml`. A rule selects pixels of given colours inside a region, groups them into
//! components and keeps the plausible ones. Atari frames use a small exact palette, so exact
//! colours (tolerance 0) are the norm.

use super::bounding_box::BoundingBox;
use super::segment::{Component, Run, Segmenter};
use crate::env::Frame;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Which of a rule's plausible components make the object.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Keep {
    /// The one with the most pixels (ties: the first in reading order).
    #[default]
    Largest,
    /// All of them together (an object drawn in separate pieces).
    All,
    /// The `instance`-th in reading order (top to bottom, then left to right): for rows of
    /// identical objects named `enemy_1`, `enemy_2`, ...
    Nth,
}

/// One object's rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColorRule {
    /// RGB colours that belong to the object.
    pub colors: Vec<[u8; 3]>,
    /// Largest per-channel difference that still matches a colour.
    #[serde(default)]
    pub tolerance: u8,
    /// `[x0, y0, x1, y1]` (x1, y1 exclusive): where the object can be; elsewhere the colours
    /// are ignored (score digits, borders in the object's colour).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region: Option<[usize; 4]>,
    /// Pixels at most this far apart belong to one component.
    #[serde(default = "default_gap")]
    pub gap: usize,
    #[serde(default = "default_min_area")]
    pub min_area: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_area: Option<usize>,
    #[serde(default)]
    pub keep: Keep,
    /// For `keep = "nth"`.
    #[serde(default)]
    pub instance: usize,
    /// What the rule catches and misses, for the person checking the overlays.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub notes: String,
}

fn default_gap() -> usize {
    1
}

fn default_min_area() -> usize {
    1
}

impl ColorRule {
    /// A rule matching exactly `colors` anywhere, keeping the largest component.
    pub fn from_colors(colors: Vec<[u8; 3]>) -> Self {
        Self {
            colors,
            tolerance: 0,
            region: None,
            gap: default_gap(),
            min_area: default_min_area(),
            max_area: None,
            keep: Keep::Largest,
            instance: 0,
            notes: String::new(),
        }
    }

    fn matches(&self, p: [u8; 3]) -> bool {
        self.colors.iter().any(|c| {
            c.iter()
                .zip(p.iter())
                .all(|(&a, &b)| a.abs_diff(b) <= self.tolerance)
        })
    }

    fn region(&self, frame: &Frame) -> BoundingBox {
        let [x0, y0, x1, y1] = self.region.unwrap_or([0, 0, frame.width, frame.height]);
        BoundingBox {
            x0: x0.min(frame.width),
            y0: y0.min(frame.height),
            x1: x1.min(frame.width),
            y1: y1.min(frame.height),
        }
    }

    /// The object as this rule finds it in `frame`: the kept components and their runs, or
    /// `None` when nothing plausible matches.
    pub fn find(&self, frame: &Frame) -> Option<RuleMatch> {
        let r = self.region(frame);
        let mut runs = Vec::new();
        for y in r.y0..r.y1 {
            let mut x = r.x0;
            while x < r.x1 {
                if self.matches(frame.pixel(x, y)) {
                    let x0 = x;
                    while x < r.x1 && self.matches(frame.pixel(x, y)) {
                        x += 1;
                    }
                    runs.push(Run { y, x0, x1: x });
                } else {
                    x += 1;
                }
            }
        }
        let mut comps = Vec::new();
        Segmenter::default().components(&runs, self.gap, &mut comps);
        let max = self.max_area.unwrap_or(usize::MAX);
        comps.retain(|c| c.area >= self.min_area && c.area <= max);
        let kept: Vec<Component> = match self.keep {
            Keep::All => comps,
            Keep::Largest => {
                // max_by_key returns the last maximum; reversing keeps the first in reading order.
                comps
                    .into_iter()
                    .rev()
                    .max_by_key(|c| c.area)
                    .into_iter()
                    .collect()
            }
            Keep::Nth => comps.into_iter().nth(self.instance).into_iter().collect(),
        };
        if kept.is_empty() {
            return None;
        }
        let kept_runs = kept
            .iter()
            .flat_map(|c| c.runs.iter().map(|&i| runs[i]))
            .collect();
        Some(RuleMatch {
            components: kept,
            runs: kept_runs,
        })
    }
}

/// What a rule found in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RuleMatch {
    pub components: Vec<Component>,
    /// The pixels, as runs.
    pub runs: Vec<Run>,
}

impl RuleMatch {
    /// Pixel centroid `(x, y)` of everything kept.
    pub fn centroid(&self) -> (f32, f32) {
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for c in &self.components {
            sx += c.sum_x;
            sy += c.sum_y;
            n += c.area;
        }
        ((sx / n as f64) as f32, (sy / n as f64) as f32)
    }

    pub fn area(&self) -> usize {
        self.components.iter().map(|c| c.area).sum()
    }
}

/// One colour's statistics over some frames: the raw material for writing rules.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorStat {
    pub color: [u8; 3],
    /// Pixels of this colour, summed over the frames.
    pub pixels: usize,
    /// Frames the colour appears in.
    pub frames: usize,
    /// Components (gap 1), summed over the frames.
    pub components: usize,
    pub min_area: usize,
    pub max_area: usize,
    /// The union of all its components' boxes.
    pub extent: BoundingBox,
}

/// Every colour in `frames`, most pixels first.
pub fn color_stats(frames: &[&Frame]) -> Vec<ColorStat> {
    let mut by_color: BTreeMap<[u8; 3], ColorStat> = BTreeMap::new();
    for frame in frames {
        let mut colors: BTreeMap<[u8; 3], ()> = BTreeMap::new();
        for p in frame.data.chunks_exact(3) {
            colors.insert([p[0], p[1], p[2]], ());
        }
        for (&color, _) in colors.iter() {
            let rule = ColorRule {
                min_area: 1,
                keep: Keep::All,
                ..ColorRule::from_colors(vec![color])
            };
            let Some(found) = rule.find(frame) else {
                continue;
            };
            let s = by_color.entry(color).or_insert(ColorStat {
                color,
                pixels: 0,
                frames: 0,
                components: 0,
                min_area: usize::MAX,
                max_area: 0,
                extent: found.components[0].bbox,
            });
            s.frames += 1;
            for c in &found.components {
                s.pixels += c.area;
                s.components += 1;
                s.min_area = s.min_area.min(c.area);
                s.max_area = s.max_area.max(c.area);
                s.extent.x0 = s.extent.x0.min(c.bbox.x0);
                s.extent.y0 = s.extent.y0.min(c.bbox.y0);
                s.extent.x1 = s.extent.x1.max(c.bbox.x1);
                s.extent.y1 = s.extent.y1.max(c.bbox.y1);
            }
        }
    }
    let mut out: Vec<ColorStat> = by_color.into_values().collect();
    out.sort_by(|a, b| b.pixels.cmp(&a.pixels).then(a.color.cmp(&b.color)));
    out
}

/// Rules for `k` objects when a task has none yet: the `k` colours with the most pixels after
/// the background (the most common colour), one object each. A starting point for a person to
/// edit, never a finished annotation.
pub fn cluster_rules(frames: &[&Frame], k: usize) -> Vec<ColorRule> {
    color_stats(frames)
        .into_iter()
        .skip(1)
        .take(k)
        .map(|s| ColorRule {
            notes: "proposed from colour clusters; check and edit".into(),
            ..ColorRule::from_colors(vec![s.color])
        })
        .collect()
}
