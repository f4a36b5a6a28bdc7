//! Connected components over horizontal pixel runs, with a gap tolerance: Atari sprites are
//! often drawn with holes and one-pixel gaps (striped boxers, dotted enemies), so pixels closer
//! than `gap` count as touching.

use super::bounding_box::BoundingBox;

/// A horizontal run of selected pixels, `x1` exclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Run {
    pub y: usize,
    pub x0: usize,
    pub x1: usize,
}

/// One connected group of runs.
#[derive(Debug, Clone, PartialEq)]
pub struct Component {
    pub area: usize,
    pub bbox: BoundingBox,
    pub sum_x: f64,
    pub sum_y: f64,
    /// Indices into the runs the component was built from, in scan order.
    pub runs: Vec<usize>,
}

impl Component {
    pub fn centroid(&self) -> (f32, f32) {
        (
            (self.sum_x / self.area as f64) as f32,
            (self.sum_y / self.area as f64) as f32,
        )
    }
}

/// Reusable buffers for [`components`], so per-frame segmentation does not allocate.
#[derive(Debug, Default)]
pub struct Segmenter {
    parent: Vec<usize>,
    root_to_comp: Vec<usize>,
}

impl Segmenter {
    /// Groups `runs` (sorted by row, then x) into components; pixels at most `gap` apart
    /// (horizontally, or in rows at most `gap` apart with overlapping x ranges widened by `gap`)
    /// join. Components come out in scan order of their first run.
    pub fn components(&mut self, runs: &[Run], gap: usize, out: &mut Vec<Component>) {
        out.clear();
        let n = runs.len();
        self.parent.clear();
        self.parent.extend(0..n);
        // `start` is the first run within `gap` rows above the current one; runs are sorted, so
        // it only moves forward.
        let mut start = 0;
        for i in 0..n {
            let r = runs[i];
            while runs[start].y + gap + 1 < r.y {
                start += 1;
            }
            for (j, &q) in runs.iter().enumerate().take(i).skip(start) {
                let touches = if q.y == r.y {
                    r.x0 <= q.x1 + gap
                } else {
                    q.x0 <= r.x1 + gap && r.x0 <= q.x1 + gap
                };
                if touches {
                    let (a, b) = (find(&mut self.parent, i), find(&mut self.parent, j));
                    if a != b {
                        // The smaller index stays root so component order is scan order.
                        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                        self.parent[hi] = lo;
                    }
                }
            }
        }
        self.root_to_comp.clear();
        self.root_to_comp.resize(n, usize::MAX);
        for (i, r) in runs.iter().enumerate() {
            let root = find(&mut self.parent, i);
            let c = if self.root_to_comp[root] == usize::MAX {
                self.root_to_comp[root] = out.len();
                out.push(Component {
                    area: 0,
                    bbox: BoundingBox {
                        x0: r.x0,
                        y0: r.y,
                        x1: r.x1,
                        y1: r.y + 1,
                    },
                    sum_x: 0.0,
                    sum_y: 0.0,
                    runs: Vec::new(),
                });
                out.len() - 1
            } else {
                self.root_to_comp[root]
            };
            let comp = &mut out[c];
            let len = r.x1 - r.x0;
            comp.area += len;
            comp.sum_x += (r.x0 + r.x1 - 1) as f64 * len as f64 / 2.0;
            comp.sum_y += (r.y * len) as f64;
            comp.bbox.x0 = comp.bbox.x0.min(r.x0);
            comp.bbox.x1 = comp.bbox.x1.max(r.x1);
            comp.bbox.y1 = comp.bbox.y1.max(r.y + 1);
            comp.runs.push(i);
        }
    }
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// The runs of `selected` (`[height, width]`, row-major).
pub fn runs_of(selected: &[bool], width: usize, out: &mut Vec<Run>) {
    out.clear();
    for (y, row) in selected.chunks_exact(width).enumerate() {
        let mut x = 0;
        while x < width {
            if row[x] {
                let x0 = x;
                while x < width && row[x] {
                    x += 1;
                }
                out.push(Run { y, x0, x1: x });
            } else {
                x += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn comps(rows: &[&str], gap: usize) -> Vec<Component> {
        let w = rows[0].len();
        let sel: Vec<bool> = rows
            .iter()
            .flat_map(|r| r.chars().map(|c| c == '#'))
            .collect();
        let mut runs = Vec::new();
        runs_of(&sel, w, &mut runs);
        let mut out = Vec::new();
        Segmenter::default().components(&runs, gap, &mut out);
        out
    }

    #[test]
    fn gap_joins_nearby_pixels_only() {
        let rows = ["##.#....#", ".........", "##......#"];
        assert_eq!(comps(&rows, 0).len(), 5);
        // gap 1: the first three blobs join across the one-pixel hole and the empty row.
        let c = comps(&rows, 1);
        assert_eq!(c.len(), 2, "{c:?}");
        assert_eq!(c[0].area, 5);
        assert_eq!(
            c[0].bbox,
            BoundingBox {
                x0: 0,
                y0: 0,
                x1: 4,
                y1: 3
            }
        );
        let (cx, cy) = c[1].centroid();
        assert_eq!((cx, cy), (8.0, 1.0));
    }
}
