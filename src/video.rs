//! Writing frames as an animated GIF, for people to look at what an agent saw.

use crate::env::Frame;
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, RgbaImage};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

/// Streams frames into an animated GIF file.
pub struct GifWriter {
    encoder: GifEncoder<BufWriter<File>>,
    delay: Delay,
}

impl GifWriter {
    /// Creates `path`; each frame is shown for `frame_ms` milliseconds.
    pub fn create(path: &Path, frame_ms: u32) -> std::io::Result<Self> {
        let file = BufWriter::new(File::create(path)?);
        // Atari frames have far fewer than 256 colours, so the encoder's exact-palette path is
        // taken and the speed setting only matters for richer frames.
        let mut encoder = GifEncoder::new_with_speed(file, 10);
        encoder
            .set_repeat(Repeat::Infinite)
            .map_err(std::io::Error::other)?;
        Ok(Self {
            encoder,
            delay: Delay::from_numer_denom_ms(frame_ms, 1),
        })
    }

    pub fn push(&mut self, frame: &Frame) -> std::io::Result<()> {
        let rgba: Vec<u8> = frame
            .data
            .chunks_exact(3)
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let img = RgbaImage::from_raw(frame.width as u32, frame.height as u32, rgba)
            .expect("frame buffer matches its size");
        self.encoder
            .encode_frame(image::Frame::from_parts(img, 0, 0, self.delay))
            .map_err(std::io::Error::other)
    }
}
