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

/// The Foxglove protocol crate says what goes on the wire and nothing else: serde, and no crate
/// that does I/O or knows the server.
#[test]
fn the_foxglove_protocol_crate_depends_on_serde_alone() {
    let manifest = std::fs::read_to_string(workspace_root().join("foxglove-ws/Cargo.toml")).unwrap();
    let deps = manifest.split("[dependencies]").nth(1).unwrap().split("\n[").next().unwrap();
    let names: Vec<&str> =
        deps.lines().filter_map(|l| l.split(['.', ' ', '=']).next()).filter(|n| !n.is_empty()).collect();
    assert_eq!(names, ["serde", "serde_json", "thiserror"], "foxglove-ws's dependencies");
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

/// The server's top-level modules (a file or folder of `server/src`, the crate root aside) and the
/// ones each names as `crate::NAME` outside its tests and comments.
fn server_module_graph() -> std::collections::BTreeMap<String, std::collections::BTreeSet<String>> {
    use std::collections::{BTreeMap, BTreeSet};
    let src = workspace_root().join("server/src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let top = |path: &Path| -> String {
        let relative = path.strip_prefix(&src).expect("under server/src");
        let first = relative.components().next().expect("a component").as_os_str().to_string_lossy();
        first.trim_end_matches(".rs").to_string()
    };
    let modules: BTreeSet<String> = files.iter().map(|f| top(f)).filter(|m| m != "lib" && m != "main").collect();
    let mut graph: BTreeMap<String, BTreeSet<String>> = modules.iter().map(|m| (m.clone(), BTreeSet::new())).collect();
    for file in &files {
        let module = top(file);
        if !modules.contains(&module) {
            continue;
        }
        let text = std::fs::read_to_string(file).unwrap();
        let code = text.split("#[cfg(test)]").next().unwrap_or_default();
        let code: String =
            code.lines().map(|l| l.split("//").next().unwrap_or_default()).collect::<Vec<_>>().join("\n");
        let mut named = Vec::new();
        for (i, _) in code.match_indices("crate::") {
            let rest = &code[i + "crate::".len()..];
            if let Some(group) = rest.strip_prefix('{') {
                // `use crate::{a::B, c}`: the first name of each path in the group.
                let group = &group[..group.find('}').unwrap_or(group.len())];
                named.extend(group.split(',').map(|p| p.trim().split("::").next().unwrap_or_default().to_string()));
                continue;
            }
            let name: String = rest.chars().take_while(|c| c.is_ascii_lowercase() || *c == '_').collect();
            // `crate::api()` and `crate::AppState` are the crate root's, not a module's.
            if rest[name.len()..].starts_with("::") {
                named.push(name);
            }
        }
        for name in named {
            if name != module && modules.contains(&name) {
                graph.get_mut(&module).expect("a module").insert(name);
            }
        }
    }
    graph
}

/// The layering of the server is a DAG: no module depends, through any chain, on one that depends
/// on it (the crate root, with `AppState` and the router, is the only thing that knows them all).
#[test]
fn the_servers_modules_import_no_cycle() {
    let graph = server_module_graph();
    // Depth-first search with a path: a back edge is a cycle.
    fn visit(
        m: &str,
        graph: &std::collections::BTreeMap<String, std::collections::BTreeSet<String>>,
        done: &mut std::collections::BTreeSet<String>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut cycle = path[i..].to_vec();
            cycle.push(m.to_string());
            return Some(cycle);
        }
        if done.contains(m) {
            return None;
        }
        path.push(m.to_string());
        for next in &graph[m] {
            if let Some(cycle) = visit(next, graph, done, path) {
                return Some(cycle);
            }
        }
        path.pop();
        done.insert(m.to_string());
        None
    }
    let mut done = std::collections::BTreeSet::new();
    for module in graph.keys() {
        if let Some(cycle) = visit(module, &graph, &mut done, &mut Vec::new()) {
            panic!("server modules import each other in a cycle: {}", cycle.join(" -> "));
        }
    }
    // The check sees what it should: the API builds on the HTTP edge, and the edge on none of the API.
    assert!(graph["api"].contains("http") && !graph["http"].contains("api"), "{graph:?}");
}

/// Every constant ARCHITECTURE.md names (`` `MAX_CLIENTS` ``, `` `live::MAX_CLIENTS` ``) is a
/// constant of the code, so the document names what the code uses rather than restating numbers
/// that drift.
#[test]
fn every_constant_the_architecture_names_exists() {
    let root = workspace_root();
    let text = std::fs::read_to_string(root.join("ARCHITECTURE.md")).unwrap();
    let mut sources = String::new();
    for dir in ["server/src", "rt-core/src"] {
        let mut files = Vec::new();
        rust_files(&root.join(dir), &mut files);
        for file in files {
            sources.push_str(&std::fs::read_to_string(file).unwrap());
        }
    }
    let mut named = Vec::new();
    for quoted in text.split('`').skip(1).step_by(2) {
        let last = quoted.rsplit("::").next().unwrap_or_default();
        let looks_constant = last.len() >= 4
            && last.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
            && last.contains('_');
        if looks_constant {
            named.push(last.to_string());
        }
    }
    assert!(named.len() >= 20, "the architecture names its limits by their constants: {named:?}");
    // Names that are not the code's constants: an environment variable, SQLite's result codes.
    let not_ours = ["MUSCLE_LAB_GIT_COMMIT", "SQLITE_CORRUPT", "SQLITE_NOTADB"];
    let missing: Vec<&String> =
        named.iter().filter(|n| !not_ours.contains(&n.as_str()) && !sources.contains(&format!("const {n}:"))).collect();
    assert!(
        missing.is_empty(),
        "ARCHITECTURE.md names constants the code does not have (a renamed or removed constant: name the new one): {missing:?}"
    );
}
