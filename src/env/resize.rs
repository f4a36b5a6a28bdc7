//! Area (box) downscaling of RGB frames, the filter OpenCV calls `INTER_AREA` and the one the
//! reference pipelines use to make the 64x64 visual input. Each output pixel is the mean of the
//! source rectangle it covers, fractional pixels weighted by their overlap, so thin objects
//! (Pong's ball, Breakout's bullet) fade instead of vanishing the way nearest-neighbour
//! sampling can make them vanish.

use super::frame::Frame;

/// A precomputed resize from one frame size to another.
#[derive(Debug, Clone)]
pub struct AreaResize {
    src: (usize, usize),
    dst: (usize, usize),
    /// Per output column: `(first source column, weights)`.
    cols: Vec<(usize, Vec<f32>)>,
    /// Per output row: `(first source row, weights)`.
    rows: Vec<(usize, Vec<f32>)>,
    /// Scratch: source rows resized horizontally, `[src_h][dst_w][3]`.
    tmp: Vec<f32>,
}

fn taps(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|i| {
            let lo = i as f64 * scale;
            let hi = (i + 1) as f64 * scale;
            let first = lo.floor() as usize;
            let last = (hi.ceil() as usize).min(src);
            let weights = (first..last)
                .map(|j| {
                    let overlap = (hi.min(j as f64 + 1.0) - lo.max(j as f64)).max(0.0);
                    (overlap / scale) as f32
                })
                .collect();
            (first, weights)
        })
        .collect()
}

impl AreaResize {
    /// A resize from `src` = `(width, height)` to `dst` = `(width, height)`.
    pub fn new(src: (usize, usize), dst: (usize, usize)) -> Self {
        Self {
            src,
            dst,
            cols: taps(src.0, dst.0),
            rows: taps(src.1, dst.1),
            tmp: vec![0.0; src.1 * dst.0 * 3],
        }
    }

    /// Resizes `frame` into `out` (reallocated only if its size is wrong).
    ///
    /// # Panics
    /// If `frame` is not of the source size this resize was made for.
    pub fn apply_into(&mut self, frame: &Frame, out: &mut Frame) {
        assert_eq!(
            (frame.width, frame.height),
            self.src,
            "AreaResize made for another frame size"
        );
        let (dw, dh) = self.dst;
        if out.width != dw || out.height != dh {
            *out = Frame::new(dw, dh);
        }
        let sw = self.src.0;
        for y in 0..self.src.1 {
            let row = &frame.data[y * sw * 3..(y + 1) * sw * 3];
            let tmp_row = &mut self.tmp[y * dw * 3..(y + 1) * dw * 3];
            for (x, (first, weights)) in self.cols.iter().enumerate() {
                let mut acc = [0f32; 3];
                for (k, w) in weights.iter().enumerate() {
                    let p = &row[(first + k) * 3..(first + k) * 3 + 3];
                    acc[0] += w * p[0] as f32;
                    acc[1] += w * p[1] as f32;
                    acc[2] += w * p[2] as f32;
                }
                tmp_row[x * 3..x * 3 + 3].copy_from_slice(&acc);
            }
        }
        for (y, (first, weights)) in self.rows.iter().enumerate() {
            let out_row = &mut out.data[y * dw * 3..(y + 1) * dw * 3];
            for (i, o) in out_row.iter_mut().enumerate() {
                let mut acc = 0f32;
                for (k, w) in weights.iter().enumerate() {
                    acc += w * self.tmp[(first + k) * dw * 3 + i];
                }
                *o = (acc + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }

    /// Resizes `frame` into a new frame.
    pub fn apply(&mut self, frame: &Frame) -> Frame {
        let mut out = Frame::new(self.dst.0, self.dst.1);
        self.apply_into(frame, &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one() {
        for (s, d) in [(210, 64), (160, 64), (64, 64), (7, 3)] {
            for (_, w) in taps(s, d) {
                let sum: f32 = w.iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{s}->{d}: {sum}");
            }
        }
    }

    #[test]
    fn uniform_frame_stays_uniform_and_integer_ratio_is_block_mean() {
        let mut f = Frame::new(160, 210);
        f.data.iter_mut().for_each(|v| *v = 77);
        let out = AreaResize::new((160, 210), (64, 64)).apply(&f);
        assert!(out.data.iter().all(|&v| v == 77));

        // 4x2 -> 2x1: each output pixel averages a 2x2 block.
        let mut f = Frame::new(4, 2);
        for (i, v) in f.data.iter_mut().enumerate() {
            *v = if (i / 3) % 4 < 2 { 100 } else { 0 };
        }
        f.data[0] = 0; // red of pixel (0, 0): block mean of red = (0 + 100 + 100 + 100) / 4
        let out = AreaResize::new((4, 2), (2, 1)).apply(&f);
        assert_eq!(out.pixel(0, 0), [75, 100, 100]);
        assert_eq!(out.pixel(1, 0), [0, 0, 0]);
    }

    #[test]
    fn a_one_pixel_dot_survives_downscaling() {
        let mut f = Frame::new(160, 210);
        let i = (100 * 160 + 80) * 3;
        f.data[i..i + 3].copy_from_slice(&[255, 255, 255]);
        let out = AreaResize::new((160, 210), (64, 64)).apply(&f);
        assert!(out.data.iter().any(|&v| v > 0));
    }
}
