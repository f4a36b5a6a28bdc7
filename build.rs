// ale-sys builds ALE's C++ core as a static library but does not declare its runtime
// dependencies; without these the final link fails on libstdc++ symbols and zlib's inflate.
fn main() {
    println!("cargo:rustc-link-lib=stdc++");
    println!("cargo:rustc-link-lib=z");
    println!("cargo:rerun-if-changed=build.rs");
}
