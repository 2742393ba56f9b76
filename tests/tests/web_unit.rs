//! The console's JavaScript unit tests (`web/test/*.test.mjs`, node's built-in test runner), so
//! `cargo test --workspace` runs them: the contract parsing, formatting, plotting and form logic
//! of `web/static/js`, without a browser. The real server's OpenAPI document is saved for them
//! (`MUSCLE_LAB_OPENAPI`), so the contract accessors are checked on what the server publishes too.

use std::process::Command;

use system_tests::{Server, workspace_root};

/// `node --version`, or None when node is not installed.
fn node_version() -> Option<String> {
    let out = Command::new("node").arg("--version").output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

#[tokio::test]
async fn the_consoles_javascript_unit_tests_pass_under_node() {
    let Some(version) = node_version() else {
        if std::env::var_os("CI").is_some_and(|v| !v.is_empty()) {
            panic!("node is not installed; CI needs it for the console's unit tests (apt-get install nodejs npm)");
        }
        eprintln!("SKIPPED web unit tests: node is not installed (apt-get install nodejs)");
        return;
    };
    eprintln!("node {version}");

    let server = Server::start();
    let response = reqwest::get(server.url("/api/v1/openapi.json")).await.expect("the server answers");
    assert_eq!(response.status(), reqwest::StatusCode::OK, "the contract is public");
    let document = response.text().await.expect("the document");
    let scratch = tempfile::tempdir().expect("a temp dir");
    let saved = scratch.path().join("openapi.json");
    std::fs::write(&saved, document).expect("the document saved");

    let output = Command::new("node")
        .args(["--test", "web/test/"])
        .env("MUSCLE_LAB_OPENAPI", &saved)
        .current_dir(workspace_root())
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "node's tests failed ({}):\n{stdout}\n{stderr}", output.status);
    // Every test ran, the real document's too (node prints `# skip N`).
    assert!(stdout.contains("# fail 0"), "{stdout}");
    assert!(stdout.contains("# skipped 0"), "no test was skipped with the real document saved:\n{stdout}");
}
