//! `rt-core serve` as the server will use it: the real process on a Unix socket in a temp dir,
//! driven through `rt_core::client`.

use std::time::{Duration, Instant};

use rt_core::client::Client;
use rt_core::experiment::Sample;
use rt_core::protocol::{ClientMessage, CoreEvent, CoreMessage, EndReason, ErrorCode, MAX_FRAME_BYTES, Role};
use rt_core::spec::{ControllerSpec, ExperimentSpec};
use system_tests::Core;

fn spec(json: serde_json::Value) -> ExperimentSpec {
    serde_json::from_value(json).expect("a valid description")
}

fn step(duration_s: f64) -> ExperimentSpec {
    spec(serde_json::json!({"muscle": "rub-125", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s}))
}

/// What one run delivered.
#[derive(Default)]
struct Run {
    run: Option<u64>,
    samples: Vec<Sample>,
    ended: Option<(EndReason, u64)>,
    events: Vec<CoreEvent>,
    errors: Vec<String>,
}

/// Receives until the run ends or `timeout`, sending heartbeats every 50 ms if `heartbeat`, and
/// calling `during(&mut client, samples so far)` after each message.
fn follow(
    client: &mut Client,
    timeout: Duration,
    heartbeat: bool,
    mut during: impl FnMut(&mut Client, &[Sample]),
) -> Run {
    let mut run = Run::default();
    let start = Instant::now();
    let mut last_beat = Instant::now();
    while start.elapsed() < timeout && run.ended.is_none() {
        if heartbeat && last_beat.elapsed() >= Duration::from_millis(50) {
            client.send(&ClientMessage::Heartbeat).unwrap();
            last_beat = Instant::now();
        }
        match client.recv_timeout(Duration::from_millis(20)) {
            Some(CoreMessage::Samples { run: r, first_seq, samples }) => {
                assert_eq!(Some(r), run.run, "samples of another run");
                assert_eq!(first_seq, run.samples.len() as u64, "gap in sequence numbers");
                run.samples.extend(samples);
            }
            Some(CoreMessage::Event { event }) => {
                match event {
                    CoreEvent::ExperimentStarted { run: r, .. } => run.run = Some(r),
                    CoreEvent::ExperimentEnded { reason, samples, .. } => run.ended = Some((reason, samples)),
                    _ => {}
                }
                run.events.push(event);
            }
            Some(CoreMessage::Error { message, .. }) => run.errors.push(message),
            _ => {}
        }
        during(client, &run.samples);
    }
    run
}

fn control(core: &Core) -> Client {
    let client = Client::connect(&core.endpoint(), "test").expect("connects");
    assert_eq!(client.role, Role::Control);
    client
}

/// The reply (`ack` or `error`) to request `id`, heartbeats going meanwhile; other messages are
/// passed to `seen`.
fn answer(client: &mut Client, id: u64, mut seen: impl FnMut(&CoreMessage)) -> CoreMessage {
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut last_beat = Instant::now();
    while Instant::now() < deadline {
        if last_beat.elapsed() >= Duration::from_millis(50) {
            client.send(&ClientMessage::Heartbeat).unwrap();
            last_beat = Instant::now();
        }
        match client.recv_timeout(Duration::from_millis(20)) {
            Some(m @ (CoreMessage::Ack { id: Some(i), .. } | CoreMessage::Error { id: Some(i), .. })) if i == id => {
                return m;
            }
            Some(other) => seen(&other),
            None => {}
        }
    }
    panic!("no answer to request {id}");
}

/// The code and field of the error answering request `id`.
fn refusal(client: &mut Client, id: u64, message: &ClientMessage) -> (ErrorCode, Option<String>) {
    client.send_request(id, message).unwrap();
    match answer(client, id, |_| {}) {
        CoreMessage::Error { code, field, message, .. } => {
            assert!(!message.is_empty());
            (code, field)
        }
        other => panic!("request {id} was not refused: {other:?}"),
    }
}

#[test]
fn every_refusal_names_its_request_and_carries_its_code() {
    let core = Core::start(&[]);
    let mut controller = control(&core);
    let mut observer = Client::connect(&core.endpoint(), "observer").unwrap();
    assert_eq!(refusal(&mut observer, 1, &ClientMessage::ClearTrip), (ErrorCode::ReadOnly, None));

    let gains = ClientMessage::SetGains { controller: ControllerSpec::Pi { kp: Some(70.0), ki: None } };
    assert_eq!(refusal(&mut controller, 2, &gains), (ErrorCode::NoRun, None));
    assert_eq!(refusal(&mut controller, 3, &ClientMessage::Stop), (ErrorCode::NoRun, None));
    let mut am04 = step(1.0);
    am04.muscle = rt_core::muscle::MuscleId::Am04;
    assert_eq!(refusal(&mut controller, 4, &ClientMessage::start(am04)), (ErrorCode::WrongRig, Some("muscle".into())));
    let mut plant = step(1.0);
    plant.plant.noise = Some(true);
    assert_eq!(refusal(&mut controller, 5, &ClientMessage::start(plant)), (ErrorCode::WrongRig, Some("plant".into())));
    let mut far = step(1.0);
    far.reference = rt_core::spec::ReferenceSpec::Step { amplitude_deg: 45.0, delay_s: 0.0 };
    let field = Some("reference.amplitude_deg".to_string());
    assert_eq!(refusal(&mut controller, 6, &ClientMessage::start(far)), (ErrorCode::Invalid, field));
    let too_fast = ClientMessage::SetGains { controller: ControllerSpec::Pi { kp: Some(-1.0), ki: None } };
    assert_eq!(refusal(&mut controller, 7, &too_fast), (ErrorCode::Invalid, Some("controller.kp".into())));
    // Even a request that does not parse is answered by its id when it has a readable one.
    controller.send_raw(&rt_core::protocol::encode(&serde_json::json!({"type": "stop", "id": 8, "bogus": 1}))).unwrap();
    assert!(matches!(answer(&mut controller, 8, |_| {}), CoreMessage::Error { code: ErrorCode::Malformed, .. }));

    // An accepted start is acked with its id and the core's run number, which its samples carry.
    controller.send_request(9, &ClientMessage::start(step(5.0))).unwrap();
    let CoreMessage::Ack { command, run: Some(run), .. } = answer(&mut controller, 9, |_| {}) else {
        panic!("start 9 was not acked with a run");
    };
    assert_eq!(command, "start");
    let mut started = None;
    let mut record = |m: &CoreMessage| {
        if let CoreMessage::Samples { run, .. }
        | CoreMessage::Event { event: CoreEvent::ExperimentStarted { run, .. } } = m
        {
            started = Some(*run);
        }
    };
    controller.send_request(10, &ClientMessage::start(step(1.0))).unwrap();
    let busy = answer(&mut controller, 10, &mut record);
    assert!(matches!(busy, CoreMessage::Error { code: ErrorCode::Busy, .. }), "{busy:?}");
    controller.send_request(11, &ClientMessage::Estop).unwrap();
    let ack = answer(&mut controller, 11, &mut record);
    assert_eq!(ack, CoreMessage::Ack { command: "estop".into(), id: Some(11), run: None, zero: None });
    assert_eq!(started, Some(run), "the run the ack named is the one running");
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        assert!(Instant::now() < deadline, "the e-stopped run did not end");
        if let Some(CoreMessage::Event { event: CoreEvent::ExperimentEnded { reason, run: r, .. } }) =
            controller.recv_timeout(Duration::from_millis(20))
        {
            assert_eq!((reason, r), (EndReason::Estop, run));
            break;
        }
    }
    assert_eq!(refusal(&mut controller, 12, &ClientMessage::start(step(1.0))), (ErrorCode::Tripped, None));
    controller.send_request(13, &ClientMessage::ClearTrip).unwrap();
    assert!(matches!(answer(&mut controller, 13, |_| {}), CoreMessage::Ack { id: Some(13), .. }));
    controller.send_request(14, &ClientMessage::Heartbeat).unwrap();
    assert!(matches!(answer(&mut controller, 14, |_| {}), CoreMessage::Ack { id: Some(14), .. }));
}

#[test]
fn a_2_s_step_delivers_every_sample_in_sequence() {
    let core = Core::start(&[]);
    let mut client = control(&core);
    assert_eq!(client.rig.name, "sim");
    assert_eq!(client.rig.rate_hz, 1000.0);
    client.send(&ClientMessage::start(step(2.0))).unwrap();
    let run = follow(&mut client, Duration::from_secs(10), true, |_, _| {});
    assert_eq!(run.ended, Some((EndReason::Completed, 2000)), "errors: {:?}", run.errors);
    assert_eq!(run.samples.len(), 2000);
    assert!(run.samples.iter().enumerate().all(|(i, s)| s.seq == i as u64));
    let Some(CoreEvent::ExperimentEnded { overruns, worst_lateness_us, .. }) = run.events.last() else {
        panic!("the last event ends the run: {:?}", run.events);
    };
    // The run's timing is a figure (it depends on the machine's load), not a pass mark; each of its
    // ticks is counted at most once.
    eprintln!("FIGURE a 2 s step at 1 kHz: {overruns} overruns, worst lateness {worst_lateness_us} µs");
    assert!(*overruns <= 2000 && *worst_lateness_us >= 0.0, "the run's timing: {overruns}, {worst_lateness_us} µs");
    let last = run.samples.last().unwrap();
    assert!((last.theta_rad - 5f64.to_radians()).abs() < 0.2 * 5f64.to_radians(), "the link followed the step");
}

#[test]
fn gains_change_mid_run() {
    let core = Core::start(&[]);
    let mut client = control(&core);
    let sine = spec(serde_json::json!({"muscle": "rub-125", "controller": {"kind": "pi", "kp": 65, "ki": 1000},
        "reference": {"kind": "sine", "amplitude_deg": 3, "period_s": 1}, "duration_s": 2}));
    client.send(&ClientMessage::start(sine)).unwrap();
    let mut sent = false;
    let run = follow(&mut client, Duration::from_secs(10), true, |c, samples| {
        if !sent && samples.len() >= 500 {
            let controller = ControllerSpec::Pi { kp: Some(130.0), ki: Some(1000.0) };
            c.send(&ClientMessage::SetGains { controller }).unwrap();
            sent = true;
        }
    });
    assert_eq!(run.ended.map(|e| e.0), Some(EndReason::Completed));
    assert!(run.events.iter().any(|e| matches!(e, CoreEvent::GainsChanged { .. })));
    // Kp = u_p / error: 65 psi/rad early, 130 late.
    let kp_psi = |s: &Sample| s.u_p_pa / s.error_rad / rt_core::units::PA_PER_PSI;
    let early = run.samples[100..400].iter().filter(|s| s.error_rad.abs() > 1e-3).map(kp_psi).collect::<Vec<_>>();
    let late = run.samples[1500..1900].iter().filter(|s| s.error_rad.abs() > 1e-3).map(kp_psi).collect::<Vec<_>>();
    assert!(!early.is_empty() && early.iter().all(|k| (k - 65.0).abs() < 1e-6), "{early:?}");
    assert!(!late.is_empty() && late.iter().all(|k| (k - 130.0).abs() < 1e-6), "{late:?}");
}

#[test]
fn estop_commands_p0_at_once_and_latches_until_cleared() {
    let core = Core::start(&[]);
    let mut client = control(&core);
    let p0 = client.rig.basic_pressure_psi * rt_core::units::PA_PER_PSI;
    client.send(&ClientMessage::start(step(5.0))).unwrap();
    let mut sent_at: Option<usize> = None;
    let run = follow(&mut client, Duration::from_secs(10), true, |c, samples| {
        if sent_at.is_none() && samples.len() >= 300 {
            c.send(&ClientMessage::Estop).unwrap();
            sent_at = Some(samples.len());
        }
    });
    let (reason, count) = run.ended.expect("the run ended");
    assert_eq!(reason, EndReason::Estop);
    assert!(count < 5000 && count as usize >= sent_at.unwrap());
    let last = run.samples.last().unwrap();
    assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (p0, p0), "the e-stop tick commands P0");
    assert!(run.samples[..run.samples.len() - 1].iter().rev().take(5).all(|s| s.p1_cmd_pa != p0), "no P0 before it");
    assert!(run.events.iter().any(|e| matches!(e, CoreEvent::Tripped { .. })));

    // Latched: a new start is refused until the trip is cleared.
    client.send(&ClientMessage::start(step(0.5))).unwrap();
    let refused = follow(&mut client, Duration::from_millis(500), true, |_, _| {});
    assert!(refused.errors.iter().any(|e| e.contains("tripped")), "{:?}", refused.errors);
    client.send(&ClientMessage::ClearTrip).unwrap();
    client.send(&ClientMessage::start(step(0.5))).unwrap();
    let again = follow(&mut client, Duration::from_secs(5), true, |_, _| {});
    assert!(again.events.iter().any(|e| matches!(e, CoreEvent::TripCleared)));
    assert_eq!(again.ended, Some((EndReason::Completed, 500)));
}

#[test]
fn silence_trips_the_watchdog_within_its_time_plus_one_tick() {
    let core = Core::start(&["--watchdog-ms", "250"]);
    let mut client = control(&core);
    let p0 = client.rig.basic_pressure_psi * rt_core::units::PA_PER_PSI;
    client.send(&ClientMessage::start(step(5.0))).unwrap();
    let run = follow(&mut client, Duration::from_secs(10), false, |_, _| {});
    let (reason, count) = run.ended.expect("the run ended");
    assert_eq!(reason, EndReason::Watchdog);
    // 250 ticks of silence at 1 kHz, then the safe state on the next tick.
    assert!((250..=252).contains(&count), "{count} samples");
    let last = run.samples.last().unwrap();
    assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (p0, p0));
}

#[test]
fn garbage_truncated_and_oversized_frames_get_errors_and_the_core_keeps_serving() {
    let mut core = Core::start(&[]);
    let mut client = control(&core);
    let expect_error = |client: &mut Client, bytes: &[u8], wait: Duration, needle: &str| {
        client.send_raw(bytes).unwrap();
        let deadline = Instant::now() + wait;
        while Instant::now() < deadline {
            if let Some(CoreMessage::Error { message, .. }) = client.recv_timeout(Duration::from_millis(50)) {
                assert!(message.contains(needle), "{message}");
                return;
            }
        }
        panic!("no error frame for {needle}");
    };
    let garbage = b"\x00\x00\x00\x0bhello world";
    expect_error(&mut client, garbage, Duration::from_secs(2), "malformed");
    let mut oversized = ((MAX_FRAME_BYTES + 1) as u32).to_be_bytes().to_vec();
    oversized.extend(vec![b' '; MAX_FRAME_BYTES + 1]);
    expect_error(&mut client, &oversized, Duration::from_secs(5), "exceeds");
    expect_error(&mut client, b"\x00\x00\x01\x00{\"type\":", Duration::from_secs(3), "truncated");
    assert!(core.is_running());
    client.send(&ClientMessage::start(step(0.3))).unwrap();
    let run = follow(&mut client, Duration::from_secs(5), true, |_, _| {});
    assert_eq!(run.ended, Some((EndReason::Completed, 300)), "{:?}", run.errors);
}

#[test]
fn a_second_client_observes_read_only() {
    let core = Core::start(&[]);
    let mut controller = control(&core);
    let mut observer = Client::connect(&core.endpoint(), "observer").unwrap();
    assert_eq!(observer.role, Role::Observer);
    observer.send(&ClientMessage::ClearTrip).unwrap();
    let refused = follow(&mut observer, Duration::from_millis(500), false, |_, _| {});
    assert!(refused.errors.iter().any(|e| e.contains("read-only")), "{:?}", refused.errors);

    controller.send(&ClientMessage::start(step(0.5))).unwrap();
    let watched = std::thread::spawn(move || {
        let watched = follow(&mut observer, Duration::from_secs(5), false, |_, _| {});
        (watched, observer)
    });
    let run = follow(&mut controller, Duration::from_secs(5), true, |_, _| {});
    assert_eq!(run.ended, Some((EndReason::Completed, 500)));
    let (watched, mut observer) = watched.join().unwrap();
    assert_eq!(watched.samples.len(), 500, "the observer sees every sample too");

    // A safety stop is never gated by role: the observer's E-STOP is obeyed and acknowledged.
    observer.send_request(9, &ClientMessage::Estop).unwrap();
    match answer(&mut observer, 9, |_| {}) {
        CoreMessage::Ack { command, .. } => assert_eq!(command, "estop"),
        other => panic!("the observer's estop was not acknowledged: {other:?}"),
    }
    controller.send(&ClientMessage::start(step(0.5))).unwrap();
    let refused = follow(&mut controller, Duration::from_millis(500), true, |_, _| {});
    assert!(refused.errors.iter().any(|e| e.contains("trip")), "tripped by the observer: {:?}", refused.errors);
}

#[test]
fn tcp_clients_get_the_same_service_and_loop_statistics() {
    let core = Core::start(&["--tcp", "127.0.0.1:0", "--rate", "2000"]);
    let endpoint = core.tcp_endpoint().expect("a TCP address");
    let mut client = Client::connect(&endpoint, "tcp-test").unwrap();
    assert_eq!(client.role, Role::Control);
    assert_eq!(client.rig.rate_hz, 2000.0);
    let mut experiment = step(0.5);
    experiment.rate_hz = Some(1000.0);
    client.send(&ClientMessage::start(experiment)).unwrap();
    let refused = follow(&mut client, Duration::from_millis(300), true, |_, _| {});
    assert!(refused.errors.iter().any(|e| e.contains("rate_hz")), "{:?}", refused.errors);

    // Limits may narrow the rig's envelope but not widen it.
    let mut wider = step(0.5);
    wider.limits.max_angle_deg = Some(client.rig.max_angle_deg + 1.0);
    client.send(&ClientMessage::start(wider)).unwrap();
    let refused = follow(&mut client, Duration::from_millis(300), true, |_, _| {});
    assert!(refused.errors.iter().any(|e| e.contains("limits.max_angle_deg")), "{:?}", refused.errors);

    client.send(&ClientMessage::start(step(0.5))).unwrap();
    let run = follow(&mut client, Duration::from_secs(5), true, |_, _| {});
    assert_eq!(run.ended, Some((EndReason::Completed, 1000)), "0.5 s at 2 kHz");
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        if let Some(CoreMessage::Stats { stats, .. }) = client.recv_timeout(Duration::from_millis(100))
            && stats.ticks > 0
        {
            assert!(stats.p50_us <= stats.p99_us && stats.p99_us <= stats.max_us, "{stats:?}");
            // Absolute deadlines: the median period is the nominal 500 µs however noisy the machine.
            assert!((stats.period_p50_us - 500.0).abs() < 100.0, "{stats:?}");
            return;
        }
    }
    panic!("no loop statistics within 3 s");
}

#[test]
fn the_core_survives_losing_its_server_and_serves_the_next_one() {
    let mut core = Core::start(&[]);
    let p0 = {
        let mut first = control(&core);
        first.send(&ClientMessage::start(step(10.0))).unwrap();
        let started = follow(&mut first, Duration::from_millis(500), true, |_, _| {});
        assert!(started.events.iter().any(|e| matches!(e, CoreEvent::ExperimentStarted { .. })));
        first.rig.basic_pressure_psi * rt_core::units::PA_PER_PSI
        // The server goes away mid-run: its connection drops here.
    };
    std::thread::sleep(Duration::from_millis(600));
    assert!(core.is_running(), "the core outlives its server");

    let mut next = Client::connect(&core.endpoint(), "next server").unwrap();
    assert_eq!(next.role, Role::Control, "control passes to the next client");
    // The watchdog ended the abandoned run and left the rig safe and tripped.
    let deadline = Instant::now() + Duration::from_secs(3);
    let state = loop {
        if let Some(CoreMessage::Stats { state, .. }) = next.recv_timeout(Duration::from_millis(100)) {
            break state;
        }
        assert!(Instant::now() < deadline, "no state from the core");
    };
    assert_eq!(state.running, None);
    assert_eq!(state.trip.map(|t| t.reason.as_str()), Some("watchdog"));
    assert!((state.p1_psi * rt_core::units::PA_PER_PSI - p0).abs() < 0.2 * rt_core::units::PA_PER_PSI, "{state:?}");
    next.send(&ClientMessage::ClearTrip).unwrap();
    next.send(&ClientMessage::start(step(0.5))).unwrap();
    let run = follow(&mut next, Duration::from_secs(5), true, |_, _| {});
    assert_eq!(run.ended, Some((EndReason::Completed, 500)), "{:?}", run.errors);
}

/// SIGTERM or SIGINT mid-run: the run ends with reason `shutdown` on a tick that commands the rig's
/// safe state (both muscles at P0), every client sees it, and the core exits 0 promptly.
fn a_signal_ends_the_run_safely_and_tells_every_client(signal: &str) {
    let mut core = Core::start(&[]);
    let mut controller = control(&core);
    let mut observer = Client::connect(&core.endpoint(), "observer").unwrap();
    assert_eq!(observer.role, Role::Observer);
    let p0 = observer.rig.basic_pressure_psi * rt_core::units::PA_PER_PSI;
    controller.send(&ClientMessage::start(step(30.0))).unwrap();
    // The controller keeps the watchdog fed until the core closes its connection.
    let heartbeats = std::thread::spawn(move || {
        loop {
            if controller.send(&ClientMessage::Heartbeat).is_err() {
                return;
            }
            let until = Instant::now() + Duration::from_millis(50);
            while Instant::now() < until {
                if controller.poll(Duration::from_millis(10)).is_err() {
                    return;
                }
            }
        }
    });
    let pid = core.child.id().to_string();
    let mut signalled = None;
    let run = follow(&mut observer, Duration::from_secs(10), false, |_, samples| {
        if signalled.is_none() && samples.len() >= 300 {
            let status = std::process::Command::new("kill").args([&format!("-{signal}"), &pid]).status().unwrap();
            assert!(status.success());
            signalled = Some(Instant::now());
        }
    });
    let signalled = signalled.expect("the run got going");
    let (reason, count) = run.ended.expect("the observer was told the run ended");
    assert_eq!(reason, EndReason::Shutdown);
    assert_eq!(count as usize, run.samples.len(), "every sample of the run arrived first");
    assert!(count < 30_000);
    let last = run.samples.last().unwrap();
    assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (p0, p0), "the last tick commands the safe state");
    assert!(run.samples.iter().rev().skip(1).take(5).all(|s| s.p1_cmd_pa != p0), "the run was commanding, not idle");
    // Then the connection ends cleanly and the process exits 0.
    let deadline = Instant::now() + Duration::from_secs(10);
    while observer.poll(Duration::from_millis(50)).is_ok() {
        assert!(Instant::now() < deadline, "the core kept the connection open");
    }
    let status = loop {
        if let Some(status) = core.child.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the core did not exit");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(status.success(), "{signal}: {status}");
    eprintln!("FIGURE {signal}: the core exited {} ms after the signal", signalled.elapsed().as_millis());
    heartbeats.join().unwrap();
}

#[test]
fn sigterm_ends_the_run_safely_and_tells_every_client() {
    a_signal_ends_the_run_safely_and_tells_every_client("TERM");
}

#[test]
fn sigint_ends_the_run_safely_and_tells_every_client() {
    a_signal_ends_the_run_safely_and_tells_every_client("INT");
}

/// A supervised core (`--parent-pid`) whose server is killed mid-run does the same as on a signal:
/// the run ends with reason `shutdown` on a tick commanding P0, clients are told, and it goes.
#[test]
fn a_supervised_core_whose_server_dies_ends_the_run_safely_first() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("core.sock");
    // The shell stands in for the server: it is the core's parent, and it is killed with SIGKILL.
    let script = format!(
        "'{}' serve --socket '{}' --parent-pid $$ & wait",
        system_tests::binary("rt-core").display(),
        socket.display()
    );
    let mut server =
        std::process::Command::new("sh").args(["-c", &script]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(server.stdout.take().unwrap()).read_line(&mut line).unwrap();
    assert!(line.contains("listening"), "{line}");
    let endpoint = format!("unix:{}", socket.display());
    let mut controller = Client::connect(&endpoint, "server").unwrap();
    let mut observer = Client::connect(&endpoint, "observer").unwrap();
    let p0 = observer.rig.basic_pressure_psi * rt_core::units::PA_PER_PSI;
    controller.send(&ClientMessage::start(step(30.0))).unwrap();
    let heartbeats = std::thread::spawn(move || {
        while controller.send(&ClientMessage::Heartbeat).is_ok() && controller.poll(Duration::from_millis(1)).is_ok() {
            while let Ok(Some(_)) = controller.poll(Duration::ZERO) {}
            std::thread::sleep(Duration::from_millis(50));
        }
    });
    let mut killed = false;
    let run = follow(&mut observer, Duration::from_secs(10), false, |_, samples| {
        if !killed && samples.len() >= 300 {
            server.kill().unwrap();
            killed = true;
        }
    });
    let _ = server.kill();
    server.wait().unwrap();
    assert!(killed);
    assert_eq!(run.ended.map(|e| e.0), Some(EndReason::Shutdown), "{:?}", run.events);
    let last = run.samples.last().unwrap();
    assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (p0, p0));
    let deadline = Instant::now() + Duration::from_secs(3);
    while observer.poll(Duration::from_millis(50)).is_ok() {
        assert!(Instant::now() < deadline, "the orphaned core kept serving");
    }
    heartbeats.join().unwrap();
}

#[test]
fn a_core_with_a_token_file_refuses_every_hello_without_its_secret() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let file = dir.path().join("core.token");
    std::fs::write(&file, "0123456789abcdef0123456789abcdef\n").expect("the secret is written");
    let core = Core::start(&["--tcp", "127.0.0.1:0", "--token-file", file.to_str().expect("utf-8")]);
    let tcp = core.tcp_endpoint().expect("a TCP endpoint");
    // Whoever connects first does not get control without the secret: not without one (told why
    // in a plain frame), not with another (the link's handshake fails and the core hangs up).
    match Client::connect_with_token(&tcp, "stranger", None) {
        Err(rt_core::client::ClientError::Refused(message)) => assert!(message.contains("shared secret"), "{message}"),
        Err(e) => panic!("no secret: refused for another reason: {e}"),
        Ok(client) => panic!("a hello without the secret got {:?}", client.role),
    }
    match Client::connect_with_token(&tcp, "stranger", Some("0123456789abcdef0123456789abcdeX")) {
        Err(rt_core::client::ClientError::LinkRefused) => {}
        Err(e) => panic!("another secret: refused for another reason: {e}"),
        Ok(client) => panic!("a hello with another secret got {:?}", client.role),
    }
    let client =
        Client::connect_with_token(&tcp, "server", Some("0123456789abcdef0123456789abcdef")).expect("connects");
    assert_eq!(client.role, Role::Control, "the secret's holder controls the rig");
    // A core open to the network must have a secret: its link is then encrypted.
    let output = std::process::Command::new(system_tests::binary("rt-core"))
        .args(["serve", "--tcp", "0.0.0.0:0", "--no-realtime"])
        .output()
        .expect("rt-core runs");
    let said = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success() && said.contains("--token-file") && said.contains("loopback"), "{said}");
    // A secret too short to be one is refused at start, naming the flag.
    std::fs::write(&file, "short").expect("written");
    let output = std::process::Command::new(system_tests::binary("rt-core"))
        .args(["serve", "--tcp", "127.0.0.1:0", "--token-file", file.to_str().expect("utf-8")])
        .output()
        .expect("rt-core runs");
    assert!(!output.status.success());
    assert!(
        String::from_utf8_lossy(&output.stderr).contains("--token-file"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// A client that proves the core's secret but is not the controller's key (`--controller-key`)
/// never controls: connected first, it observes, every command but the E-STOP is refused, and the
/// controller's key takes control when it connects, even from an older connection of its own.
#[test]
fn a_client_with_the_secret_but_not_the_controller_key_only_observes() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let file = dir.path().join("core.token");
    let secret = "0123456789abcdef0123456789abcdef";
    std::fs::write(&file, format!("{secret}\n")).expect("the secret is written");
    let server_key = rt_core::link::Identity::generate().expect("a key");
    let core = Core::start(&[
        "--tcp",
        "127.0.0.1:0",
        "--token-file",
        file.to_str().expect("utf-8"),
        "--controller-key",
        &server_key.public_hex(),
    ]);
    let tcp = core.tcp_endpoint().expect("a TCP endpoint");
    let mut rogue = Client::connect_with_token(&tcp, "rogue", Some(secret)).expect("the secret's holder connects");
    assert_eq!(rogue.role, Role::Observer, "first, but not the controller");
    let spec: rt_core::spec::ExperimentSpec =
        serde_json::from_value(serde_json::json!({"muscle": "rub-125", "controller": {"kind": "pi", "kp": 100000},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}))
        .expect("a description");
    for (id, message) in [(1, ClientMessage::start(spec)), (2, ClientMessage::ClearTrip), (3, ClientMessage::Stop)] {
        rogue.send_request(id, &message).expect("sent");
        let reply = wait_for_reply(&rogue, id);
        let refused = matches!(&reply, CoreMessage::Error { message, .. } if message.contains("read-only"));
        assert!(refused, "{} from an observer: {reply:?}", message.command());
    }
    rogue.send_request(4, &ClientMessage::Estop).expect("sent");
    assert!(matches!(wait_for_reply(&rogue, 4), CoreMessage::Ack { .. }), "an observer may always E-STOP");

    let first = Client::connect_as(&tcp, "server", Some(secret), Some(&server_key)).expect("connects");
    assert_eq!(first.role, Role::Control, "the controller's key controls");
    // Its server reconnecting (the old connection not yet gone) takes control back.
    let mut second = Client::connect_as(&tcp, "server again", Some(secret), Some(&server_key)).expect("connects");
    assert_eq!(second.role, Role::Control);
    second.send_request(5, &ClientMessage::ClearTrip).expect("sent");
    assert!(matches!(wait_for_reply(&second, 5), CoreMessage::Ack { .. }));
}

/// The ack or error answering request `id`.
fn wait_for_reply(client: &Client, id: u64) -> CoreMessage {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match client.recv_timeout(Duration::from_millis(100)) {
            Some(m @ (CoreMessage::Ack { id: Some(i), .. } | CoreMessage::Error { id: Some(i), .. })) if i == id => {
                return m;
            }
            _ => assert!(Instant::now() < deadline, "no answer to request {id}"),
        }
    }
}
