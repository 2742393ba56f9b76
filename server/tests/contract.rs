//! The API's contract, in-process: `app()` with a temporary archive and a rig that is not
//! connected, driven with `oneshot` requests (no child processes, no ports). What a client sends
//! and what it gets back: status codes, problem documents, limits. Supervision and faults are the
//! system tests' (`tests/`), which run the real binaries.

use std::collections::BTreeMap;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use muscle_lab::auth::Role;
use muscle_lab::rigs::{RigHandle, RigSource};
use muscle_lab::simulate::Limits;
use muscle_lab::{AppState, app};
use serde_json::{Value, json};
use tower::ServiceExt;

/// The router over a fresh archive, with one rig (`sim`) whose core is not connected.
struct TestApp {
    router: axum::Router,
    /// An admin token every request carries.
    token: String,
    _dir: tempfile::TempDir,
}

impl TestApp {
    async fn new(limits: Limits) -> TestApp {
        let dir = tempfile::tempdir().expect("a temp dir");
        let archive = muscle_lab::archive::Archive::open(dir.path()).await.expect("an archive");
        let rig = RigHandle::new("sim".into(), RigSource::Remote { endpoint: "tcp://127.0.0.1:9".into() });
        let rigs = BTreeMap::from([("sim".to_string(), rig)]);
        let security = muscle_lab::auth::guard::Security::new(80, false, &[]);
        let state = AppState::new(archive, rigs, 1, limits, security, std::time::Duration::from_secs(30));
        let (_, token) =
            state.accounts.create_token("contract", Role::Admin, None, None, None).await.expect("an admin token");
        TestApp { router: app(state), token, _dir: dir }
    }

    /// The status, content type and JSON body (Null if none) of one request.
    async fn call(&self, method: &str, path: &str, body: Option<Value>) -> (StatusCode, String, Value) {
        let mut request = Request::builder()
            .method(method)
            .uri(path)
            .header(header::HOST, "localhost")
            .header(header::AUTHORIZATION, format!("Bearer {}", self.token));
        let body = match body {
            Some(json) => {
                request = request.header(header::CONTENT_TYPE, "application/json");
                Body::from(json.to_string())
            }
            None => Body::empty(),
        };
        let response = self.router.clone().oneshot(request.body(body).expect("a request")).await.expect("an answer");
        let status = response.status();
        let kind = response.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
        let bytes = axum::body::to_bytes(response.into_body(), 64 << 20).await.expect("a body");
        (status, kind, serde_json::from_slice(&bytes).unwrap_or(Value::Null))
    }
}

/// Asserts a problem document with this status, and returns it.
fn problem((status, kind, body): (StatusCode, String, Value), expected: StatusCode) -> Value {
    assert_eq!(status, expected, "{body}");
    assert_eq!(kind, "application/problem+json", "{body}");
    assert_eq!(body["status"], expected.as_u16(), "{body}");
    assert!(body["title"].is_string() && body["detail"].as_str().is_some_and(|d| !d.is_empty()), "{body}");
    body
}

const UNPROCESSABLE: StatusCode = StatusCode::UNPROCESSABLE_ENTITY;

fn step() -> Value {
    json!({"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1})
}

#[tokio::test]
async fn bad_requests_get_problem_documents_naming_what_was_wrong() {
    let app = TestApp::new(Limits::default()).await;
    problem(app.call("GET", "/api/v1/nope", None).await, StatusCode::NOT_FOUND);
    problem(app.call("GET", "/api/v1/runs/abc", None).await, StatusCode::BAD_REQUEST);
    problem(app.call("GET", "/api/v1/runs/12345", None).await, StatusCode::NOT_FOUND);
    let p = problem(app.call("GET", "/api/v1/runs?status=finished", None).await, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["field"], "status");
    let p = problem(app.call("GET", "/api/v1/runs?limit=0", None).await, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["field"], "limit");
    problem(app.call("GET", "/api/v1/rigs/nope", None).await, StatusCode::NOT_FOUND);
    problem(app.call("GET", "/api/v1/rigs/sim/live", None).await, StatusCode::BAD_REQUEST);
    problem(app.call("POST", "/api/v1/rigs/sim/launch", None).await, StatusCode::NOT_FOUND);
    let mut bad = step();
    bad["duration_s"] = json!(-1);
    let p = problem(app.call("POST", "/api/v1/analysis", Some(bad)).await, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["field"], "duration_s");
    let p =
        problem(app.call("GET", "/api/v1/compare?runs=1&max_points=1", None).await, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["field"], "max_points");
}

/// The typed edge of a launch, a check and a batch: a field of the request around the description
/// is judged where it stands and named; a field that would be passed over is refused.
#[tokio::test]
async fn the_fields_around_a_description_are_read_once_and_named_when_wrong() {
    let app = TestApp::new(Limits::default()).await;
    let with = |key: &str, value: Value| {
        let mut body = step();
        body[key] = value;
        Some(body)
    };
    let field = |body: Value| body["field"].as_str().map(str::to_string);
    // A check judges the description's own plant: a launch's model would be passed over.
    let p = problem(
        app.call("POST", "/api/v1/analysis", with("model", json!({"pressure_lag_s": 0.002}))).await,
        UNPROCESSABLE,
    );
    assert_eq!(field(p.clone()).as_deref(), Some("model"));
    assert!(p["detail"].as_str().is_some_and(|d| d.contains("plant.pressure_lag_s")), "{p}");
    // ... but a launch's acknowledge and mode are accepted there, so a launch's body checks as it is.
    let (status, _, checked) = app.call("POST", "/api/v1/analysis", with("acknowledge", json!(["saturated"]))).await;
    assert_eq!(status, StatusCode::OK, "{checked}");
    // A simulation has nothing to acknowledge or assume.
    let p = problem(
        app.call("POST", "/api/v1/experiments", with("acknowledge", json!(["saturated"]))).await,
        UNPROCESSABLE,
    );
    assert_eq!(field(p).as_deref(), Some("acknowledge"));
    let p = problem(app.call("POST", "/api/v1/experiments", with("mode", json!("orbit"))).await, UNPROCESSABLE);
    assert_eq!(field(p).as_deref(), Some("mode"));
    let mut realtime = step();
    realtime["mode"] = json!("realtime");
    realtime["rig"] = json!("sim");
    realtime["acknowledge"] = json!(["not_a_reason"]);
    let p = problem(app.call("POST", "/api/v1/experiments", Some(realtime)).await, UNPROCESSABLE);
    assert_eq!(field(p).as_deref(), Some("acknowledge"));
    // A batch's options are typed; its sweep is judged by the sweep's rules.
    let batch = json!({"experiments": [step()], "mode": "realtime", "rig": "sim", "rest_s": "long"});
    let p = problem(app.call("POST", "/api/v1/batches", Some(batch)).await, UNPROCESSABLE);
    assert_eq!(field(p).as_deref(), Some("rest_s"));
    let p = problem(app.call("POST", "/api/v1/batches", Some(json!({"experiments": []}))).await, UNPROCESSABLE);
    assert_eq!(field(p).as_deref(), Some("experiments"));
    // A bare controller and a wrapped one are one body; a wrong gain is named inside it.
    let p =
        problem(app.call("PUT", "/api/v1/rigs/sim/gains", Some(json!({"kind": "pi", "kp": "x"}))).await, UNPROCESSABLE);
    assert!(field(p.clone()).is_some_and(|f| f.starts_with("controller")), "{p}");
    let p = problem(
        app.call(
            "PUT",
            "/api/v1/rigs/sim/gains",
            Some(json!({"controller": {"kind": "pi"}, "model": {"pressure_lag_s": 5}})),
        )
        .await,
        UNPROCESSABLE,
    );
    assert_eq!(field(p).as_deref(), Some("model.pressure_lag_s"));
}

#[tokio::test]
async fn a_rig_whose_core_is_away_refuses_commands_with_503_and_saves_nothing() {
    let app = TestApp::new(Limits::default()).await;
    for command in ["estop", "stop", "clear-trip"] {
        problem(app.call("POST", &format!("/api/v1/rigs/sim/{command}"), None).await, StatusCode::SERVICE_UNAVAILABLE);
    }
    let mut launch = step();
    launch["mode"] = json!("realtime");
    launch["rig"] = json!("sim");
    problem(app.call("POST", "/api/v1/experiments", Some(launch)).await, StatusCode::SERVICE_UNAVAILABLE);
    let (status, _, runs) = app.call("GET", "/api/v1/runs", None).await;
    assert_eq!((status, &runs["total"]), (StatusCode::OK, &json!(0)), "{runs}");
}

#[tokio::test]
async fn the_simulation_queue_and_the_batch_grid_are_bounded() {
    let app = TestApp::new(Limits { max_queued_runs: 3, ..Limits::default() }).await;
    let axis: Vec<u32> = (0..1000).collect();
    let grid = json!({"base": step(), "grid": {"controller.kp": axis, "controller.ki": axis}});
    let p = problem(app.call("POST", "/api/v1/batches", Some(grid)).await, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(p["detail"].as_str().unwrap_or_default().contains("1000 × 1000 = 1000000 runs"), "{p}");
    // More runs than the empty queue holds can never fit: 422 naming the cap, not a retry later.
    let four = json!({"base": step(), "grid": {"controller.kp": [40, 50, 60, 70]}});
    let p = problem(app.call("POST", "/api/v1/batches", Some(four)).await, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(p["detail"].as_str().unwrap_or_default().contains("4 runs of at most 3"), "{p}");
    assert_eq!(p["field"], "grid", "{p}");
    let three = json!({"base": step(), "grid": {"controller.kp": [40, 50, 60]}});
    let (status, _, created) = app.call("POST", "/api/v1/batches", Some(three)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{created}");
}

#[tokio::test]
async fn sample_requests_are_bounded_before_any_work() {
    let app = TestApp::new(Limits::default()).await;
    let mut simulate = step();
    simulate["mode"] = json!("simulate");
    let (status, _, created) = app.call("POST", "/api/v1/experiments", Some(simulate)).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    for query in ["max_points=3", "max_points=100001", "from_s=2&to_s=1", "format=xml"] {
        let p = problem(
            app.call("GET", &format!("/api/v1/runs/{id}/samples?{query}"), None).await,
            StatusCode::UNPROCESSABLE_ENTITY,
        );
        assert!(p["field"].is_string(), "{query}: {p}");
    }
}

#[tokio::test]
async fn pages_that_do_not_exist_are_html_pages_saying_so() {
    let app = TestApp::new(Limits::default()).await;
    for path in ["/nope", "/runs/abc", "/runs/777"] {
        let request = Request::builder()
            .uri(path)
            .header(header::HOST, "localhost")
            .header(header::AUTHORIZATION, format!("Bearer {}", app.token))
            .body(Body::empty())
            .expect("a request");
        let response = app.router.clone().oneshot(request).await.expect("an answer");
        assert_eq!(response.status(), StatusCode::NOT_FOUND, "{path}");
        let kind = response.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
        assert!(kind.starts_with("text/html"), "{path}: {kind}");
        let bytes = axum::body::to_bytes(response.into_body(), 1 << 20).await.expect("a body");
        let page = String::from_utf8_lossy(&bytes);
        assert!(page.contains("<h1>Not found</h1>") && page.contains("Back to the runs"), "{path}: {page}");
    }
}

/// The contract every page reads is sent once: an ETag, and 304 with no body to a client that
/// holds it (the console revalidates it at each page load).
#[tokio::test]
async fn the_document_is_not_sent_again_to_a_client_that_holds_it() {
    let app = TestApp::new(Limits::default()).await;
    let get = |etag: Option<&str>| {
        let mut request = Request::builder().uri("/api/v1/openapi.json").header(header::HOST, "localhost");
        if let Some(etag) = etag {
            request = request.header(header::IF_NONE_MATCH, etag);
        }
        app.router.clone().oneshot(request.body(Body::empty()).expect("a request"))
    };
    let first = get(None).await.expect("an answer");
    assert_eq!(first.status(), StatusCode::OK);
    let etag = first.headers().get(header::ETAG).and_then(|v| v.to_str().ok()).expect("an ETag").to_string();
    let bytes = axum::body::to_bytes(first.into_body(), 8 << 20).await.expect("a body");
    let document: Value = serde_json::from_slice(&bytes).expect("the document");
    assert_eq!(document["openapi"].as_str().map(|v| &v[..3]), Some("3.1"));
    let again = get(Some(&etag)).await.expect("an answer");
    assert_eq!(again.status(), StatusCode::NOT_MODIFIED);
    assert!(axum::body::to_bytes(again.into_body(), 1024).await.expect("a body").is_empty());
    let other = get(Some("\"not-this-one\"")).await.expect("an answer");
    assert_eq!(other.status(), StatusCode::OK, "a stale copy gets the document");
}
