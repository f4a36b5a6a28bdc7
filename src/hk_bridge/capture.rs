//! Frames from the game window. [`Capture`] is the small interface the server loop uses;
//! [`WindowCapture`] (the `bridge` feature) implements it with `xcap`, which reads a window's
//! pixels on Windows (the game machine), X11 (the tests, under Xvfb) and macOS through one
//! API. [`crop_rgba`] and [`fit`] turn what the OS returns into the announced frame.

use crate::env::Frame;

/// Pixels to cut from each side of the captured window (a title bar and borders).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Crop {
    pub left: u32,
    pub top: u32,
    pub right: u32,
    pub bottom: u32,
}

impl Crop {
    /// Parses `LEFT,TOP,RIGHT,BOTTOM` in pixels.
    pub fn parse(text: &str) -> Result<Self, String> {
        let v: Vec<u32> = text
            .split(',')
            .map(|s| s.trim().parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("`{text}` is not LEFT,TOP,RIGHT,BOTTOM in pixels"))?;
        match v[..] {
            [left, top, right, bottom] => Ok(Self {
                left,
                top,
                right,
                bottom,
            }),
            _ => Err(format!(
                "`{text}` has {} numbers; LEFT,TOP,RIGHT,BOTTOM needs 4",
                v.len()
            )),
        }
    }
}

/// RGBA pixels (row-major, top row first) to an RGB frame without the crop's margins. A crop
/// that leaves nothing is an error.
pub fn crop_rgba(rgba: &[u8], width: u32, height: u32, crop: Crop) -> Result<Frame, String> {
    let (w, h) = (width as usize, height as usize);
    if rgba.len() != w * h * 4 {
        return Err(format!(
            "{} bytes for a {width}x{height} RGBA image",
            rgba.len()
        ));
    }
    let out_w = width.checked_sub(crop.left + crop.right).filter(|&v| v > 0);
    let out_h = height
        .checked_sub(crop.top + crop.bottom)
        .filter(|&v| v > 0);
    let (Some(out_w), Some(out_h)) = (out_w, out_h) else {
        return Err(format!(
            "the crop {},{},{},{} leaves nothing of the {width}x{height} window",
            crop.left, crop.top, crop.right, crop.bottom
        ));
    };
    let (ow, oh) = (out_w as usize, out_h as usize);
    let mut data = Vec::with_capacity(ow * oh * 3);
    for y in 0..oh {
        let row = &rgba[((y + crop.top as usize) * w + crop.left as usize) * 4..][..ow * 4];
        for px in row.chunks_exact(4) {
            data.extend_from_slice(&px[..3]);
        }
    }
    Ok(Frame {
        width: ow,
        height: oh,
        data,
    })
}

/// `frame` at `width x height`: itself when it already has that size, else resized (bilinear),
/// so every observation of a connection has the size its Welcome announced even if the window
/// was resized.
pub fn fit(frame: Frame, width: u32, height: u32) -> Frame {
    if (frame.width, frame.height) == (width as usize, height as usize) {
        return frame;
    }
    let img = image::RgbImage::from_raw(frame.width as u32, frame.height as u32, frame.data)
        .expect("a frame holds width*height*3 bytes");
    let resized =
        image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle);
    Frame {
        width: width as usize,
        height: height as usize,
        data: resized.into_raw(),
    }
}

/// A source of frames: the game window.
pub trait Capture {
    /// One frame, as the window shows it now (its own size; the server fits it).
    fn grab(&mut self) -> Result<Frame, String>;
    /// What is being captured, for logs.
    fn describe(&self) -> String;
}

#[cfg(feature = "bridge")]
pub use window::{WindowCapture, window_titles};

#[cfg(feature = "bridge")]
mod window {
    use super::{Capture, Crop, crop_rgba};
    use crate::env::Frame;

    /// The titles of the windows the OS lists, for a "window not found" message.
    pub fn window_titles() -> Vec<String> {
        xcap::Window::all()
            .map(|ws| {
                ws.iter()
                    .filter_map(|w| w.title().ok())
                    .filter(|t| !t.is_empty())
                    .collect()
            })
            .unwrap_or_default()
    }

    /// The first window whose title is `title` or, failing that, contains it (case-insensitive).
    fn find(title: &str) -> Result<xcap::Window, String> {
        let windows = xcap::Window::all().map_err(|e| format!("cannot list the windows: {e}"))?;
        let want = title.to_lowercase();
        let titled: Vec<(xcap::Window, String)> = windows
            .into_iter()
            .filter_map(|w| {
                let t = w.title().ok()?;
                Some((w, t))
            })
            .collect();
        let exact = titled.iter().position(|(_, t)| t.to_lowercase() == want);
        let partial = || {
            titled
                .iter()
                .position(|(_, t)| t.to_lowercase().contains(&want))
        };
        match exact.or_else(partial) {
            Some(i) => Ok(titled.into_iter().nth(i).expect("index found above").0),
            None => {
                let names: Vec<String> = titled
                    .iter()
                    .map(|(_, t)| format!("`{t}`"))
                    .filter(|t| t != "``")
                    .collect();
                Err(format!(
                    "no window with `{title}` in its title (is the game running, and on this \
                     desktop?); windows seen: {}",
                    if names.is_empty() {
                        "none".to_string()
                    } else {
                        names.join(", ")
                    }
                ))
            }
        }
    }

    /// Captures one window, found by title, through xcap.
    pub struct WindowCapture {
        title: String,
        window: xcap::Window,
        crop: Crop,
    }

    impl WindowCapture {
        /// Finds the window whose title is or contains `title`; an error lists the windows seen.
        pub fn open(title: &str, crop: Crop) -> Result<Self, String> {
            Ok(Self {
                title: title.to_string(),
                window: find(title)?,
                crop,
            })
        }

        fn grab_once(&self) -> Result<Frame, String> {
            let img = self
                .window
                .capture_image()
                .map_err(|e| format!("cannot capture the window `{}`: {e}", self.title))?;
            let (w, h) = img.dimensions();
            crop_rgba(img.as_raw(), w, h, self.crop)
        }
    }

    impl Capture for WindowCapture {
        fn grab(&mut self) -> Result<Frame, String> {
            match self.grab_once() {
                Ok(f) => Ok(f),
                // The game may have been restarted: its new window has the same title.
                Err(first) => {
                    self.window = find(&self.title).map_err(|e| format!("{first}; {e}"))?;
                    self.grab_once()
                }
            }
        }

        fn describe(&self) -> String {
            let title = self.window.title().unwrap_or_default();
            format!("window `{title}`")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_cuts_the_margins_and_drops_alpha() {
        // 4x3 RGBA: pixel (x, y) = [x, y, 9, 255].
        let mut rgba = Vec::new();
        for y in 0..3u8 {
            for x in 0..4u8 {
                rgba.extend_from_slice(&[x, y, 9, 255]);
            }
        }
        let f = crop_rgba(&rgba, 4, 3, Crop::default()).unwrap();
        assert_eq!((f.width, f.height), (4, 3));
        assert_eq!(f.pixel(3, 2), [3, 2, 9]);
        let crop = Crop::parse("1, 1, 1, 0").unwrap();
        let f = crop_rgba(&rgba, 4, 3, crop).unwrap();
        assert_eq!((f.width, f.height), (2, 2));
        assert_eq!(f.data, [1, 1, 9, 2, 1, 9, 1, 2, 9, 2, 2, 9]);
        let e = crop_rgba(&rgba, 4, 3, Crop::parse("2,0,2,0").unwrap()).unwrap_err();
        assert!(e.contains("leaves nothing"), "{e}");
        assert!(crop_rgba(&rgba[1..], 4, 3, crop).is_err());
    }

    #[test]
    fn crop_parse_errors() {
        assert!(Crop::parse("1,2,3").unwrap_err().contains("needs 4"));
        assert!(Crop::parse("1,2,3,x").unwrap_err().contains("not LEFT"));
    }

    #[test]
    fn fit_keeps_the_size_or_resizes() {
        let f = Frame {
            width: 2,
            height: 2,
            data: vec![100; 12],
        };
        assert_eq!(fit(f.clone(), 2, 2), f);
        let big = fit(f, 4, 3);
        assert_eq!((big.width, big.height, big.data.len()), (4, 3, 36));
        assert!(big.data.iter().all(|&v| v == 100));
    }
}
