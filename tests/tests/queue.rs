//! Each rig's experiment queue, unattended as a lab script leaves it: five realtime experiments and
//! a 2 × 2 realtime sweep queued, the server killed in the middle and started again (the queue
//! comes back paused, the run it was doing interrupted), resumed, and every run archived once in
//! order; an E-STOP mid-queue pauses it; a console launch while it runs is refused naming it.

use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;

fn step(amplitude_deg: f64) -> Value {
    json!({"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": amplitude_deg}, "duration_s": 2.5})
}

async fn queue(server: &Server, client: &reqwest::Client) -> Value {
    server.get_json(client, "/api/v1/rigs/sim/queue").await
}

fn time_s(at: &Value) -> f64 {
    let at = at.as_str().expect("a time");
    let parsed = time::OffsetDateTime::parse(at, &time::format_description::well_known::Rfc3339).expect("RFC 3339");
    parsed.unix_timestamp_nanos() as f64 / 1e9
}

#[tokio::test]
async fn a_queue_survives_a_restart_paused_and_archives_every_run_once_in_order() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let mut server = Server::start_in(dir.path());
    let client = server.client();
    server.wait_for_rig(&client).await;
    let mut items = Vec::new();
    for (i, amplitude) in [5.0, 6.0, 7.0, 8.0, 9.0].into_iter().enumerate() {
        let mut experiment = step(amplitude);
        if i == 2 {
            // Long enough that the kill below lands inside it, not just after it.
            experiment["duration_s"] = json!(8);
        }
        let (status, created) =
            server.post_json(&client, "/api/v1/rigs/sim/queue", json!({"experiment": experiment})).await;
        assert_eq!(status, StatusCode::CREATED, "{created}");
        items.push(created["item_id"].as_i64().expect("an item"));
    }
    let sweep = json!({"sweep": {"base": step(5.0), "grid": {"reference.amplitude_deg": [5, 7], "duration_s": [2.5, 3]}}, "tag": "sweep"});
    let (status, created) = server.post_json(&client, "/api/v1/rigs/sim/queue", sweep).await;
    assert_eq!((status, created["experiments"].as_u64()), (StatusCode::CREATED, Some(4)), "{created}");
    items.push(created["item_id"].as_i64().expect("an item"));
    let listed = queue(&server, &client).await;
    assert_eq!(listed["state"], "running", "an idle queue starts when given work: {listed}");
    assert!(listed["estimated_s"].as_f64().is_some_and(|s| s >= 23.0), "an ETA: {listed}");
    // Each item says what it runs: its 5°, 6°, … step, not only "item 3".
    let amplitudes: Vec<f64> = listed["items"]
        .as_array()
        .expect("items")
        .iter()
        .take(5)
        .map(|item| item["experiment"]["reference"]["amplitude_deg"].as_f64().unwrap_or(f64::NAN))
        .collect();
    assert_eq!(amplitudes, [5.0, 6.0, 7.0, 8.0, 9.0], "{listed}");
    // A console launch while the queue runs is refused, naming it.
    let (status, refused) = server
        .post_json(&client, "/api/v1/experiments", json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}))
        .await;
    assert_eq!(status, StatusCode::CONFLICT, "{refused}");
    assert!(refused["detail"].as_str().unwrap_or("").contains("queue"), "{refused}");

    // Kill the server during the third run: once its run is on the rig, well before its 8 s end.
    let third = server
        .poll(&client, "/api/v1/rigs/sim/queue", Duration::from_secs(60), |q| {
            q["items"][0]["item_id"] == items[2] && q["items"][0]["run_ids"].as_array().is_some_and(|r| !r.is_empty())
        })
        .await;
    let third_run = third["items"][0]["run_ids"][0].clone();
    server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"] == third_run).await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    server.kill();
    let server = Server::start_in(dir.path());
    let client = server.client();
    server.wait_for_rig(&client).await;
    let after = queue(&server, &client).await;
    assert_eq!(after["state"], "paused", "it never resumes by itself: {after}");
    assert!(after["paused_reason"].as_str().unwrap_or("").contains("restarted"), "{after}");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(queue(&server, &client).await["state"], "paused");
    // The server crashed, so its rig's core comes back tripped (core_restarted) until cleared.
    let rig = server.get_json(&client, "/api/v1/rigs/sim").await;
    assert_eq!(rig["state"]["trip"]["reason"], "core_restarted", "{rig}");
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/queue/resume", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let started = Instant::now();
    let done = server.poll(&client, "/api/v1/rigs/sim/queue", Duration::from_secs(120), |q| q["state"] == "idle").await;
    eprintln!("FIGURE queue: the rest ran in {:.1} s after the resume", started.elapsed().as_secs_f64());

    // Every item is done, each run archived once, in the queue's order.
    let by_id = |id: i64| done["items"].as_array().expect("items").iter().find(|i| i["item_id"] == id).cloned();
    let mut run_ids = Vec::new();
    for id in &items {
        let item = by_id(*id).unwrap_or_else(|| panic!("item {id} in the history: {done}"));
        if *id == items[2] {
            // Its run was interrupted by the restart: the history says so.
            assert_eq!(item["status"], "failed", "{item}");
            assert!(item["detail"].as_str().unwrap_or("").contains("interrupted"), "{item}");
        } else {
            assert_eq!(item["status"], "done", "{item}");
        }
        run_ids.extend(item["run_ids"].as_array().expect("run ids").iter().map(|r| r.as_i64().expect("an id")));
    }
    assert_eq!(run_ids.len(), 9, "five experiments and a 2 × 2 sweep: {run_ids:?}");
    assert!(run_ids.windows(2).all(|w| w[0] < w[1]), "in order, none twice: {run_ids:?}");
    let runs = server.get_json(&client, "/api/v1/runs?limit=100").await;
    let archived: Vec<i64> =
        runs["runs"].as_array().expect("runs").iter().map(|r| r["id"].as_i64().expect("id")).collect();
    assert_eq!(archived.len(), 9, "nothing ran twice or outside the queue: {archived:?}");
    let mut gaps = Vec::new();
    let mut previous: Option<Value> = None;
    for id in &run_ids {
        let run = server.get_json(&client, &format!("/api/v1/runs/{id}")).await;
        let expected = if *id == run_ids[2] { "interrupted" } else { "completed" };
        assert_eq!(run["status"], expected, "run {id}: {}", run["status"]);
        assert_eq!(run["launched_by"], "token:tests-admin", "queued work runs as its owner");
        if let Some(prev) = &previous
            && expected == "completed"
            && prev["status"] == "completed"
        {
            // The gap less the arm's own return to rest (the queue waits for it): the queue's overhead.
            let rested = prev["events"].as_array().into_iter().flatten().find(|e| e["kind"] == "queue_rested");
            let returned = rested.and_then(|e| e["body"]["returned_to_rest_s"].as_f64()).unwrap_or(0.0);
            let gap = time_s(&run["started_at"]) - time_s(&prev["ended_at"]);
            gaps.push((gap, gap - returned));
        }
        previous = Some(run);
    }
    let sweep_run = server.get_json(&client, &format!("/api/v1/runs/{}", run_ids[8])).await;
    assert_eq!(sweep_run["tags"], json!(["sweep"]), "{}", sweep_run["tags"]);
    let worst = |pick: fn(&(f64, f64)) -> f64| gaps.iter().map(pick).fold(0.0, f64::max);
    let mean = |pick: fn(&(f64, f64)) -> f64| gaps.iter().map(pick).sum::<f64>() / gaps.len() as f64;
    eprintln!(
        "FIGURE queue idle time between runs (rest_s 0): mean {:.3} s, worst {:.3} s, of which the queue's own overhead \
         (less the arm's return to rest) mean {:.3} s, worst {:.3} s, over {} gaps",
        mean(|g| g.0),
        worst(|g| g.0),
        mean(|g| g.1),
        worst(|g| g.1),
        gaps.len()
    );
    // The overhead is a figure (it depends on the machine's load); the bound only catches a queue
    // that waits needlessly (a sleep of seconds), which no busy machine explains.
    assert!(worst(|g| g.1) < 5.0, "the queue adds far under 5 s to the arm's return to rest: {gaps:?}");
}

#[tokio::test]
async fn an_estop_mid_queue_pauses_it_and_nothing_more_runs_until_resumed() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let long =
        json!({"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 20});
    let (status, created) =
        server.post_json(&client, "/api/v1/rigs/sim/queue", json!({"experiment": long, "repeat": 3})).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(20), |r| r["running_run"].is_i64()).await;
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let paused =
        server.poll(&client, "/api/v1/rigs/sim/queue", Duration::from_secs(20), |q| q["state"] == "paused").await;
    assert!(paused["paused_reason"].as_str().unwrap_or("").contains("estop"), "{paused}");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let still = queue(&server, &client).await;
    assert_eq!(still["items"][0]["launched"], 1, "nothing more ran: {still}");
    assert_eq!(server.get_json(&client, "/api/v1/rigs/sim").await["running_run"], Value::Null);
    // Removing, moving and pausing answer with the queue; abort stops a running one.
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/clear-trip", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/queue/resume", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(20), |r| r["running_run"].is_i64()).await;
    let (status, aborted) = server.post_json(&client, "/api/v1/rigs/sim/queue/abort", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{aborted}");
    assert!(aborted["paused_reason"].as_str().unwrap_or("").contains("aborted"), "{aborted}");
    server.poll(&client, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"].is_null()).await;
    let after = queue(&server, &client).await;
    assert_eq!((after["state"].as_str(), after["items"][0]["launched"].as_i64()), (Some("paused"), Some(2)), "{after}");
    let audit = server.get_json(&client, "/api/v1/audit?action=queue_abort").await;
    assert_eq!(audit["entries"][0]["outcome"], "ok", "{audit}");
}

#[tokio::test]
async fn a_realtime_batch_is_queued_on_its_rig_and_shown_as_a_batch() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let sweep = json!({"mode": "realtime", "rig": "sim", "base": step(5.0),
                       "grid": {"reference.amplitude_deg": [5, 7], "duration_s": [2.5, 3]}, "tag": "rt-sweep"});
    let (status, created) = server.post_json(&client, "/api/v1/batches", sweep).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{created}");
    let (batch, item) =
        (created["batch_id"].as_i64().expect("a batch"), created["queue_item"].as_i64().expect("an item"));
    let listed = queue(&server, &client).await;
    assert_eq!(listed["items"][0]["item_id"], item, "{listed}");
    let done = server
        .poll(&client, &format!("/api/v1/batches/{batch}"), Duration::from_secs(90), |b| b["status"] == "completed")
        .await;
    assert_eq!((done["total"].as_i64(), done["done"].as_i64()), (Some(4), Some(4)), "{done}");
    let runs = done["runs"].as_array().expect("the batch's runs");
    assert_eq!(runs.len(), 4, "{done}");
    // The same request simulated is still a simulated batch; a realtime one needs its rig.
    let (status, _) = server
        .post_json(&client, "/api/v1/batches", json!({"mode": "simulate", "base": {"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}, "grid": {"controller.kp": [40, 60]}}))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED);
    let (status, refused) = server
        .post_json(
            &client,
            "/api/v1/batches",
            json!({"mode": "realtime", "base": step(5.0), "grid": {"duration_s": [2, 3]}}),
        )
        .await;
    assert_eq!((status, refused["field"].as_str()), (StatusCode::UNPROCESSABLE_ENTITY, Some("rig")), "{refused}");
}

/// The largest item a rig's queue takes (10,000 experiments), and the fullest queue (1,000 items,
/// or 10,000 waiting experiments): taken, listed, and past them a clear 429 or 422, never a queue
/// that cannot be read.
#[tokio::test]
async fn the_largest_item_and_the_fullest_queue_are_taken_and_past_them_refused() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (status, paused) = server.post_json(&client, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert_eq!((status, &paused["state"]), (StatusCode::OK, &json!("paused")), "{paused}");
    let amplitudes: Vec<f64> = (0..100).map(|i| 1.0 + f64::from(i) * 0.05).collect();
    let largest = json!({"sweep": {"base": step(5.0), "grid": {"reference.amplitude_deg": amplitudes}}, "repeat": 100});
    let started = Instant::now();
    let (status, created) = server.post_json(&client, "/api/v1/rigs/sim/queue", largest.clone()).await;
    let queued_s = started.elapsed().as_secs_f64();
    assert_eq!((status, created["experiments"].as_u64()), (StatusCode::CREATED, Some(10_000)), "{created}");
    let big = created["item_id"].as_i64().expect("an item");
    let started = Instant::now();
    let listed = queue(&server, &client).await;
    let listed_s = started.elapsed().as_secs_f64();
    assert_eq!(listed["items"][0]["experiments"], 10_000, "{}", listed["items"][0]);
    eprintln!(
        "FIGURE queue: a 10,000-experiment item queued in {queued_s:.2} s, the queue listed in {listed_s:.3} s (debug build)"
    );
    // One experiment more than a rig's queue holds: 429, saying so.
    let response = client
        .post(server.url("/api/v1/rigs/sim/queue"))
        .json(&json!({"experiment": step(5.0)}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(response.headers().contains_key("retry-after"));
    let refused: Value = response.json().await.expect("a problem");
    assert!(refused["detail"].as_str().unwrap_or("").contains("10000 experiments waiting"), "{refused}");
    // An item larger than any item may be: 422 naming repeat.
    let mut larger = largest;
    larger["repeat"] = json!(101);
    let (status, refused) = server.post_json(&client, "/api/v1/rigs/sim/queue", larger).await;
    assert_eq!((status, &refused["field"]), (StatusCode::UNPROCESSABLE_ENTITY, &json!("repeat")), "{refused}");
    let removed = client.delete(server.url(&format!("/api/v1/rigs/sim/queue/{big}"))).send().await.expect("an answer");
    assert_eq!(removed.status(), StatusCode::OK);

    // A thousand items, then the thousand-and-first is refused.
    let started = Instant::now();
    for i in 0..1000 {
        let (status, created) = server
            .post_json(&client, "/api/v1/rigs/sim/queue", json!({"experiment": step(5.0), "tag": format!("n{i}")}))
            .await;
        assert_eq!(status, StatusCode::CREATED, "item {i}: {created}");
    }
    eprintln!("FIGURE queue: 1,000 items queued one by one in {:.1} s (debug build)", started.elapsed().as_secs_f64());
    let (status, refused) = server.post_json(&client, "/api/v1/rigs/sim/queue", json!({"experiment": step(5.0)})).await;
    assert_eq!(status, StatusCode::TOO_MANY_REQUESTS, "{refused}");
    assert!(refused["detail"].as_str().unwrap_or("").contains("1000 items"), "{refused}");
    let full = queue(&server, &client).await;
    assert_eq!(full["state"], "paused", "nothing ran: {}", full["state"]);
    assert_eq!(full["items"].as_array().map(|i| i.iter().filter(|i| i["status"] == "queued").count()), Some(1000));
}

/// A realtime batch whose queue item is removed before all its runs says so (`incomplete`) instead
/// of `running` for ever, so a script waiting on it stops.
#[tokio::test]
async fn a_realtime_batch_whose_item_is_removed_ends_incomplete() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let (status, _) = server.post_json(&client, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, created) = server
        .post_json(
            &client,
            "/api/v1/batches",
            json!({"mode": "realtime", "rig": "sim", "base": step(5.0), "grid": {"duration_s": [2, 3]}}),
        )
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{created}");
    let (batch, item) =
        (created["batch_id"].as_i64().expect("a batch"), created["queue_item"].as_i64().expect("an item"));
    let waiting = server.get_json(&client, &format!("/api/v1/batches/{batch}")).await;
    assert_eq!((&waiting["status"], &waiting["done"]), (&json!("running"), &json!(0)), "{waiting}");
    let removed = client.delete(server.url(&format!("/api/v1/rigs/sim/queue/{item}"))).send().await.expect("an answer");
    assert_eq!(removed.status(), StatusCode::OK);
    let ended = server.get_json(&client, &format!("/api/v1/batches/{batch}")).await;
    assert_eq!(
        (&ended["status"], &ended["done"], &ended["total"]),
        (&json!("incomplete"), &json!(0), &json!(2)),
        "{ended}"
    );
    let listed = server.get_json(&client, "/api/v1/batches").await;
    assert_eq!(listed["batches"][0]["status"], "incomplete", "{listed}");
}

/// Authority is checked when a queued item acts, not when it was queued: the items of a user
/// disabled since, or of a token revoked since, never run. Each fails saying why, the queue pauses
/// saying why, the audit log records the refusal, and no run is launched as them.
#[tokio::test]
async fn a_queued_item_whose_owner_was_disabled_or_revoked_since_never_runs() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert!(status.is_success(), "{body}");
    let (status, body) = server
        .post_json(
            &admin,
            "/api/v1/users",
            json!({"name": "carl", "role": "operator", "password": "carl's long passphrase"}),
        )
        .await;
    assert!(status.is_success(), "{body}");
    let token = |name: &str, user: Option<&str>| {
        let body = match user {
            Some(user) => json!({"name": name, "role": "operator", "user": user}),
            None => json!({"name": name, "role": "operator"}),
        };
        let (admin, server) = (&admin, &server);
        async move {
            let (status, created) = server.post_json(admin, "/api/v1/tokens", body).await;
            assert!(status.is_success(), "{created}");
            (created["id"].as_i64().unwrap(), system_tests::client_with_token(created["token"].as_str().unwrap()))
        }
    };
    let (_, carl) = token("carl-script", Some("carl")).await;
    let (night_id, night) = token("night-script", None).await;
    for client in [&carl, &night] {
        let (status, created) =
            server.post_json(client, "/api/v1/rigs/sim/queue", json!({"experiment": step(5.0)})).await;
        assert_eq!(status, StatusCode::CREATED, "{created}");
    }
    // Then carl is disabled and the script's token revoked, and the queue resumed.
    let response = admin.patch(server.url("/api/v1/users/carl")).json(&json!({"disabled": true})).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let response = admin.delete(server.url(&format!("/api/v1/tokens/{night_id}"))).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    for (owner, why) in [("carl", "is disabled"), ("token:night-script", "was revoked")] {
        let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/resume", json!({})).await;
        assert!(status.is_success(), "{body}");
        let paused = server
            .poll(&admin, "/api/v1/rigs/sim/queue", Duration::from_secs(20), |q| {
                q["state"] == "paused"
                    && q["items"].as_array().unwrap().iter().any(|i| i["owner"] == owner && i["status"] == "failed")
            })
            .await;
        let reason = paused["paused_reason"].as_str().unwrap_or_default();
        assert!(reason.contains(why), "the queue says why: {paused}");
    }
    let runs = server.get_json(&admin, "/api/v1/runs").await;
    assert_eq!(runs["total"], 0, "nothing was launched as them: {runs}");
    let audit = server.get_json(&admin, "/api/v1/audit?action=queue_launch").await;
    let refused: Vec<_> = audit["entries"].as_array().unwrap().iter().filter(|e| e["outcome"] == "refused").collect();
    assert_eq!(refused.len(), 2, "{audit}");
}

/// An unattended queue stops at a tracking run that rings as it stops at a step that does not
/// settle: a sine with Kp 300 on RUB-125 oscillates at about 8.5 Hz, the queue pauses saying so,
/// and the next item waits.
#[tokio::test]
async fn a_queue_pauses_at_a_sine_that_keeps_oscillating() {
    let server = Server::start();
    let client = server.client();
    server.wait_for_rig(&client).await;
    let sine = json!({"controller": {"kind": "pi", "kp": 300}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 4},
                      "duration_s": 4});
    let mut checked = sine.clone();
    checked["muscle"] = json!("rub-125");
    let (status, check) = server.post_json(&client, "/api/v1/analysis", checked).await;
    assert_eq!(status, StatusCode::OK, "{check}");
    let unsafe_reasons = system_tests::unsafe_reasons(&check);
    let mut ringing = sine;
    ringing["acknowledge"] = json!(unsafe_reasons);
    for experiment in [ringing, step(5.0)] {
        let (status, created) =
            server.post_json(&client, "/api/v1/rigs/sim/queue", json!({"experiment": experiment})).await;
        assert_eq!(status, StatusCode::CREATED, "{created}");
    }
    let paused =
        server.poll(&client, "/api/v1/rigs/sim/queue", Duration::from_secs(40), |q| q["state"] == "paused").await;
    let reason = paused["paused_reason"].as_str().unwrap_or_default();
    assert!(reason.contains("kept oscillating"), "the queue says why: {paused}");
    let runs = server.get_json(&client, "/api/v1/runs").await;
    assert_eq!(runs["total"], 1, "the step waits: {runs}");
}

/// Whoever does not hold the rig's lease (nor own the item) touches no one else's queue: abort,
/// pause, remove and move are 409 naming the holder; resume is only for the next item's owner (it
/// runs their items as them) or an admin; an admin may do all of it.
#[tokio::test]
async fn one_rule_for_the_queue_controls_the_lease_or_the_item() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let alice = system_tests::client_with_token(&server.token("alice", "operator"));
    let bob = system_tests::client_with_token(&server.token("bob", "operator"));
    let mut alices = Vec::new();
    for _ in 0..2 {
        let (status, created) =
            server.post_json(&alice, "/api/v1/rigs/sim/queue", json!({"experiment": step(5.0)})).await;
        assert_eq!(status, StatusCode::CREATED, "{created}");
        alices.push(created["item_id"].as_i64().unwrap());
    }
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(10), |r| r["running_run"].is_i64()).await;
    let second = alices[1];
    let refused = [
        server.post_json(&bob, "/api/v1/rigs/sim/queue/abort", json!({})).await,
        server.post_json(&bob, "/api/v1/rigs/sim/queue/pause", json!({})).await,
        {
            let response = bob.delete(server.url(&format!("/api/v1/rigs/sim/queue/{second}"))).send().await.unwrap();
            (response.status(), response.json::<Value>().await.unwrap())
        },
        {
            let url = server.url(&format!("/api/v1/rigs/sim/queue/{second}"));
            let response = bob.patch(url).json(&json!({"position": 1})).send().await.unwrap();
            (response.status(), response.json::<Value>().await.unwrap())
        },
    ];
    for (status, problem) in refused {
        assert_eq!(status, StatusCode::CONFLICT, "{problem}");
        assert!(problem["detail"].as_str().unwrap_or_default().contains("token:alice"), "names the holder: {problem}");
    }
    // Bob's own item is his to remove, whoever holds the rig.
    let (status, created) = server.post_json(&bob, "/api/v1/rigs/sim/queue", json!({"experiment": step(5.0)})).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let bobs = created["item_id"].as_i64().unwrap();
    let response = bob.delete(server.url(&format!("/api/v1/rigs/sim/queue/{bobs}"))).send().await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    // Alice pauses her queue; Bob may not resume it (the next item is hers), she may.
    let (status, body) = server.post_json(&alice, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    server.poll(&admin, "/api/v1/rigs/sim", Duration::from_secs(20), |r| r["running_run"].is_null()).await;
    let (status, problem) = server.post_json(&bob, "/api/v1/rigs/sim/queue/resume", json!({})).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    assert_eq!(queue(&server, &admin).await["state"], "paused");
    let (status, body) = server.post_json(&alice, "/api/v1/rigs/sim/queue/resume", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    // An admin may stop it all.
    let (status, body) = server.post_json(&admin, "/api/v1/rigs/sim/queue/abort", json!({})).await;
    assert_eq!(status, StatusCode::OK, "{body}");
}

/// A run is held by its launcher for its whole length: a script silent for longer than the lease's
/// timeout keeps its rig while its run goes, and a launch that was refused took no lease at all.
#[tokio::test]
async fn a_run_keeps_its_launchers_lease_to_its_end_and_a_refused_launch_takes_none() {
    let server = Server::start_with(&["--lease-timeout-s", "1"]);
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let alice = system_tests::client_with_token(&server.token("alice", "operator"));
    let bob = system_tests::client_with_token(&server.token("bob", "operator"));
    let launch = |amplitude_deg: f64, duration_s: f64| {
        json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": amplitude_deg}, "duration_s": duration_s})
    };
    let (status, problem) = server.post_json(&alice, "/api/v1/experiments", launch(500.0, 1.0)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert_eq!(server.get_json(&admin, "/api/v1/rigs/sim/lease").await["lease"], Value::Null, "no lease taken");

    let (status, created) = server.post_json(&alice, "/api/v1/experiments", launch(5.0, 6.0)).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().unwrap();
    // Three lease timeouts of silence from alice, her run going.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let (status, problem) =
        server.put_json(&bob, "/api/v1/rigs/sim/gains", json!({"kind": "pi", "kp": 50, "ki": 900})).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    let (status, problem) = server.post_json(&bob, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem}");
    let run = server.wait_for_run(&admin, id, Duration::from_secs(20)).await;
    assert_eq!(run["status"], "completed", "alice's run went to its end: {run}");
}

/// The queue holds the rig through its rests between runs: a direct launch then is refused, naming
/// the queue, and does not pause it.
#[tokio::test]
async fn a_direct_launch_during_a_queue_rest_is_refused_and_the_queue_goes_on() {
    let server = Server::start();
    let admin = server.client();
    server.wait_for_rig(&admin).await;
    let item = json!({"experiment": step(5.0), "repeat": 2, "rest_s": 5});
    let (status, created) = server.post_json(&admin, "/api/v1/rigs/sim/queue", item).await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    // The first run ends; the rig rests.
    server.poll(&admin, "/api/v1/runs", Duration::from_secs(20), |r| r["runs"][0]["status"] == "completed").await;
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let resting = queue(&server, &admin).await;
    let (status, problem) = server.post_json(&admin, "/api/v1/experiments", body).await;
    assert_eq!(status, StatusCode::CONFLICT, "{problem} (the queue: {resting})");
    assert!(problem["detail"].as_str().unwrap_or_default().contains("queue"), "{problem}");
    let done = server.poll(&admin, "/api/v1/rigs/sim/queue", Duration::from_secs(30), |q| q["state"] == "idle").await;
    assert_eq!(
        server.get_json(&admin, "/api/v1/runs").await["total"],
        2,
        "both of the queue's runs, nothing else: {done}"
    );
}
