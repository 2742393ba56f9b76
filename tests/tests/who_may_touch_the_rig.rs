//! Who may touch the rig, tested as users and attackers meet it: every route of the router for every
//! role (from the server's own OpenAPI document, so a new route cannot skip the check), cross-site
//! forms and foreign Host headers, a revoked token, two operators contending for one rig, the audit
//! log of a day's actions, and the first start's one-time link and password sign-in.

use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::{Server, client_with_token};

const LONG: Duration = Duration::from_secs(60);

/// The role each route needs, as the issue states the policy (independent of the server's table):
/// reads are a viewer's, as is E-STOP and the pure pre-flight computation; users, tokens, the
/// audit log and rig parameters an admin's; every other change an operator's.
fn needed(method: &str, path: &str) -> Option<&'static str> {
    match (method, path) {
        ("GET", "/api/v1/openapi.json") | ("POST", "/api/v1/session") => None,
        (_, p) if p.starts_with("/api/v1/users") || p.starts_with("/api/v1/tokens") || p == "/api/v1/audit" => {
            Some("admin")
        }
        ("PUT", "/api/v1/rigs/{rig}/parameters") => Some("admin"),
        ("GET", _)
        | ("POST", "/api/v1/analysis")
        | ("POST", "/api/v1/rigs/{rig}/gains/check")
        | ("DELETE", "/api/v1/session")
        | ("PUT", "/api/v1/session/password") => Some("viewer"),
        _ => Some("operator"),
    }
}

const ROLES: [&str; 3] = ["viewer", "operator", "admin"];

fn rank(role: &str) -> usize {
    ROLES.iter().position(|r| *r == role).expect("a role")
}

fn assert_problem(status: StatusCode, body: &Value, expected: StatusCode, what: &str) {
    assert_eq!(status, expected, "{what}: {body}");
    assert_eq!(body["status"], expected.as_u16(), "{what}: {body}");
    assert!(body["detail"].as_str().is_some_and(|d| !d.is_empty()), "{what}: {body}");
}

async fn send(client: &reqwest::Client, method: &str, url: &str) -> (StatusCode, Value) {
    let method = reqwest::Method::from_bytes(method.as_bytes()).expect("a method");
    let mut request = client.request(method.clone(), url);
    if method != reqwest::Method::GET {
        request = request.json(&json!({}));
    }
    let response = request.send().await.expect("the server answers");
    let status = response.status();
    (status, response.json().await.unwrap_or(Value::Null))
}

#[tokio::test]
async fn every_route_of_the_router_refuses_strangers_and_too_little_role() {
    let server = Server::start();
    let anonymous = reqwest::Client::new();
    let document: Value = anonymous
        .get(server.url("/api/v1/openapi.json"))
        .send()
        .await
        .expect("the document is public")
        .json()
        .await
        .expect("JSON");
    let tokens: Vec<(&str, reqwest::Client)> =
        ROLES.iter().map(|role| (*role, client_with_token(&server.token(&format!("matrix-{role}"), role)))).collect();
    let mut checked = 0;
    for (path, item) in document["paths"].as_object().expect("paths") {
        for (method, operation) in item.as_object().expect("an item") {
            let method = method.to_uppercase();
            // `{command}` is four routes to the guard: E-STOP is a viewer's, stop, clear-trip and zero not.
            let commands: &[&str] =
                if path.contains("{command}") { &["estop", "stop", "clear-trip", "zero"] } else { &[""] };
            for command in commands {
                let concrete = path
                    .replace("{rig}", "no-such-rig")
                    .replace("{command}", command)
                    .replace("{id}", "999999")
                    .replace("{item_id}", "999999")
                    .replace("{name}", "no-such-user");
                let need = match *command {
                    "estop" => Some("viewer"),
                    "stop" | "clear-trip" | "zero" => Some("operator"),
                    _ => needed(&method, path),
                };
                // The document says the same as the policy the issue states.
                let security = &operation["security"];
                match need {
                    None => assert_eq!(security, &json!([]), "{method} {path} is public: {security}"),
                    Some(role) => assert!(
                        security.to_string().contains(role),
                        "{method} {path} needs {role}; the document says {security}"
                    ),
                }
                let url = server.url(&concrete);
                let (status, body) = send(&anonymous, &method, &url).await;
                match need {
                    None => assert!(status != StatusCode::UNAUTHORIZED, "{method} {concrete} is public: {body}"),
                    Some(_) => assert_problem(status, &body, StatusCode::UNAUTHORIZED, &format!("{method} {concrete}")),
                }
                for (role, client) in &tokens {
                    let (status, body) = send(client, &method, &url).await;
                    let what = format!("{method} {concrete} as {role}");
                    match need {
                        Some(needed) if rank(role) < rank(needed) => {
                            assert_problem(status, &body, StatusCode::FORBIDDEN, &what);
                            assert!(body["detail"].as_str().unwrap_or("").contains(needed), "{what}: {body}");
                        }
                        _ => assert!(
                            status != StatusCode::UNAUTHORIZED && status != StatusCode::FORBIDDEN,
                            "{what} is allowed, got {status}: {body}"
                        ),
                    }
                }
                checked += 1;
            }
        }
    }
    eprintln!("FIGURE role matrix: {checked} route variants × 4 callers");
    assert!(checked >= 35, "only {checked} routes");
    // The live WebSocket too: no handshake without credentials.
    let refused = tokio_tungstenite::connect_async(server.ws_url("/api/v1/rigs/sim/live")).await;
    match refused {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), StatusCode::UNAUTHORIZED)
        }
        other => panic!("an anonymous live socket: {:?}", other.map(|(_, r)| r.status())),
    }
}

/// A technician (operator) signed in with a password, as their browser holds the session cookie.
async fn signed_in_operator(server: &Server, admin: &reqwest::Client) -> reqwest::Client {
    let body = json!({"name": "tech", "role": "operator", "password": "correct horse"});
    let (status, _) = server.post_json(admin, "/api/v1/users", body).await;
    assert_eq!(status, StatusCode::CREATED);
    let browser = reqwest::Client::builder().cookie_store(true).build().expect("a client");
    let (status, _) =
        server.post_json(&browser, "/api/v1/session", json!({"user": "tech", "password": "correct horse"})).await;
    assert_eq!(status, StatusCode::OK);
    browser
}

#[tokio::test]
async fn cross_site_forms_foreign_hosts_and_foreign_websockets_are_refused() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let browser = signed_in_operator(&server, &admin).await;
    // A page on another site posts a body-less form to the rig, with the cookie (as a lax browser would).
    for command in ["clear-trip", "stop", "estop"] {
        let response = browser
            .post(server.url(&format!("/api/v1/rigs/sim/{command}")))
            .header("origin", "http://evil.example")
            .header("content-type", "application/x-www-form-urlencoded")
            .send()
            .await
            .expect("an answer");
        let status = response.status();
        let body: Value = response.json().await.unwrap_or(Value::Null);
        assert_problem(status, &body, StatusCode::FORBIDDEN, command);
        assert!(body["detail"].as_str().unwrap_or("").contains("evil.example"), "{body}");
    }
    // Nothing reached the rig: it is not tripped (the forged E-STOP would have latched a trip).
    let rig = server.get_json(&admin, "/api/v1/rigs/sim").await;
    assert_eq!(rig["tripped"], false, "{rig}");
    // The same request from the console's own origin works.
    let response = browser
        .post(server.url("/api/v1/rigs/sim/estop"))
        .header("origin", server.base.as_str())
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    // DNS rebinding: a name that is not the server's, on a page and on the API.
    for path in ["/", "/api/v1/rigs", "/api/v1/openapi.json"] {
        let response = admin.get(server.url(path)).header("host", "evil.example:8080").send().await.expect("an answer");
        assert_eq!(response.status(), StatusCode::MISDIRECTED_REQUEST, "{path}");
        let body: Value = response.json().await.unwrap_or(Value::Null);
        assert!(body["detail"].as_str().unwrap_or("").contains("evil.example"), "{path}: {body}");
    }
    // The live WebSocket from another origin is refused even with a valid token; from ours it opens.
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut foreign = server.ws_request("/api/v1/rigs/sim/live");
    foreign.headers_mut().insert("origin", "http://evil.example".parse().expect("a header"));
    match tokio_tungstenite::connect_async(foreign).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), StatusCode::FORBIDDEN)
        }
        other => panic!("a foreign-origin socket: {:?}", other.map(|(_, r)| r.status())),
    }
    let mut own = server.ws_url("/api/v1/rigs/sim/live").into_client_request().expect("a request");
    own.headers_mut().insert("origin", server.base.parse().expect("a header"));
    own.headers_mut().insert("authorization", format!("Bearer {}", server.token).parse().expect("a header"));
    assert!(tokio_tungstenite::connect_async(own).await.is_ok(), "the console's own origin connects");
}

/// A browser that sends no Origin still says where a request comes from: `Sec-Fetch-Site`, else the
/// `Referer`. A state change with the session cookie from another site is refused by either.
#[tokio::test]
async fn a_cookie_request_without_origin_is_judged_by_sec_fetch_site_then_referer() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let browser = signed_in_operator(&server, &admin).await;
    let estop = |header: &'static str, value: String| {
        browser.post(server.url("/api/v1/rigs/sim/estop")).header(header, value).send()
    };
    let forged = [
        ("referer", "http://evil.example/attack.html".to_string(), "evil.example"),
        ("sec-fetch-site", "cross-site".to_string(), "cross-site"),
        ("sec-fetch-site", "same-site".to_string(), "same-site"),
    ];
    for (header, value, named) in forged {
        let response = estop(header, value.clone()).await.expect("an answer");
        let status = response.status();
        let body: Value = response.json().await.unwrap_or(Value::Null);
        assert_problem(status, &body, StatusCode::FORBIDDEN, &format!("{header}: {value}"));
        assert!(body["detail"].as_str().unwrap_or("").contains(named), "{body}");
    }
    // Nothing reached the rig: it is not tripped (the forged E-STOP would have latched a trip).
    let rig = server.get_json(&admin, "/api/v1/rigs/sim").await;
    assert_eq!(rig["tripped"], false, "{rig}");
    // The console's own page says so, either way, and is obeyed.
    let response = estop("sec-fetch-site", "same-origin".into()).await.expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(5), |r| r["tripped"] == true).await;
    let response = browser
        .post(server.url("/api/v1/rigs/sim/clear-trip"))
        .header("referer", format!("{}/console", server.base))
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
}

#[tokio::test]
async fn a_revoked_token_is_refused_at_once_and_secrets_are_never_listed() {
    let server = Server::start();
    let admin = server.client();
    let (status, created) =
        server.post_json(&admin, "/api/v1/tokens", json!({"name": "nightly sweep", "role": "operator"})).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let secret = created["token"].as_str().expect("the secret, once").to_string();
    let script = client_with_token(&secret);
    let (status, me) = (StatusCode::OK, server.get_json(&script, "/api/v1/session").await);
    assert_eq!(
        (status, me["name"].as_str(), me["role"].as_str()),
        (StatusCode::OK, Some("token:nightly sweep"), Some("operator"))
    );
    // Its use is recorded after the answer (bookkeeping never delays a request): soon, not at once.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    let entry = loop {
        let listed =
            admin.get(server.url("/api/v1/tokens")).send().await.expect("an answer").text().await.expect("text");
        assert!(!listed.contains(&secret), "the list shows a secret");
        let tokens: Value = serde_json::from_str(&listed).expect("JSON");
        let entry = tokens["tokens"].as_array().expect("tokens").iter().find(|t| t["name"] == "nightly sweep").cloned();
        let entry = entry.expect("the token is listed");
        if entry["last_used_at"].is_string() || std::time::Instant::now() > deadline {
            break entry;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    assert!(entry["last_used_at"].is_string(), "its use is recorded: {entry}");
    let id = entry["id"].as_i64().expect("an id");
    let response = admin.delete(server.url(&format!("/api/v1/tokens/{id}"))).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    let response = script.get(server.url("/api/v1/rigs")).send().await.expect("an answer");
    let status = response.status();
    let body: Value = response.json().await.unwrap_or(Value::Null);
    assert_problem(status, &body, StatusCode::UNAUTHORIZED, "a revoked token");
    assert!(body["detail"].as_str().unwrap_or("").contains("revoked"), "{body}");
    // The command line's tokens are refused as promptly, and a made-up one never works.
    let response = client_with_token("mlt_0000").get(server.url("/api/v1/rigs")).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
}

/// A user and a token that acts as them.
async fn user_with_token(server: &Server, admin: &reqwest::Client, name: &str, role: &str) -> reqwest::Client {
    let (status, body) = server
        .post_json(admin, "/api/v1/users", json!({"name": name, "role": role, "password": format!("{name}-password")}))
        .await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    let (status, body) = server
        .post_json(admin, "/api/v1/tokens", json!({"name": format!("{name}'s script"), "role": role, "user": name}))
        .await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    client_with_token(body["token"].as_str().expect("a token"))
}

fn step(duration_s: f64) -> Value {
    json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s})
}

#[tokio::test]
async fn one_operator_holds_a_rig_and_others_are_told_who() {
    let server = Server::start_with(&["--lease-timeout-s", "2"]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let alice = user_with_token(&server, &admin, "alice", "operator").await;
    let bob = user_with_token(&server, &admin, "bob", "operator").await;

    // Alice's script launches without asking for the rig: the launch takes its lease.
    let (status, created) = server.post_json(&alice, "/api/v1/experiments", step(30.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let run_id = created["run_id"].as_i64().expect("a run");
    let rig = server.get_json(&bob, "/api/v1/rigs/sim").await;
    assert_eq!(rig["lease"]["holder"], "alice", "others see who holds it: {rig}");
    // Bob cannot stop her run, change its gains or take the rig: 409 naming her.
    for (method, path, body) in [
        ("POST", "/api/v1/rigs/sim/stop", json!({})),
        ("PUT", "/api/v1/rigs/sim/gains", json!({"kind": "pi", "kp": 50, "ki": 900})),
        ("POST", "/api/v1/rigs/sim/lease", json!({})),
        ("POST", "/api/v1/experiments", step(1.0)),
    ] {
        let request = bob.request(reqwest::Method::from_bytes(method.as_bytes()).expect("a method"), server.url(path));
        let response = request.json(&body).send().await.expect("an answer");
        let status = response.status();
        let problem: Value = response.json().await.unwrap_or(Value::Null);
        assert_problem(status, &problem, StatusCode::CONFLICT, path);
        assert_eq!(problem["holder"], "alice", "{path}: {problem}");
        assert!(problem["detail"].as_str().unwrap_or("").contains("alice"), "{problem}");
    }
    // E-STOP is never gated: Bob's stops the rig at once.
    let (status, reply) = server.post_json(&bob, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!((status, reply["acknowledged"].as_bool()), (StatusCode::OK, Some(true)), "{reply}");
    let run = server.wait_for_run(&admin, run_id, LONG).await;
    assert_eq!(run["end_reason"], "estop", "{}", run["end_reason"]);
    assert_eq!(run["launched_by"], "alice", "a run records who launched it: {run}");
    // After two silent seconds Alice's lease lapses, and Bob's clear-trip takes the rig.
    tokio::time::sleep(Duration::from_millis(2300)).await;
    let (status, reply) = server.post_json(&bob, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{reply}");
    let lease = server.get_json(&alice, "/api/v1/rigs/sim/lease").await;
    assert_eq!(lease["lease"]["holder"], "bob", "{lease}");
    // Alice cannot release Bob's lease; an admin takes it over, and that is recorded.
    let response = alice.delete(server.url("/api/v1/rigs/sim/lease")).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::CONFLICT);
    let (status, taken) = server.post_json(&bob, "/api/v1/rigs/sim/lease", json!({"take_over": true})).await;
    assert_eq!(status, StatusCode::FORBIDDEN, "only an admin takes over: {taken}");
    let (status, taken) = server.post_json(&admin, "/api/v1/rigs/sim/lease", json!({"take_over": true})).await;
    assert_eq!((status, taken["holder"].as_str()), (StatusCode::OK, Some("token:tests-admin")), "{taken}");
    let audit = server.get_json(&admin, "/api/v1/audit?action=lease_takeover").await;
    let entry = &audit["entries"][0];
    assert_eq!(entry["actor"], "token:tests-admin", "{audit}");
    assert!(entry["message"].as_str().unwrap_or("").contains("from bob"), "{audit}");
    // The holder gives it back; then it is free.
    let response = admin.delete(server.url("/api/v1/rigs/sim/lease")).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(server.get_json(&bob, "/api/v1/rigs/sim/lease").await["lease"], Value::Null);
}

#[tokio::test]
async fn the_audit_log_records_every_action_with_who_where_and_what_came_of_it() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let operator = user_with_token(&server, &admin, "olga", "operator").await;
    let viewer = user_with_token(&server, &admin, "vic", "viewer").await;
    let browser = reqwest::Client::builder().cookie_store(true).build().expect("a client");
    // A failed and a good sign-in.
    let (status, _) =
        server.post_json(&browser, "/api/v1/session", json!({"user": "olga", "password": "wrong one"})).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    let (status, _) =
        server.post_json(&browser, "/api/v1/session", json!({"user": "olga", "password": "olga-password"})).await;
    assert_eq!(status, StatusCode::OK);
    // A day's actions: launch, gains, stop, E-STOP, clear-trip, parameters, notes, a batch, tokens, users.
    let (status, created) = server.post_json(&operator, "/api/v1/experiments", step(30.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let run_id = created["run_id"].as_i64().expect("a run");
    server.poll(&admin, "/api/v1/rigs/sim", LONG, |r| r["running_run"] == run_id).await;
    let (status, reply) =
        server.put_json(&operator, "/api/v1/rigs/sim/gains", json!({"kind": "pi", "kp": 50, "ki": 900})).await;
    assert_eq!(status, StatusCode::OK, "{reply}");
    let (status, _) = server.post_json(&operator, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    server.wait_for_run(&admin, run_id, LONG).await;
    let (status, _) = server.post_json(&viewer, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, StatusCode::FORBIDDEN, "a viewer's stop is refused, and recorded");
    let (status, _) = server.post_json(&viewer, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, _) = server.post_json(&operator, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, _) = server
        .put_json(&admin, "/api/v1/rigs/sim/parameters", json!({"kd_nm_per_rad": 2.5, "c_nm_s_per_rad": 0.1}))
        .await;
    assert_eq!(status, StatusCode::OK);
    let response = operator
        .patch(server.url(&format!("/api/v1/runs/{run_id}")))
        .json(&json!({"notes": "valve 2 sticky"}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    let batch = json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}, "grid": {"controller.kp": [40, 60]}});
    let (status, _) = server.post_json(&operator, "/api/v1/batches", batch).await;
    assert_eq!(status, StatusCode::ACCEPTED);
    let (status, created) = server.post_json(&admin, "/api/v1/tokens", json!({"name": "temp", "role": "viewer"})).await;
    assert_eq!(status, StatusCode::CREATED);
    let response =
        admin.delete(server.url(&format!("/api/v1/tokens/{}", created["id"]))).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    let response = admin
        .patch(server.url("/api/v1/users/vic"))
        .json(&json!({"role": "operator"}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);
    let response = browser.delete(server.url("/api/v1/session")).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::OK);

    let audit = server.get_json(&admin, "/api/v1/audit?limit=1000").await;
    let entries = audit["entries"].as_array().expect("entries").clone();
    let find = |action: &str, actor: &str, outcome: &str| {
        entries.iter().find(|e| e["action"] == action && e["actor"] == actor && e["outcome"] == outcome).cloned()
    };
    for (action, actor, outcome) in [
        ("sign_in", "olga", "refused"),
        ("sign_in", "olga", "ok"),
        ("launch", "olga", "ok"),
        ("gains", "olga", "ok"),
        ("stop", "olga", "ok"),
        ("stop", "vic", "refused"),
        ("estop", "vic", "ok"),
        ("clear-trip", "olga", "ok"),
        ("parameters", "token:tests-admin", "ok"),
        ("run_edit", "olga", "ok"),
        ("batch", "olga", "ok"),
        ("token_create", "token:tests-admin", "ok"),
        ("token_revoke", "token:tests-admin", "ok"),
        ("user_add", "token:tests-admin", "ok"),
        ("user_change", "token:tests-admin", "ok"),
        ("sign_out", "olga", "ok"),
    ] {
        let entry =
            find(action, actor, outcome).unwrap_or_else(|| panic!("no {outcome} {action} by {actor} in {audit}"));
        assert_eq!(entry["remote"], "127.0.0.1", "from where: {entry}");
        assert!(entry["at"].is_string() && entry["status"].is_i64(), "{entry}");
        assert!(entry["via"] == "token" || entry["via"] == "session" || entry["via"] == "none", "{entry}");
    }
    // What was asked is kept, but never a password.
    let gains = find("gains", "olga", "ok").expect("the gain change");
    assert_eq!(gains["request"]["kp"], 50, "{gains}");
    assert_eq!(gains["rig"], "sim", "{gains}");
    let refused = find("sign_in", "olga", "refused").expect("the failed sign-in");
    assert_eq!(refused["request"]["password"], "(removed)", "{refused}");
    assert!(!audit.to_string().contains("olga-password") && !audit.to_string().contains("wrong one"));
    let refused_stop = find("stop", "vic", "refused").expect("the viewer's stop");
    assert_eq!(refused_stop["status"], 403, "{refused_stop}");
    assert!(refused_stop["message"].as_str().unwrap_or("").contains("needs operator"), "{refused_stop}");
    // Filters narrow it; a viewer may not read it.
    let only = server.get_json(&admin, "/api/v1/audit?actor=vic&outcome=refused").await;
    assert!(
        only["entries"].as_array().is_some_and(|e| !e.is_empty() && e.iter().all(|e| e["actor"] == "vic")),
        "{only}"
    );
    let response = viewer.get(server.url("/api/v1/audit")).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::FORBIDDEN);
}

#[tokio::test]
async fn the_first_start_prints_a_one_time_link_and_passwords_sign_in_with_a_strict_cookie() {
    let server = Server::start();
    let link = server.sign_in_url();
    assert!(link.starts_with(&server.base) && link.contains("/sign-in?code="), "{link}");
    let browser = reqwest::Client::builder()
        .cookie_store(true)
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .expect("a client");
    let response = browser.get(&link).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    let cookie = response.headers()["set-cookie"].to_str().expect("text").to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    assert!(!cookie.contains("Secure"), "plain HTTP on loopback: no Secure flag ({cookie})");
    let me = server.get_json(&browser, "/api/v1/session").await;
    assert_eq!((me["name"].as_str(), me["role"].as_str()), (Some("admin"), Some("admin")), "{me}");
    // Once only.
    let again = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().expect("a client");
    assert_eq!(again.get(&link).send().await.expect("an answer").status(), StatusCode::UNAUTHORIZED);
    // A page without a session sends the visitor to sign in.
    let response = again.get(server.url("/runs")).send().await.expect("an answer");
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(response.headers()["location"], "/login?next=%2Fruns");

    // `muscle-lab user add` reads the password from standard input.
    use std::io::Write;
    let mut add = std::process::Command::new(system_tests::binary("muscle-lab"))
        .arg("--data-dir")
        .arg(&server.data_dir)
        .args(system_tests::engine::archive_args(&server.data_dir))
        .args(["user", "add", "tech", "--role", "operator"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("user add runs");
    add.stdin.take().expect("stdin").write_all(b"lab-day-2026\n").expect("the password is sent");
    let output = add.wait_with_output().expect("user add ends");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stdout));
    let tech = reqwest::Client::builder().cookie_store(true).build().expect("a client");
    let (status, body) =
        server.post_json(&tech, "/api/v1/session", json!({"user": "tech", "password": "nope-nope"})).await;
    assert_problem(status, &body, StatusCode::UNAUTHORIZED, "a wrong password");
    let (status, body) =
        server.post_json(&tech, "/api/v1/session", json!({"user": "tech", "password": "lab-day-2026"})).await;
    assert_eq!((status, body["role"].as_str()), (StatusCode::OK, Some("operator")), "{body}");
    let page = tech.get(server.url("/")).send().await.expect("an answer").text().await.expect("a page");
    assert!(page.contains("data-user=\"tech\"") && page.contains("Sign out"), "the nav shows who you are");
    assert!(!page.contains("href=\"/admin\""), "an operator sees no admin page");
    // Signing out ends the session.
    assert_eq!(tech.delete(server.url("/api/v1/session")).send().await.expect("an answer").status(), StatusCode::OK);
    assert_eq!(
        tech.get(server.url("/api/v1/session")).send().await.expect("an answer").status(),
        StatusCode::UNAUTHORIZED
    );
}

#[test]
fn a_network_address_without_tls_is_refused_unless_asked_for() {
    let output = std::process::Command::new(system_tests::binary("muscle-lab"))
        .args(["--bind", "0.0.0.0:0", "--data-dir"])
        .arg(tempfile::tempdir().expect("a dir").path())
        .output()
        .expect("muscle-lab runs");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--tls-cert") && stderr.contains("--insecure-http"), "{stderr}");
}

#[tokio::test]
async fn the_servers_own_core_answers_only_the_holder_of_the_data_folders_secret() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let secret_file = server.data_dir.join("core.token");
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(&secret_file).expect("core.token exists").permissions().mode();
    assert_eq!(mode & 0o077, 0, "core.token is the server user's alone: {mode:o}");
    let socket = format!("unix:{}", server.data_dir.join("sim.sock").display());
    match rt_core::client::Client::connect(&socket, "intruder") {
        Err(rt_core::client::ClientError::Refused(message)) => assert!(message.contains("shared secret"), "{message}"),
        Err(e) => panic!("refused for another reason: {e}"),
        Ok(client) => panic!("a hello without the secret got {:?}", client.role),
    }
    // The server itself is connected and in control.
    let rig = server.get_json(&admin, "/api/v1/rigs/sim").await;
    assert_eq!((rig["connected"].as_bool(), rig["role"].as_str()), (Some(true), Some("control")), "{rig}");
}

/// `muscle-lab --tls-cert --tls-key` serves HTTPS (rustls), with Secure cookies; checked with the
/// `openssl` and `curl` command-line tools as an independent client.
#[test]
fn with_a_certificate_it_serves_https_and_its_cookies_are_secure() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    let made = std::process::Command::new("openssl")
        .args(["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=localhost"])
        .args(["-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1", "-keyout"])
        .arg(&key)
        .arg("-out")
        .arg(&cert)
        .output()
        .expect("openssl runs (Debian's openssl package)");
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let data = tempfile::tempdir().expect("a data dir");
    let (cert_arg, key_arg) = (cert.to_str().expect("utf-8"), key.to_str().expect("utf-8"));
    let server = Server::start_in_with_args(
        data.path(),
        &["--tls-cert", cert_arg, "--tls-key", key_arg, "--foxglove", "127.0.0.1:0"],
    );
    let link = server.sign_in_url();
    assert!(link.starts_with("https://"), "the printed link is https: {link}");
    let https = server.base.replacen("http://", "https://", 1);
    let curl = |args: &[&str]| {
        let out = std::process::Command::new("curl")
            .args(["-s", "--cacert", cert_arg, "-H", &format!("Authorization: Bearer {}", server.token)])
            .args(args)
            .output()
            .expect("curl runs");
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let rigs = curl(&[&format!("{https}/api/v1/rigs")]);
    assert!(rigs.contains("\"rigs\""), "over TLS: {rigs}");
    let link = link.replacen("127.0.0.1", "localhost", 1);
    let headers = curl(&["-D", "-", "-o", "/dev/null", &link]);
    let cookie = headers.lines().find(|l| l.to_ascii_lowercase().starts_with("set-cookie")).unwrap_or_default();
    assert!(
        cookie.contains("Secure") && cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{headers}"
    );
    // The Foxglove endpoint is served over TLS too (wss://): its own problem documents come back.
    let foxglove = server.foxglove.clone().expect("--foxglove");
    assert!(foxglove.starts_with("wss://"), "{foxglove}");
    let answer = curl(&[&format!("{}/?token={}", foxglove.replacen("wss://", "https://", 1), server.token)]);
    assert!(answer.contains("foxglove.sdk.v1 or foxglove.websocket.v1"), "over TLS: {answer}");
    // Plain HTTP to the TLS port gets nowhere.
    let plain =
        std::process::Command::new("curl").args(["-s", "-m", "5", &format!("{}/api/v1/rigs", server.base)]).output();
    assert!(plain.map(|o| !String::from_utf8_lossy(&o.stdout).contains("\"rigs\"")).unwrap_or(true));
}

/// A password guesser is held back per user name and address: after five wrong passwords the sixth
/// try is a 429 with Retry-After, even with the right password, before any password is checked;
/// other users are not affected, and every attempt is in the audit log.
#[tokio::test]
async fn password_guessing_is_throttled_per_user_name() {
    let server = Server::start();
    let admin = server.client();
    for name in ["vera", "walt"] {
        let body = json!({"name": name, "role": "viewer", "password": format!("{name}-secret-1")});
        let (status, created) = server.post_json(&admin, "/api/v1/users", body).await;
        assert_eq!(status, StatusCode::CREATED, "{created}");
    }
    let guesser = reqwest::Client::new();
    let started = std::time::Instant::now();
    for i in 0..5 {
        let (status, _) = server
            .post_json(&guesser, "/api/v1/session", json!({"user": "vera", "password": format!("guess {i}")}))
            .await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "guess {i}");
    }
    eprintln!("FIGURE sign-in: 5 wrong passwords took {:.2} s", started.elapsed().as_secs_f64());
    let response = guesser
        .post(server.url("/api/v1/session"))
        .json(&json!({"user": "vera", "password": "vera-secret-1"}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
    let retry: u64 = response.headers()["retry-after"].to_str().ok().and_then(|r| r.parse().ok()).expect("Retry-After");
    assert_eq!(retry, 1, "the back-off starts at 1 s");
    let body: Value = response.json().await.expect("a problem");
    assert!(body["detail"].as_str().unwrap_or("").contains("too many failed sign-ins for \"vera\""), "{body}");
    let (status, me) = server
        .post_json(&reqwest::Client::new(), "/api/v1/session", json!({"user": "walt", "password": "walt-secret-1"}))
        .await;
    assert_eq!((status, &me["name"]), (StatusCode::OK, &json!("walt")), "{me}");
    let audit = server.get_json(&admin, "/api/v1/audit?actor=vera&limit=100").await;
    let statuses: Vec<i64> =
        audit["entries"].as_array().into_iter().flatten().filter_map(|e| e["status"].as_i64()).collect();
    assert_eq!(statuses.iter().filter(|s| **s == 401).count(), 5, "{audit}");
    assert_eq!(statuses.iter().filter(|s| **s == 429).count(), 1, "{audit}");
}

/// Revocation reaches open sockets: a live stream opened with a token closes within a second of
/// the token's revocation, and one opened with a user's token within a second of the user's
/// disable, with a close frame that says why.
#[tokio::test]
async fn revoking_a_token_or_disabling_its_user_closes_their_live_streams_within_a_second() {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let (status, body) = server
        .post_json(&admin, "/api/v1/users", json!({"name": "wendy", "role": "viewer", "password": "correct horse"}))
        .await;
    assert!(status.is_success(), "{body}");
    for (name, user, revoke) in [("kiosk", None, true), ("wendy-wall", Some("wendy"), false)] {
        let mut body = json!({"name": name, "role": "viewer"});
        if let Some(user) = user {
            body["user"] = json!(user);
        }
        let (status, created) = server.post_json(&admin, "/api/v1/tokens", body).await;
        assert!(status.is_success(), "{created}");
        let mut request = server.ws_request("/api/v1/rigs/sim/live?fps=5");
        let bearer = format!("Bearer {}", created["token"].as_str().unwrap()).parse().unwrap();
        request.headers_mut().insert("authorization", bearer);
        let (mut socket, _) = tokio_tungstenite::connect_async(request).await.expect("a live stream");
        let first = socket.next().await.expect("a frame").expect("a frame");
        assert!(matches!(first, Message::Text(_)), "{first:?}");
        let response = if revoke {
            admin.delete(server.url(&format!("/api/v1/tokens/{}", created["id"]))).send().await.unwrap()
        } else {
            admin.patch(server.url("/api/v1/users/wendy")).json(&json!({"disabled": true})).send().await.unwrap()
        };
        assert_eq!(response.status(), StatusCode::OK);
        let changed = std::time::Instant::now();
        let closed = tokio::time::timeout(Duration::from_secs(5), async {
            while let Some(Ok(message)) = socket.next().await {
                if let Message::Close(frame) = message {
                    return frame.map(|f| f.reason.to_string());
                }
            }
            None
        })
        .await
        .expect("the stream ends");
        let after = changed.elapsed();
        assert!(closed.as_deref().is_some_and(|r| r.contains("revoked")), "{name}: {closed:?}");
        assert!(after < Duration::from_secs(1), "{name}: closed {after:?} after the change");
        eprintln!("FIGURE live stream of {name} closed {:.0} ms after the change", after.as_secs_f64() * 1e3);
    }
}

/// A `Host` that only starts like one of this server's names is not one of them.
#[tokio::test]
async fn a_host_header_that_only_starts_like_this_servers_name_is_refused() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = Server::start();
    for (host, expected) in
        [("[::1]evil.com", "400"), ("localhost@evil.com", "400"), ("evil.com", "421"), ("localhost", "200")]
    {
        let mut stream = tokio::net::TcpStream::connect(server.addr()).await.unwrap();
        let request = format!("GET /api/v1/openapi.json HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n");
        stream.write_all(request.as_bytes()).await.unwrap();
        let mut answer = vec![0u8; 64];
        let n = stream.read(&mut answer).await.unwrap();
        let status = String::from_utf8_lossy(&answer[..n]);
        assert!(status.starts_with(&format!("HTTP/1.1 {expected}")), "Host {host}: {status}");
    }
}
