use std::path::{Path, PathBuf};

fn main() {
    // ale-sys builds ALE's C++ core as a static library but does not declare its runtime
    // dependencies; without these the final link fails on libstdc++ symbols and zlib's inflate.
    if std::env::var_os("CARGO_FEATURE_ATARI").is_some() {
        println!("cargo:rustc-link-lib=stdc++");
        println!("cargo:rustc-link-lib=z");
    }
    println!("cargo:rerun-if-changed=build.rs");
    embed_configs();
    embed_annotations();
}

/// Ships the annotation sets the configs name (`annotations/<domain>/<task>/`: `objects.toml`,
/// `frames/`, `masks/`; the overlays are for people, not for loading), so a shipped config
/// works after `cargo install` without the checkout.
fn embed_annotations() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("annotations");
    println!("cargo:rerun-if-changed={}", root.display());
    let mut files = Vec::new();
    collect_all(&root, &mut files);
    files.sort();
    let mut out = String::from("&[\n");
    for file in &files {
        let name = file
            .strip_prefix(&root)
            .unwrap()
            .to_string_lossy()
            .replace('\\', "/");
        let parts: Vec<&str> = name.split('/').collect();
        let wanted = match parts.as_slice() {
            [_, _, "objects.toml"] => true,
            [_, _, "frames" | "masks", _] => name.ends_with(".png"),
            _ => false,
        };
        if wanted {
            println!("cargo:rerun-if-changed={}", file.display());
            out.push_str(&format!(
                "    ({name:?}, include_bytes!({:?})),\n",
                file.display().to_string()
            ));
        }
    }
    out.push(']');
    let dest = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("embedded_annotations.rs");
    std::fs::write(dest, out).unwrap();
}

fn collect_all(dir: &Path, files: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            println!("cargo:rerun-if-changed={}", path.display());
            collect_all(&path, files);
        } else {
            files.push(path);
        }
    }
}

/// Ships every `configs/**/*.toml` inside the binary, so `--config atari/pong.toml` works after
/// `cargo install` from any directory.
fn embed_configs() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("configs");
    println!("cargo:rerun-if-changed={}", root.display());
    let mut files = Vec::new();
    collect(&root, &mut files);
    files.sort();
    let mut out = String::from("&[\n");
    for file in &files {
        println!("cargo:rerun-if-changed={}", file.display());
        let name = file
            .strip_prefix(&root)
            .unwrap()
            .to_string_lossy()
            .replace('\\', "/");
        out.push_str(&format!(
            "    ({name:?}, include_str!({:?})),\n",
            file.display().to_string()
        ));
    }
    out.push(']');
    let dest = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("embedded_configs.rs");
    std::fs::write(dest, out).unwrap();
}

fn collect(dir: &Path, files: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            println!("cargo:rerun-if-changed={}", path.display());
            collect(&path, files);
        } else if path.extension().is_some_and(|e| e == "toml") {
            files.push(path);
        }
    }
}
