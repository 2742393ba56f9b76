//! E-STOP under the faults a lab has: a full disk, a thousand half-open sockets, a flood of
//! sign-ins with huge user names, a core killed after an E-STOP, a frozen server, a frozen core.
//! For each, an E-STOP from every path a person or a script has (an API token, a signed-in
//! session, a Foxglove client's service, the local command line, and the console's button clicked
//! in headless Chromium) must reach the core, be acknowledged and trip it. The latency of each
//! (request, or click, to the core's acknowledgement) is printed as a `FIGURE` line: a figure of
//! the machine, not a pass mark. (The console's button under an open dialog is
//! `browser_console.rs`'s `estop_is_fixed_in_place_and_works_while_a_confirmation_is_open`.)

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use system_tests::browser::Browser;
use system_tests::{Server, binary};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const PASSWORD: &str = "fault-tolerant-1";

/// The server's bounds, as `muscle_lab::auth::audit::INDIVIDUAL_PER_MINUTE` and
/// `muscle_lab::MAX_BODY_BYTES` state them.
mod muscle_lab_bounds {
    pub const INDIVIDUAL_PER_MINUTE: u64 = 20;
    pub const MAX_BODY_BYTES: usize = 2 * 1024 * 1024;
}

/// A server with a Foxglove endpoint, a technician with a password, an operator token, and the
/// console open in a browser.
struct Rig {
    server: Server,
    admin: reqwest::Client,
    /// A signed-in browser's session (a cookie), the technician's.
    session: reqwest::Client,
    token: String,
    /// The console, signed in by the first start's link, open on the rig (None only where
    /// Chromium is missing outside CI: `Browser::start` says so).
    console: Option<Browser>,
}

/// Records, in the page, when the E-STOP button is clicked and when the console's E-STOP request
/// gets its answer (and which), so the console's own round trip is what is measured.
const TIME_THE_CONSOLES_ESTOP: &str = r#"
    if (!window.__estopTimed) {
      window.__estopTimed = true;
      document.querySelector('#estop').addEventListener('click', () => { window.__estopClicked = performance.now(); }, true);
      const send = window.fetch.bind(window);
      window.fetch = async (input, init) => {
        const answer = await send(input, init);
        if (String(input.url ?? input).endsWith('/estop')) {
          window.__estopAnswered = { ms: performance.now() - window.__estopClicked, status: answer.status };
        }
        return answer;
      };
    }
    window.__estopAnswered = null;
    return true"#;

/// Opens the console, signed in, and waits until it shows the rig connected.
async fn open_console(server: &Server) -> Option<Browser> {
    let browser = Browser::start().await?;
    browser.sign_in(server).await;
    let connected = "document.querySelector('#st-connected').textContent === 'connected'";
    browser.wait_until("the console shows the rig connected", connected, Duration::from_secs(20)).await;
    Some(browser)
}

async fn rig_in(data_dir: &Path, extra: &[&str]) -> Rig {
    let mut args = vec!["--foxglove", "127.0.0.1:0"];
    args.extend_from_slice(extra);
    let server = Server::start_in_with_args(data_dir, &args);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let (status, created) = server
        .post_json(&admin, "/api/v1/users", json!({"name": "tech", "role": "operator", "password": PASSWORD}))
        .await;
    assert!(status.is_success(), "{created}");
    let session = reqwest::Client::builder().cookie_store(true).build().unwrap();
    let (status, me) =
        server.post_json(&session, "/api/v1/session", json!({"user": "tech", "password": PASSWORD})).await;
    assert!(status.is_success(), "{me}");
    let token = server.token("fault-operator", "operator");
    let console = open_console(&server).await;
    Rig { server, admin, session, token, console }
}

/// Clears the rig's trip (as the admin, who may take the lease) and waits until it reads armed.
async fn clear(rig: &Rig) {
    let (status, body) = rig.server.post_json(&rig.admin, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    assert!(status.is_success(), "{body}");
    rig.server.poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["tripped"] == false).await;
}

/// Waits until the rig reads tripped by an E-STOP.
async fn assert_tripped_by_estop(rig: &Rig, path: &str, fault: &str) {
    let tripped =
        rig.server.poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["tripped"] == true).await;
    assert_eq!(tripped["state"]["trip"]["reason"], "estop", "{fault}, {path}: {tripped}");
}

/// An E-STOP through the REST API with `client`: its latency to the core's acknowledgement.
async fn estop_rest(rig: &Rig, client: &reqwest::Client, what: &str) -> Duration {
    let began = Instant::now();
    let response = client.post(rig.server.url("/api/v1/rigs/sim/estop")).send().await.expect("an answer");
    let latency = began.elapsed();
    let status = response.status();
    let body: Value = response.json().await.unwrap_or(Value::Null);
    assert_eq!((status.as_u16(), &body["acknowledged"]), (200, &json!(true)), "{what}: {body}");
    latency
}

/// An E-STOP as a Foxglove client's `/muscle_lab/estop` service call.
async fn estop_foxglove(rig: &Rig) -> Duration {
    let url = format!("{}/?token={}", rig.server.foxglove.as_deref().expect("a Foxglove endpoint"), rig.token);
    let mut request = url.into_client_request().unwrap();
    request.headers_mut().insert("sec-websocket-protocol", "foxglove.websocket.v1".parse().unwrap());
    let (mut socket, _) = tokio_tungstenite::connect_async(request).await.expect("a Foxglove connection");
    let service = loop {
        let Some(Ok(Message::Text(text))) = socket.next().await else { panic!("no advertiseServices") };
        let message: Value = serde_json::from_str(text.as_str()).unwrap();
        if message["op"] == "advertiseServices" {
            let services = message["services"].as_array().cloned().unwrap_or_default();
            let estop = services.iter().find(|s| s["name"] == "/muscle_lab/estop").expect("the estop service");
            break estop["id"].as_u64().unwrap() as u32;
        }
    };
    let mut call = vec![2];
    call.extend_from_slice(&service.to_le_bytes());
    call.extend_from_slice(&7u32.to_le_bytes());
    call.extend_from_slice(&4u32.to_le_bytes());
    call.extend_from_slice(b"json{}");
    let began = Instant::now();
    socket.send(Message::Binary(call.into())).await.unwrap();
    let deadline = began + Duration::from_secs(10);
    while Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_secs(10), socket.next()).await {
            Ok(Some(Ok(Message::Binary(data)))) if data[0] == 3 => {
                let latency = began.elapsed();
                let encoding_len = u32::from_le_bytes(data[9..13].try_into().unwrap()) as usize;
                let answer: Value = serde_json::from_slice(&data[13 + encoding_len..]).unwrap();
                assert_eq!(answer["acknowledged"], true, "Foxglove: {answer}");
                return latency;
            }
            Ok(Some(Ok(Message::Text(text)))) if text.contains("serviceCallFailure") => panic!("Foxglove: {text}"),
            Ok(Some(Ok(_))) => {}
            other => panic!("Foxglove: no answer to the E-STOP: {other:?}"),
        }
    }
    panic!("Foxglove: no answer to the E-STOP within 10 s")
}

/// An E-STOP from the rig PC's shell: `muscle-lab --data-dir DIR estop`.
fn estop_cli(data_dir: &Path) -> Duration {
    let began = Instant::now();
    let out = Command::new(binary("muscle-lab")).arg("--data-dir").arg(data_dir).arg("estop").output().unwrap();
    let latency = began.elapsed();
    let said: Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|_| panic!("CLI: {}", String::from_utf8_lossy(&out.stderr)));
    assert!(out.status.success() && said["acknowledged"] == true, "CLI: {said}");
    latency
}

/// Clicks the console's E-STOP button (a real click, at its place on the page): the time from the
/// click to the answer the console got, which must be the core's acknowledgement, shown as such.
async fn estop_button(console: &Browser) -> Duration {
    console.eval(TIME_THE_CONSOLES_ESTOP).await;
    console.click("#estop").await;
    let answered =
        console.wait_until("the console's E-STOP is answered", "window.__estopAnswered", Duration::from_secs(10)).await;
    assert_eq!(answered["status"], 200, "console: {answered}");
    let failed = console.eval("return document.querySelector('#estop-failed').open").await;
    assert_eq!(failed, false, "console: an acknowledged E-STOP raises no alarm");
    Duration::from_secs_f64(answered["ms"].as_f64().expect("a time") / 1e3)
}

/// E-STOPs the rig by every path in turn under `fault`, clearing the trip between them; prints
/// each latency as a figure.
async fn estop_every_way(rig: &Rig, fault: &str) {
    let token = system_tests::client_with_token(&rig.token);
    for path in ["token REST", "session REST", "Foxglove", "local CLI", "console button"] {
        let latency = match path {
            "token REST" => estop_rest(rig, &token, path).await,
            "session REST" => estop_rest(rig, &rig.session, path).await,
            "Foxglove" => estop_foxglove(rig).await,
            "local CLI" => estop_cli(&rig.server.data_dir),
            _ => match &rig.console {
                Some(console) => estop_button(console).await,
                None => continue,
            },
        };
        assert_tripped_by_estop(rig, path, fault).await;
        eprintln!("FIGURE E-STOP latency, {fault}, {path}: {:.1} ms", latency.as_secs_f64() * 1e3);
        clear(rig).await;
    }
}

#[tokio::test]
async fn on_a_full_disk_every_estop_path_trips_the_core_and_answers_200() {
    if !system_tests::may_mount() {
        return;
    }
    let disk = system_tests::SmallDisk::mount(64);
    let data = disk.dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    let rig = rig_in(&data, &["--disk-reserve-mib", "0"]).await;
    // A run is going when the disk fills.
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 60});
    let (status, created) = rig.server.post_json(&rig.admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    disk.fill();
    tokio::time::sleep(Duration::from_millis(500)).await;
    estop_every_way(&rig, "disk full").await;
    // The latch is kept even now (its block was allocated at start): a respawn would be tripped.
    estop_rest(&rig, &system_tests::client_with_token(&rig.token), "token REST").await;
    let latch = std::fs::read_to_string(data.join("sim.latch")).unwrap();
    assert!(latch.contains("\"estop\""), "{latch}");
}

/// Opens `count` connections from `source` that send half a request and then nothing.
async fn half_open(source: std::net::IpAddr, target: &str, count: usize) -> Vec<tokio::net::TcpStream> {
    use tokio::io::AsyncWriteExt;
    let mut held = Vec::new();
    for _ in 0..count {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(std::net::SocketAddr::new(source, 0)).unwrap();
        let Ok(mut stream) = socket.connect(target.parse().unwrap()).await else { continue };
        let _ = stream.write_all(b"POST /api/v1/rigs/sim/estop HTTP/1.1\r\nHost: localhost\r\n").await;
        held.push(stream);
    }
    held
}

/// Raises this process's descriptor limit to its hard limit (the test holds a thousand sockets).
fn raise_own_fd_limit() {
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit/setrlimit with a valid pointer to a local.
    unsafe {
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit);
        limit.rlim_cur = limit.rlim_max;
        libc::setrlimit(libc::RLIMIT_NOFILE, &limit);
    }
}

#[tokio::test]
async fn a_thousand_half_open_sockets_do_not_keep_an_estop_out() {
    raise_own_fd_limit();
    let data = tempfile::tempdir().unwrap();
    let rig = rig_in(data.path(), &[]).await;
    // Four other hosts (loopback addresses) each try 250 half-sent requests: each gets at most
    // its share, and the server still takes the technician's connections.
    let mut held = Vec::new();
    for host in 2..=5u8 {
        held.extend(half_open(std::net::IpAddr::from([127, 0, 0, host]), rig.server.addr(), 250).await);
    }
    eprintln!("FIGURE half-open sockets opened against the server: {}", held.len());
    estop_every_way(&rig, "1,000 half-open sockets").await;
    // They are closed by the header-read timeout (10 s), not held for ever.
    tokio::time::sleep(Duration::from_secs(11)).await;
    let mut closed = 0;
    for stream in &held {
        let mut byte = [0u8; 1];
        if let Ok(Ok(0) | Err(_)) = tokio::time::timeout(Duration::from_millis(10), stream.peek(&mut byte)).await {
            closed += 1;
        }
    }
    assert_eq!(closed, held.len(), "every half-open socket was closed within the header-read timeout");
}

/// The resident memory of process `pid`, bytes.
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let kib: u64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    kib * 1024
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_sign_ins_with_1_and_2_mib_user_names_stores_little_and_keeps_estop_working() {
    let data = tempfile::tempdir().unwrap();
    let rig = rig_in(data.path(), &[]).await;
    let pid = rig.server.child.id();
    let before = rss_bytes(pid);
    let audit_before = std::fs::metadata(data.path().join("archive.sqlite")).map(|m| m.len()).unwrap_or(0);
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let began = Instant::now();
    let flood = tokio::spawn(sign_in_flood(rig.server.url("/api/v1/session"), answered.clone()));
    // Every E-STOP path while the flood is under way.
    while answered.load(std::sync::atomic::Ordering::Relaxed) < 100 {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    estop_every_way(&rig, "sign-in flood").await;
    let during = answered.load(std::sync::atomic::Ordering::Relaxed);
    assert!(during < 1000, "the E-STOPs were sent during the flood (it had {during} of 1,000 answers)");
    for (status, len) in flood.await.expect("the flood") {
        assert!(matches!(status, 401 | 429), "{status}");
        assert!(len < 4096, "the answer quotes the name cut short: {len} bytes");
    }
    let grown = rss_bytes(pid).saturating_sub(before);
    eprintln!(
        "FIGURE 1,000 sign-ins with 1 and 2 MiB names in {:.1} s: server RSS grew {:.1} MB",
        began.elapsed().as_secs_f64(),
        grown as f64 / 1e6
    );
    assert!(grown < 20_000_000, "the throttle keeps fixed-size keys: RSS grew {grown} bytes");
    // The audit log keeps a few short rows, not gigabytes.
    let audit = rig.server.get_json(&rig.admin, "/api/v1/audit?action=sign_in&limit=1000").await;
    let rows = audit["entries"].as_array().cloned().unwrap_or_default();
    // One by one only the first 20 of each minute the flood spanned, and a summary of the rest.
    let minutes = began.elapsed().as_secs() / 60 + 2;
    let bound = minutes * (muscle_lab_bounds::INDIVIDUAL_PER_MINUTE + 1) + 4;
    assert!((rows.len() as u64) <= bound, "{} rows over {minutes} minutes (at most {bound})", rows.len());
    assert!(rows.iter().all(|r| r.to_string().len() < 2048), "every field bounded");
    let wal = std::fs::metadata(data.path().join("archive.sqlite-wal")).map(|m| m.len()).unwrap_or(0);
    let stored = std::fs::metadata(data.path().join("archive.sqlite")).map(|m| m.len()).unwrap_or(0) + wal;
    eprintln!(
        "FIGURE the archive after the flood: {:.2} MB (before {:.2} MB)",
        stored as f64 / 1e6,
        audit_before as f64 / 1e6
    );
    assert!(stored < audit_before + 20_000_000, "the flood did not fill the disk: {stored} bytes");
}

/// 1,000 sign-ins by a stranger, eight at a time as a flood comes, with 1 MiB user names and every
/// fourth as long as the body limit lets a name be (2 MiB less the rest of the body), the attack's
/// size: each answer's status and length, counting them in `answered` as they come.
async fn sign_in_flood(url: String, answered: std::sync::Arc<std::sync::atomic::AtomicUsize>) -> Vec<(u16, usize)> {
    let stranger = reqwest::Client::new();
    let mib = "x".repeat(1 << 20);
    let two_mib = "x".repeat(muscle_lab_bounds::MAX_BODY_BYTES - 100);
    futures_util::stream::iter(0..1000)
        .map(|i| {
            let name = if i % 4 == 0 { &two_mib } else { &mib };
            let body = serde_json::to_vec(&json!({"user": format!("{i}{name}"), "password": "guess"})).unwrap();
            let request = stranger.post(&url).header("content-type", "application/json").body(body);
            let answered = answered.clone();
            async move {
                let response = request.send().await.expect("an answer");
                let status = response.status().as_u16();
                let len = response.bytes().await.map(|b| b.len()).unwrap_or(0);
                answered.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                (status, len)
            }
        })
        .buffer_unordered(8)
        .collect::<Vec<_>>()
        .await
}

#[tokio::test]
async fn a_core_killed_after_an_estop_comes_back_tripped_and_a_launch_is_refused() {
    let data = tempfile::tempdir().unwrap();
    let rig = rig_in(data.path(), &[]).await;
    let token = system_tests::client_with_token(&rig.token);
    estop_rest(&rig, &token, "token REST").await;
    let before = rig.server.get_json(&rig.admin, "/api/v1/rigs/sim").await;
    let pid = before["core_pid"].as_u64().expect("a core pid");
    Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap();
    let after = rig
        .server
        .poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(20), |r| {
            // Connected to the new core, and its state heard (the status between its hello and
            // its first state frame has none yet).
            r["connected"] == true && r["core_pid"].as_u64().is_some_and(|p| p != pid) && r["state"].is_object()
        })
        .await;
    assert_eq!((&after["tripped"], &after["state"]["trip"]["reason"]), (&json!(true), &json!("estop")), "{after}");
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let (status, refused) = rig.server.post_json(&rig.admin, "/api/v1/experiments", body).await;
    assert_eq!(status.as_u16(), 409, "{refused}");
    clear(&rig).await;
    estop_every_way(&rig, "core respawned after an E-STOP").await;
}

#[tokio::test]
async fn a_frozen_server_lets_the_core_go_safe_saying_so_and_the_local_estop_still_works() {
    let data = tempfile::tempdir().unwrap();
    let rig = rig_in(data.path(), &[]).await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = rig.server.post_json(&rig.admin, "/api/v1/experiments", body).await;
    assert!(status.is_success(), "{created}");
    let run_id = created["run_id"].as_i64().unwrap();
    rig.server.poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == run_id).await;
    // The whole server stops (SIGSTOP) for 2 s: its heartbeats stop, the core's watchdog ends the
    // run; the rig PC's own E-STOP needs no server and is answered at once.
    let pid = rig.server.child.id().to_string();
    Command::new("kill").args(["-STOP", &pid]).status().unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let latency = estop_cli(&rig.server.data_dir);
    eprintln!("FIGURE E-STOP latency, server frozen, local CLI: {:.1} ms", latency.as_secs_f64() * 1e3);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    Command::new("kill").args(["-CONT", &pid]).status().unwrap();
    let run = rig.server.wait_for_run(&rig.admin, run_id, Duration::from_secs(20)).await;
    // The E-STOP or the watchdog ended it, whichever the core saw first; both trip it.
    assert_eq!(run["status"], "tripped", "{run}");
    let rig_now = rig.server.get_json(&rig.admin, "/api/v1/rigs/sim").await;
    assert_eq!(rig_now["tripped"], true, "{rig_now}");
    clear(&rig).await;
    estop_every_way(&rig, "after a frozen server").await;
}

#[tokio::test]
async fn a_frozen_core_reads_stale_with_its_age_and_the_estop_sent_meanwhile_trips_it_when_it_runs() {
    let data = tempfile::tempdir().unwrap();
    let rig = rig_in(data.path(), &[]).await;
    let fresh = rig.server.get_json(&rig.admin, "/api/v1/rigs/sim").await;
    assert_eq!(fresh["stale"], false, "{fresh}");
    assert!(fresh["state_age_ms"].as_u64().is_some_and(|a| a < 5_000), "{fresh}");
    let pid = fresh["core_pid"].as_u64().expect("a core pid").to_string();
    Command::new("kill").args(["-STOP", &pid]).status().unwrap();
    let stale = rig.server.poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["stale"] == true).await;
    assert_eq!(stale["connected"], true, "{stale}");
    // Stale is "silent for more than the 250 ms watchdog"; the age is in whole milliseconds.
    assert!(stale["state_age_ms"].as_u64().is_some_and(|a| a >= 250), "older than the watchdog: {stale}");
    // An E-STOP now cannot be acknowledged by a frozen core: the answer says so (503), never "sent".
    let began = Instant::now();
    let response = system_tests::client_with_token(&rig.token)
        .post(rig.server.url("/api/v1/rigs/sim/estop"))
        .send()
        .await
        .unwrap();
    eprintln!(
        "FIGURE E-STOP latency, frozen core (SIGSTOP), token REST: {} after {:.0} ms",
        response.status(),
        began.elapsed().as_secs_f64() * 1e3
    );
    assert_eq!(response.status(), 503);
    // The console's button meets the same frozen core: it must not claim a stop, but raise its
    // blocking alarm with the reason.
    if let Some(console) = &rig.console {
        console.eval(TIME_THE_CONSOLES_ESTOP).await;
        console.click("#estop").await;
        let answered = console
            .wait_until("the console's E-STOP is answered", "window.__estopAnswered", Duration::from_secs(15))
            .await;
        eprintln!(
            "FIGURE E-STOP latency, frozen core (SIGSTOP), console button: {} after {:.0} ms",
            answered["status"],
            answered["ms"].as_f64().unwrap_or(f64::NAN)
        );
        assert_eq!(answered["status"], 503, "console: {answered}");
        console
            .wait_until(
                "the unconfirmed E-STOP alarm",
                "document.querySelector('#estop-failed').open",
                Duration::from_secs(5),
            )
            .await;
    }
    Command::new("kill").args(["-CONT", &pid]).status().unwrap();
    // Once it runs again it takes the E-STOP it was sent, and reads fresh.
    let back = rig.server.poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["tripped"] == true).await;
    assert_eq!(back["state"]["trip"]["reason"], "estop", "{back}");
    rig.server.poll(&rig.admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["stale"] == false).await;
}
