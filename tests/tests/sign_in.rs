//! Signing in, as its owner and its attackers meet it: `next` never leads off-site, a guesser at
//! another address never locks the owner out, the one-time code stays out of the logs, a user signed
//! in by link is asked to set a password, a new password or a disable ends the user's other
//! sessions, and the command line's `user passwd` and `sign-in-link` beside a running server.

use std::io::{BufRead, Write};
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;

/// A client with its own cookie jar (a browser), never following redirects.
fn browser() -> reqwest::Client {
    reqwest::Client::builder().cookie_store(true).redirect(reqwest::redirect::Policy::none()).build().expect("a client")
}

/// A browser whose connections come from `source` (another loopback address: another machine).
fn browser_from(source: &str) -> reqwest::Client {
    reqwest::Client::builder()
        .cookie_store(true)
        .local_address(source.parse::<std::net::IpAddr>().expect("an address"))
        .build()
        .expect("a client")
}

async fn add_user(server: &Server, name: &str, password: &str) {
    let body = json!({"name": name, "role": "operator", "password": password});
    let (status, created) = server.post_json(&server.client(), "/api/v1/users", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
}

async fn sign_in(server: &Server, client: &reqwest::Client, user: &str, password: &str) -> (StatusCode, Value) {
    server.post_json(client, "/api/v1/session", json!({"user": user, "password": password})).await
}

async fn who(server: &Server, client: &reqwest::Client) -> StatusCode {
    client.get(server.url("/api/v1/session")).send().await.expect("an answer").status()
}

/// Runs the real `muscle-lab --data-dir DIR ARGS…` with `stdin`; its exit status and stdout.
fn cli(server: &Server, args: &[&str], stdin: &str) -> (std::process::ExitStatus, String, String) {
    let mut child = std::process::Command::new(system_tests::binary("muscle-lab"))
        .arg("--data-dir")
        .arg(&server.data_dir)
        .args(system_tests::engine::archive_args(&server.data_dir))
        .args(args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("muscle-lab runs");
    child.stdin.take().expect("stdin").write_all(stdin.as_bytes()).expect("stdin written");
    let output = child.wait_with_output().expect("it ends");
    let text = |b: &[u8]| String::from_utf8_lossy(b).to_string();
    (output.status, text(&output.stdout), text(&output.stderr))
}

/// What an attribute's HTML text says (askama escapes these).
fn unescape(html: &str) -> String {
    html.replace("&#x2f;", "/")
        .replace("&#47;", "/")
        .replace("&quot;", "\"")
        .replace("&#x27;", "'")
        .replace("&#39;", "'")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&amp;", "&")
}

/// Where a browser on `base` goes for `target`, parsed as browsers parse URLs; panics if that is
/// another origin or not a one-slash path.
fn assert_same_origin(base: &url::Url, target: &str, what: &str) {
    let url = base.join(target).unwrap_or_else(|e| panic!("{what}: {target:?} does not parse ({e})"));
    assert_eq!(url.origin(), base.origin(), "{what}: {target:?} leads to {url}");
    assert!(url.path().starts_with('/') && !url.path().starts_with("//"), "{what}: {target:?} is {url}");
    assert!(!target.chars().any(|c| c.is_control() || c == '\\'), "{what}: {target:?}");
}

#[tokio::test]
async fn no_next_leads_a_browser_off_site_after_signing_in() {
    let server = Server::start();
    add_user(&server, "tess", "tess-secret-1").await;
    let base = url::Url::parse(&server.base).expect("a URL");
    let evil = [
        "/%09/evil.example/x",
        "/%0a/evil.example/x",
        "/%0d%0a/evil.example/x",
        "/%5Cevil.example",
        "/\\evil.example",
        "%5C%5Cevil.example",
        "//evil.example",
        "%2F%2Fevil.example",
        "///evil.example/x",
        "https://evil.example/x",
        "https:%2F%2Fevil.example",
        "http://evil.example@127.0.0.1/",
        "javascript:alert(1)",
        "%20//evil.example",
    ];
    for next in evil {
        let client = browser();
        // The raw query, as a link would carry it.
        let page = client.get(format!("{}/login?next={next}", server.base)).send().await.expect("the page");
        assert_eq!(page.status(), StatusCode::OK, "{next}");
        let html = page.text().await.expect("a page");
        let start = html.find("data-next=\"").expect("the form says where to go") + "data-next=\"".len();
        let end = start + html[start..].find('"').expect("the attribute ends");
        let data_next = unescape(&html[start..end]);
        assert_same_origin(&base, &data_next, &format!("the login page's data-next for {next}"));
        // The login page's script sends it with the password and goes where the answer says.
        let body = json!({"user": "tess", "password": "tess-secret-1", "next": data_next});
        let (status, answer) = server.post_json(&client, "/api/v1/session", body).await;
        assert_eq!(status, StatusCode::OK, "{next}: {answer}");
        let target = answer["next"].as_str().unwrap_or_else(|| panic!("{next}: no next in {answer}"));
        assert_same_origin(&base, target, &format!("the sign-in's next for {next}"));
        // The sign-in API refuses the raw evil value just the same.
        let decoded: String = url::form_urlencoded::parse(format!("next={next}").as_bytes())
            .next()
            .map(|(_, v)| v.to_string())
            .expect("a value");
        let body = json!({"user": "tess", "password": "tess-secret-1", "next": decoded});
        let (status, answer) = server.post_json(&browser(), "/api/v1/session", body).await;
        assert_eq!((status, answer["next"].as_str()), (StatusCode::OK, Some("/")), "{decoded:?}: {answer}");
    }
    // A path of this server is kept.
    let body = json!({"user": "tess", "password": "tess-secret-1", "next": "/runs?tag=a#top"});
    let (_, answer) = server.post_json(&browser(), "/api/v1/session", body).await;
    assert_eq!(answer["next"], "/runs?tag=a#top", "{answer}");
    // The page's script checks the answer too, as the browser parses it.
    let script = reqwest::get(server.url("/static/js/login.js")).await.expect("the script").text().await.expect("text");
    assert!(script.contains("sameOriginPath(answer") && script.contains("url.origin === location.origin"), "{script}");
}

#[tokio::test]
async fn a_guesser_at_another_address_never_locks_the_owner_out() {
    let server = Server::start();
    let response = server
        .client()
        .patch(server.url("/api/v1/users/admin"))
        .json(&json!({"password": "owner-secret-1"}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    let attacker = browser_from("127.0.0.2");
    let mut statuses = Vec::new();
    let mut last_refusal = None;
    for i in 0..30 {
        let response = attacker
            .post(server.url("/api/v1/session"))
            .json(&json!({"user": "admin", "password": format!("guess {i}")}))
            .send()
            .await
            .expect("an answer");
        statuses.push(response.status().as_u16());
        if response.status() == StatusCode::TOO_MANY_REQUESTS {
            let retry = response.headers().get("retry-after").and_then(|r| r.to_str().ok()?.parse::<u64>().ok());
            let body: Value = response.json().await.expect("a problem document");
            last_refusal = Some((retry, body));
        }
    }
    assert_eq!(&statuses[..5], &[401; 5], "five free failures: {statuses:?}");
    assert!(statuses[5..].iter().all(|s| *s == 429), "then the attacker waits: {statuses:?}");
    let (retry, body) = last_refusal.expect("refused");
    assert!(retry.is_some_and(|r| (1..=900).contains(&r)), "Retry-After: {retry:?}");
    assert_eq!(body["status"], 429, "{body}");
    assert!(body["detail"].as_str().unwrap_or("").contains("too many failed sign-ins for \"admin\""), "{body}");
    // The admin at the rig PC signs in at once, with the right password.
    let owner = browser_from("127.0.0.1");
    let started = std::time::Instant::now();
    let (status, me) = sign_in(&server, &owner, "admin", "owner-secret-1").await;
    assert_eq!((status, me["name"].as_str()), (StatusCode::OK, Some("admin")), "{me}");
    eprintln!(
        "FIGURE sign-in: the owner signed in {:.2} s after 30 guesses elsewhere",
        started.elapsed().as_secs_f64()
    );
    // The attacker, even with the right password now, still waits.
    let (status, _) = sign_in(&server, &attacker, "admin", "owner-secret-1").await;
    assert_eq!(status, StatusCode::TOO_MANY_REQUESTS);
}

#[test]
fn the_one_time_code_is_printed_on_stdout_and_never_logged() {
    let dir = tempfile::tempdir().expect("a folder");
    let stderr = dir.path().join("stderr.log");
    let mut child = std::process::Command::new(system_tests::binary("muscle-lab"))
        .args(["--bind", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path().join("data"))
        // What a systemd unit logs to the journal by default.
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::fs::File::create(&stderr).expect("a log file"))
        .spawn()
        .expect("the server starts");
    let mut lines = std::io::BufReader::new(child.stdout.take().expect("stdout")).lines();
    let url = lines
        .by_ref()
        .take(5)
        .map_while(Result::ok)
        .filter_map(|l| serde_json::from_str::<Value>(&l).ok())
        .find_map(|v| v["sign_in_url"].as_str().map(str::to_string))
        .expect("the first start prints a sign-in link on stdout");
    let code = url.split("code=").nth(1).expect("a code").to_string();
    assert!(code.len() >= 32, "{url}");
    // Let it log what it logs once serving.
    std::thread::sleep(Duration::from_millis(1500));
    let _ = child.kill();
    let _ = child.wait();
    let log = std::fs::read_to_string(&stderr).expect("the log");
    assert!(log.contains("listening on"), "the log is captured: {log}");
    assert!(!log.contains(&code), "the one-time code is in the log:\n{log}");
    assert!(log.contains("standard output"), "the log says where the link is: {log}");
}

#[tokio::test]
async fn a_user_signed_in_by_link_is_asked_for_a_password_and_setting_it_ends_their_other_sessions() {
    let server = Server::start();
    let a = browser();
    assert_eq!(a.get(server.sign_in_url()).send().await.expect("an answer").status(), StatusCode::SEE_OTHER);
    let me = server.get_json(&a, "/api/v1/session").await;
    assert_eq!((me["name"].as_str(), me["password_set"].as_bool()), (Some("admin"), Some(false)), "{me}");
    // The console asks for one on every page (session.js shows the form when password_set is false).
    let page = a.get(server.url("/")).send().await.expect("a page").text().await.expect("text");
    assert!(page.contains("/js/session.js"), "every signed-in page loads session.js");
    let script = reqwest::get(server.url("/static/js/session.js")).await.expect("js").text().await.expect("text");
    assert!(
        script.contains("password_set === false || me?.by_link") && script.contains("/session/password"),
        "{script}"
    );
    // A second session of the same user, by a new link from the command line.
    let (status, out, err) = cli(&server, &["sign-in-link", "admin", "--base-url", &server.base], "");
    assert!(status.success(), "{err}");
    let link: Value = serde_json::from_str(out.trim()).expect("one JSON line");
    let b = browser();
    assert_eq!(
        b.get(link["sign_in_url"].as_str().expect("a URL")).send().await.expect("an answer").status(),
        StatusCode::SEE_OTHER
    );
    assert_eq!(who(&server, &b).await, StatusCode::OK);
    // The rules of passwords hold here too.
    let (status, body) = server.put_json(&a, "/api/v1/session/password", json!({"password": "short"})).await;
    assert_eq!((status, body["field"].as_str()), (StatusCode::UNPROCESSABLE_ENTITY, Some("password")), "{body}");
    // A token cannot set a password.
    let (status, body) =
        server.put_json(&server.client(), "/api/v1/session/password", json!({"password": "long enough 1"})).await;
    assert_eq!(status, StatusCode::FORBIDDEN, "{body}");
    let (status, me) = server.put_json(&a, "/api/v1/session/password", json!({"password": "admin-secret-1"})).await;
    assert_eq!((status, me["password_set"].as_bool()), (StatusCode::OK, Some(true)), "{me}");
    assert_eq!(who(&server, &a).await, StatusCode::OK, "the session that set it stays");
    assert_eq!(who(&server, &b).await, StatusCode::UNAUTHORIZED, "the other session ended");
    assert_eq!(sign_in(&server, &browser(), "admin", "admin-secret-1").await.0, StatusCode::OK);
    // Changing it again needs the current one.
    let (status, body) = server.put_json(&a, "/api/v1/session/password", json!({"password": "admin-secret-2"})).await;
    assert_eq!(
        (status, body["field"].as_str()),
        (StatusCode::UNPROCESSABLE_ENTITY, Some("current_password")),
        "{body}"
    );
    let wrong = json!({"password": "admin-secret-2", "current_password": "nope-nope"});
    assert_eq!(server.put_json(&a, "/api/v1/session/password", wrong).await.0, StatusCode::FORBIDDEN);
    let audit = server.get_json(&server.client(), "/api/v1/audit?action=password_set&limit=100").await;
    assert!(audit["entries"].as_array().is_some_and(|e| e.iter().any(|e| e["status"] == 200)), "{audit}");
}

#[tokio::test]
async fn a_disable_or_an_admins_new_password_ends_the_users_sessions() {
    let server = Server::start();
    let admin = server.client();
    add_user(&server, "bo", "bo-secret-1").await;
    let patch = |body: Value| {
        let request = admin.patch(server.url("/api/v1/users/bo")).json(&body);
        async move { request.send().await.expect("an answer").status() }
    };
    // Disabled and enabled again before the session's next request: it stays ended.
    let c = browser();
    assert_eq!(sign_in(&server, &c, "bo", "bo-secret-1").await.0, StatusCode::OK);
    assert_eq!(patch(json!({"disabled": true})).await, StatusCode::OK);
    assert_eq!(patch(json!({"disabled": false})).await, StatusCode::OK);
    assert_eq!(who(&server, &c).await, StatusCode::UNAUTHORIZED, "a disable ends the sessions");
    // An admin's new password for bo ends bo's sessions too.
    let d = browser();
    assert_eq!(sign_in(&server, &d, "bo", "bo-secret-1").await.0, StatusCode::OK);
    assert_eq!(patch(json!({"password": "bo-secret-2"})).await, StatusCode::OK);
    assert_eq!(who(&server, &d).await, StatusCode::UNAUTHORIZED, "a new password ends the sessions");
    assert_eq!(sign_in(&server, &d, "bo", "bo-secret-2").await.0, StatusCode::OK);
}

#[tokio::test]
async fn the_command_line_sets_a_password_and_makes_a_sign_in_link_beside_a_running_server() {
    let server = Server::start();
    add_user(&server, "ana", "ana-secret-1").await;
    let session = browser();
    assert_eq!(sign_in(&server, &session, "ana", "ana-secret-1").await.0, StatusCode::OK);
    // `user passwd` reads one line from standard input, like `user add`.
    let (status, out, err) = cli(&server, &["user", "passwd", "ana"], "ana-secret-2\n");
    assert!(status.success(), "{err}");
    let user: Value = serde_json::from_str(out.trim()).expect("the user as JSON");
    assert_eq!((user["name"].as_str(), user["has_password"].as_bool()), (Some("ana"), Some(true)), "{user}");
    assert_eq!(who(&server, &session).await, StatusCode::UNAUTHORIZED, "her sessions ended");
    assert_eq!(sign_in(&server, &browser(), "ana", "ana-secret-1").await.0, StatusCode::UNAUTHORIZED);
    assert_eq!(sign_in(&server, &browser(), "ana", "ana-secret-2").await.0, StatusCode::OK);
    // The same rules as everywhere: a short password or an unknown user is refused.
    let (status, _, err) = cli(&server, &["user", "passwd", "ana"], "short\n");
    assert!(!status.success() && err.contains("at least 8"), "{err}");
    let (status, _, err) = cli(&server, &["user", "passwd", "nobody"], "long enough 1\n");
    assert!(!status.success() && err.contains("nobody"), "{err}");
    // `sign-in-link` prints a one-time link, on stdout only, that signs ana in once.
    let (status, out, err) = cli(&server, &["sign-in-link", "ana", "--base-url", &server.base], "");
    assert!(status.success(), "{err}");
    let link: Value = serde_json::from_str(out.trim()).expect("one JSON line");
    let (url, code) = (link["sign_in_url"].as_str().expect("a URL"), link["code"].as_str().expect("a code"));
    assert!(url.starts_with(&server.base) && url.ends_with(code), "{link}");
    assert_eq!((link["user"].as_str(), link["expires_at"].is_string()), (Some("ana"), true), "{link}");
    assert!(!err.contains(code), "the code is on stdout only: {err}");
    let b = browser();
    assert_eq!(b.get(url).send().await.expect("an answer").status(), StatusCode::SEE_OTHER);
    let me = server.get_json(&b, "/api/v1/session").await;
    assert_eq!((&me["name"], &me["by_link"], &me["password_set"]), (&json!("ana"), &json!(true), &json!(true)), "{me}");
    // The way back for a lost password: a session signed in by link sets one without the current one,
    // once; the next change needs the password just set.
    let (status, me) = server.put_json(&b, "/api/v1/session/password", json!({"password": "ana-secret-3"})).await;
    assert_eq!((status, &me["by_link"]), (StatusCode::OK, &json!(false)), "{me}");
    let (status, body) = server.put_json(&b, "/api/v1/session/password", json!({"password": "ana-secret-4"})).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    assert_eq!(sign_in(&server, &browser(), "ana", "ana-secret-3").await.0, StatusCode::OK);
    assert_eq!(browser().get(url).send().await.expect("an answer").status(), StatusCode::UNAUTHORIZED, "once");
    let (status, _, err) = cli(&server, &["sign-in-link", "nobody"], "");
    assert!(!status.success() && err.contains("nobody"), "{err}");
    // Both are in the audit log, without the password or the code.
    let audit = server.get_json(&server.client(), "/api/v1/audit?limit=100").await;
    let text = audit.to_string();
    assert!(text.contains("user_passwd") && text.contains("sign_in_link"), "{audit}");
    assert!(!text.contains("ana-secret-2") && !text.contains(code), "{audit}");
}

/// In a real Chromium: the console asks the admin signed in by the first start's link for a
/// password and sets it; then, signed out, the sign-in page with `next=/%09/evil.example/x` (which a
/// browser reads as `//evil.example/x`) brings them back to this server, not the other site.
#[tokio::test]
async fn in_a_browser_the_console_asks_for_a_password_and_next_stays_on_this_server() {
    let server = Server::start();
    let Some(browser) = system_tests::browser::Browser::start().await else { return };
    let short = Duration::from_secs(10);
    browser.goto(&server.sign_in_url()).await;
    browser.wait_for("#set-password", short).await;
    browser.fill("#set-password-new", "console-secret-1").await;
    browser.fill("#set-password-again", "console-secret-2").await;
    browser.click("#set-password-submit").await;
    browser.wait_until("the mismatch is said", "!document.querySelector('#set-password-error').hidden", short).await;
    browser.fill("#set-password-again", "console-secret-1").await;
    browser.click("#set-password-submit").await;
    browser.wait_until("the form is gone once set", "!document.querySelector('#set-password')", short).await;
    let me = browser.eval("return fetch('/api/v1/session').then(r => r.json())").await;
    assert_eq!(me["password_set"], true, "{me}");
    // Next time, no form.
    browser.goto(&server.url("/runs")).await;
    browser.wait_until("the page loaded", "document.readyState === 'complete'", short).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(browser.eval("return !!document.querySelector('#set-password')").await, false);
    browser.click("#sign-out").await;
    browser.wait_until("signed out", "location.pathname === '/login'", short).await;
    browser.goto(&format!("{}/login?next=/%09/evil.example/x", server.base)).await;
    browser.fill("#login-user", "admin").await;
    browser.fill("#login-password", "console-secret-1").await;
    browser.click("#login-submit").await;
    let home = format!("location.host === {:?} && location.pathname === '/'", server.addr());
    browser.wait_until("back on this server after signing in", &home, short).await;
    let errors = browser.console_errors().await;
    assert!(errors.is_empty(), "the pages logged errors: {errors:#?}");
    browser.close().await;
}
