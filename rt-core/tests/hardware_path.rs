//! The whole hardware path end to end without the board: `rt-core serve --rig-file` on the virtual
//! board (channel map, calibration, the Skip policy, safe outputs, read errors), driven through
//! `rt_core::client` like the server drives it, with the board's output log showing what reached
//! the valves.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rt_core::client::Client;
use rt_core::experiment::{Experiment, Sample, TripReason};
use rt_core::muscle::ENCODER_COUNT_RAD;
use rt_core::plant::{PlantConfig, SimRig};
use rt_core::protocol::{ClientMessage, CoreEvent, CoreMessage, EndReason};
use rt_core::rig::Rig;
use rt_core::spec::ExperimentConfig;
use rt_core::spec::ExperimentSpec;

const EXAMPLE: &str = include_str!("../../examples/rigs/virtual-rub-125.toml");
/// One step of the valves' 12-bit ±10 V outputs.
const DAC_LSB_V: f64 = 20.0 / 4096.0;
/// The example's safe outputs: 30 psi at Kv = 0.1 V/psi.
const SAFE_V: f64 = 3.0;

/// A running core, ended (SIGKILL) on drop if still there.
struct Core {
    child: Child,
    socket: PathBuf,
}

impl Core {
    fn start(dir: &Path, tag: &str, args: &[&str]) -> Core {
        let socket = dir.join(format!("{tag}.sock"));
        let mut child = Command::new(env!("CARGO_BIN_EXE_rt-core"))
            .args(["serve", "--socket", socket.to_str().expect("utf-8 path")])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("rt-core starts");
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line).expect("a line");
        assert!(line.contains("listening"), "unexpected first line: {line:?}");
        Core { child, socket }
    }

    fn client(&self) -> Client {
        Client::connect(&format!("unix:{}", self.socket.display()), "test").expect("connects")
    }

    fn signal(&mut self, signal: libc::c_int) {
        // SAFETY: kill on our own child's pid.
        assert_eq!(unsafe { libc::kill(self.child.id() as libc::pid_t, signal) }, 0);
    }

    /// Waits for the process to exit and returns its exit code.
    fn wait_exit(&mut self) -> Option<i32> {
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status.code();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("the core did not exit");
    }
}

impl Drop for Core {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The example rig file with its board's log in `dir` and `extra` settings added to `[daq]`.
fn rig_file(dir: &Path, extra: &str) -> (PathBuf, PathBuf) {
    let log = dir.join("valves.csv");
    let daq = format!("kind = \"virtual\"\nlog_csv = {:?}\n{extra}", log.display().to_string());
    // A watchdog of 2 s: this test's client beats from the thread that reads the samples, which a
    // busy machine may starve for longer than the example's 250 ms; no test here is about how
    // soon the watchdog acts, only that it does.
    let text = EXAMPLE.replacen("kind = \"virtual\"", &daq, 1).replacen("watchdog_ms = 250", "watchdog_ms = 2000", 1);
    assert!(text.contains("watchdog_ms = 2000"), "the example's watchdog line");
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    (path, log)
}

fn step(duration_s: f64) -> ExperimentSpec {
    serde_json::from_value(serde_json::json!({"muscle": "rub-125", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": duration_s, "rate_hz": 1000}))
    .expect("a valid description")
}

#[derive(Default)]
struct Run {
    samples: Vec<Sample>,
    ended: Option<(EndReason, u64, Option<TripReason>, u64)>,
}

/// Starts `spec` and follows it to its end (heartbeats while `heartbeat` says so), calling `during`
/// with the samples so far.
fn follow(
    client: &mut Client,
    spec: ExperimentSpec,
    mut heartbeat: impl FnMut(&[Sample]) -> bool,
    mut during: impl FnMut(&mut Client, &[Sample]),
) -> Run {
    client.send(&ClientMessage::start(spec)).unwrap();
    let mut run = Run::default();
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut last_beat = Instant::now();
    while run.ended.is_none() {
        assert!(Instant::now() < deadline, "the run did not end");
        if heartbeat(&run.samples) && last_beat.elapsed() >= Duration::from_millis(50) {
            let _ = client.send(&ClientMessage::Heartbeat);
            last_beat = Instant::now();
        }
        match client.recv_timeout(Duration::from_millis(20)) {
            Some(CoreMessage::Samples { first_seq, samples, .. }) => {
                assert_eq!(first_seq, run.samples.len() as u64, "gap in sequence numbers");
                run.samples.extend(samples);
            }
            Some(CoreMessage::Event { event: CoreEvent::ExperimentEnded { reason, samples, trip, overruns, .. } }) => {
                run.ended = Some((reason, samples, trip.map(|t| t.reason), overruns))
            }
            Some(CoreMessage::Error { message, .. }) => panic!("refused: {message}"),
            _ => {}
        }
        during(client, &run.samples);
    }
    run
}

/// The board's log: (t_s, channel, volts) rows.
fn log_rows(log: &Path) -> Vec<(f64, u32, f64)> {
    let text = std::fs::read_to_string(log).expect("the board's log");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t_s,channel,volts"));
    lines
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].parse().unwrap(), f[1].parse().unwrap(), f[2].parse().unwrap())
        })
        .collect()
}

/// The last value written to each valve is the safe output, and the run had commanded something
/// else before (so the log shows the end, not a rig that never moved).
fn assert_safe_last(log: &Path, what: &str) {
    let rows = log_rows(log);
    for channel in [0, 1] {
        let written: Vec<f64> = rows.iter().filter(|r| r.1 == channel).map(|r| r.2).collect();
        let last = *written.last().unwrap_or_else(|| panic!("{what}: nothing written to channel {channel}"));
        assert!((last - SAFE_V).abs() <= DAC_LSB_V / 2.0, "{what}: channel {channel} ended at {last} V");
        let moved = written.iter().any(|v| (v - SAFE_V).abs() > 0.05);
        assert!(moved, "{what}: channel {channel} was never commanded away from the safe output");
    }
}

/// Lets the board's log writer catch up (it drains every 5 ms).
fn settle() {
    std::thread::sleep(Duration::from_millis(200));
}

/// Ticks `experiment` on `rig` to its end, one period at a time (the loop's tick, in lockstep).
fn run_in_lockstep<R: Rig>(rig: &mut R, config: &ExperimentConfig) -> Vec<Sample> {
    let mut experiment = Experiment::new(config);
    let mut samples = Vec::new();
    loop {
        let outcome = experiment.tick(rig);
        samples.push(outcome.sample);
        rig.advance(1.0 / config.rate_hz);
        if outcome.ended.is_some() {
            return samples;
        }
    }
}

/// The hardware path (channel map, calibration, the converters' codes and counts, the safe outputs)
/// against the simulated rig, in lockstep: both are ticked by the same experiment code one period
/// at a time, so the comparison is of the program, whatever the host's load. (How the two loops
/// keep time when served is a benchmark: `rt-core bench-loop --rig-file FILE`.)
#[test]
fn a_step_on_the_virtual_board_agrees_with_the_simulated_rig_within_one_encoder_count() {
    let dir = tempfile::tempdir().unwrap();
    let (rig, _) = rig_file(dir.path(), "");
    let rig_config = rt_core::rigfile::parse(&std::fs::read_to_string(&rig).unwrap()).unwrap();
    // Each core's own start rule turns the description into its configuration, as when served.
    let board_description = rt_core::serve::describe_hardware(&rig_config);
    let sim_description =
        rt_core::serve::describe_sim("sim", rig_config.muscle, rig_config.rate_hz, rig_config.watchdog_s);
    let board_config = board_description.check_start(&step(1.0)).expect("the board takes the step");
    let sim_config = sim_description.check_start(&step(1.0)).expect("the simulator takes the step");

    let mut board = rt_core::daq::open(&rig_config, dir.path()).expect("the virtual board opens");
    let mut sim = SimRig::new(PlantConfig::from_preset(rig_config.muscle.preset()));
    let board_run = run_in_lockstep(&mut board, &board_config);
    let sim_run = run_in_lockstep(&mut sim, &sim_config);
    assert_eq!((board_run.len(), sim_run.len()), (1000, 1000), "every sample of a 1 s step at 1 kHz");

    let mut worst = 0.0f64;
    for (s, b) in sim_run.iter().zip(&board_run) {
        assert_eq!(s.seq, b.seq);
        worst = worst.max((s.theta_rad - b.theta_rad).abs());
    }
    eprintln!("worst θ difference: {worst:e} rad ({:.3} encoder counts)", worst / ENCODER_COUNT_RAD);
    assert!(worst <= ENCODER_COUNT_RAD + 1e-12, "worst θ difference {worst} rad");
    // The step did move the link (5° is 87 counts).
    let last = board_run.last().unwrap();
    assert!((last.theta_rad.to_degrees() - 5.0).abs() < 1.0, "{}", last.theta_rad.to_degrees());
}

#[test]
fn safe_outputs_are_the_last_values_in_the_boards_log_after_the_end_of_a_run_an_estop_and_a_lost_client() {
    let dir = tempfile::tempdir().unwrap();
    let (rig, log) = rig_file(dir.path(), "");
    let core = Core::start(dir.path(), "board", &["--rig-file", rig.to_str().unwrap()]);
    let mut client = core.client();

    let run = follow(&mut client, step(0.5), |_| true, |_, _| {});
    assert_eq!(run.ended.unwrap().0, EndReason::Completed);
    settle();
    assert_safe_last(&log, "end of run");

    let mut sent = false;
    let run = follow(
        &mut client,
        step(10.0),
        |_| true,
        |client, samples| {
            if samples.len() > 300 && !sent {
                client.send(&ClientMessage::Estop).unwrap();
                sent = true;
            }
        },
    );
    assert_eq!(run.ended.unwrap().0, EndReason::Estop);
    settle();
    assert_safe_last(&log, "e-stop");
    client.send(&ClientMessage::ClearTrip).unwrap();

    // The client stops its heartbeats and goes: the watchdog (2 s here) ends the run.
    let run = follow(&mut client, step(10.0), |samples| samples.len() < 300, |_, _| {});
    assert_eq!(run.ended.unwrap().0, EndReason::Watchdog);
    drop(client);
    settle();
    assert_safe_last(&log, "client gone");
}

#[test]
fn a_read_error_during_a_run_trips_it_daq_error_with_the_safe_outputs_last() {
    let dir = tempfile::tempdir().unwrap();
    // The loop ticks from start-up, so the board's clock is ahead of the run by the set-up time.
    let (rig, log) = rig_file(dir.path(), "fail_reads_after_s = 2.0");
    let core = Core::start(dir.path(), "board", &["--rig-file", rig.to_str().unwrap()]);
    let run = follow(&mut core.client(), step(10.0), |_| true, |_, _| {});
    let (reason, samples, trip, _) = run.ended.unwrap();
    assert_eq!((reason, trip), (EndReason::Tripped, Some(TripReason::DaqError)));
    assert!(samples > 10 && samples < 2100, "{samples}");
    settle();
    assert_safe_last(&log, "daq_error trip");
}

#[test]
fn sigterm_and_sigint_of_the_core_leave_the_safe_outputs_last_in_the_boards_log() {
    for (signal, name) in [(libc::SIGTERM, "SIGTERM"), (libc::SIGINT, "SIGINT")] {
        let dir = tempfile::tempdir().unwrap();
        let (rig, log) = rig_file(dir.path(), "");
        let mut core = Core::start(dir.path(), "board", &["--rig-file", rig.to_str().unwrap()]);
        let mut client = core.client();
        client.send(&ClientMessage::start(step(10.0))).unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        let mut samples = 0;
        while samples < 300 {
            assert!(Instant::now() < deadline, "{name}: no samples");
            let _ = client.send(&ClientMessage::Heartbeat);
            if let Some(CoreMessage::Samples { samples: s, .. }) = client.recv_timeout(Duration::from_millis(20)) {
                samples += s.len();
            }
        }
        core.signal(signal);
        let mut ended = None;
        let deadline = Instant::now() + Duration::from_secs(5);
        while ended.is_none() && Instant::now() < deadline {
            if let Some(CoreMessage::Event { event: CoreEvent::ExperimentEnded { reason, .. } }) =
                client.recv_timeout(Duration::from_millis(20))
            {
                ended = Some(reason);
            }
        }
        assert_eq!(ended, Some(EndReason::Shutdown), "{name}");
        assert_eq!(core.wait_exit(), Some(0), "{name}");
        assert_safe_last(&log, name);
    }
}

#[test]
fn a_bad_rig_file_is_refused_at_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    for (from, to, key) in [
        ("max_pressure_psi = 55", "max_pressure_psi = 80", "envelope.max_pressure_psi = 80 is wider than the RUB-125"),
        ("kind = \"virtual\"", "kind = \"virtual\"\nunplugged = [\"sensors.p2\"]", "sensors.p2: reads 0.000 V"),
        ("kind = \"virtual\"", "kind = \"virtual\"\nfail_reads_after_s = 0", "encoder: reading the counter"),
        ("counts_per_rev = 10000", "counts_per_rev = \"many\"", "counts_per_rev"),
    ] {
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, EXAMPLE.replacen(from, to, 1)).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_rt-core"))
            .args(["serve", "--socket"])
            .arg(dir.path().join("bad.sock"))
            .arg("--rig-file")
            .arg(&path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{to}: {stderr}");
        assert!(stderr.contains(key), "{to}: {stderr}");
        assert!(out.stdout.is_empty(), "{to}: it never listened");
    }
}

/// The reply (`ack` or `error`) to request `id`, other messages passed to `seen`.
fn answer(client: &mut Client, id: u64, mut seen: impl FnMut(&CoreMessage)) -> CoreMessage {
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        let _ = client.send(&ClientMessage::Heartbeat);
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

#[test]
fn the_zero_procedure_is_answered_with_what_it_measured_and_refused_while_running() {
    use rt_core::protocol::ErrorCode;
    let dir = tempfile::tempdir().unwrap();
    let (rig, _) = rig_file(dir.path(), "counter_at_rest = -321\nsensor_zero_error_v = [0.03, -0.02]");
    let core = Core::start(dir.path(), "board", &["--rig-file", rig.to_str().unwrap()]);
    let mut client = core.client();
    let observer = core.client();
    assert_eq!(observer.role, rt_core::protocol::Role::Observer);

    let out_of_range = ClientMessage::Zero { rest_pressure_psi: Some(500.0) };
    client.send_request(1, &out_of_range).unwrap();
    let CoreMessage::Error { code: ErrorCode::Invalid, field: Some(field), .. } = answer(&mut client, 1, |_| {}) else {
        panic!("an out-of-range rest pressure was not refused");
    };
    assert_eq!(field, "rest_pressure_psi");

    client.send_request(2, &ClientMessage::Zero { rest_pressure_psi: None }).unwrap();
    let CoreMessage::Ack { command, zero: Some(zero), .. } = answer(&mut client, 2, |_| {}) else {
        panic!("zero was not acked with its measurement");
    };
    assert_eq!(command, "zero");
    assert_eq!(zero.zero_counts, -321);
    assert!((zero.rest_p1_psi - 30.0).abs() < 1e-9 && (zero.rest_p2_psi - 30.0).abs() < 1e-9);
    // 0.03 V of zero error is 1.09 psi: the new offset takes it out.
    assert!((zero.p1_before_psi - 31.09).abs() < 0.1, "{zero:?}");
    assert!((zero.p1_offset_psi - (-36.259434433 - 1.088)).abs() < 0.1, "{zero:?}");
    // Observers are told, and the rig at rest now reads θ = 0 and the rest pressure.
    let deadline = Instant::now() + Duration::from_secs(3);
    let (mut zeroed, mut reading) = (false, None);
    while (!zeroed || reading.is_none()) && Instant::now() < deadline {
        match observer.recv_timeout(Duration::from_millis(20)) {
            Some(CoreMessage::Event { event: CoreEvent::Zeroed { zero: z } }) => zeroed = z == zero,
            Some(CoreMessage::Reading { theta_rad, p1_pa, .. }) if zeroed => reading = Some((theta_rad, p1_pa)),
            _ => {}
        }
    }
    assert!(zeroed, "observers got the zeroed event");
    let (theta_rad, p1_pa) = reading.expect("a reading after the zero");
    assert_eq!(theta_rad, 0.0);
    assert!((p1_pa / 6894.757 - 30.0).abs() < 0.1, "{}", p1_pa / 6894.757);

    // Refused while a run is going, by the running-run code.
    client.send_request(3, &ClientMessage::start(step(5.0))).unwrap();
    assert!(matches!(answer(&mut client, 3, |_| {}), CoreMessage::Ack { run: Some(_), .. }));
    client.send_request(4, &ClientMessage::Zero { rest_pressure_psi: None }).unwrap();
    let CoreMessage::Error { code, message, .. } = answer(&mut client, 4, |_| {}) else { panic!("zero while running") };
    assert_eq!(code, ErrorCode::Busy, "{message}");
    client.send(&ClientMessage::Stop).unwrap();

    // The simulated rig has nothing to zero.
    let sim = Core::start(dir.path(), "sim", &[]);
    let mut sim_client = sim.client();
    sim_client.send_request(5, &ClientMessage::Zero { rest_pressure_psi: None }).unwrap();
    let CoreMessage::Error { code, .. } = answer(&mut sim_client, 5, |_| {}) else { panic!("the simulator zeroed") };
    assert_eq!(code, ErrorCode::WrongRig);
}
