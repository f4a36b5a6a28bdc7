//! The annotation sets shipped inside the binary: `build.rs` embeds every
//! `annotations/<domain>/<task>/` (`objects.toml`, `frames/`, `masks/`), so the shipped configs
//! work after `cargo install` with the checkout gone. A set is written out the first time it is
//! needed, into the system's temporary directory under a digest of its contents, and loads from
//! there like any other set.

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// `(path under annotations/, contents)` of every shipped file.
static FILES: &[(&str, &[u8])] = include!(concat!(env!("OUT_DIR"), "/embedded_annotations.rs"));

/// The shipped sets, as `domain/task`.
pub fn shipped_sets() -> Vec<&'static str> {
    let mut sets: Vec<&str> = FILES
        .iter()
        .filter_map(|(name, _)| name.strip_suffix("/objects.toml"))
        .collect();
    sets.sort_unstable();
    sets
}

/// The shipped set that `path` names (`annotations/<domain>/<task>`, as the shipped configs
/// write it, or `<domain>/<task>`), written out where it can be loaded; `None` where this binary
/// ships no such set.
pub fn materialise(path: &Path) -> std::io::Result<Option<PathBuf>> {
    let name = path.to_string_lossy().replace('\\', "/");
    let name = name.trim_end_matches('/');
    let set = name.strip_prefix("annotations/").unwrap_or(name);
    let prefix = format!("{set}/");
    let files: Vec<(&str, &[u8])> = FILES
        .iter()
        .filter_map(|(n, bytes)| n.strip_prefix(prefix.as_str()).map(|rest| (rest, *bytes)))
        .collect();
    if !files.iter().any(|(n, _)| *n == "objects.toml") {
        return Ok(None);
    }
    let mut digest = Sha256::new();
    for (n, bytes) in &files {
        digest.update(n.as_bytes());
        digest.update((bytes.len() as u64).to_le_bytes());
        digest.update(bytes);
    }
    let hex: String = digest.finalize()[..6]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let root = std::env::temp_dir().join("octorm-annotations");
    let dir = root.join(format!("{}-{hex}", set.replace('/', "-")));
    if dir.join("objects.toml").is_file() {
        return Ok(Some(dir));
    }
    // Written beside and renamed into place, so a reader never sees half a set (two processes
    // writing the same set at once: one rename wins, the other's copy is removed).
    let tmp = root.join(format!(
        ".{}-{hex}.{}",
        set.replace('/', "-"),
        std::process::id()
    ));
    for (n, bytes) in &files {
        let file = tmp.join(n);
        if let Some(parent) = file.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(&file, bytes)?;
    }
    if std::fs::rename(&tmp, &dir).is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
        if !dir.join("objects.toml").is_file() {
            return Err(std::io::Error::other(format!(
                "cannot write the shipped annotation set {set} to {}",
                dir.display()
            )));
        }
    }
    Ok(Some(dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_set_materialises_and_loads() {
        let sets = shipped_sets();
        assert!(
            sets.contains(&"atari/pong") && sets.contains(&"toy/catch"),
            "{sets:?}"
        );
        for set in ["atari/pong", "toy/catch"] {
            let dir = materialise(&Path::new("annotations").join(set))
                .unwrap()
                .unwrap();
            crate::objects::AnnotationSet::load(&dir).unwrap();
        }
        assert!(
            materialise(Path::new("annotations/atari/nope"))
                .unwrap()
                .is_none()
        );
    }
}
