//! The annotation set format: a round trip and every validation error, each naming its file.

use octorm::env::Frame;
use octorm::objects::annotation::{
    AnnotatedFrame, AnnotationError, AnnotationSet, Mask, ObjectsFile,
};
use octorm::objects::{ColorRule, Keep};
use std::path::Path;

const W: usize = 24;
const H: usize = 18;

/// Two objects: a red square (id 1) and a blue bar (id 2) on grey, in `n` frames.
fn sample_set(n: usize) -> AnnotationSet {
    let mut frames = Vec::new();
    for i in 0..n {
        let mut frame = Frame::new(W, H);
        let mut mask = Mask::new(W, H);
        for y in 0..H {
            for x in 0..W {
                let (c, id) = if (2 + i..6 + i).contains(&x) && (3..7).contains(&y) {
                    ([200, 30, 30], 1)
                } else if (15..17).contains(&x) && (4 + i..12 + i).contains(&y) {
                    ([30, 30, 200], 2)
                } else {
                    ([90, 90, 90], 0)
                };
                let p = (y * W + x) * 3;
                frame.data[p..p + 3].copy_from_slice(&c);
                mask.data[y * W + x] = id;
            }
        }
        frames.push(AnnotatedFrame {
            name: format!("{i:05}"),
            frame,
            mask,
        });
    }
    let mut rules = std::collections::BTreeMap::new();
    rules.insert(
        "bar".to_string(),
        ColorRule {
            region: Some([10, 0, W, H]),
            keep: Keep::Largest,
            notes: "the blue bar".into(),
            ..ColorRule::from_colors(vec![[30, 30, 200]])
        },
    );
    AnnotationSet {
        dir: Default::default(),
        meta: ObjectsFile {
            names: vec!["square".into(), "bar".into()],
            width: W,
            height: H,
            made_with: "by hand, in a test".into(),
            notes: String::new(),
            rules,
            generated: Default::default(),
        },
        frames,
    }
}

fn saved(n: usize) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    sample_set(n).save(dir.path()).unwrap();
    dir
}

fn err_of(dir: &Path) -> (AnnotationError, String) {
    let e = AnnotationSet::load(dir).expect_err("the set must be rejected");
    let msg = e.to_string();
    (e, msg)
}

#[test]
fn round_trip_keeps_frames_masks_and_metadata() {
    let dir = saved(3);
    let loaded = AnnotationSet::load(dir.path()).unwrap();
    let original = sample_set(3);
    assert_eq!(loaded.meta, original.meta);
    assert_eq!(loaded.frames, original.frames);
    assert_eq!(loaded.names(), ["square", "bar"]);
    assert_eq!(loaded.resolution(), (W, H));
    // Masks are written as palette PNGs, as Cutie reads them.
    let bytes = std::fs::read(dir.path().join("masks/00000.png")).unwrap();
    let dec = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    assert_eq!(dec.info().color_type, png::ColorType::Indexed);
}

#[test]
fn frame_and_mask_of_different_sizes() {
    let dir = saved(2);
    Mask::new(W + 1, H)
        .save_png(&dir.path().join("masks/00001.png"))
        .unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::SizeMismatch { .. }), "{e:?}");
    assert!(
        msg.contains("masks/00001.png") && msg.contains("25x18"),
        "{msg}"
    );
}

#[test]
fn mask_id_beyond_k() {
    let dir = saved(2);
    let mut m = sample_set(2).frames[0].mask.clone();
    m.data[5 * W + 7] = 3;
    m.save_png(&dir.path().join("masks/00000.png")).unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(
        matches!(
            e,
            AnnotationError::IdBeyondK {
                id: 3,
                k: 2,
                x: 7,
                y: 5,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(msg.contains("masks/00000.png"), "{msg}");
}

#[test]
fn object_absent_from_every_mask() {
    let dir = saved(2);
    for i in 0..2 {
        let mut m = sample_set(2).frames[i].mask.clone();
        for v in &mut m.data {
            if *v == 2 {
                *v = 0;
            }
        }
        m.save_png(&dir.path().join(format!("masks/{i:05}.png")))
            .unwrap();
    }
    let (e, msg) = err_of(dir.path());
    assert!(
        matches!(e, AnnotationError::ObjectAbsent { id: 2, .. }),
        "{e:?}"
    );
    assert!(
        msg.contains("`bar`") && msg.contains(&dir.path().display().to_string()),
        "{msg}"
    );
}

#[test]
fn empty_set() {
    let dir = saved(1);
    std::fs::remove_file(dir.path().join("frames/00000.png")).unwrap();
    std::fs::remove_file(dir.path().join("masks/00000.png")).unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::Empty { .. }), "{e:?}");
    assert!(msg.contains("empty"), "{msg}");
}

#[test]
fn mask_that_is_not_indexed() {
    let dir = saved(2);
    // An RGB picture of the ids is the usual mistake (a mask saved by an image editor).
    let m = &sample_set(2).frames[1].mask;
    let rgb: Vec<u8> = m.data.iter().flat_map(|&v| [v, v, v]).collect();
    image::save_buffer(
        dir.path().join("masks/00001.png"),
        &rgb,
        W as u32,
        H as u32,
        image::ExtendedColorType::Rgb8,
    )
    .unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::NotIndexed { .. }), "{e:?}");
    assert!(
        msg.contains("masks/00001.png") && msg.contains("Rgb"),
        "{msg}"
    );
}

#[test]
fn frame_without_mask_and_mask_without_frame() {
    let dir = saved(2);
    std::fs::remove_file(dir.path().join("masks/00001.png")).unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::MissingMask { .. }), "{e:?}");
    assert!(msg.contains("frames/00001.png"), "{msg}");

    let dir = saved(2);
    std::fs::remove_file(dir.path().join("frames/00001.png")).unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::MissingFrame { .. }), "{e:?}");
    assert!(msg.contains("masks/00001.png"), "{msg}");
}

#[test]
fn frames_at_another_resolution_than_objects_toml() {
    let dir = saved(1);
    let toml_path = dir.path().join("objects.toml");
    let text = std::fs::read_to_string(&toml_path).unwrap();
    std::fs::write(&toml_path, text.replace("width = 24", "width = 32")).unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::Resolution { .. }), "{e:?}");
    assert!(
        msg.contains("frames/00000.png") && msg.contains("32x18"),
        "{msg}"
    );
}

#[test]
fn bad_objects_toml() {
    let dir = saved(1);
    let toml_path = dir.path().join("objects.toml");
    std::fs::write(&toml_path, "names = []\nwidth = 24\nheight = 18\n").unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::NoNames { .. }), "{e:?}");
    assert!(msg.contains("objects.toml"), "{msg}");

    std::fs::write(&toml_path, "names = [\"a\"]\nwidht = 24\n").unwrap();
    let (e, msg) = err_of(dir.path());
    assert!(matches!(e, AnnotationError::Toml { .. }), "{e:?}");
    assert!(
        msg.contains("objects.toml") && msg.contains("widht"),
        "{msg}"
    );
}
