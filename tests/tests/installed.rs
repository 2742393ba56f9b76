//! The binaries as a lab installs them: copied off the build tree (or installed by `cargo install`,
//! when `.ci/run` gives their folder in `MUSCLE_LAB_INSTALL_BIN`), started from an empty folder with
//! the source tree out of reach (a tmpfs mounted over it in a mount namespace of their own), must
//! serve the whole console — pages, scripts, stylesheet, uPlot — and run the rig.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use system_tests::browser::Browser;
use system_tests::{Server, binary, create_token_with, workspace_root};

/// The folder holding the installed `muscle-lab` and `rt-core`: `MUSCLE_LAB_INSTALL_BIN`, else
/// copies of the built ones in `scratch` (what `cargo install` does, minus the build).
fn installed_bin(scratch: &Path) -> PathBuf {
    if let Some(dir) = std::env::var_os("MUSCLE_LAB_INSTALL_BIN") {
        return PathBuf::from(dir);
    }
    let bin = scratch.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    for name in ["muscle-lab", "rt-core"] {
        std::fs::copy(binary(name), bin.join(name)).unwrap();
    }
    bin
}

/// Whether this process may hide the source tree from a child (root, with util-linux's `unshare`).
fn can_hide_the_source_tree() -> bool {
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let ok = root
        && Command::new("unshare")
            .args(["--mount", "--propagation", "private", "--", "true"])
            .status()
            .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("CI").is_none_or(|v| v.is_empty()),
            "CI runs as root with util-linux: the source tree must be hidden from the installed binary"
        );
        eprintln!("NOTE: not root (or no unshare): the installed binary runs with the source tree in reach");
    }
    ok
}

/// `program args…`, run from `cwd`, in a mount namespace where the workspace (source, `web/`,
/// `target/`) is an empty tmpfs when `hide` is set.
fn command(program: &Path, args: &[&str], cwd: &Path, hide: bool) -> Command {
    let mut command = if hide {
        let mut c = Command::new("unshare");
        c.args(["--mount", "--propagation", "private", "--", "sh", "-c"])
            .arg(r#"mount -t tmpfs -o size=1m,mode=0555 tmpfs "$0" && exec "$@""#)
            .arg(workspace_root())
            .arg(program);
        c
    } else {
        Command::new(program)
    };
    command.args(args).current_dir(cwd).env("RUST_LOG", "warn");
    command
}

#[tokio::test]
async fn the_installed_binaries_serve_the_whole_console_with_the_source_tree_out_of_reach() {
    let scratch = tempfile::tempdir().unwrap();
    let bin = installed_bin(scratch.path());
    let (muscle_lab, rt_core) = (bin.join("muscle-lab"), bin.join("rt-core"));
    let cwd = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    let hide = can_hide_the_source_tree();

    // Both say what they are, with the commit they were built from.
    for program in [&muscle_lab, &rt_core] {
        let out = command(program, &["--version"], cwd.path(), hide).output().unwrap();
        let said = String::from_utf8_lossy(&out.stdout);
        let name = program.file_name().unwrap().to_string_lossy();
        assert!(said.starts_with(&format!("{name} {} (commit ", env!("CARGO_PKG_VERSION"))), "{said}");
    }
    if hide {
        // The namespace really hides the tree: the installed binary cannot see its own sources.
        let out =
            command(Path::new("/bin/ls"), &[workspace_root().to_str().unwrap()], cwd.path(), true).output().unwrap();
        assert!(out.status.success() && out.stdout.is_empty(), "{}", String::from_utf8_lossy(&out.stdout));
    }

    let token = create_token_with(&muscle_lab, data.path(), "installed", "admin");
    let data_dir = data.path().to_str().unwrap();
    let server = Server::from_command(
        command(&muscle_lab, &["--bind", "127.0.0.1:0", "--data-dir", data_dir], cwd.path(), hide),
        data.path(),
        token,
    );
    let http = server.client();
    server.wait_for_rig(&http).await;

    // Every file a page loads is there, typed, and cached for good under the bundle's hash.
    let page = reqwest::get(server.url("/login")).await.unwrap().text().await.unwrap();
    let assets: Vec<&str> =
        page.match_indices("\"/assets/").map(|(i, _)| page[i + 1..].split('"').next().unwrap()).collect();
    assert!(assets.len() >= 4, "the login page loads the bundle: {assets:?}");
    for asset in &assets {
        let response = reqwest::get(server.url(asset)).await.unwrap();
        assert_eq!(response.status(), 200, "{asset}");
        let cache = response.headers()["cache-control"].to_str().unwrap().to_string();
        assert!(cache.contains("immutable") && cache.contains("max-age=31536000"), "{asset}: {cache}");
        let kind = response.headers()["content-type"].to_str().unwrap().to_string();
        let expected = if asset.ends_with(".js") {
            "javascript"
        } else if asset.ends_with(".css") {
            "text/css"
        } else {
            "image/svg"
        };
        assert!(kind.contains(expected), "{asset}: {kind}");
        assert!(!response.bytes().await.unwrap().is_empty(), "{asset}");
    }
    // The unhashed path of earlier releases still answers, revalidated by its ETag.
    let old = reqwest::get(server.url("/static/js/console.js")).await.unwrap();
    assert_eq!(old.headers()["cache-control"], "no-cache");
    let etag = old.headers()["etag"].clone();
    let again = reqwest::Client::new()
        .get(server.url("/static/js/console.js"))
        .header("if-none-match", etag)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 304);
    assert_eq!(reqwest::get(server.url("/assets/x/js/nothing.js")).await.unwrap().status(), 404);

    // A realtime run from the installed server records what produced it.
    let body = serde_json::json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let run = server.run_to_end(&http, body, Duration::from_secs(30)).await;
    assert_eq!(run["software_version"], env!("CARGO_PKG_VERSION"), "{run}");
    let commit = run["git_commit"].as_str().expect("a commit");
    assert!(commit == "unknown" || commit.len() == 40, "{run}");
    assert!(run["core_version"].as_str().unwrap().contains(commit), "{run}");

    // The console works in a browser: its scripts ran (the rig shows connected, the gains are
    // loaded), uPlot drew the plots and the stylesheet applied.
    let Some(browser) = Browser::start().await else { return };
    browser.sign_in(&server).await;
    browser.goto(&server.url("/")).await;
    let live = "document.querySelector('#st-connected').textContent === 'connected' \
                && document.querySelector('#g-kp').value !== '' \
                && typeof uPlot === 'function' && document.querySelectorAll('.uplot').length > 0";
    browser.wait_until("the console's scripts run", live, Duration::from_secs(20)).await;
    let styled = browser
        .eval(
            "return [...document.styleSheets].filter(s => s.href && s.cssRules.length > 0)
               .map(s => new URL(s.href).pathname.split('/').pop())",
        )
        .await;
    assert_eq!(styled, serde_json::json!(["uplot.min.css", "console.css"]), "stylesheets applied");
    browser.screenshot("installed-console").await;
    let errors = browser.console_errors().await;
    assert!(errors.is_empty(), "the installed console logged errors: {errors:#?}");
    browser.close().await;
}

#[tokio::test]
async fn core_bin_runs_the_rigs_with_an_rt_core_found_on_path_and_refuses_a_wrong_one() {
    let scratch = tempfile::tempdir().unwrap();
    let bin = installed_bin(scratch.path());
    let muscle_lab = bin.join("muscle-lab");
    let data = tempfile::tempdir().unwrap();
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());

    let mut wrong = Command::new(&muscle_lab);
    wrong.args(["--bind", "127.0.0.1:0", "--core-bin", "/bin/true", "--data-dir"]).arg(data.path());
    let out = wrong.output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--core-bin /bin/true: expected an `rt-core"), "{stderr}");

    let token = create_token_with(&muscle_lab, data.path(), "core-bin", "admin");
    let mut command = Command::new(&muscle_lab);
    command
        .args(["--bind", "127.0.0.1:0", "--core-bin", "rt-core", "--data-dir"])
        .arg(data.path())
        .env("PATH", path)
        .env("RUST_LOG", "warn");
    let server = Server::from_command(command, data.path(), token);
    let http = server.client();
    let rig = server.wait_for_rig(&http).await;
    // The core is the separate rt-core process, not muscle-lab's own.
    let pid = rig["core_pid"].as_u64().expect("a core pid");
    let exe = std::fs::read_link(format!("/proc/{pid}/exe")).unwrap();
    assert_eq!(exe.file_name().unwrap(), "rt-core", "{}", exe.display());
    assert!(rig["rig"]["core_version"].as_str().unwrap().starts_with(env!("CARGO_PKG_VERSION")), "{rig}");
}

/// Every `--flag` of a command line, for checking it against `muscle-lab --help`.
fn flags(line: &str) -> Vec<String> {
    line.split(|c: char| c.is_whitespace() || c == '"' || c == ',' || c == '[' || c == ']')
        .filter(|w| w.starts_with("--"))
        .map(|w| w.split('=').next().unwrap_or(w).to_string())
        .collect()
}

#[test]
fn the_service_unit_and_the_containerfile_start_the_server_with_flags_it_has() {
    let help = Command::new(binary("muscle-lab")).arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout).to_string();
    let unit = std::fs::read_to_string(workspace_root().join("deploy/muscle-lab.service")).unwrap();
    let exec = unit.lines().find(|l| l.starts_with("ExecStart=")).expect("an ExecStart");
    let containerfile = std::fs::read_to_string(workspace_root().join("Containerfile")).unwrap();
    let entry: String = containerfile
        .lines()
        .filter(|l| l.starts_with("ENTRYPOINT") || l.starts_with("CMD"))
        .collect::<Vec<_>>()
        .join(" ");
    for flag in flags(exec).into_iter().chain(flags(&entry)) {
        assert!(help.contains(&format!("{flag} ")) || help.contains(&format!("{flag}\n")), "muscle-lab has no {flag}");
    }
    // What a rig PC relies on: its own user, its state directory, hardening, real-time limits.
    for setting in [
        "User=muscle-lab",
        "StateDirectory=muscle-lab",
        "ProtectSystem=strict",
        "NoNewPrivileges=yes",
        "LimitRTPRIO=",
        "LimitMEMLOCK=",
        "Restart=on-failure",
        // The first start's one-time sign-in link (stdout) stays out of the journal.
        "StandardOutput=null",
        "--data-dir /var/lib/muscle-lab",
    ] {
        assert!(unit.contains(setting), "the unit lacks {setting}");
    }
    assert!(containerfile.contains("USER muscle-lab") && containerfile.contains("VOLUME /data"));
    for path in ["server", "rt-core"] {
        assert!(containerfile.contains(&format!("--path {path} ")), "the image installs {path}");
    }
    // systemd itself accepts the unit (with ExecStart pointing at a real binary).
    let Ok(out) = Command::new("systemd-analyze").arg("--version").output() else {
        eprintln!("NOTE: no systemd-analyze; the unit was checked by its text only");
        return;
    };
    assert!(out.status.success());
    let dir = tempfile::tempdir().unwrap();
    let local = unit.replace("/usr/local/bin/muscle-lab", binary("muscle-lab").to_str().unwrap());
    let path = dir.path().join("muscle-lab.service");
    std::fs::write(&path, local).unwrap();
    let out = Command::new("systemd-analyze").arg("verify").arg(&path).output().unwrap();
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && !said.contains("muscle-lab.service"), "systemd-analyze verify: {said}");
}
