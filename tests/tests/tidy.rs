//! Conventions checked by `cargo test` rather than by memory: module docs, the architecture map,
//! rt-core's dependency invariant, and the console's scripts.

use std::path::Path;

use system_tests::workspace_root;

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn every_source_file_starts_with_a_module_doc() {
    let mut files = Vec::new();
    for dir in [
        "rt-core/src",
        "rt-core/tests",
        "rt-core/benches",
        "server/src",
        "tests/src",
        "tests/tests",
        "fuzz/fuzz_targets",
    ] {
        rust_files(&workspace_root().join(dir), &mut files);
    }
    assert!(files.len() > 10);
    let missing: Vec<_> =
        files.iter().filter(|f| !std::fs::read_to_string(f).unwrap().trim_start().starts_with("//!")).collect();
    assert!(missing.is_empty(), "files without a //! doc: {missing:?}");
}

#[test]
fn architecture_names_every_rt_core_module_and_workspace_member() {
    let arch = std::fs::read_to_string(workspace_root().join("ARCHITECTURE.md")).unwrap();
    let mut files = Vec::new();
    rust_files(&workspace_root().join("rt-core/src"), &mut files);
    rust_files(&workspace_root().join("server/src"), &mut files);
    for f in files {
        let stem = f.file_stem().unwrap().to_str().unwrap();
        let name = match stem {
            "lib" if f.starts_with(workspace_root().join("rt-core")) => continue,
            "lib" => "lib.rs".to_string(),
            "main" => "main.rs".to_string(),
            "mod" => f.parent().unwrap().file_name().unwrap().to_str().unwrap().to_string(),
            s => s.to_string(),
        };
        assert!(
            arch.contains(&format!("`{name}`")) || arch.contains(&format!("::{name}`")),
            "ARCHITECTURE.md does not name {name}"
        );
    }
    for member in ["rt-core/", "tests/", "server/", "web/", "migrations/"] {
        assert!(arch.contains(&format!("`{member}`")), "ARCHITECTURE.md does not name {member}");
    }
}

#[test]
fn rt_core_depends_on_no_async_http_sql_or_mcap_crate() {
    let manifest = std::fs::read_to_string(workspace_root().join("rt-core/Cargo.toml")).unwrap();
    let deps = manifest.split("[dependencies]").nth(1).unwrap().split("\n[").next().unwrap();
    for forbidden in ["tokio", "axum", "hyper", "sqlx", "mcap", "reqwest", "tower", "async-std"] {
        assert!(!deps.lines().any(|l| l.trim_start().starts_with(forbidden)), "rt-core depends on {forbidden}");
    }
}

/// The console's scripts follow the same rule (a leading `//` comment saying what the file is for),
/// every script a template loads exists, and no third-party code sits in `web/static/js` (npm
/// brings it: see `web/package.json`).
#[test]
fn every_console_script_says_what_it_is_for_and_every_loaded_one_exists() {
    let js = workspace_root().join("web/static/js");
    let mut scripts = Vec::new();
    for entry in std::fs::read_dir(&js).unwrap() {
        let path = entry.unwrap().path();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("// "), "{} does not start with a comment saying what it is for", path.display());
        assert!(
            !text.contains("@license") && !text.contains("uPlot.js"),
            "{} looks like vendored code",
            path.display()
        );
        scripts.push(path.file_name().unwrap().to_string_lossy().to_string());
    }
    assert!(scripts.len() >= 8, "{scripts:?}");
    for entry in std::fs::read_dir(workspace_root().join("web/templates")).unwrap() {
        let text = std::fs::read_to_string(entry.unwrap().path()).unwrap();
        // Pages load the embedded bundle (`muscle_lab::assets`), never a path of the build tree.
        assert!(!text.contains("\"/static/") && !text.contains("\"/vendor/"), "a template loads an unhashed path");
        const PREFIX: &str = "src=\"{{ crate::assets::base() }}/js/";
        for (i, _) in text.match_indices(PREFIX) {
            let name = text[i + PREFIX.len()..].split('"').next().unwrap();
            assert!(scripts.iter().any(|s| s == name), "a template loads missing js/{name}");
        }
        let loads = text.match_indices(PREFIX).count();
        assert!(loads > 0 || !text.contains("<script type=\"module\""), "a template loads a script another way");
    }
}
