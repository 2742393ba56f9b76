//! Who acts is an id, not a name, and what it holds ends when its authority does: two tokens of one
//! name hold a rig apart, a queued item dies with the token it was queued with, revocations from the
//! command line and ended sessions close every kind of open socket (live, replay) within a second,
//! one principal cannot take every live seat, and a client that answers no ping gives its seat back.

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::{Server, client_with_token};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::handshake::client::Request;

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

fn step(duration_s: f64) -> Value {
    json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

/// A token made through the API: its id and a client that sends it.
async fn api_token(server: &Server, body: Value) -> (i64, String, reqwest::Client) {
    let (status, created) = server.post_json(&server.client(), "/api/v1/tokens", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let secret = created["token"].as_str().expect("a secret").to_string();
    (created["id"].as_i64().expect("an id"), secret.clone(), client_with_token(&secret))
}

async fn add_user(server: &Server, name: &str, role: &str) {
    let body = json!({"name": name, "role": role, "password": format!("{name}'s long passphrase")});
    let (status, created) = server.post_json(&server.client(), "/api/v1/users", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
}

/// Signs `name` in and returns the session's `Cookie` header value.
async fn session_cookie(server: &Server, name: &str) -> String {
    let body = json!({"user": name, "password": format!("{name}'s long passphrase")});
    let response = reqwest::Client::new().post(server.url("/api/v1/session")).json(&body).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let cookie = response.headers().get("set-cookie").and_then(|v| v.to_str().ok()).expect("a session cookie");
    cookie.split(';').next().expect("name=value").to_string()
}

fn ws_with(server: &Server, path: &str, header: (&'static str, String)) -> Request {
    let mut request = server.ws_url(path).into_client_request().expect("a WebSocket URL");
    request.headers_mut().insert(header.0, header.1.parse().expect("a header value"));
    request
}

fn bearer(secret: &str) -> (&'static str, String) {
    ("authorization", format!("Bearer {secret}"))
}

async fn open(request: Request) -> Socket {
    let (mut socket, _) = tokio_tungstenite::connect_async(request).await.expect("the socket opens");
    let first = socket.next().await.expect("a frame").expect("a frame");
    assert!(matches!(first, Message::Text(_)), "{first:?}");
    socket
}

/// How long after now `socket` is closed by the server, and the close frame's reason.
async fn closed_after(socket: &mut Socket, since: Instant) -> (Duration, Option<String>) {
    let reason = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(Ok(message)) = socket.next().await {
            if let Message::Close(frame) = message {
                return frame.map(|f| f.reason.to_string());
            }
        }
        None
    })
    .await
    .expect("the server ends the socket within 5 s");
    (since.elapsed(), reason)
}

/// The real `muscle-lab --data-dir DIR ARGS…` with `stdin`, which must succeed.
fn cli(server: &Server, args: &[&str], stdin: &str) -> String {
    use std::io::Write;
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
    assert!(output.status.success(), "{args:?}: {}", String::from_utf8_lossy(&output.stderr));
    String::from_utf8_lossy(&output.stdout).to_string()
}

/// Two scripts' tokens named alike are two principals: the one that launched holds the rig, and the
/// other gets 409 on its stop and its gains, as anyone else would.
#[tokio::test]
async fn two_tokens_of_one_name_hold_a_rig_apart() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let (_, _, first) = api_token(&server, json!({"name": "lab-script", "role": "operator"})).await;
    let (_, _, second) = api_token(&server, json!({"name": "lab-script", "role": "operator"})).await;
    let (status, created) = server.post_json(&first, "/api/v1/experiments", step(30.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let run_id = created["run_id"].as_i64().expect("a run");
    for (path, body) in
        [("/api/v1/rigs/sim/stop", json!({})), ("/api/v1/rigs/sim/gains", json!({"kind": "pi", "kp": 50, "ki": 900}))]
    {
        let request =
            if path.ends_with("gains") { second.put(server.url(path)) } else { second.post(server.url(path)) };
        let response = request.json(&body).send().await.expect("an answer");
        let status = response.status();
        let problem: Value = response.json().await.unwrap_or(Value::Null);
        assert_eq!(status, StatusCode::CONFLICT, "{path}: {problem}");
        assert_eq!(problem["holder"], "token:lab-script", "{problem}");
    }
    let run = server.get_json(&admin, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["status"], "running", "the other token did not stop it: {run}");
    let (status, reply) = server.post_json(&first, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, StatusCode::OK, "its own launcher stops it: {reply}");
    server.wait_for_run(&admin, run_id, Duration::from_secs(30)).await;
}

/// A user's item queued with one of their tokens fails when that token is revoked, though the user
/// is still enabled: authority is the credential's too, checked when the item acts.
#[tokio::test]
async fn a_queued_item_fails_when_the_token_it_was_queued_with_is_revoked() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    add_user(&server, "ursula", "operator").await;
    let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert!(status.is_success(), "{body}");
    let (token_id, _, script) =
        api_token(&server, json!({"name": "ursula-night", "role": "operator", "user": "ursula"})).await;
    let mut item = step(2.0);
    item.as_object_mut().expect("an object").retain(|k, _| k != "rig" && k != "mode");
    let (status, created) = server.post_json(&script, "/api/v1/rigs/sim/queue", json!({"experiment": item})).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let response = admin.delete(server.url(&format!("/api/v1/tokens/{token_id}"))).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/resume", json!({})).await;
    assert!(status.is_success(), "{body}");
    let paused = server
        .poll(&admin, "/api/v1/rigs/sim/queue", Duration::from_secs(20), |q| {
            q["state"] == "paused" && q["items"].as_array().is_some_and(|i| i.iter().any(|i| i["status"] == "failed"))
        })
        .await;
    let reason = paused["paused_reason"].as_str().unwrap_or_default();
    assert!(reason.contains("revoked"), "the queue says why: {paused}");
    let runs = server.get_json(&admin, "/api/v1/runs").await;
    assert_eq!(runs["total"], 0, "nothing was launched as ursula: {runs}");
}

/// A user demoted to viewer after queueing an item: the item fails when it comes up (a viewer may not
/// launch), the queue pauses saying so, and nothing is launched as them.
#[tokio::test]
async fn a_queued_item_of_a_user_demoted_since_never_runs() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    add_user(&server, "dora", "operator").await;
    let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert!(status.is_success(), "{body}");
    let (_, _, script) = api_token(&server, json!({"name": "dora-day", "role": "operator", "user": "dora"})).await;
    let mut item = step(2.0);
    item.as_object_mut().expect("an object").retain(|k, _| k != "rig" && k != "mode");
    let (status, created) = server.post_json(&script, "/api/v1/rigs/sim/queue", json!({"experiment": item})).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let response = admin.patch(server.url("/api/v1/users/dora")).json(&json!({"role": "viewer"})).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/resume", json!({})).await;
    assert!(status.is_success(), "{body}");
    let paused = server
        .poll(&admin, "/api/v1/rigs/sim/queue", Duration::from_secs(20), |q| {
            q["state"] == "paused" && q["items"].as_array().is_some_and(|i| i.iter().any(|i| i["status"] == "failed"))
        })
        .await;
    let reason = paused["paused_reason"].as_str().unwrap_or_default();
    assert!(reason.contains("viewer") && reason.contains("may not launch"), "the queue says why: {paused}");
    assert_eq!(server.get_json(&admin, "/api/v1/runs").await["total"], 0, "nothing was launched as dora");
}

/// A token revoked on the command line (another process), a password set on the command line, and
/// a sign-out each close the open sockets they stood behind within a second: live streams and a
/// replay alike, with a close frame saying why.
#[tokio::test]
async fn command_line_revocations_and_ended_sessions_close_open_sockets_within_a_second() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    // A run to replay, looping slowly so that it never ends by itself.
    let body = json!({"mode": "simulate", "muscle": "am-02", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2});
    let created = server.post_json(&admin, "/api/v1/experiments", body).await.1;
    let run_id = created["run_id"].as_i64().expect("a run");
    server.wait_for_run(&admin, run_id, Duration::from_secs(60)).await;
    let replay = format!("/api/v1/runs/{run_id}/replay?speed=0.1&loop=true");

    // 1. A token made and revoked on the command line, behind a live stream and a replay.
    let secret = server.token("wall", "viewer");
    let mut live = open(ws_with(&server, "/api/v1/rigs/sim/live?fps=5", bearer(&secret))).await;
    let mut replayed = open(ws_with(&server, &replay, bearer(&secret))).await;
    let listed = cli(&server, &["token", "list"], "");
    let id = listed
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|t| t["name"] == "wall")
        .and_then(|t| t["id"].as_i64())
        .expect("the token is listed");
    cli(&server, &["token", "revoke", &id.to_string()], "");
    let revoked = Instant::now();
    for (what, socket) in [("live", &mut live), ("replay", &mut replayed)] {
        let (after, reason) = closed_after(socket, revoked).await;
        assert!(reason.as_deref().is_some_and(|r| r.contains("revoked")), "{what}: {reason:?}");
        assert!(after < Duration::from_secs(1), "{what} closed {after:?} after `token revoke`");
        eprintln!("FIGURE {what} socket closed {:.0} ms after `muscle-lab token revoke`", after.as_secs_f64() * 1e3);
    }

    // 2. A session's sockets, when its user's password is set on the command line.
    add_user(&server, "sam", "viewer").await;
    let cookie = session_cookie(&server, "sam").await;
    let mut live = open(ws_with(&server, "/api/v1/rigs/sim/live?fps=5", ("cookie", cookie.clone()))).await;
    let mut replayed = open(ws_with(&server, &replay, ("cookie", cookie))).await;
    cli(&server, &["user", "passwd", "sam"], "sam's new passphrase\n");
    let changed = Instant::now();
    for (what, socket) in [("live", &mut live), ("replay", &mut replayed)] {
        let (after, reason) = closed_after(socket, changed).await;
        assert!(reason.as_deref().is_some_and(|r| r.contains("revoked")), "{what}: {reason:?}");
        assert!(after < Duration::from_secs(1), "{what} closed {after:?} after `user passwd`");
    }

    // 3. Signing out ends that session's live stream, not another session's.
    add_user(&server, "tia", "viewer").await;
    let (leaving, staying) = (session_cookie(&server, "tia").await, session_cookie(&server, "tia").await);
    let mut gone = open(ws_with(&server, "/api/v1/rigs/sim/live?fps=5", ("cookie", leaving.clone()))).await;
    let mut kept = open(ws_with(&server, "/api/v1/rigs/sim/live?fps=5", ("cookie", staying))).await;
    let response =
        reqwest::Client::new().delete(server.url("/api/v1/session")).header("cookie", leaving).send().await.unwrap();
    assert!(response.status().is_success(), "{}", response.status());
    let (after, reason) = closed_after(&mut gone, Instant::now()).await;
    assert!(reason.is_some() && after < Duration::from_secs(1), "{after:?} {reason:?}");
    let still = tokio::time::timeout(Duration::from_secs(2), kept.next()).await;
    assert!(matches!(still, Ok(Some(Ok(Message::Text(_))))), "the other session still streams: {still:?}");
}

/// One principal holds at most `--max-viewers-per-principal` live seats (429 past it) while
/// another, even of the same name, still gets one; and sockets whose client answers no ping are
/// dropped after `--socket-idle-s`, giving their seats back.
#[tokio::test]
async fn one_principal_cannot_take_every_seat_and_silent_sockets_give_theirs_back() {
    let server = Server::start_with(&["--max-viewers-per-principal", "3", "--socket-idle-s", "2"]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let (_, hog, _) = api_token(&server, json!({"name": "kiosk", "role": "viewer"})).await;
    let (_, other, _) = api_token(&server, json!({"name": "kiosk", "role": "viewer"})).await;
    let path = "/api/v1/rigs/sim/live?fps=5";
    // Three sockets that are never read again: their client answers no ping.
    let mut held = Vec::new();
    for _ in 0..3 {
        held.push(open(ws_with(&server, path, bearer(&hog))).await);
    }
    let opened = Instant::now();
    match tokio_tungstenite::connect_async(ws_with(&server, path, bearer(&hog))).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
            let body = String::from_utf8_lossy(response.body().as_deref().unwrap_or_default()).to_string();
            assert!(body.contains("--max-viewers-per-principal"), "{body}");
        }
        other => panic!("a fourth seat for one principal: {:?}", other.map(|(_, r)| r.status())),
    }
    let mut fair = open(ws_with(&server, path, bearer(&other))).await;
    // This client keeps reading (so tungstenite answers the server's pings) all along.
    let reader = tokio::spawn(async move {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(5) {
            match fair.next().await {
                Some(Ok(_)) => {}
                other => return Err(format!("ended after {:?}: {other:?}", start.elapsed())),
            }
        }
        Ok(())
    });
    // The silent three are dropped after about 2 s; the hog may then open again.
    let deadline = Instant::now() + Duration::from_secs(10);
    let reopened = loop {
        if let Ok((socket, _)) = tokio_tungstenite::connect_async(ws_with(&server, path, bearer(&hog))).await {
            break socket;
        }
        assert!(Instant::now() < deadline, "silent sockets never gave their seats back");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let after = opened.elapsed();
    assert!(after >= Duration::from_millis(1500), "dropped after {after:?}, before the idle limit");
    eprintln!("FIGURE silent sockets gave their seats back {:.1} s after they went silent", after.as_secs_f64());
    drop(reopened);
    // A client that answers pings stays past the idle limit.
    let kept = tokio::time::timeout(Duration::from_secs(10), reader).await.expect("the reader ends");
    assert!(matches!(kept, Ok(Ok(()))), "a client that answers pings is kept: {kept:?}");
    drop(held);
}
