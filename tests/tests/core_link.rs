//! The link between the server and a core elsewhere, as the network sees it: the shared secret
//! never crosses the wire, nothing on it is a plain frame, and only the server's key controls the
//! rig, whoever holds the secret and connects first.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rt_core::client::Client;
use rt_core::protocol::Role;
use serde_json::json;
use system_tests::{Core, Server};

/// A TCP proxy to `target` that keeps a copy of every byte it passes, both ways.
fn recording_proxy(target: std::net::SocketAddr) -> (std::net::SocketAddr, Arc<Mutex<Vec<u8>>>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap();
    let captured = Arc::new(Mutex::new(Vec::new()));
    let kept = captured.clone();
    std::thread::spawn(move || {
        for client in listener.incoming().flatten() {
            let Ok(core) = TcpStream::connect(target) else { continue };
            for (mut from, mut to) in [
                (client.try_clone().unwrap(), core.try_clone().unwrap()),
                (core.try_clone().unwrap(), client.try_clone().unwrap()),
            ] {
                let kept = kept.clone();
                std::thread::spawn(move || {
                    let mut buf = [0u8; 16 * 1024];
                    while let Ok(n) = from.read(&mut buf) {
                        if n == 0 || to.write_all(&buf[..n]).is_err() {
                            break;
                        }
                        kept.lock().unwrap().extend_from_slice(&buf[..n]);
                    }
                    let _ = to.shutdown(std::net::Shutdown::Write);
                });
            }
        }
    });
    (address, captured)
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

#[tokio::test]
async fn the_link_to_a_remote_core_is_encrypted_carries_no_secret_and_only_the_server_controls() {
    // The server's secret and key, made before it starts so that the core can be given copies.
    let data = tempfile::tempdir().unwrap();
    let secret = "5ecre7f00dfeed5ecre7f00dfeed5ecre7f00dfeed5ecre7f00dfeed00c0ffee";
    std::fs::write(data.path().join("core.token"), format!("{secret}\n")).unwrap();
    let server_key = rt_core::link::Identity::generate().unwrap();
    std::fs::write(data.path().join("core-link.key"), server_key.to_file_text()).unwrap();
    let public = data.path().join("core-link.pub");
    std::fs::write(&public, server_key.public_hex()).unwrap();
    let token_file = data.path().join("core.token");
    let core = Core::start(&[
        "--tcp",
        "127.0.0.1:0",
        "--name",
        "lab",
        "--token-file",
        token_file.to_str().unwrap(),
        "--controller-key-file",
        public.to_str().unwrap(),
    ]);
    let core_address: std::net::SocketAddr = core.listening["listening"]["tcp"].as_str().unwrap().parse().unwrap();

    // Someone who holds the secret connects while no server is there: an observer, not control.
    let rogue = Client::connect_with_token(&format!("tcp://{core_address}"), "rogue", Some(secret)).unwrap();
    assert_eq!(rogue.role, Role::Observer);

    let (proxy, captured) = recording_proxy(core_address);
    let server = Server::start_in_with_args(data.path(), &["--rig", &format!("lab=tcp://{proxy}")]);
    let admin = server.client();
    let rig = server
        .poll(&admin, "/api/v1/rigs/lab", Duration::from_secs(20), |r| r["connected"] == true && r["role"] == "control")
        .await;
    assert_eq!(rig["role"], "control", "the server controls, though another client came first: {rig}");
    let body = json!({"rig": "lab", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1});
    let run = server.run_to_end(&admin, body, Duration::from_secs(30)).await;
    assert_eq!(run["status"], "completed", "{run}");
    assert!(run["sample_count"].as_u64().unwrap_or(0) >= 900, "{run}");

    let wire = captured.lock().unwrap().clone();
    assert!(wire.len() > 100_000, "a second of telemetry went through the proxy: {} bytes", wire.len());
    assert!(!contains(&wire, secret.as_bytes()), "the secret crossed the wire");
    assert!(!contains(&wire, &secret.as_bytes()[..16]), "part of the secret crossed the wire");
    for plain in [&b"\"type\""[..], b"hello", b"samples", b"theta", b"muscle-lab"] {
        assert!(!contains(&wire, plain), "{:?} crossed the wire in the clear", String::from_utf8_lossy(plain));
    }
    eprintln!("FIGURE core link: {} bytes captured, none of them plain", wire.len());
}
