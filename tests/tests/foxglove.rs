//! The Foxglove endpoint (`muscle-lab --foxglove ADDR`) as Foxglove tools use it: npm's
//! `@foxglove/ws-protocol` client (subprotocol `foxglove.websocket.v1`, as Lichtblick and
//! PlotJuggler connect) and a client that offers only `foxglove.sdk.v1` (the Foxglove app). Each
//! receives every sample of a live run in order, with the advertised schema and the MCAP export's
//! log times; Kp set as a parameter lands in the run's gain history; `estop` as a service trips the
//! rig; a viewer cannot write; an archived run plays back at 2× in half its duration, with pause.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const TOOLS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/foxglove");

fn start_server() -> Server {
    let server = Server::start_with(&["--foxglove", "127.0.0.1:0"]);
    assert!(server.foxglove.is_some(), "the listening line names the Foxglove endpoint");
    server
}

fn endpoint(server: &Server, token: &str, query: &str) -> String {
    format!("{}/?token={token}{query}", server.foxglove.as_deref().expect("--foxglove"))
}

fn step(duration_s: f64) -> Value {
    json!({"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

fn start_ns(run: &Value) -> u64 {
    let at = run["started_at"].as_str().expect("a started run");
    let parsed = time::OffsetDateTime::parse(at, &time::format_description::well_known::Rfc3339).expect("RFC 3339");
    parsed.unix_timestamp_nanos() as u64
}

/// The run's samples are all among `received` (seq, t_s, log time ns), in order, once each, at the
/// MCAP export's log times (the run's start + t).
fn assert_every_sample_in_order(received: &[(u64, f64, u64)], run: &Value) {
    let count = run["sample_count"].as_u64().expect("a count") as usize;
    assert!(count > 1000, "a run of seconds at 1 kHz: {run}");
    let first = received.iter().position(|(seq, t_s, _)| *seq == 0 && *t_s == 0.0).expect("the run's first sample");
    let of_run = &received[first..(first + count).min(received.len())];
    assert_eq!(of_run.len(), count, "every sample of the run arrived");
    let start = start_ns(run);
    for (i, (seq, t_s, log_ns)) in of_run.iter().enumerate() {
        assert_eq!(*seq, i as u64, "in order, none missing or twice (at {i})");
        let expected = start + (t_s * 1e9).round() as u64;
        assert_eq!(*log_ns, expected, "log time of sample {seq}: run start + t, as in the MCAP export");
    }
}

// ---- npm's @foxglove/ws-protocol client (tests/tools/foxglove/client.mjs) ----

/// `npm ci` of the test client's lockfile, once per test binary.
fn npm_installed() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        if std::path::Path::new(TOOLS).join("node_modules/@foxglove/ws-protocol").exists() {
            return;
        }
        let status = Command::new("npm")
            .args(["ci", "--no-audit", "--no-fund"])
            .current_dir(TOOLS)
            .status()
            .expect("npm (Debian's npm package) to install the test client");
        assert!(status.success(), "npm ci in {TOOLS}");
    });
}

struct NodeClient {
    child: Child,
    stdin: ChildStdin,
    lines: std::sync::mpsc::Receiver<Value>,
}

impl NodeClient {
    fn connect(url: &str) -> NodeClient {
        npm_installed();
        let mut child = Command::new("node")
            .arg(format!("{TOOLS}/client.mjs"))
            .arg(url)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("node");
        let stdin = child.stdin.take().expect("stdin");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let value = serde_json::from_str(&line).unwrap_or_else(|_| json!({"unparsed": line}));
                if tx.send(value).is_err() {
                    return;
                }
            }
        });
        NodeClient { child, stdin, lines }
    }

    fn send(&mut self, command: Value) {
        writeln!(self.stdin, "{command}").expect("the client takes commands");
    }

    /// The next line with `key`, skipping others (up to `timeout`).
    fn expect(&self, key: &str, timeout: Duration) -> Value {
        let deadline = Instant::now() + timeout;
        let mut seen = Vec::new();
        while let Some(left) = deadline.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(line) if line.get(key).is_some() => return line,
                Ok(line) => seen.push(line),
                Err(_) => break,
            }
        }
        panic!("no {key:?} from the npm client within {timeout:?}; it said {seen:?}");
    }
}

impl Drop for NodeClient {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[tokio::test]
async fn the_npm_foxglove_client_watches_a_live_run_sets_kp_and_starts_it_as_a_service() {
    let server = start_server();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let token = server.token("foxglove-operator", "operator");
    let mut fox = NodeClient::connect(&endpoint(&server, &token, ""));
    let open = fox.expect("open", Duration::from_secs(20));
    assert_eq!(open["protocol"], "foxglove.websocket.v1");
    let info = fox.expect("serverInfo", Duration::from_secs(5));
    assert_eq!(info["serverInfo"]["metadata"]["rig"], "sim", "{info}");
    let advertised = fox.expect("advertise", Duration::from_secs(5));
    let schema_of = |topic: &str| {
        advertised["advertise"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|c| c["topic"] == topic)
            .map(|c| c["schemaName"].clone())
    };
    // The MCAP export's topics and schemas, and live the status too.
    assert_eq!(schema_of("/muscle_lab/samples"), Some(json!("muscle_lab.Sample")), "{advertised}");
    assert_eq!(schema_of("/muscle_lab/log"), Some(json!("foxglove.Log")), "{advertised}");
    assert_eq!(schema_of("/muscle_lab/events"), Some(json!("muscle_lab.Event")), "{advertised}");
    assert_eq!(schema_of("/muscle_lab/status"), Some(json!("muscle_lab.Status")), "{advertised}");
    let services = fox.expect("services", Duration::from_secs(5));
    assert_eq!(services["services"], json!(["/muscle_lab/estop", "/muscle_lab/stop", "/muscle_lab/start"]));
    fox.send(json!({"do": "subscribe", "topics": ["/muscle_lab/samples", "/muscle_lab/log", "/muscle_lab/status"]}));
    fox.expect("subscribed", Duration::from_secs(5));

    // Start a run through the service: the answer is the API's.
    fox.send(json!({"do": "call", "service": "/muscle_lab/start", "request": step(4.0)}));
    let started = fox.expect("response", Duration::from_secs(20));
    let run_id = started["response"]["run_id"].as_i64().unwrap_or_else(|| panic!("a run: {started}"));
    server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == run_id).await;
    fox.send(json!({"do": "get", "names": [], "id": "before"}));
    let before = fox.expect("parameterValues", Duration::from_secs(5));
    let param = |values: &Value, name: &str| {
        values["parameterValues"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|p| p["name"] == name)
            .map(|p| p["value"].clone())
    };
    assert_eq!(param(&before, "/muscle_lab/running_run"), Some(json!(run_id)), "{before}");
    assert_eq!(
        param(&before, "/muscle_lab/gains/kp").and_then(|v| v.as_f64()),
        Some(65.0),
        "Table 4.1's Kp for RUB-125: {before}"
    );

    // Kp through parameters during the run: the live-gain rules apply and the reply says what happened.
    fox.send(json!({"do": "set", "parameters": [{"name": "/muscle_lab/gains/kp", "value": 50}], "id": "set-kp"}));
    let after = fox.expect("parameterValues", Duration::from_secs(20));
    assert_eq!(after["id"], "set-kp", "{after}");
    assert_eq!(param(&after, "/muscle_lab/gains/kp").and_then(|v| v.as_f64()), Some(50.0), "{after}");
    // A controller's kind is not a gain: refused, said so, nothing changed.
    fox.send(json!({"do": "set", "parameters": [{"name": "/muscle_lab/gains/kind", "value": "pi_ff"}], "id": "kind"}));
    let refused = fox.expect("status", Duration::from_secs(5));
    assert!(refused["status"]["message"].as_str().unwrap_or("").contains("read-only"), "{refused}");
    // An unsafe Kp goes through the same check as the console's Apply: Foxglove cannot ask a
    // person, so it is refused, naming the verdict and its reasons, and nothing reaches the core.
    fox.send(json!({"do": "set", "parameters": [{"name": "/muscle_lab/gains/kp", "value": 1500}], "id": "unsafe"}));
    let refused = fox.expect("status", Duration::from_secs(20));
    let message = refused["status"]["message"].as_str().unwrap_or("");
    assert!(message.contains("unsafe") && message.contains("unstable_linear"), "{refused}");
    let kept = fox.expect("parameterValues", Duration::from_secs(5));
    assert_eq!(param(&kept, "/muscle_lab/gains/kp").and_then(|v| v.as_f64()), Some(50.0), "{kept}");

    let run = server.wait_for_run(&client, run_id, Duration::from_secs(30)).await;
    assert_eq!(run["status"], "completed", "{}", run);
    let history = run["gain_history"].as_array().expect("a gain history");
    assert_eq!(history.len(), 1, "{history:?}");
    assert_eq!(history[0]["gains"]["kp"], 50.0, "{history:?}");
    let audit = server.get_json(&client, "/api/v1/audit?actor=token:foxglove-operator&limit=50").await;
    let actions: Vec<&str> =
        audit["entries"].as_array().into_iter().flatten().filter_map(|e| e["action"].as_str()).collect();
    assert!(actions.contains(&"launch") && actions.contains(&"gains"), "audited as the token: {audit}");

    tokio::time::sleep(Duration::from_millis(300)).await;
    fox.send(json!({"do": "report"}));
    let report = fox.expect("report", Duration::from_secs(10));
    let samples = &report["report"]["/muscle_lab/samples"];
    assert_eq!(samples["bad"], json!([]), "every sample has the advertised schema's fields");
    let numbers = |key: &str| samples[key].as_array().cloned().unwrap_or_default();
    let received: Vec<(u64, f64, u64)> = numbers("seq")
        .iter()
        .zip(numbers("t_s"))
        .zip(numbers("log_time_ns"))
        .map(|((seq, t_s), log)| {
            (
                seq.as_u64().expect("seq"),
                t_s.as_f64().expect("t"),
                log.as_str().and_then(|l| l.parse().ok()).expect("ns"),
            )
        })
        .collect();
    assert_every_sample_in_order(&received, &run);
    assert!(report["report"]["/muscle_lab/log"]["count"].as_u64().unwrap_or(0) >= 2, "the run's events as log lines");
    assert!(report["report"]["/muscle_lab/status"]["count"].as_u64().unwrap_or(0) >= 2, "the rig's status");
    eprintln!(
        "FIGURE foxglove (npm ws-protocol): {} samples received of a {}-sample run",
        received.len(),
        run["sample_count"]
    );
}

// ---- a client offering only foxglove.sdk.v1 ----

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

#[derive(Debug)]
enum In {
    Text(Value),
    Message { subscription: u32, log_ns: u64, payload: Value },
    ServiceResponse { call: u32, payload: Value },
    Playback { status: u8, time_ns: u64, speed: f32, did_seek: bool, request_id: String },
}

struct SdkClient {
    socket: Socket,
    channels: Vec<Value>,
    services: Vec<Value>,
    info: Value,
}

fn le<const N: usize>(data: &[u8], at: usize) -> [u8; N] {
    data[at..at + N].try_into().expect("long enough")
}

impl SdkClient {
    async fn connect(url: &str) -> SdkClient {
        let mut request = url.into_client_request().expect("a URL");
        request.headers_mut().insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().expect("a header"));
        let (socket, response) = tokio_tungstenite::connect_async(request).await.expect("a Foxglove connection");
        assert_eq!(response.headers()["sec-websocket-protocol"], "foxglove.sdk.v1");
        let mut client = SdkClient { socket, channels: Vec::new(), services: Vec::new(), info: Value::Null };
        client.info = client.text_op("serverInfo").await;
        client.channels = client.text_op("advertise").await["channels"].as_array().cloned().expect("channels");
        client
    }

    async fn next(&mut self, timeout: Duration) -> Option<In> {
        loop {
            let message = tokio::time::timeout(timeout, self.socket.next()).await.ok()??.ok()?;
            return Some(match message {
                Message::Text(text) => In::Text(serde_json::from_str(text.as_str()).expect("JSON")),
                Message::Binary(data) => match data[0] {
                    1 => In::Message {
                        subscription: u32::from_le_bytes(le(&data, 1)),
                        log_ns: u64::from_le_bytes(le(&data, 5)),
                        payload: serde_json::from_slice(&data[13..]).expect("a JSON message"),
                    },
                    3 => {
                        let encoding_len = u32::from_le_bytes(le(&data, 9)) as usize;
                        In::ServiceResponse {
                            call: u32::from_le_bytes(le(&data, 5)),
                            payload: serde_json::from_slice(&data[13 + encoding_len..]).expect("JSON"),
                        }
                    }
                    5 => {
                        // opcode, status, time u64, speed f32, did_seek, request id (u32 length, UTF-8)
                        let len = u32::from_le_bytes(le(&data, 15)) as usize;
                        In::Playback {
                            status: data[1],
                            time_ns: u64::from_le_bytes(le(&data, 2)),
                            speed: f32::from_le_bytes(le(&data, 10)),
                            did_seek: data[14] != 0,
                            request_id: String::from_utf8(data[19..19 + len].to_vec()).expect("UTF-8"),
                        }
                    }
                    other => panic!("unknown server opcode {other}"),
                },
                _ => continue,
            });
        }
    }

    /// The next text message with `op`, skipping the rest.
    async fn text_op(&mut self, op: &str) -> Value {
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Some(In::Text(v)) = self.next(Duration::from_secs(20)).await
                && v["op"] == op
            {
                return v;
            }
        }
        panic!("no {op} message");
    }

    async fn send(&mut self, value: Value) {
        self.socket.send(Message::Text(value.to_string().into())).await.expect("sent");
    }

    fn channel(&self, topic: &str) -> u32 {
        let found = self.channels.iter().find(|c| c["topic"] == topic).unwrap_or_else(|| panic!("no {topic}"));
        found["id"].as_u64().expect("an id") as u32
    }

    async fn subscribe(&mut self, subscription: u32, topic: &str) {
        let channel = self.channel(topic);
        self.send(json!({"op": "subscribe", "subscriptions": [{"id": subscription, "channelId": channel}]})).await;
    }

    async fn call(&mut self, service_id: u32, call_id: u32, request: &Value) {
        let mut data = vec![2];
        data.extend_from_slice(&service_id.to_le_bytes());
        data.extend_from_slice(&call_id.to_le_bytes());
        data.extend_from_slice(&4u32.to_le_bytes());
        data.extend_from_slice(b"json");
        data.extend_from_slice(request.to_string().as_bytes());
        self.socket.send(Message::Binary(data.into())).await.expect("sent");
    }

    async fn playback(&mut self, play: bool, speed: f32, seek_ns: Option<u64>, request_id: &str) {
        let mut data = vec![3, u8::from(!play)];
        data.extend_from_slice(&speed.to_le_bytes());
        data.push(u8::from(seek_ns.is_some()));
        data.extend_from_slice(&seek_ns.unwrap_or(0).to_le_bytes());
        data.extend_from_slice(&(request_id.len() as u32).to_le_bytes());
        data.extend_from_slice(request_id.as_bytes());
        self.socket.send(Message::Binary(data.into())).await.expect("sent");
    }
}

#[tokio::test]
async fn an_sdk_v1_viewer_sees_every_sample_cannot_write_and_its_estop_service_trips_the_rig() {
    let server = start_server();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let viewer = server.token("foxglove-viewer", "viewer");
    let mut fox = SdkClient::connect(&endpoint(&server, &viewer, "&rig=sim")).await;
    assert_eq!(fox.info["metadata"]["subprotocol"], "foxglove.sdk.v1", "{}", fox.info);
    // A viewer is offered E-STOP only (a safety stop is never gated by role).
    let services = fox.text_op("advertiseServices").await;
    fox.services = services["services"].as_array().cloned().expect("services");
    let names: Vec<&str> = fox.services.iter().filter_map(|s| s["name"].as_str()).collect();
    assert_eq!(names, ["/muscle_lab/estop"], "{services}");
    let schema: Value = serde_json::from_str(
        fox.channels.iter().find(|c| c["topic"] == "/muscle_lab/samples").expect("samples")["schema"]
            .as_str()
            .expect("a schema"),
    )
    .expect("a JSON Schema");
    let required: Vec<String> = schema["required"]
        .as_array()
        .expect("required fields")
        .iter()
        .map(|f| f.as_str().expect("a name").into())
        .collect();
    fox.subscribe(7, "/muscle_lab/samples").await;
    fox.send(json!({"op": "subscribeParameterUpdates", "parameterNames": ["/muscle_lab/gains/kp", "/muscle_lab/running_run"]})).await;

    let (status, created) = server
        .post_json(&client, "/api/v1/experiments", json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                                                         "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3}))
        .await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let run_id = created["run_id"].as_i64().expect("a run");
    let mut received = Vec::new();
    let mut updates = Vec::new();
    let mut refusal = None;
    let mut asked = false;
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        let Some(message) = fox.next(Duration::from_secs(5)).await else { break };
        match message {
            In::Message { subscription, log_ns, payload } => {
                assert_eq!(subscription, 7);
                for field in &required {
                    assert!(payload[field].is_number(), "{field} of {payload}");
                }
                let seq = payload["seq"].as_u64().expect("seq");
                received.push((seq, payload["t_s"].as_f64().expect("t"), log_ns));
                if seq == 500 && !asked {
                    // A viewer may not change gains: the API's 403, said so.
                    asked = true;
                    fox.send(json!({"op": "setParameters", "parameters": [{"name": "/muscle_lab/gains/kp", "value": 50}], "id": "v"})).await;
                }
                if seq == 2999 {
                    break;
                }
            }
            In::Text(v) if v["op"] == "status" => refusal = Some(v),
            In::Text(v) if v["op"] == "parameterValues" => updates.push(v),
            _ => {}
        }
    }
    let run = server.wait_for_run(&client, run_id, Duration::from_secs(20)).await;
    assert_every_sample_in_order(&received, &run);
    let refusal = refusal.expect("a refusal");
    assert!(refusal["message"].as_str().unwrap_or("").contains("403"), "{refusal}");
    assert!(run["gain_history"].as_array().is_some_and(Vec::is_empty), "nothing changed: {}", run["gain_history"]);
    assert!(
        updates.iter().any(|u| u["parameters"]
            .as_array()
            .into_iter()
            .flatten()
            .any(|p| p["name"] == "/muscle_lab/running_run" && p["value"] == run_id)),
        "a parameter update when the run started: {updates:?}"
    );

    // E-STOP through the service trips the rig, and the answer is the API's.
    let estop = fox.services[0]["id"].as_u64().expect("an id") as u32;
    fox.call(estop, 11, &json!({})).await;
    let answer = loop {
        match fox.next(Duration::from_secs(10)).await.expect("an answer") {
            In::ServiceResponse { call, payload } => break (call, payload),
            In::Text(v) if v["op"] == "serviceCallFailure" => panic!("refused: {v}"),
            _ => {}
        }
    };
    assert_eq!(
        (answer.0, &answer.1["command"], &answer.1["acknowledged"]),
        (11, &json!("estop"), &json!(true)),
        "{:?}",
        answer.1
    );
    let rig = server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(5), |r| r["tripped"] == true).await;
    assert!(rig["trip"].to_string().contains("estop"), "{rig}");
    // stop is not this viewer's: refused without reaching the API.
    fox.call(2, 12, &json!({})).await;
    let failure = fox.text_op("serviceCallFailure").await;
    assert_eq!(failure["callId"], 12, "{failure}");
}

#[tokio::test]
async fn refusals_say_what_was_wrong() {
    let server = start_server();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let http = server.foxglove.as_deref().expect("--foxglove").replacen("ws://", "http://", 1);
    let plain = reqwest::Client::new();
    let upgrade = |url: String, protocol: &'static str| {
        plain
            .get(url)
            .header("connection", "upgrade")
            .header("upgrade", "websocket")
            .header("sec-websocket-version", "13")
            .header("sec-websocket-key", "dGhlIHNhbXBsZSBub25jZQ==")
            .header("sec-websocket-protocol", protocol)
            .send()
    };
    let token = server.token("foxglove-refusals", "viewer");
    for (url, protocol, status, says) in [
        (format!("{http}/"), "foxglove.websocket.v1", 401, "token"),
        (format!("{http}/?token=mlt_nonsense"), "foxglove.websocket.v1", 401, "not one this server issued"),
        (format!("{http}/?token={token}"), "foxglove.sdk.v1.1", 400, "foxglove.sdk.v1 or foxglove.websocket.v1"),
        (format!("{http}/?token={token}&rig=nowhere"), "foxglove.sdk.v1", 404, "nowhere"),
        (format!("{http}/?token={token}&replay=999"), "foxglove.sdk.v1", 404, "999"),
        (format!("{http}/?token={token}&speed=2"), "foxglove.sdk.v1", 422, "replay"),
        (format!("{http}/?token={token}&replay=1&speed=50"), "foxglove.sdk.v1", 404, "run 1"),
        (format!("{http}/?token={token}&bogus=1"), "foxglove.sdk.v1", 400, "bogus"),
    ] {
        let response = upgrade(url.clone(), protocol).await.expect("an answer");
        assert_eq!(response.status().as_u16(), status, "{url}");
        let body: Value = response.json().await.expect("a JSON problem");
        assert!(body["detail"].as_str().unwrap_or("").contains(says), "{url}: {body}");
    }
}

/// What a hostile client can ask for is bounded: no second copy of a channel, no parameter names
/// that are not parameters, no message larger than a REST body.
#[tokio::test]
async fn a_hostile_client_is_bounded() {
    let server = start_server();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let token = server.token("foxglove-hostile", "viewer");
    let mut fox = SdkClient::connect(&endpoint(&server, &token, "")).await;
    let samples = fox.channel("/muscle_lab/samples");
    fox.send(
        json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": samples}, {"id": 2, "channelId": samples}]}),
    )
    .await;
    let refused = fox.text_op("status").await;
    assert!(refused["message"].as_str().unwrap_or("").contains("subscribed already, as 1"), "{refused}");
    let junk: Vec<String> = (0..10_000).map(|i| format!("/junk/{i}")).collect();
    fox.send(json!({"op": "subscribeParameterUpdates", "parameterNames": junk})).await;
    let warned = fox.text_op("status").await;
    assert!(warned["message"].as_str().unwrap_or("").starts_with("10000 names are no parameter"), "{warned}");
    // A 3 MiB message is more than any request may be: the server closes the connection.
    let huge = json!({"op": "getParameters", "parameterNames": ["x".repeat(3 << 20)]});
    let _ = fox.socket.send(Message::Text(huge.to_string().into())).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    let closed = loop {
        match tokio::time::timeout(Duration::from_secs(10), fox.socket.next()).await {
            Ok(None | Some(Err(_)) | Some(Ok(Message::Close(_)))) => break true,
            Ok(Some(Ok(_))) if Instant::now() < deadline => continue,
            _ => break false,
        }
    };
    assert!(closed, "the connection ends");
    // And the server is fine.
    assert!(server.get_json(&client, "/api/v1/rigs/sim").await["connected"] == true);
}

#[test]
fn a_foxglove_endpoint_on_a_network_address_without_tls_is_refused() {
    let output = Command::new(system_tests::binary("muscle-lab"))
        .args(["--foxglove", "0.0.0.0:0", "--data-dir"])
        .arg(tempfile::tempdir().expect("a dir").path())
        .output()
        .expect("muscle-lab runs");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("Foxglove") && stderr.contains("--tls-cert"), "{stderr}");
}

#[tokio::test]
async fn an_archived_run_plays_back_at_2x_in_half_its_duration_with_pause_and_seek() {
    let server = start_server();
    let client = server.client();
    let (status, created) = server
        .post_json(&client, "/api/v1/experiments", json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
                                                         "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3}))
        .await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let run_id = created["run_id"].as_i64().expect("a run");
    let run = server.wait_for_run(&client, run_id, Duration::from_secs(30)).await;
    let count = run["sample_count"].as_u64().expect("samples") as usize;
    let token = server.token("foxglove-replay", "viewer");
    let mut fox = SdkClient::connect(&endpoint(&server, &token, &format!("&replay={run_id}&speed=2"))).await;
    // Labelled a replay, with the run's time range for the app's playback bar.
    assert_eq!(fox.info["metadata"]["mode"], "replay", "{}", fox.info);
    assert!(fox.info["name"].as_str().unwrap_or("").contains("REPLAY"), "{}", fox.info);
    assert_eq!(fox.info["capabilities"], json!(["playbackControl"]), "{}", fox.info);
    let start = start_ns(&run);
    assert_eq!(fox.info["dataStartTime"], json!({"sec": start / 1_000_000_000, "nsec": start % 1_000_000_000}));
    let label = fox.text_op("status").await;
    assert!(label["message"].as_str().unwrap_or("").contains("not the rig"), "{label}");
    fox.subscribe(1, "/muscle_lab/samples").await;
    let began = Instant::now();
    let mut received = Vec::new();
    let mut ended = None;
    while ended.is_none() {
        match fox.next(Duration::from_secs(10)).await.expect("playback goes on") {
            In::Message { payload, log_ns, .. } => {
                received.push((payload["seq"].as_u64().expect("seq"), payload["t_s"].as_f64().expect("t"), log_ns));
            }
            In::Playback { status: 3, .. } => ended = Some(began.elapsed()),
            _ => {}
        }
    }
    let took = ended.expect("ended").as_secs_f64();
    let duration_s = count as f64 / run["rate_hz"].as_f64().expect("a rate");
    eprintln!("FIGURE foxglove replay: a {duration_s:.1} s run at 2x took {took:.2} s, {} samples", received.len());
    assert_eq!(received.len(), count, "every sample once");
    assert_every_sample_in_order(&received, &run);
    // Paced: never faster than 2× (a busy machine only slows it), and clearly faster than 1×.
    assert!((0.4 * duration_s..0.9 * duration_s).contains(&took), "2× of its duration: {took} s");

    // Seek back to 1 s, paused: the state says so and nothing plays until play.
    fox.playback(false, 2.0, Some(start + 1_000_000_000), "seek").await;
    let state = loop {
        if let Some(In::Playback { status, time_ns, speed, did_seek, request_id }) =
            fox.next(Duration::from_secs(5)).await
        {
            break (status, time_ns, speed, did_seek, request_id);
        }
    };
    assert_eq!(state, (1, start + 1_000_000_000, 2.0, true, "seek".to_string()));
    assert!(fox.next(Duration::from_millis(400)).await.is_none(), "paused: nothing arrives");
    fox.playback(true, 10.0, None, "play").await;
    let mut first_after = None;
    while first_after.is_none() {
        if let Some(In::Message { payload, .. }) = fox.next(Duration::from_secs(5)).await {
            first_after = payload["seq"].as_u64();
        }
    }
    assert_eq!(first_after, Some(1000), "playback resumes at the seek: 1 s at 1 kHz");
}

/// A Foxglove session ends the moment its token is revoked (close 1008, saying why): a live one and
/// a replay alike.
#[tokio::test]
async fn a_foxglove_session_ends_when_its_token_is_revoked() {
    let server = start_server();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2});
    let (status, created) = server.post_json(&admin, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let run_id = created["run_id"].as_i64().expect("a run");
    server.wait_for_run(&admin, run_id, Duration::from_secs(30)).await;
    for (what, query) in [("live", String::new()), ("replay", format!("&replay={run_id}&speed=0.1&loop=true"))] {
        let (status, created) =
            server.post_json(&admin, "/api/v1/tokens", json!({"name": format!("wall-{what}"), "role": "viewer"})).await;
        assert!(status.is_success(), "{created}");
        let mut client = SdkClient::connect(&endpoint(&server, created["token"].as_str().unwrap(), &query)).await;
        let response = admin.delete(server.url(&format!("/api/v1/tokens/{}", created["id"]))).send().await.unwrap();
        assert_eq!(response.status(), StatusCode::OK);
        let revoked = Instant::now();
        let closed = tokio::time::timeout(Duration::from_secs(5), async {
            while let Some(Ok(message)) = client.socket.next().await {
                if let Message::Close(frame) = message {
                    return frame.map(|f| f.reason.to_string());
                }
            }
            None
        })
        .await
        .expect("the session ends");
        assert!(closed.as_deref().is_some_and(|r| r.contains("revoked")), "{what}: {closed:?}");
        let after = revoked.elapsed();
        assert!(after < Duration::from_secs(1), "{what}: closed {after:?} after the revocation");
    }
}
