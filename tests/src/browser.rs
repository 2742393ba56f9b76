//! A headless Chromium driven over WebDriver, for end-to-end tests of the browser console: start it
//! with [`Browser::start`], point it at a [`crate::Server`], and click, type, wait and read as a user
//! would. Failed waits leave a screenshot in the artifacts folder, and [`Browser::console_errors`]
//! reads the page's console so a test can insist that a page logs no errors.
//!
//! Needs Debian's `chromium` and `chromium-driver` (or `CHROMIUM` / `CHROMEDRIVER` pointing at
//! others). Without them the tests are skipped, except under `CI`, where they fail.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::elements::Element;
use fantoccini::wd::WebDriverCompatibleCommand;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{Value, json};

/// How long [`Browser::click`], [`Browser::fill`] and [`Browser::text`] wait for their element.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// A WebDriver session in a headless Chromium, with the chromedriver that serves it.
///
/// Chromedriver runs in a process group of its own, which Chromium joins; dropping the `Browser`
/// (also while a failed test unwinds) ends that whole group, and so does a watchdog if the test
/// process dies without unwinding. [`Browser::close`] first ends the session politely.
pub struct Browser {
    client: Client,
    driver: Child,
    /// `sh` waiting for its stdin to close, then ending the driver's process group.
    watchdog: Option<Child>,
    artifacts: PathBuf,
    /// Chromium's profile and `TMPDIR`, so that what it leaves behind when killed goes with it.
    _scratch: tempfile::TempDir,
}

/// The password [`Browser::sign_in`] gives the first admin.
pub const ADMIN_PASSWORD: &str = "browser-admin-1";

impl Browser {
    /// Starts chromedriver on a free port and opens a session in a fresh headless Chromium.
    ///
    /// Returns `None` (after saying why) when chromedriver or Chromium is not installed, so the
    /// caller can skip its test; panics instead when the environment variable `CI` is set.
    pub async fn start() -> Option<Browser> {
        let (driver_path, chromium) = match (find_chromedriver(), find_chromium()) {
            (Ok(driver), Ok(chromium)) => (driver, chromium),
            (driver, chromium) => {
                let missing: Vec<String> = [driver.err(), chromium.err()].into_iter().flatten().collect();
                let missing = missing.join("; ");
                if std::env::var_os("CI").is_some_and(|v| !v.is_empty()) {
                    panic!(
                        "{missing}. CI needs Debian's chromium and chromium-driver: \
                         apt-get install chromium chromium-driver"
                    );
                }
                eprintln!(
                    "SKIPPED browser test: {missing} (apt-get install chromium chromium-driver, \
                     or set CHROMEDRIVER / CHROMIUM)"
                );
                return None;
            }
        };

        let port =
            std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free local port").port();
        let scratch = tempfile::tempdir().expect("a temp dir for Chromium");
        let (profile, tmp) = (scratch.path().join("profile"), scratch.path().join("tmp"));
        std::fs::create_dir(&tmp).expect("a TMPDIR for Chromium");
        let mut driver = {
            use std::os::unix::process::CommandExt;
            Command::new(&driver_path)
                .arg(format!("--port={port}"))
                .env("TMPDIR", &tmp)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .process_group(0)
                .spawn()
                .unwrap_or_else(|e| panic!("{} does not start: {e}", driver_path.display()))
        };
        // Should anything below panic, dropping the watchdog closes its stdin, which ends the driver.
        let watchdog = spawn_watchdog(driver.id());
        let webdriver = format!("http://127.0.0.1:{port}");
        wait_until_ready(&webdriver, &mut driver).await;

        let mut args: Vec<Value> = [
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--disable-background-networking",
            "--disable-component-update",
            "--no-first-run",
            "--window-size=1440,900",
        ]
        .into_iter()
        .map(Value::from)
        .collect();
        args.push(format!("--user-data-dir={}", profile.display()).into());
        let capabilities = json!({
            "goog:chromeOptions": { "binary": chromium, "args": args },
            "goog:loggingPrefs": { "browser": "ALL" },
        });
        let Value::Object(capabilities) = capabilities else { unreachable!() };
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        let client = match ClientBuilder::new(connector).capabilities(capabilities).connect(&webdriver).await {
            Ok(client) => client,
            Err(e) => panic!("chromedriver at {webdriver} would not open a Chromium session: {e}"),
        };
        Some(Browser { client, driver, watchdog: Some(watchdog), artifacts: artifacts_dir(), _scratch: scratch })
    }

    /// The underlying WebDriver client, for whatever the helpers here do not cover.
    /// Signs in as the server's first admin with the one-time link it printed, and sets the password
    /// ([`ADMIN_PASSWORD`]) the console then asks for, as a technician does on a fresh install; the
    /// session cookie then carries every page.
    pub async fn sign_in(&self, server: &crate::Server) {
        self.goto(&server.sign_in_url()).await;
        let signed_in = "location.pathname === '/' && !!document.querySelector('#who')";
        self.wait_until("signed in by the one-time link", signed_in, Duration::from_secs(10)).await;
        self.wait_for("#set-password", Duration::from_secs(10)).await;
        self.fill("#set-password-new", ADMIN_PASSWORD).await;
        self.fill("#set-password-again", ADMIN_PASSWORD).await;
        self.click("#set-password-submit").await;
        let set = "!document.querySelector('#set-password')";
        self.wait_until("the password the console asked for is set", set, Duration::from_secs(10)).await;
    }

    pub fn client(&self) -> &Client {
        &self.client
    }

    /// Navigates to `url` and waits for the page to load.
    pub async fn goto(&self, url: &str) {
        self.client.goto(url).await.unwrap_or_else(|e| panic!("cannot open {url}: {e}"));
    }

    /// Runs `js` as a function body in the page (so it says `return ...`) and gives its result.
    pub async fn eval(&self, js: &str) -> Value {
        self.client.execute(js, vec![]).await.unwrap_or_else(|e| panic!("script failed: {e}\n{js}"))
    }

    /// Evaluates the JavaScript expression `js_predicate` every 100 ms until it is truthy and
    /// returns that value. After `timeout`, takes a screenshot and panics naming `what`, the last
    /// value (or script error) and the page's URL. Script errors count as "not yet", so the
    /// expression may touch elements that do not exist yet.
    pub async fn wait_until(&self, what: &str, js_predicate: &str, timeout: Duration) -> Value {
        let script = format!("return ({js_predicate});");
        let deadline = Instant::now() + timeout;
        loop {
            let last = match self.client.execute(&script, vec![]).await {
                Ok(value) if truthy(&value) => return value,
                Ok(value) => value.to_string(),
                Err(e) => format!("script error: {e}"),
            };
            if Instant::now() >= deadline {
                self.fail(what, &format!("`{js_predicate}` was still {last}"), timeout).await;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Waits until an element matches `css` and is displayed, and returns it; on timeout, as
    /// [`Browser::wait_until`].
    pub async fn wait_for(&self, css: &str, timeout: Duration) -> Element {
        let deadline = Instant::now() + timeout;
        loop {
            let last = match self.client.find(Locator::Css(css)).await {
                Ok(element) => match element.is_displayed().await {
                    Ok(true) => return element,
                    Ok(false) => "present but not displayed".to_string(),
                    Err(e) => format!("error asking whether it is displayed: {e}"),
                },
                Err(e) => format!("not found ({e})"),
            };
            if Instant::now() >= deadline {
                self.fail(&format!("element {css}"), &last, timeout).await;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Clicks the element `css`, once it is displayed.
    pub async fn click(&self, css: &str) {
        let element = self.wait_for(css, DEFAULT_TIMEOUT).await;
        element.click().await.unwrap_or_else(|e| panic!("cannot click {css}: {e}"));
    }

    /// Replaces the contents of the input `css` with `text`, typed key by key.
    pub async fn fill(&self, css: &str, text: &str) {
        let element = self.wait_for(css, DEFAULT_TIMEOUT).await;
        element.clear().await.unwrap_or_else(|e| panic!("cannot clear {css}: {e}"));
        element.send_keys(text).await.unwrap_or_else(|e| panic!("cannot type into {css}: {e}"));
    }

    /// The rendered text of the element `css`, once it is displayed.
    pub async fn text(&self, css: &str) -> String {
        let element = self.wait_for(css, DEFAULT_TIMEOUT).await;
        element.text().await.unwrap_or_else(|e| panic!("cannot read the text of {css}: {e}"))
    }

    /// Saves a PNG of the window as `<artifacts>/<name>.png` and returns its path. The folder is
    /// `MUSCLE_LAB_ARTIFACTS` if set, else `browser-artifacts` in the cargo target folder.
    pub async fn screenshot(&self, name: &str) -> PathBuf {
        let path = self.try_screenshot(name).await.unwrap_or_else(|e| panic!("{e}"));
        eprintln!("screenshot: {}", path.display());
        path
    }

    async fn try_screenshot(&self, name: &str) -> Result<PathBuf, String> {
        let png = self.client.screenshot().await.map_err(|e| format!("cannot take screenshot {name}: {e}"))?;
        std::fs::create_dir_all(&self.artifacts)
            .map_err(|e| format!("cannot create {}: {e}", self.artifacts.display()))?;
        let path = self.artifacts.join(format!("{}.png", sanitize(name)));
        std::fs::write(&path, png).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        Ok(path)
    }

    /// The console's errors (level SEVERE: `console.error`, uncaught exceptions, failed requests)
    /// logged since the previous call, except the 404 for a missing favicon.ico.
    ///
    /// Reads chromedriver's log of the browser (the `goog:loggingPrefs` capability), through the
    /// legacy `POST /session/{id}/se/log` endpoint, which also empties it.
    pub async fn console_errors(&self) -> Vec<String> {
        let entries = self.client.issue_cmd(BrowserLog).await.unwrap_or_else(|e| {
            panic!("chromedriver would not give the browser's console log (POST /session/{{id}}/se/log): {e}")
        });
        let Value::Array(entries) = entries else { panic!("the browser log is not a list: {entries}") };
        entries
            .iter()
            .filter(|entry| entry["level"] == "SEVERE")
            .map(|entry| entry["message"].as_str().map_or_else(|| entry.to_string(), str::to_string))
            .filter(|message| !message.contains("favicon.ico"))
            .collect()
    }

    /// Ends the session (chromedriver then quits Chromium) and stops chromedriver.
    pub async fn close(self) {
        if let Err(e) = self.client.clone().close().await {
            eprintln!("ending the WebDriver session failed ({e}); killing chromedriver's process group instead");
        }
        // Drop ends the process group, taking any Chromium process that outlived the session.
    }

    /// Screenshot (if the browser still can), then panic: what a failed wait leaves behind.
    async fn fail(&self, what: &str, last: &str, timeout: Duration) -> ! {
        let url = match self.client.current_url().await {
            Ok(url) => url.to_string(),
            Err(e) => format!("unknown ({e})"),
        };
        let shot = match self.try_screenshot(&format!("timeout-{what}")).await {
            Ok(path) => path.display().to_string(),
            Err(e) => format!("none: {e}"),
        };
        panic!("timed out after {timeout:?} waiting for {what}: {last}\n  at {url}\n  screenshot: {shot}");
    }
}

impl Drop for Browser {
    /// Closes the watchdog's stdin so that it ends chromedriver's process group, and waits (up to
    /// 3 s) until no process of the group is left, so that the scratch folder can go.
    fn drop(&mut self) {
        let Some(mut watchdog) = self.watchdog.take() else { return };
        drop(watchdog.stdin.take());
        let _ = self.driver.wait();
        let deadline = Instant::now() + Duration::from_secs(3);
        while live_processes_in_group(self.driver.id()) > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        // The watchdog sleeps 2 s before its SIGKILL, in case something ignored SIGTERM.
        std::thread::spawn(move || watchdog.wait());
    }
}

/// How many processes of process group `pgid` are alive (zombies don't count), from `/proc`.
fn live_processes_in_group(pgid: u32) -> usize {
    let Ok(entries) = std::fs::read_dir("/proc") else { return 0 };
    let pgid = pgid.to_string();
    entries
        .flatten()
        .filter(|entry| entry.file_name().to_str().is_some_and(|name| name.bytes().all(|b| b.is_ascii_digit())))
        .filter_map(|entry| std::fs::read_to_string(entry.path().join("stat")).ok())
        .filter(|stat| {
            // "pid (comm) state ppid pgrp ...", where comm may contain anything, even ") ".
            let fields: Vec<&str> = stat.rsplit_once(')').map_or(vec![], |(_, rest)| rest.split_whitespace().collect());
            matches!(fields.as_slice(), [state, _ppid, pgrp, ..] if *pgrp == pgid && !matches!(*state, "Z" | "X"))
        })
        .count()
}

/// A shell that waits for its stdin to reach end of file (when the `Browser` drops it, or when the
/// test process dies however it dies), then terminates process group `pgid` and, two seconds later,
/// kills whatever is left of it. It ignores the signals a terminal's Ctrl-C or hang-up send.
fn spawn_watchdog(pgid: u32) -> Child {
    const SCRIPT: &str = r#"trap '' INT HUP TERM QUIT
cat >/dev/null
kill -TERM "-$1" 2>/dev/null || exit 0
sleep 2
kill -KILL "-$1" 2>/dev/null
exit 0"#;
    Command::new("sh")
        .args(["-c", SCRIPT, "browser-watchdog"])
        .arg(pgid.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("sh starts")
}

/// Polls chromedriver's `/status` until it says it is ready; panics after 20 s or if it exits.
async fn wait_until_ready(webdriver: &str, driver: &mut Child) {
    let http = reqwest::Client::builder().timeout(Duration::from_secs(2)).build().expect("an HTTP client");
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let last = match http.get(format!("{webdriver}/status")).send().await {
            Ok(response) => match response.json::<Value>().await {
                Ok(status) if status["value"]["ready"] == true => return,
                Ok(status) => status.to_string(),
                Err(e) => e.to_string(),
            },
            Err(e) => e.to_string(),
        };
        if let Ok(Some(status)) = driver.try_wait() {
            panic!("chromedriver exited ({status}) before it was ready: {last}");
        }
        assert!(Instant::now() < deadline, "chromedriver at {webdriver} not ready after 20 s: {last}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// `CHROMEDRIVER`, else `/usr/bin/chromedriver`, else `chromedriver` on `PATH`.
fn find_chromedriver() -> Result<PathBuf, String> {
    if let Some(path) = std::env::var_os("CHROMEDRIVER") {
        return existing(PathBuf::from(path), "CHROMEDRIVER");
    }
    let default = PathBuf::from("/usr/bin/chromedriver");
    if default.is_file() {
        return Ok(default);
    }
    std::env::var_os("PATH")
        .iter()
        .flat_map(std::env::split_paths)
        .map(|dir| dir.join("chromedriver"))
        .find(|path| path.is_file())
        .ok_or_else(|| "no chromedriver (not in /usr/bin nor on PATH, and CHROMEDRIVER is unset)".to_string())
}

/// `CHROMIUM`, else `/usr/bin/chromium`.
fn find_chromium() -> Result<PathBuf, String> {
    match std::env::var_os("CHROMIUM") {
        Some(path) => existing(PathBuf::from(path), "CHROMIUM"),
        None => existing(PathBuf::from("/usr/bin/chromium"), "the default browser"),
    }
}

fn existing(path: PathBuf, what: &str) -> Result<PathBuf, String> {
    if path.is_file() { Ok(path) } else { Err(format!("{what} {} does not exist", path.display())) }
}

/// `MUSCLE_LAB_ARTIFACTS`, else `browser-artifacts` in the cargo target folder.
fn artifacts_dir() -> PathBuf {
    match std::env::var_os("MUSCLE_LAB_ARTIFACTS") {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => crate::target_dir().join("browser-artifacts"),
    }
}

/// JavaScript's truthiness, for values that came back as JSON (NaN arrives as null).
fn truthy(value: &Value) -> bool {
    match value {
        Value::Null => false,
        Value::Bool(b) => *b,
        Value::Number(n) => n.as_f64() != Some(0.0),
        Value::String(s) => !s.is_empty(),
        Value::Array(_) | Value::Object(_) => true,
    }
}

/// `name` as a file name: letters, digits, `-`, `_` and `.` kept, anything else a `-`.
fn sanitize(name: &str) -> String {
    let name: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '-' }).collect();
    let name = name.trim_matches(|c| c == '-' || c == '.');
    if name.is_empty() { "screenshot".to_string() } else { name.chars().take(100).collect() }
}

/// chromedriver's legacy "get log" command for the `browser` log, which it still serves in W3C mode
/// at `POST /session/{id}/se/log`.
#[derive(Debug)]
struct BrowserLog;

impl WebDriverCompatibleCommand for BrowserLog {
    fn endpoint(&self, base_url: &url::Url, session_id: Option<&str>) -> Result<url::Url, url::ParseError> {
        base_url.join(&format!("session/{}/se/log", session_id.unwrap_or_default()))
    }

    fn method_and_body(&self, _request_url: &url::Url) -> (http::Method, Option<String>) {
        (http::Method::POST, Some(json!({ "type": "browser" }).to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truthiness_follows_javascript() {
        for falsy in [json!(null), json!(false), json!(0), json!(0.0), json!("")] {
            assert!(!truthy(&falsy), "{falsy}");
        }
        for truthy_value in [json!(true), json!(1), json!(-0.5), json!("0"), json!([]), json!({})] {
            assert!(truthy(&truthy_value), "{truthy_value}");
        }
    }

    #[test]
    fn screenshot_names_are_safe_file_names() {
        assert_eq!(sanitize("timeout-element #runs > tr.done"), "timeout-element--runs---tr.done");
        assert_eq!(sanitize("../../etc/passwd"), "etc-passwd");
        assert_eq!(sanitize("…"), "screenshot");
    }
}
