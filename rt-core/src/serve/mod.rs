//! `rt-core serve`: the long-running process that drives one rig in real time and serves one
//! controlling client (plus read-only observers) over the [`crate::protocol`].
//!
//! Threads: `rt-loop` (the fixed-rate loop, [`rt_loop`]), `hub` (owns the loop's queue ends,
//! [`hub`]), one accept thread per listener and a reader and a writer per connection ([`conn`]).
//! This is the crate's I/O edge: the modules above it stay pure.

pub mod clock;
pub mod conn;
pub mod hub;
pub mod latch;
pub mod rt_loop;

use std::net::TcpListener;
use std::os::unix::net::UnixListener;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use serde::Serialize;

use crate::muscle::MuscleId;
use crate::plant::{PlantConfig, SimRig};
use crate::protocol::{LoopStats, RigDescription};
use crate::rig::Rig;
use crate::rigfile::RigConfig;
use crate::spec::{MAX_RATE_HZ, MIN_RATE_HZ};

use rt_loop::{OverrunPolicy, RtLoop};

/// How to run the core.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub name: String,
    pub muscle: MuscleId,
    pub rate_hz: f64,
    pub watchdog_s: f64,
    pub unix_socket: Option<PathBuf>,
    pub tcp: Option<String>,
    /// Ask for SCHED_FIFO and mlockall (warn if refused).
    pub realtime: bool,
    /// Exit (the run ended with reason `shutdown`, the rig left in its safe state) once this process
    /// is no longer our parent: a server's own simulated core goes when its server goes, even after a
    /// SIGKILL.
    pub parent_pid: Option<u32>,
    /// The shared secret every client must prove in the core link's handshake (from
    /// `--token-file`; see [`crate::link`]), after which the link is encrypted; `None` admits any
    /// client in plain frames (loopback and Unix sockets only).
    pub token: Option<String>,
    /// The only client key that may control the rig (`--controller-key`): others that prove the
    /// secret are observers. `None`: the first client to say hello controls.
    pub controller_key: Option<[u8; 32]>,
    /// Where the trip latch is kept across restarts (`--latch-file`, see [`latch`]); `None` keeps
    /// it in memory only, and every start is armed.
    pub latch_file: Option<PathBuf>,
}

/// Why the core could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("no listener: give a Unix socket path, a TCP address, or both")]
    NoListener,
    #[error("rate {0} Hz is outside {MIN_RATE_HZ}..={MAX_RATE_HZ}")]
    Rate(f64),
    #[error("cannot listen on {what}: {source}")]
    Listen { what: String, source: std::io::Error },
    #[error("a thread panicked; the rig was left in its safe state")]
    Panicked,
    /// The hardware rig refused to start (a board, channel or sensor check failed).
    #[error("the rig cannot start: {0}")]
    Rig(crate::daq::DaqError),
    #[error("cannot keep the trip latch in {path}: {source}")]
    Latch { path: String, source: std::io::Error },
    #[error(
        "--tcp {0} is not a loopback address: give --token-file, so that the link is encrypted and only the \
         secret's holders connect"
    )]
    OpenTcp(String),
    #[error("the core link: {0}")]
    Link(#[from] crate::link::LinkError),
}

/// Where the core listens once started (the TCP address resolved, for port 0).
#[derive(Debug, Clone)]
pub struct Listening {
    pub unix_socket: Option<PathBuf>,
    pub tcp: Option<std::net::SocketAddr>,
}

/// The rig description a simulated rig of `muscle` announces.
pub fn describe_sim(name: &str, muscle: MuscleId, rate_hz: f64, watchdog_s: f64) -> RigDescription {
    let preset = muscle.preset();
    RigDescription {
        name: name.to_string(),
        muscle,
        backend: "simulator".into(),
        rate_hz,
        watchdog_s,
        max_angle_deg: preset.default_max_angle_deg(),
        max_pressure_psi: preset.default_max_pressure_psi(),
        basic_pressure_psi: preset.assumptions.basic_pressure_psi,
        identified: Default::default(),
        core_version: Some(crate::build_info::LONG_VERSION.into()),
        rig_file_sha256: None,
        safety_lines: None,
    }
}

/// The rig description a hardware rig from a rig file announces (its backend is the board's kind).
pub fn describe_hardware(config: &RigConfig) -> RigDescription {
    RigDescription {
        name: config.name.clone(),
        muscle: config.muscle,
        backend: config.backend().into(),
        rate_hz: config.rate_hz,
        watchdog_s: config.watchdog_s,
        max_angle_deg: config.max_angle_deg,
        max_pressure_psi: config.max_pressure_psi,
        basic_pressure_psi: crate::units::pa_to_psi(
            0.5 * (config.calibration.safe.p1_pa + config.calibration.safe.p2_pa),
        ),
        identified: config.identified,
        core_version: Some(crate::build_info::LONG_VERSION.into()),
        rig_file_sha256: Some(config.file_sha256.clone()),
        safety_lines: (config.safety.estop.is_some() || config.safety.enable.is_some()).then_some(
            crate::protocol::SafetyLinesWired {
                estop_input: config.safety.estop.is_some(),
                enable_output: config.safety.enable.is_some(),
            },
        ),
    }
}

/// The options a rig file gives (name, muscle, rate, watchdog), with the listeners and process
/// settings of the command line.
pub fn options_for(config: &RigConfig, listeners: ServeOptions) -> ServeOptions {
    ServeOptions {
        name: config.name.clone(),
        muscle: config.muscle,
        rate_hz: config.rate_hz,
        watchdog_s: config.watchdog_s,
        ..listeners
    }
}

/// Starts the core on a simulated rig and serves until SIGTERM, SIGINT, a panic or (with
/// `parent_pid`) the parent's death; then ends the running experiment on a tick that commands the
/// safe state, tells every client (`experiment_ended`, reason `shutdown`), flushes the connections and
/// returns (`Err(Panicked)` after a panic). `on_listening` is called once the listeners are bound
/// (the binary prints it; tests read it).
pub fn serve(options: ServeOptions, on_listening: impl FnOnce(&Listening)) -> Result<(), ServeError> {
    check_options(&options)?;
    let rig = SimRig::new(PlantConfig::from_preset(options.muscle.preset()));
    let description = describe_sim(&options.name, options.muscle, options.rate_hz, options.watchdog_s);
    run_core(options, rig, description, OverrunPolicy::CatchUp, on_listening)
}

/// Like [`serve`], on the hardware rig a rig file describes (`rt-core serve --rig-file FILE`): the
/// board is opened and checked first (safe outputs written, every channel read once; a failed read or
/// a sensor outside its physical range refuses the start, naming the key), then the loop runs it with
/// [`OverrunPolicy::Skip`]. The safe outputs are written again when the loop ends and when the rig is
/// dropped, on every way out. `base_dir` is the rig file's folder (for relative paths in it).
pub fn serve_rig_file(
    options: ServeOptions,
    config: &RigConfig,
    base_dir: &std::path::Path,
    on_listening: impl FnOnce(&Listening),
) -> Result<(), ServeError> {
    let options = options_for(config, options);
    check_options(&options)?;
    let rig = crate::daq::open(config, base_dir).map_err(ServeError::Rig)?;
    run_core(options, rig, describe_hardware(config), OverrunPolicy::Skip, on_listening)
}

fn check_options(options: &ServeOptions) -> Result<(), ServeError> {
    if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&options.rate_hz) {
        return Err(ServeError::Rate(options.rate_hz));
    }
    if options.unix_socket.is_none() && options.tcp.is_none() {
        return Err(ServeError::NoListener);
    }
    Ok(())
}

/// Binds the listeners, runs the loop over `rig` and the hub until the exit watch says stop.
fn run_core<R: Rig + Send + 'static>(
    options: ServeOptions,
    rig: R,
    description: RigDescription,
    policy: OverrunPolicy,
    on_listening: impl FnOnce(&Listening),
) -> Result<(), ServeError> {
    let unix = match &options.unix_socket {
        Some(path) => {
            let _ = std::fs::remove_file(path);
            Some(
                UnixListener::bind(path)
                    .map_err(|source| ServeError::Listen { what: path.display().to_string(), source })?,
            )
        }
        None => None,
    };
    let tcp = match &options.tcp {
        Some(addr) => {
            Some(TcpListener::bind(addr).map_err(|source| ServeError::Listen { what: addr.clone(), source })?)
        }
        None => None,
    };
    let listening =
        Listening { unix_socket: options.unix_socket.clone(), tcp: tcp.as_ref().and_then(|l| l.local_addr().ok()) };
    if let (Some(addr), None) = (listening.tcp, &options.token)
        && !addr.ip().is_loopback()
    {
        return Err(ServeError::OpenTcp(addr.to_string()));
    }
    // This core's key is made anew each start: clients prove the secret, not who the core is.
    let link = match &options.token {
        Some(secret) => Some(std::sync::Arc::new(conn::LinkConfig {
            key: crate::link::LinkKey::from_secret(secret),
            me: crate::link::Identity::generate()?,
        })),
        None => None,
    };

    let (latch, start_trip) = match &options.latch_file {
        Some(path) => {
            let (latch, trip, warning) = latch::LatchFile::open(path)
                .map_err(|source| ServeError::Latch { path: path.display().to_string(), source })?;
            if let Some(warning) = warning {
                eprintln!("rt-core: warning: {warning}");
            }
            (Some(Arc::new(latch)), trip)
        }
        None => (None, None),
    };
    let (mut rt, ends) = RtLoop::new(rig, options.rate_hz, options.watchdog_s, policy);
    if let Some(trip) = start_trip {
        rt.start_tripped(trip);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let realtime = options.realtime;
    let loop_stop = stop.clone();
    let rt_thread = thread::Builder::new()
        .name("rt-loop".into())
        .spawn(move || {
            if realtime {
                for warning in clock::try_realtime(80) {
                    eprintln!("rt-core: warning: {warning}");
                }
            }
            // The rig comes back in its safe state and is dropped here (a hardware rig writes its
            // safe outputs once more and flushes its board's log).
            drop(rt.run(&loop_stop));
        })
        .expect("spawning the loop thread");

    let (hub_tx, hub_rx) = mpsc::channel();
    if let Some(listener) = unix {
        conn::accept_unix(listener, hub_tx.clone(), link.clone());
    }
    if let Some(listener) = tcp {
        conn::accept_tcp(listener, hub_tx.clone(), link);
    }
    watch_for_exit(options.parent_pid, stop, hub_tx.clone());
    on_listening(&listening);
    let hub = hub::Hub::new(description, ends, hub_rx)
        .control_only_for(options.controller_key)
        .keep_latch(latch.clone(), start_trip);
    let hub_thread = thread::Builder::new().name("hub".into()).spawn(move || hub.run()).expect("spawning the hub");
    let _keep_open = hub_tx;
    let _ = hub_thread.join();
    let _ = rt_thread.join();
    if PANICKED.load(Ordering::SeqCst) {
        return Err(ServeError::Panicked);
    }
    // Only a stop someone asked for (SIGTERM, SIGINT) is clean; the parent's death is not, and
    // the next start comes back tripped `core_restarted`.
    if let Some(latch) = &latch
        && SIGNALLED.load(Ordering::SeqCst)
    {
        latch.clean_exit();
    }
    Ok(())
}

/// Set by SIGTERM, SIGINT or a panic: the exit watch then shuts the core down.
static EXIT_REQUESTED: AtomicBool = AtomicBool::new(false);
/// Set by a panic, so that the process exits with an error once the rig is safe.
static PANICKED: AtomicBool = AtomicBool::new(false);
/// Set by SIGTERM or SIGINT: an exit someone asked for.
static SIGNALLED: AtomicBool = AtomicBool::new(false);
/// How often the exit watch looks at the flags and the parent.
const EXIT_POLL: Duration = Duration::from_millis(20);

extern "C" fn on_exit_signal(_: libc::c_int) {
    // Async-signal-safe: atomic stores.
    SIGNALLED.store(true, Ordering::SeqCst);
    EXIT_REQUESTED.store(true, Ordering::SeqCst);
}

/// Every way out ends the same way, the hub's shutdown (the run ends with reason `shutdown` on a tick
/// commanding the safe state, every client is told and flushed): SIGTERM and SIGINT, a panic (the
/// default message is printed first; a panic of the loop thread itself leaves nothing to command the
/// rig, but the process still tells its clients and exits), and the parent's death with
/// `--parent-pid`. A thread watches for them and tells the hub, and sets `stop`, which the loop obeys
/// by itself should the hub be gone.
fn watch_for_exit(parent_pid: Option<u32>, stop: Arc<AtomicBool>, hub: mpsc::Sender<hub::HubInput>) {
    for signal in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: the handler only stores to an atomic; the sigaction is zeroed, then filled in.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_exit_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            action.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut());
        }
    }
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        default_hook(info);
        PANICKED.store(true, Ordering::SeqCst);
        EXIT_REQUESTED.store(true, Ordering::SeqCst);
    }));
    thread::Builder::new()
        .name("exit-watch".into())
        .spawn(move || {
            // SAFETY: getppid has no preconditions.
            let orphaned = || parent_pid.is_some_and(|parent| unsafe { libc::getppid() } as u32 != parent);
            while !EXIT_REQUESTED.load(Ordering::SeqCst) && !orphaned() {
                thread::sleep(EXIT_POLL);
            }
            stop.store(true, Ordering::SeqCst);
            let _ = hub.send(hub::HubInput::Shutdown);
        })
        .expect("spawning the exit watch");
}

/// Jitter of the real loop and of a bare `clock_nanosleep` loop at the same rate.
#[derive(Debug, Clone, Serialize)]
pub struct BenchLoopReport {
    pub rate_hz: f64,
    pub seconds: f64,
    pub rt_core: JitterFigures,
    pub bare: JitterFigures,
    pub p99_ratio: f64,
}

/// Wake-up jitter |actual − intended| in microseconds.
#[derive(Debug, Clone, Serialize)]
pub struct JitterFigures {
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub overruns: u64,
}

impl From<LoopStats> for JitterFigures {
    fn from(s: LoopStats) -> JitterFigures {
        JitterFigures { p50_us: s.p50_us, p99_us: s.p99_us, p999_us: s.p999_us, max_us: s.max_us, overruns: s.overruns }
    }
}

/// Runs the real loop (simulator attached, a sine experiment running, its telemetry drained by another
/// thread) and a bare absolute-deadline sleep loop at the same rate, alternating one-second segments
/// of each so both see the same background load, and reports both.
pub fn bench_loop(seconds: f64, rate_hz: f64, realtime: bool) -> BenchLoopReport {
    if realtime {
        for warning in clock::try_realtime(80) {
            eprintln!("rt-core: warning: {warning}");
        }
    }
    let segments = seconds.ceil().max(1.0) as usize;
    let segment_s = seconds / segments as f64;
    let (mut rt_late, mut bare_late) = (Vec::new(), Vec::new());
    let (mut rt_overruns, mut bare_overruns) = (0, 0);
    let mut rig = SimRig::new(PlantConfig::from_preset(MuscleId::Rub125.preset()));
    for _ in 0..segments {
        let (r, late, overruns) = bench_segment(rig, segment_s, rate_hz, realtime, OverrunPolicy::CatchUp);
        rig = r;
        rt_late.extend(late);
        rt_overruns += overruns;
        let (late, overruns) = bare_segment(segment_s, rate_hz, realtime);
        bare_late.extend(late);
        bare_overruns += overruns;
    }
    let rt_stats = hub::summarize(&mut rt_late, rt_overruns);
    let bare_stats = hub::summarize(&mut bare_late, bare_overruns);
    BenchLoopReport {
        rate_hz,
        seconds,
        p99_ratio: if bare_stats.p99_us > 0.0 { rt_stats.p99_us / bare_stats.p99_us } else { f64::NAN },
        rt_core: rt_stats.into(),
        bare: bare_stats.into(),
    }
}

/// The loop's wake-up lateness on a rig file's hardware rig and on the simulated rig, measured in one
/// run (alternating one-second segments, so both see the same background load).
#[derive(Debug, Clone, Serialize)]
pub struct BenchRigReport {
    pub rate_hz: f64,
    pub seconds: f64,
    /// The rig file's board (`virtual`, `comedi`).
    pub backend: String,
    pub hardware: JitterFigures,
    pub simulated: JitterFigures,
    /// hardware p99 / simulated p99.
    pub p99_ratio: f64,
}

/// Runs the real loop (a sine experiment running, telemetry drained) alternately on the hardware rig
/// of `config` (Skip policy) and on the simulated rig of its muscle (CatchUp), one-second segments
/// each, at the rig file's rate, and reports both lateness distributions.
pub fn bench_rig(
    config: &RigConfig,
    base_dir: &std::path::Path,
    seconds: f64,
    realtime: bool,
) -> Result<BenchRigReport, ServeError> {
    if realtime {
        for warning in clock::try_realtime(80) {
            eprintln!("rt-core: warning: {warning}");
        }
    }
    let rate_hz = config.rate_hz;
    let segments = seconds.ceil().max(1.0) as usize;
    let segment_s = seconds / segments as f64;
    let mut hardware = crate::daq::open(config, base_dir).map_err(ServeError::Rig)?;
    let mut sim = SimRig::new(PlantConfig::from_preset(config.muscle.preset()));
    let (mut hw_late, mut sim_late) = (Vec::new(), Vec::new());
    let (mut hw_overruns, mut sim_overruns) = (0, 0);
    for _ in 0..segments {
        let (r, late, overruns) = bench_segment(hardware, segment_s, rate_hz, realtime, OverrunPolicy::Skip);
        hardware = r;
        hw_late.extend(late);
        hw_overruns += overruns;
        let (r, late, overruns) = bench_segment(sim, segment_s, rate_hz, realtime, OverrunPolicy::CatchUp);
        sim = r;
        sim_late.extend(late);
        sim_overruns += overruns;
    }
    let hw = hub::summarize(&mut hw_late, hw_overruns);
    let simulated = hub::summarize(&mut sim_late, sim_overruns);
    Ok(BenchRigReport {
        rate_hz,
        seconds,
        backend: config.backend().to_string(),
        p99_ratio: if simulated.p99_us > 0.0 { hw.p99_us / simulated.p99_us } else { f64::NAN },
        hardware: hw.into(),
        simulated: simulated.into(),
    })
}

/// One segment of the real loop: returns the rig, the wake-up lateness of each tick (ns) and overruns.
fn bench_segment<R: Rig + Send + 'static>(
    rig: R,
    seconds: f64,
    rate_hz: f64,
    realtime: bool,
    policy: OverrunPolicy,
) -> (R, Vec<u64>, u64) {
    use crate::experiment::Experiment;
    use crate::spec::ExperimentSpec;
    use rt_loop::{RtCommand, RtRequest};

    let (rt, mut ends) = RtLoop::new(rig, rate_hz, seconds + 10.0, policy);
    let spec: ExperimentSpec = serde_json::from_value(serde_json::json!({
        "muscle": MuscleId::Rub125, "controller": {"kind": "pi_ff"},
        "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2},
        "duration_s": seconds + 5.0, "rate_hz": rate_hz
    }))
    .expect("a valid description");
    let config = spec.resolve().expect("a valid description");
    let experiment = Box::new(Experiment::new(&config));
    let _ = ends.commands.push(RtRequest::untagged(RtCommand::Start { run: 1, experiment, place_link_rad: None }));

    let stop = Arc::new(AtomicBool::new(false));
    let loop_stop = stop.clone();
    let handle = thread::Builder::new()
        .name("rt-loop".into())
        .spawn(move || {
            if realtime {
                let _ = clock::try_realtime(80);
            }
            rt.run(&loop_stop)
        })
        .expect("spawning the loop thread");
    let ticks = (seconds * rate_hz).round() as usize;
    let mut late = Vec::with_capacity(ticks);
    let mut overruns = 0;
    while late.len() < ticks {
        while let Ok(t) = ends.timing.pop() {
            late.push(t.late_ns);
            overruns += u64::from(t.overrun);
        }
        while ends.telemetry.pop().is_ok() {}
        thread::sleep(std::time::Duration::from_millis(1));
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let rig = handle.join().expect("the loop thread ends");
    late.truncate(ticks);
    (rig, late, overruns)
}

/// One segment of a bare `clock_nanosleep(TIMER_ABSTIME)` loop on a thread of its own.
fn bare_segment(seconds: f64, rate_hz: f64, realtime: bool) -> (Vec<u64>, u64) {
    thread::spawn(move || {
        if realtime {
            let _ = clock::try_realtime(80);
        }
        let period = (1e9 / rate_hz).round() as u64;
        let ticks = (seconds * rate_hz).round() as usize;
        let mut late = Vec::with_capacity(ticks);
        let mut overruns = 0;
        let mut deadline = clock::now_ns() + period;
        for _ in 0..ticks {
            clock::sleep_until_ns(deadline);
            late.push(clock::now_ns().saturating_sub(deadline));
            overruns += u64::from(clock::now_ns() > deadline + period);
            deadline += period;
        }
        (late, overruns)
    })
    .join()
    .expect("the bare loop runs")
}
