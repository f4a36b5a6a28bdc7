//! Pictures for people: annotation overlays and tracking overlays, with object names in a tiny
//! built-in 3x5 pixel font (so no font file ships with the binary).

use super::annotation::{Mask, palette_color};
use super::bounding_box::BoundingBox;
use super::extractor::ObjectFrame;
use crate::env::Frame;

/// `frame` enlarged `s` times (nearest neighbour).
pub fn scale(frame: &Frame, s: usize) -> Frame {
    let mut out = Frame::new(frame.width * s, frame.height * s);
    for y in 0..out.height {
        for x in 0..out.width {
            let p = frame.pixel(x / s, y / s);
            let i = (y * out.width + x) * 3;
            out.data[i..i + 3].copy_from_slice(&p);
        }
    }
    out
}

fn put(frame: &mut Frame, x: usize, y: usize, c: [u8; 3]) {
    if x < frame.width && y < frame.height {
        let i = (y * frame.width + x) * 3;
        frame.data[i..i + 3].copy_from_slice(&c);
    }
}

/// A one-pixel rectangle outline; `b` in `frame` pixels.
pub fn draw_box(frame: &mut Frame, b: BoundingBox, c: [u8; 3]) {
    if b.x1 <= b.x0 || b.y1 <= b.y0 {
        return;
    }
    for x in b.x0..b.x1 {
        put(frame, x, b.y0, c);
        put(frame, x, b.y1 - 1, c);
    }
    for y in b.y0..b.y1 {
        put(frame, b.x0, y, c);
        put(frame, b.x1 - 1, y, c);
    }
}

/// 3x5 glyphs, one 3-bit row each (bit 2 = left column).
fn glyph(ch: char) -> [u8; 5] {
    match ch.to_ascii_lowercase() {
        'a' => [2, 5, 7, 5, 5],
        'b' => [6, 5, 6, 5, 6],
        'c' => [3, 4, 4, 4, 3],
        'd' => [6, 5, 5, 5, 6],
        'e' => [7, 4, 6, 4, 7],
        'f' => [7, 4, 6, 4, 4],
        'g' => [3, 4, 5, 5, 3],
        'h' => [5, 5, 7, 5, 5],
        'i' => [7, 2, 2, 2, 7],
        'j' => [1, 1, 1, 5, 2],
        'k' => [5, 5, 6, 5, 5],
        'l' => [4, 4, 4, 4, 7],
        'm' => [5, 7, 7, 5, 5],
        'n' => [6, 5, 5, 5, 5],
        'o' => [2, 5, 5, 5, 2],
        'p' => [6, 5, 6, 4, 4],
        'q' => [2, 5, 5, 6, 3],
        'r' => [6, 5, 6, 5, 5],
        's' => [3, 4, 2, 1, 6],
        't' => [7, 2, 2, 2, 2],
        'u' => [5, 5, 5, 5, 7],
        'v' => [5, 5, 5, 5, 2],
        'w' => [5, 5, 7, 7, 5],
        'x' => [5, 5, 2, 5, 5],
        'y' => [5, 5, 2, 2, 2],
        'z' => [7, 1, 2, 4, 7],
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [6, 1, 2, 4, 7],
        '3' => [6, 1, 2, 1, 6],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 6, 1, 6],
        '6' => [3, 4, 7, 5, 7],
        '7' => [7, 1, 2, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 6],
        '_' => [0, 0, 0, 0, 7],
        '-' => [0, 0, 7, 0, 0],
        '%' => [5, 1, 2, 4, 5],
        '.' => [0, 0, 0, 0, 2],
        ':' => [0, 2, 0, 2, 0],
        _ => [0, 0, 0, 0, 0],
    }
}

/// Writes `text` with its top-left at `(x, y)`, each font pixel `s x s`, on a black backing so
/// it reads on any background.
pub fn draw_text(frame: &mut Frame, x: usize, y: usize, text: &str, c: [u8; 3], s: usize) {
    let n = text.chars().count();
    for yy in y..y + 7 * s {
        for xx in x..x + (4 * n + 1) * s {
            put(frame, xx, yy, [0, 0, 0]);
        }
    }
    for (i, ch) in text.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..s {
                        for dx in 0..s {
                            put(
                                frame,
                                x + (1 + i * 4 + col) * s + dx,
                                y + (1 + row) * s + dy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Where to put a label for box `b` (in scaled pixels): above it when there is room, else below.
fn label_at(b: BoundingBox, s: usize, frame: &Frame) -> (usize, usize) {
    let y = if b.y0 >= 8 * s {
        b.y0 - 7 * s
    } else {
        (b.y1 + s).min(frame.height.saturating_sub(7 * s))
    };
    (b.x0.min(frame.width.saturating_sub(4 * s)), y)
}

fn scaled_box(b: BoundingBox, s: usize) -> BoundingBox {
    BoundingBox {
        x0: b.x0 * s,
        y0: b.y0 * s,
        x1: b.x1 * s,
        y1: b.y1 * s,
    }
}

/// The bounding box of mask id `id`, if any pixel has it.
pub fn mask_box(mask: &Mask, id: u8) -> Option<BoundingBox> {
    let mut b: Option<BoundingBox> = None;
    for y in 0..mask.height {
        for x in 0..mask.width {
            if mask.get(x, y) == id {
                let bb = b.get_or_insert(BoundingBox {
                    x0: x,
                    y0: y,
                    x1: x + 1,
                    y1: y + 1,
                });
                bb.x0 = bb.x0.min(x);
                bb.x1 = bb.x1.max(x + 1);
                bb.y1 = bb.y1.max(y + 1);
            }
        }
    }
    b
}

/// For checking an annotated frame: the frame (left) and the frame with each object's mask
/// painted in its palette colour, boxed and named (right), both enlarged 3x.
pub fn annotation_overlay(frame: &Frame, mask: &Mask, names: &[String]) -> Frame {
    const S: usize = 3;
    let left = scale(frame, S);
    let mut painted = frame.clone();
    for (i, &id) in mask.data.iter().enumerate() {
        if id > 0 {
            let c = palette_color(id);
            painted.data[i * 3..i * 3 + 3].copy_from_slice(&c);
        }
    }
    let mut right = scale(&painted, S);
    for (k, name) in names.iter().enumerate() {
        let id = (k + 1) as u8;
        let c = palette_color(id);
        match mask_box(mask, id) {
            Some(b) => {
                let sb = scaled_box(b, S);
                draw_box(
                    &mut right,
                    BoundingBox {
                        x0: sb.x0.saturating_sub(1),
                        y0: sb.y0.saturating_sub(1),
                        x1: sb.x1 + 1,
                        y1: sb.y1 + 1,
                    },
                    c,
                );
                let (x, y) = label_at(sb, 2, &right);
                draw_text(&mut right, x, y, name, c, 2);
            }
            None => {
                // Listed up from the bottom; a frame too small for the list clips it at the top.
                let y = right.height.saturating_sub(15 * (names.len() - k));
                draw_text(&mut right, 2, y, &format!("{name}: absent"), c, 2);
            }
        }
    }
    side_by_side(&left, &right)
}

/// For checking tracking: the frame enlarged 2x with each present object's box and name.
pub fn tracking_overlay(frame: &Frame, objects: &ObjectFrame, names: &[String]) -> Frame {
    const S: usize = 2;
    let mut out = scale(frame, S);
    if let Some(mask) = &objects.mask {
        tint(&mut out, mask, S);
    }
    for (k, name) in names.iter().enumerate() {
        if let Some(b) = objects.boxes[k] {
            let c = palette_color((k + 1) as u8);
            let sb = scaled_box(b, S);
            draw_box(&mut out, sb, c);
            let (x, y) = label_at(sb, 1, &out);
            draw_text(&mut out, x, y, name, c, 1);
        }
    }
    out
}

/// Blends each object pixel of `mask` (at the frame's resolution) with its object's colour in
/// an image scaled by `s`.
fn tint(out: &mut Frame, mask: &Mask, s: usize) {
    for y in 0..out.height {
        for x in 0..out.width {
            let (mx, my) = (x / s, y / s);
            if mx >= mask.width || my >= mask.height {
                continue;
            }
            let id = mask.get(mx, my);
            if id == 0 {
                continue;
            }
            let c = palette_color(id);
            let i = (y * out.width + x) * 3;
            for (v, &c) in out.data[i..i + 3].iter_mut().zip(&c) {
                *v = ((*v as u16 + c as u16) / 2) as u8;
            }
        }
    }
}

/// `a` and `b` side by side with a 4-pixel grey gap, top-aligned.
pub fn side_by_side(a: &Frame, b: &Frame) -> Frame {
    let width = a.width + 4 + b.width;
    let height = a.height.max(b.height);
    let mut out = Frame::new(width, height);
    for y in 0..height {
        for x in a.width..a.width + 4 {
            put(&mut out, x, y, [96, 96, 96]);
        }
    }
    for (img, x0) in [(a, 0), (b, a.width + 4)] {
        for y in 0..img.height {
            let src = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
            let dst = (y * width + x0) * 3;
            out.data[dst..dst + src.len()].copy_from_slice(src);
        }
    }
    out
}
