//! Replaying an archived run over WebSocket in the live view's frames: every sample once and in
//! order, at the speed asked for (2× takes about half the run's duration), with pause, seek and
//! speed from the client, and clear refusals for a bad speed, a missing run and a plain GET.

use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use reqwest::StatusCode;
use serde_json::{Value, json};
use system_tests::Server;
use tokio_tungstenite::tungstenite::Message;

async fn simulated_run(server: &Server, client: &reqwest::Client, duration_s: f64) -> i64 {
    let body = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s});
    server.run_to_end(client, body, Duration::from_secs(60)).await["id"].as_i64().expect("a run")
}

async fn next_json(
    ws: &mut (impl StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin),
) -> Option<Value> {
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.ok()?? {
            Ok(Message::Text(text)) => return serde_json::from_str(text.as_str()).ok(),
            Ok(Message::Close(_)) | Err(_) => return None,
            Ok(_) => continue,
        }
    }
}

#[tokio::test]
async fn a_run_replayed_at_twice_its_speed_arrives_whole_in_about_half_its_time() {
    let server = Server::start();
    let client = server.client();
    let id = simulated_run(&server, &client, 3.0).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(server.ws_request(&format!("/api/v1/runs/{id}/replay?speed=2")))
        .await
        .expect("the replay opens");
    let started = Instant::now();
    let head = next_json(&mut ws).await.expect("a first frame");
    assert_eq!(
        (head["type"].as_str(), head["state"].as_str(), head["replay"].as_bool()),
        (Some("replay"), Some("playing"), Some(true)),
        "{head}"
    );
    assert_eq!(head["sample_count"], 3000, "{head}");
    let mut next_seq = 0u64;
    let mut last_t = -1.0;
    loop {
        let frame = next_json(&mut ws).await.expect("frames until the end");
        if frame["type"] == "replay" {
            assert_eq!(frame["state"], "ended", "{frame}");
            break;
        }
        assert_eq!((frame["type"].as_str(), frame["replay"].as_bool()), (Some("samples"), Some(true)));
        assert_eq!(frame["first_seq"], next_seq, "every sample once, in order");
        let t_s = frame["t_s"].as_array().expect("t_s");
        assert_eq!(t_s.len() as u64, frame["count"].as_u64().expect("count"));
        for t in t_s {
            let t = t.as_f64().expect("a time");
            assert!(t > last_t, "in order");
            last_t = t;
        }
        next_seq += t_s.len() as u64;
    }
    let took = started.elapsed().as_secs_f64();
    eprintln!("FIGURE replay: a 3.0 s run at 2× took {took:.2} s ({next_seq} samples)");
    assert_eq!(next_seq, 3000, "all its samples");
    // Paced: never faster than 2× (a busy machine only slows it), and clearly faster than 1×; how
    // close to 1.5 s it comes is the figure above.
    assert!((1.2..2.7).contains(&took), "2× of a 3 s run: {took:.2} s");
}

#[tokio::test]
async fn replay_pauses_seeks_and_changes_speed_on_request() {
    let server = Server::start();
    let client = server.client();
    let id = simulated_run(&server, &client, 2.0).await;
    let (mut ws, _) =
        tokio_tungstenite::connect_async(server.ws_request(&format!("/api/v1/runs/{id}/replay?from_s=1&loop=true")))
            .await
            .expect("the replay opens");
    let head = next_json(&mut ws).await.expect("a first frame");
    assert_eq!(head["position_s"], 1.0, "{head}");
    let first = next_json(&mut ws).await.expect("samples");
    assert!(first["t_s"][0].as_f64().is_some_and(|t| (t - 1.0).abs() < 0.01), "from 1 s: {}", first["t_s"][0]);
    ws.send(Message::Text(r#"{"type": "pause"}"#.into())).await.expect("sent");
    let paused = loop {
        let frame = next_json(&mut ws).await.expect("an answer");
        if frame["type"] == "replay" {
            break frame;
        }
    };
    assert_eq!(paused["state"], "paused", "{paused}");
    // Nothing arrives while paused.
    assert!(tokio::time::timeout(Duration::from_millis(400), ws.next()).await.is_err(), "paused means quiet");
    ws.send(Message::Text(r#"{"type": "seek", "t_s": 0.5}"#.into())).await.expect("sent");
    assert_eq!(next_json(&mut ws).await.expect("an answer")["position_s"], 0.5);
    ws.send(Message::Text(r#"{"type": "speed", "speed": 10}"#.into())).await.expect("sent");
    assert_eq!(next_json(&mut ws).await.expect("an answer")["speed"], 10.0);
    ws.send(Message::Text(r#"{"type": "play"}"#.into())).await.expect("sent");
    let mut saw = None;
    for _ in 0..200 {
        let frame = next_json(&mut ws).await.expect("frames");
        if frame["type"] == "samples" && saw.is_none() {
            saw = frame["t_s"][0].as_f64();
        }
        if frame["state"] == "looped" {
            break;
        }
    }
    assert!(saw.is_some_and(|t| (t - 0.5).abs() < 0.05), "played on from the seek: {saw:?}");
    ws.send(Message::Text(r#"{"type": "speed", "speed": 50}"#.into())).await.expect("sent");
    let refused = loop {
        let frame = next_json(&mut ws).await.expect("an answer");
        if frame["type"] == "error" {
            break frame;
        }
    };
    assert!(refused["detail"].as_str().unwrap_or("").contains("0.1..=10"), "{refused}");
}

#[tokio::test]
async fn replay_refuses_what_it_cannot_play() {
    let server = Server::start();
    let client = server.client();
    let id = simulated_run(&server, &client, 1.0).await;
    for (path, status) in [
        (format!("/api/v1/runs/{id}/replay?speed=20"), StatusCode::UNPROCESSABLE_ENTITY),
        ("/api/v1/runs/999999/replay".to_string(), StatusCode::NOT_FOUND),
        (format!("/api/v1/runs/{id}/replay"), StatusCode::BAD_REQUEST),
    ] {
        let response = client.get(server.url(&path)).send().await.expect("an answer");
        assert_eq!(response.status(), status, "{path}");
        let body: Value = response.json().await.unwrap_or(Value::Null);
        assert!(body["detail"].is_string(), "{path}: {body}");
    }
}

/// A replay is a viewer: past `--max-viewers`, live or replay, the next one gets 503.
#[tokio::test]
async fn replays_count_among_the_viewers() {
    let server = Server::start_with(&["--max-viewers", "1"]);
    let client = server.client();
    let id = simulated_run(&server, &client, 1.0).await;
    let (mut first, _) =
        tokio_tungstenite::connect_async(server.ws_request(&format!("/api/v1/runs/{id}/replay?loop=true")))
            .await
            .expect("the one place");
    assert!(next_json(&mut first).await.is_some_and(|f| f["type"] == "replay"));
    let refused = tokio_tungstenite::connect_async(server.ws_request(&format!("/api/v1/runs/{id}/replay"))).await;
    match refused {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 503);
        }
        other => panic!("a second viewer is refused: {other:?}"),
    }
    let _ = first.close(None).await;
}
