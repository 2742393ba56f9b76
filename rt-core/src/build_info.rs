//! What this build is: the package version and the git commit it was built from (`build.rs`), for
//! `--version`, the core's hello and every archived run.

/// The package version (the workspace's, shared by `rt-core` and `muscle-lab`).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The full git commit the build came from, or `unknown`.
pub const GIT_COMMIT: &str = env!("MUSCLE_LAB_GIT_COMMIT");

/// `0.1.0 (commit 0123456789ab…)`, what `--version` prints after the program's name.
pub const LONG_VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (commit ", env!("MUSCLE_LAB_GIT_COMMIT"), ")");

/// The SHA-256 of a file's bytes, as 64 lowercase hex digits (a rig file's, in its hello and runs).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_long_version_names_the_version_and_a_commit() {
        assert!(super::LONG_VERSION.starts_with(super::VERSION));
        assert!(super::GIT_COMMIT == "unknown" || super::GIT_COMMIT.chars().all(|c| c.is_ascii_hexdigit()));
        // The well-known digest of "abc".
        assert_eq!(super::sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }
}
