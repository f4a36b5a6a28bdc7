use std::path::{Path, PathBuf};

fn main() {
    // ale-sys builds ALE's C++ core as a static library but does not declare its runtime
    // dependencies; without these the final link fails on libstdc++ symbols and zlib's inflate.
    if std::env::var_os("CARGO_FEATURE_ATARI").is_some() {
        println!("cargo:rustc-link-lib=stdc++");
        println!("cargo:rustc-link-lib=z");
    }
    println!("cargo:rerun-if-changed=build.rs");
    // Every `configs/**/*.toml`, so `--config atari/pong.toml` works after `cargo install` from
    // any directory.
    embed("configs", "embedded_configs.rs", "include_str", |name| {
        name.ends_with(".toml")
    });
    // `suites/*.toml`, so `octorm suite run smoke.toml` works from any directory too.
    embed("suites", "embedded_suites.rs", "include_str", |name| {
        name.ends_with(".toml")
    });
    // The annotation sets the configs name (`annotations/<domain>/<task>/`: `objects.toml`,
    // `frames/`, `masks/`; the overlays are for people, not for loading), so a shipped config
    // works without the checkout.
    embed(
        "annotations",
        "embedded_annotations.rs",
        "include_bytes",
        |name| {
            let parts: Vec<&str> = name.split('/').collect();
            match parts.as_slice() {
                [_, _, "objects.toml"] => true,
                [_, _, "frames" | "masks", _] => name.ends_with(".png"),
                _ => false,
            }
        },
    );
}

/// Writes `OUT_DIR/out`: a slice of `(path under dir, include_xxx!(file))` for every file under
/// `dir` whose path `keep` takes, sorted by path.
fn embed(dir: &str, out: &str, include: &str, keep: fn(&str) -> bool) {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join(dir);
    println!("cargo:rerun-if-changed={}", root.display());
    let mut files = Vec::new();
    collect(&root, &mut files);
    files.sort();
    let mut text = String::from("&[\n");
    for file in &files {
        let name = file
            .strip_prefix(&root)
            .unwrap()
            .to_string_lossy()
            .replace('\\', "/");
        if keep(&name) {
            println!("cargo:rerun-if-changed={}", file.display());
            text.push_str(&format!(
                "    ({name:?}, {include}!({:?})),\n",
                file.display().to_string()
            ));
        }
    }
    text.push(']');
    let dest = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join(out);
    std::fs::write(dest, text).unwrap();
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
        } else {
            files.push(path);
        }
    }
}
