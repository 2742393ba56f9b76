//! Links libcomedi (Debian's `libcomedi-dev`) when the `comedi` feature is on; nothing otherwise.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_COMEDI").is_some() {
        println!("cargo:rustc-link-lib=comedi");
    }
}
