//! The I/O side's single owner of the loop's queues: it turns client messages into loop commands,
//! and the loop's telemetry into frames for every connection. Runs on its own (non-real-time) thread;
//! connections talk to it through a channel, so only one thread ever touches each SPSC queue end.

use std::collections::HashMap;
use std::panic::{self, AssertUnwindSafe};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::thread;
use std::time::{Duration, Instant};

use crate::experiment::{Experiment, Sample};
use crate::protocol::{
    ClientMessage, ClientRequest, CoreEvent, CoreMessage, CoreState, ErrorCode, LoopStats, PROTOCOL_VERSION,
    RigDescription, Role, StartRefusal, encode,
};
use crate::rig::SensorReading;
use crate::spec::ExperimentSpec;
use crate::units::{pa_to_psi, rad_to_deg};

/// Why a realtime description may not carry a `plant` block (now in [`crate::protocol`]).
pub use crate::protocol::PLANT_ON_A_RIG;

use super::rt_loop::{LoopEnds, RtCommand, RtRequest, Tag, Telemetry, TickTiming};

/// A connection's id, unique for the process's life.
pub type ConnId = u64;

/// An encoded frame, shared by every connection it goes to.
pub type Frame = Arc<Vec<u8>>;

/// What connections tell the hub.
pub enum HubInput {
    Connected {
        id: ConnId,
        out: SyncSender<Frame>,
        /// The client's link key, once it has proved the core's secret.
        peer: Option<[u8; 32]>,
    },
    Message {
        id: ConnId,
        request: Box<ClientRequest>,
    },
    /// A frame that was refused (`code` malformed, oversized or truncated), with the request id it
    /// carried if one could be read.
    BadFrame {
        id: ConnId,
        code: ErrorCode,
        request: Option<u64>,
        message: String,
    },
    Disconnected {
        id: ConnId,
    },
    Shutdown,
}

struct Connection {
    out: SyncSender<Frame>,
    role: Option<Role>,
    /// The client's key, proved in the link's handshake (none on a core without a secret).
    peer: Option<[u8; 32]>,
}

/// Frames of samples are flushed at least this often...
const FLUSH_INTERVAL: Duration = Duration::from_millis(10);
/// ... or when this many samples are waiting.
const MAX_BATCH: usize = 1000;
/// Loop statistics go out this often.
const STATS_INTERVAL: Duration = Duration::from_secs(1);
/// How long a shutdown waits for the loop to end its run and go.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(2);
/// How long a shutdown then waits for the connections' writers to deliver their queues.
const WRITERS_GRACE: Duration = Duration::from_secs(1);
/// At most one `overrun_burst` event goes out per this interval.
pub const OVERRUN_REPORT_INTERVAL: Duration = Duration::from_secs(1);

/// Coalesces overrunning ticks into `overrun_burst` events, at most one per
/// [`OVERRUN_REPORT_INTERVAL`]: the first overrun after a quiet interval is reported at once, later
/// ones are counted and reported together once the interval since the last event has passed.
#[derive(Debug, Default)]
pub struct OverrunReport {
    count: u64,
    worst_late_ns: u64,
    last_event: Option<Instant>,
}

impl OverrunReport {
    /// Counts one tick's timing.
    pub fn record(&mut self, timing: &TickTiming) {
        if timing.overrun {
            self.count += 1;
            self.worst_late_ns = self.worst_late_ns.max(timing.late_ns);
        }
    }

    /// The event due at `now`, if any overruns are waiting and the interval since the last has passed.
    pub fn poll(&mut self, now: Instant) -> Option<CoreEvent> {
        if self.last_event.is_some_and(|last| now.duration_since(last) < OVERRUN_REPORT_INTERVAL) {
            return None;
        }
        self.take(now)
    }

    /// The waiting overruns as an event whatever the interval (at shutdown).
    pub fn take(&mut self, now: Instant) -> Option<CoreEvent> {
        if self.count == 0 {
            return None;
        }
        self.last_event = Some(now);
        let count = std::mem::take(&mut self.count);
        let worst_lateness_us = std::mem::take(&mut self.worst_late_ns) as f64 / 1000.0;
        Some(CoreEvent::OverrunBurst { count, worst_lateness_us })
    }
}

pub struct Hub {
    rig: RigDescription,
    ends: LoopEnds,
    inputs: Receiver<HubInput>,
    connections: HashMap<ConnId, Connection>,
    controller: Option<ConnId>,
    next_run: u64,
    batch: Vec<Sample>,
    batch_run: u64,
    last_flush: Instant,
    late_ns: Vec<u64>,
    period_ns: Vec<u64>,
    overruns: u64,
    overrun_report: OverrunReport,
    last_stats: Instant,
    running: Option<u64>,
    trip: Option<crate::experiment::Trip>,
    reading: SensorReading,
    /// The hardware safety lines as the loop last reported them (None: not wired, or not yet read).
    estop_input: Option<crate::rig::ChainState>,
    valve_power: Option<crate::protocol::ValvePower>,
    /// The one client key that may control (`serve --controller-key`), if any.
    controller_key: Option<[u8; 32]>,
    /// Where the trip latch is kept across restarts (`serve --latch-file`), if anywhere.
    latch: Option<Arc<super::latch::LatchFile>>,
}

impl Hub {
    pub fn new(rig: RigDescription, ends: LoopEnds, inputs: Receiver<HubInput>) -> Hub {
        Hub {
            rig,
            ends,
            inputs,
            connections: HashMap::new(),
            controller: None,
            next_run: 1,
            batch: Vec::with_capacity(MAX_BATCH),
            batch_run: 0,
            last_flush: Instant::now(),
            late_ns: Vec::new(),
            period_ns: Vec::new(),
            overruns: 0,
            overrun_report: OverrunReport::default(),
            last_stats: Instant::now(),
            running: None,
            trip: None,
            reading: SensorReading::default(),
            estop_input: None,
            valve_power: None,
            controller_key: None,
            latch: None,
        }
    }

    /// Keeps the trip latch in `latch` from now on; the loop starts latched with `trip` (the
    /// file's, see [`super::latch`]).
    pub fn keep_latch(
        mut self,
        latch: Option<Arc<super::latch::LatchFile>>,
        trip: Option<crate::experiment::Trip>,
    ) -> Hub {
        self.latch = latch;
        self.trip = trip;
        self
    }

    /// Grants control only to the client whose link key is `key` (none: to the first to say hello).
    /// The key's newest connection takes control from an older one (its server reconnecting).
    pub fn control_only_for(mut self, key: Option<[u8; 32]>) -> Hub {
        self.controller_key = key;
        self
    }

    /// Serves until told to shut down (or every sender is gone, or the hub panics); then shuts the
    /// loop down and passes on everything it still reports (the last run's end), and flushes every
    /// connection ([`Hub::shutdown`]). A panic is resumed afterwards.
    pub fn run(mut self) {
        // Heartbeats pass through here to the loop.
        super::clock::favour_heartbeat_thread();
        let served = panic::catch_unwind(AssertUnwindSafe(|| self.serve()));
        self.shutdown();
        if let Err(panic) = served {
            panic::resume_unwind(panic);
        }
    }

    fn serve(&mut self) {
        loop {
            match self.inputs.recv_timeout(Duration::from_millis(2)) {
                Ok(HubInput::Shutdown) | Err(RecvTimeoutError::Disconnected) => return,
                Ok(input) => self.handle(input),
                Err(RecvTimeoutError::Timeout) => {}
            }
            while let Ok(input) = self.inputs.try_recv() {
                if matches!(input, HubInput::Shutdown) {
                    return;
                }
                self.handle(input);
            }
            self.drain_loop();
            if self.last_stats.elapsed() >= STATS_INTERVAL {
                self.send_stats();
            }
        }
    }

    /// Tells the loop to end and relays what it still sends until it has gone (its running
    /// experiment ends with reason `shutdown` on a tick that commands the safe state), then sends
    /// the last statistics, closes every connection and waits, boundedly, for their writers to
    /// deliver what is queued. Commands that arrive meanwhile are not served.
    pub fn shutdown(&mut self) {
        let deadline = Instant::now() + SHUTDOWN_GRACE;
        let mut asked = false;
        loop {
            if !asked {
                asked = self.ends.commands.push(RtRequest::untagged(RtCommand::Shutdown)).is_ok();
            }
            let gone = self.ends.telemetry.is_abandoned();
            self.drain_loop();
            if gone || Instant::now() >= deadline {
                break;
            }
            thread::sleep(Duration::from_millis(1));
        }
        self.flush();
        if let Some(event) = self.overrun_report.take(Instant::now()) {
            self.broadcast(&CoreMessage::Event { event });
        }
        self.send_stats();
        // Dropping the senders ends each writer once it has written its queue.
        self.connections.clear();
        super::conn::wait_for_writers(WRITERS_GRACE);
    }

    fn handle(&mut self, input: HubInput) {
        match input {
            HubInput::Connected { id, out, peer } => {
                self.connections.insert(id, Connection { out, role: None, peer });
            }
            HubInput::Disconnected { id } => {
                self.connections.remove(&id);
                if self.controller == Some(id) {
                    // The watchdog ends a running experiment once heartbeats stop.
                    self.controller = None;
                }
            }
            HubInput::BadFrame { id, code, request, message } => {
                self.reply(id, CoreMessage::Error { code, message, field: None, id: request })
            }
            HubInput::Message { id, request } => self.on_message(id, *request),
            HubInput::Shutdown => {}
        }
    }

    fn on_message(&mut self, id: ConnId, ClientRequest { id: request, message }: ClientRequest) {
        let Some(role) = self.connections.get(&id).map(|c| c.role) else {
            return;
        };
        let tag = Tag { conn: id, id: request };
        match (role, message) {
            (None, ClientMessage::Hello { protocol, .. }) => {
                if protocol != PROTOCOL_VERSION {
                    let message = format!("protocol {protocol} not supported; this core speaks {PROTOCOL_VERSION}");
                    return self.refuse(tag, ErrorCode::Protocol, None, message);
                }
                let peer = self.connections.get(&id).and_then(|c| c.peer);
                let role = match self.controller_key {
                    // Only the controller's key controls: its newest connection takes over.
                    Some(key) if peer == Some(key) => {
                        if let Some(old) = self.controller.replace(id)
                            && let Some(c) = self.connections.get_mut(&old)
                        {
                            c.role = Some(Role::Observer);
                        }
                        Role::Control
                    }
                    Some(_) => Role::Observer,
                    None if self.controller.is_none() => {
                        self.controller = Some(id);
                        Role::Control
                    }
                    None => Role::Observer,
                };
                if let Some(c) = self.connections.get_mut(&id) {
                    c.role = Some(role);
                }
                let hello = CoreMessage::Hello { protocol: PROTOCOL_VERSION, rig: self.rig.clone(), role, id: request };
                self.reply(id, hello);
                self.reply(id, self.stats_message(LoopStats::default()));
            }
            (None, _) => self.refuse(tag, ErrorCode::Protocol, None, "send a hello first".into()),
            (Some(_), ClientMessage::Hello { .. }) => {
                self.refuse(tag, ErrorCode::Protocol, None, "already said hello".into())
            }
            // A safety stop is never gated by role: any connected client may press E-STOP.
            (Some(Role::Observer), ClientMessage::Estop) => self.command(tag, ClientMessage::Estop),
            (Some(Role::Observer), message) => {
                let message = format!("{}: read-only: another client controls this rig", message.command());
                self.refuse(tag, ErrorCode::ReadOnly, None, message)
            }
            (Some(Role::Control), message) => self.command(tag, message),
        }
    }

    /// Checks what the hub can (the description against the rig, the gains) and queues the command;
    /// the loop answers the rest (an ack, or a refusal for a running or tripped rig).
    fn command(&mut self, tag: Tag, message: ClientMessage) {
        let name = message.command();
        let command = match message {
            ClientMessage::Heartbeat => RtCommand::Heartbeat,
            ClientMessage::Stop => RtCommand::Stop,
            ClientMessage::Estop => RtCommand::Estop,
            ClientMessage::ClearTrip => RtCommand::ClearTrip,
            ClientMessage::SetGains { controller } => match controller.resolve(self.rig.muscle.preset()) {
                Ok(gains) => RtCommand::SetGains(gains),
                Err(e) => {
                    let field = e.field().map(str::to_string);
                    return self.refuse(tag, ErrorCode::Invalid, field, format!("set_gains: {e}"));
                }
            },
            ClientMessage::Start { experiment } => match self.build(&experiment) {
                Ok(command) => command,
                Err(StartRefusal { code, field, message }) => {
                    return self.refuse(tag, code, field, format!("start: {message}"));
                }
            },
            ClientMessage::Zero { rest_pressure_psi } => match rest_pressure_psi {
                Some(psi) if !(psi.is_finite() && (0.0..=self.rig.max_pressure_psi).contains(&psi)) => {
                    let message = format!(
                        "zero: rest_pressure_psi = {psi} is outside 0..={} psi (the rig's envelope)",
                        self.rig.max_pressure_psi
                    );
                    return self.refuse(tag, ErrorCode::Invalid, Some("rest_pressure_psi".into()), message);
                }
                Some(psi) => {
                    let pa = crate::units::psi_to_pa(psi);
                    RtCommand::Zero { rest: Some(crate::rig::PressureCommand { p1_pa: pa, p2_pa: pa }) }
                }
                None => RtCommand::Zero { rest: None },
            },
            ClientMessage::Hello { .. } => unreachable!("handled before"),
        };
        let heartbeat = matches!(command, RtCommand::Heartbeat);
        if self.ends.commands.push(RtRequest { tag, command }).is_err() {
            let message = format!("{name}: the core is busy: command queue full");
            self.refuse(tag, ErrorCode::QueueFull, None, message);
        } else if heartbeat && tag.id.is_some() {
            // The loop does not answer heartbeats; one that asks for an answer gets it here.
            self.reply(tag.conn, CoreMessage::Ack { command: name.into(), id: tag.id, run: None, zero: None });
        }
    }

    /// Checks a start request against this rig ([`RigDescription::check_start`]) and builds the
    /// experiment off the real-time thread.
    fn build(&mut self, spec: &ExperimentSpec) -> Result<RtCommand, StartRefusal> {
        let config = self.rig.check_start(spec)?;
        let place_link_rad = config.program.start_angle_rad();
        let run = self.next_run;
        self.next_run += 1;
        Ok(RtCommand::Start { run, experiment: Box::new(Experiment::new(&config)), place_link_rad })
    }

    fn drain_loop(&mut self) {
        while let Ok(item) = self.ends.telemetry.pop() {
            match item {
                Telemetry::Sample { run, sample } => {
                    if run != self.batch_run || self.batch.len() >= MAX_BATCH {
                        self.flush();
                        self.batch_run = run;
                    }
                    self.batch.push(sample);
                }
                Telemetry::Event(event) => {
                    self.flush();
                    match event {
                        CoreEvent::ExperimentStarted { run, .. } => self.running = Some(run),
                        CoreEvent::ExperimentEnded { .. } => self.running = None,
                        CoreEvent::Tripped { trip } => {
                            self.trip = Some(trip);
                            if let Some(latch) = &self.latch {
                                latch.record(Some(trip));
                            }
                        }
                        CoreEvent::TripCleared => {
                            self.trip = None;
                            if let Some(latch) = &self.latch {
                                latch.record(None);
                            }
                        }
                        CoreEvent::EstopInput { open } => {
                            use crate::rig::ChainState;
                            self.estop_input = Some(if open { ChainState::Open } else { ChainState::Closed });
                        }
                        CoreEvent::ValvePower { enabled } => {
                            use crate::protocol::ValvePower;
                            self.valve_power = Some(if enabled { ValvePower::Enabled } else { ValvePower::Off });
                        }
                        _ => {}
                    }
                    self.broadcast(&CoreMessage::Event { event });
                }
                Telemetry::Reading { tick, reading } => {
                    self.reading = reading;
                    // The rig at rest, for viewers' plots (20 Hz; samples stream only during runs).
                    let t_s = tick as f64 / self.rig.rate_hz;
                    let message = CoreMessage::Reading {
                        t_s,
                        theta_rad: reading.theta_rad,
                        p1_pa: reading.p1_pa,
                        p2_pa: reading.p2_pa,
                    };
                    self.broadcast(&message);
                }
                Telemetry::Refused { command, why, tag } => {
                    self.refuse(tag, why.code(), None, format!("{command}: {}", why.message()));
                }
                Telemetry::Accepted { command, tag, run } => {
                    let ack = CoreMessage::Ack { command: command.to_string(), id: tag.id, run, zero: None };
                    self.reply(tag.conn, ack);
                }
                Telemetry::Zeroed { tag, zero } => {
                    self.flush();
                    // Recorded: in the core's log, to the asker, and to every client as an event.
                    eprintln!(
                        "rt-core: zero recorded: encoder.zero_counts = {}, sensors.p1.offset_psi = {:.4}, \
                         sensors.p2.offset_psi = {:.4} (at rest: θ read {:.3}°, p1 {:.3} psi at {:.4} V, p2 {:.3} psi \
                         at {:.4} V; rest pressures {} / {} psi)",
                        zero.zero_counts,
                        zero.p1_offset_psi,
                        zero.p2_offset_psi,
                        zero.theta_before_deg,
                        zero.p1_before_psi,
                        zero.p1_v,
                        zero.p2_before_psi,
                        zero.p2_v,
                        zero.rest_p1_psi,
                        zero.rest_p2_psi
                    );
                    let ack = CoreMessage::Ack { command: "zero".into(), id: tag.id, run: None, zero: Some(zero) };
                    self.reply(tag.conn, ack);
                    self.broadcast(&CoreMessage::Event { event: CoreEvent::Zeroed { zero } });
                }
            }
        }
        while let Ok(timing) = self.ends.timing.pop() {
            self.late_ns.push(timing.late_ns);
            if timing.period_ns > 0 {
                self.period_ns.push(timing.period_ns);
            }
            if timing.overrun {
                self.overruns += 1;
            }
            self.overrun_report.record(&timing);
        }
        if let Some(event) = self.overrun_report.poll(Instant::now()) {
            self.flush();
            self.broadcast(&CoreMessage::Event { event });
        }
        while self.ends.finished.pop().is_ok() {}
        if !self.batch.is_empty() && self.last_flush.elapsed() >= FLUSH_INTERVAL {
            self.flush();
        }
    }

    fn flush(&mut self) {
        self.last_flush = Instant::now();
        if self.batch.is_empty() {
            return;
        }
        if let Some(last) = self.batch.last() {
            self.reading = SensorReading { theta_rad: last.theta_rad, p1_pa: last.p1_pa, p2_pa: last.p2_pa };
        }
        let samples = std::mem::replace(&mut self.batch, Vec::with_capacity(MAX_BATCH));
        let first_seq = samples[0].seq;
        self.broadcast(&CoreMessage::Samples { run: self.batch_run, first_seq, samples });
    }

    fn send_stats(&mut self) {
        self.last_stats = Instant::now();
        let mut stats = summarize(&mut self.late_ns, self.overruns);
        if let Some([p50, p99, p999, max]) = percentiles_us(&mut self.period_ns) {
            (stats.period_p50_us, stats.period_p99_us, stats.period_p999_us, stats.period_max_us) =
                (p50, p99, p999, max);
        }
        self.late_ns.clear();
        self.period_ns.clear();
        self.overruns = 0;
        let message = self.stats_message(stats);
        self.broadcast(&message);
    }

    fn stats_message(&self, stats: LoopStats) -> CoreMessage {
        CoreMessage::Stats {
            stats,
            state: CoreState {
                running: self.running,
                trip: self.trip,
                theta_deg: rad_to_deg(self.reading.theta_rad),
                p1_psi: pa_to_psi(self.reading.p1_pa),
                p2_psi: pa_to_psi(self.reading.p2_pa),
                estop_input: self.estop_input,
                valve_power: self.valve_power,
            },
        }
    }

    /// Refuses the request `tag` with `code`.
    fn refuse(&mut self, tag: Tag, code: ErrorCode, field: Option<String>, message: String) {
        self.reply(tag.conn, CoreMessage::Error { code, message, field, id: tag.id });
    }

    fn reply(&mut self, id: ConnId, message: CoreMessage) {
        let frame = Arc::new(encode(&message));
        if let Some(c) = self.connections.get_mut(&id) {
            send(c, frame);
        }
    }

    fn broadcast(&mut self, message: &CoreMessage) {
        let frame = Arc::new(encode(message));
        for c in self.connections.values_mut().filter(|c| c.role.is_some()) {
            send(c, frame.clone());
        }
    }
}

/// Queues a frame for a connection's writer without waiting: a connection too slow to drain its
/// 1024 frames (about 10 s at 1 kHz) loses frames rather than slowing the hub, and with it the loop's
/// telemetry and every other client. A gone connection is removed by its reader.
fn send(connection: &mut Connection, frame: Frame) {
    let _ = connection.out.try_send(frame);
}

/// [p50, p99, p99.9, max] of nanosecond durations, in µs; None if there are none.
pub fn percentiles_us(ns: &mut [u64]) -> Option<[f64; 4]> {
    if ns.is_empty() {
        return None;
    }
    ns.sort_unstable();
    let pick = |q: f64| ns[((ns.len() as f64 - 1.0) * q).round() as usize] as f64 / 1000.0;
    Some([pick(0.50), pick(0.99), pick(0.999), ns[ns.len() - 1] as f64 / 1000.0])
}

/// Wake-up lateness percentiles (µs) over an interval: one lateness per tick.
pub fn summarize(late_ns: &mut [u64], overruns: u64) -> LoopStats {
    let mut stats = LoopStats { ticks: late_ns.len() as u64, overruns, ..LoopStats::default() };
    if let Some([p50, p99, p999, max]) = percentiles_us(late_ns) {
        (stats.p50_us, stats.p99_us, stats.p999_us, stats.max_us) = (p50, p99, p999, max);
    }
    stats
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(overrun: bool, late_us: u64) -> TickTiming {
        TickTiming { late_ns: late_us * 1000, period_ns: 1_000_000, overrun }
    }

    /// An idle 10 s run that overruns every 30 ms (330 bursts of one) yields one event a second, and
    /// the events account for every overrun and the worst lateness.
    #[test]
    fn overruns_are_coalesced_to_at_most_one_event_a_second() {
        let t0 = Instant::now();
        let mut report = OverrunReport::default();
        let mut events = Vec::new();
        for ms in 0..10_000u64 {
            let overrun = ms % 30 == 29;
            report.record(&tick(overrun, if ms == 5_009 { 900 } else { 40 + ms % 7 }));
            // The hub polls after every drain (every 2 ms or so); here, every millisecond.
            if let Some(event) = report.poll(t0 + Duration::from_millis(ms)) {
                events.push((ms, event));
            }
        }
        assert!(events.len() <= 11, "{} events in 10 s", events.len());
        assert!(
            events.windows(2).all(|w| w[1].0 - w[0].0 >= 1000),
            "{:?}",
            events.iter().map(|e| e.0).collect::<Vec<_>>()
        );
        assert_eq!(events[0].0, 29, "the first overrun is reported at once");
        let counts: Vec<u64> = events
            .iter()
            .map(|(_, e)| match e {
                CoreEvent::OverrunBurst { count, .. } => *count,
                other => panic!("{other:?}"),
            })
            .collect();
        let left = report.take(t0 + Duration::from_secs(10)).map_or(0, |e| match e {
            CoreEvent::OverrunBurst { count, .. } => count,
            _ => 0,
        });
        assert_eq!(counts.iter().sum::<u64>() + left, 333, "every overrun counted once: {counts:?} + {left}");
        let worst: Vec<f64> = events
            .iter()
            .map(|(_, e)| match e {
                CoreEvent::OverrunBurst { worst_lateness_us, .. } => *worst_lateness_us,
                _ => unreachable!(),
            })
            .collect();
        assert_eq!(worst.iter().cloned().fold(0.0, f64::max), 900.0, "{worst:?}");
        assert_eq!(worst.iter().filter(|w| **w == 900.0).count(), 1, "the worst belongs to one interval: {worst:?}");
        // Ticks that did not overrun are not counted, and nothing waits: no event.
        report.record(&tick(false, 5_000));
        assert_eq!(report.poll(t0 + Duration::from_secs(20)), None);
    }

    /// After a quiet spell, a new overrun is reported at once; within the interval it waits.
    #[test]
    fn an_overrun_waits_only_for_the_interval_since_the_last_event() {
        let t0 = Instant::now();
        let mut report = OverrunReport::default();
        assert_eq!(report.poll(t0), None, "nothing to report");
        report.record(&tick(true, 1200));
        assert_eq!(report.poll(t0), Some(CoreEvent::OverrunBurst { count: 1, worst_lateness_us: 1200.0 }));
        report.record(&tick(true, 300));
        report.record(&tick(true, 700));
        assert_eq!(report.poll(t0 + Duration::from_millis(999)), None);
        let due = report.poll(t0 + Duration::from_millis(1000));
        assert_eq!(due, Some(CoreEvent::OverrunBurst { count: 2, worst_lateness_us: 700.0 }));
        report.record(&tick(true, 50));
        assert_eq!(
            report.poll(t0 + Duration::from_secs(5)),
            Some(CoreEvent::OverrunBurst { count: 1, worst_lateness_us: 50.0 })
        );
    }
}
