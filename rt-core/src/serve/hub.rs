//! The I/O side's single owner of the loop's queues: it turns client messages into loop commands,
//! and the loop's telemetry into frames for every connection. Runs on its own (non-real-time) thread;
//! connections talk to it through a channel, so only one thread ever touches each SPSC queue end.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::time::{Duration, Instant};

use crate::experiment::{Experiment, Sample};
use crate::protocol::{
    ClientMessage, CoreEvent, CoreMessage, CoreState, LoopStats, PROTOCOL_VERSION, RigDescription, Role, encode,
};
use crate::rig::SensorReading;
use crate::spec::{ExperimentSpec, PlantSpec};

/// Why a realtime description may not carry a `plant` block.
pub const PLANT_ON_A_RIG: &str =
    "plant: a realtime experiment runs on the rig's own plant; vary the plant in simulate mode";
use crate::units::{pa_to_psi, rad_to_deg};

use super::rt_loop::{LoopEnds, RtCommand, Telemetry};

/// A connection's id, unique for the process's life.
pub type ConnId = u64;

/// An encoded frame, shared by every connection it goes to.
pub type Frame = Arc<Vec<u8>>;

/// What connections tell the hub.
pub enum HubInput {
    Connected { id: ConnId, out: SyncSender<Frame> },
    Message { id: ConnId, message: Box<ClientMessage> },
    BadFrame { id: ConnId, message: String },
    Disconnected { id: ConnId },
    Shutdown,
}

struct Connection {
    out: SyncSender<Frame>,
    role: Option<Role>,
}

/// Frames of samples are flushed at least this often...
const FLUSH_INTERVAL: Duration = Duration::from_millis(10);
/// ... or when this many samples are waiting.
const MAX_BATCH: usize = 1000;
/// Loop statistics go out this often.
const STATS_INTERVAL: Duration = Duration::from_secs(1);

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
    last_stats: Instant,
    running: Option<u64>,
    trip: Option<crate::experiment::Trip>,
    reading: SensorReading,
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
            last_stats: Instant::now(),
            running: None,
            trip: None,
            reading: SensorReading::default(),
        }
    }

    /// Runs until told to shut down; then tells the loop to stop.
    pub fn run(mut self) {
        loop {
            match self.inputs.recv_timeout(Duration::from_millis(2)) {
                Ok(HubInput::Shutdown) | Err(RecvTimeoutError::Disconnected) => break,
                Ok(input) => self.handle(input),
                Err(RecvTimeoutError::Timeout) => {}
            }
            while let Ok(input) = self.inputs.try_recv() {
                if matches!(input, HubInput::Shutdown) {
                    self.shutdown();
                    return;
                }
                self.handle(input);
            }
            self.drain_loop();
            if self.last_stats.elapsed() >= STATS_INTERVAL {
                self.send_stats();
            }
        }
        self.shutdown();
    }

    fn shutdown(&mut self) {
        let _ = self.ends.commands.push(RtCommand::Shutdown);
    }

    fn handle(&mut self, input: HubInput) {
        match input {
            HubInput::Connected { id, out } => {
                self.connections.insert(id, Connection { out, role: None });
            }
            HubInput::Disconnected { id } => {
                self.connections.remove(&id);
                if self.controller == Some(id) {
                    // The watchdog ends a running experiment once heartbeats stop.
                    self.controller = None;
                }
            }
            HubInput::BadFrame { id, message } => self.reply(id, CoreMessage::Error { message }),
            HubInput::Message { id, message } => self.on_message(id, *message),
            HubInput::Shutdown => {}
        }
    }

    fn on_message(&mut self, id: ConnId, message: ClientMessage) {
        let Some(role) = self.connections.get(&id).map(|c| c.role) else {
            return;
        };
        match (role, message) {
            (None, ClientMessage::Hello { protocol, .. }) => {
                if protocol != PROTOCOL_VERSION {
                    let message = format!("protocol {protocol} not supported; this core speaks {PROTOCOL_VERSION}");
                    self.reply(id, CoreMessage::Error { message });
                    return;
                }
                let role = if self.controller.is_none() {
                    self.controller = Some(id);
                    Role::Control
                } else {
                    Role::Observer
                };
                if let Some(c) = self.connections.get_mut(&id) {
                    c.role = Some(role);
                }
                self.reply(id, CoreMessage::Hello { protocol: PROTOCOL_VERSION, rig: self.rig.clone(), role });
                self.reply(id, self.stats_message(LoopStats::default()));
            }
            (None, _) => self.error(id, "send a hello first"),
            (Some(_), ClientMessage::Hello { .. }) => self.error(id, "already said hello"),
            (Some(Role::Observer), _) => self.error(id, "read-only: another client controls this rig"),
            (Some(Role::Control), message) => self.command(id, message),
        }
    }

    fn command(&mut self, id: ConnId, message: ClientMessage) {
        let command = match message {
            ClientMessage::Heartbeat => RtCommand::Heartbeat,
            ClientMessage::Stop => RtCommand::Stop,
            ClientMessage::Estop => RtCommand::Estop,
            ClientMessage::ClearTrip => RtCommand::ClearTrip,
            ClientMessage::SetGains { controller } => match controller.resolve(self.rig.muscle.preset()) {
                Ok(gains) => RtCommand::SetGains(gains),
                Err(e) => return self.error(id, &e.to_string()),
            },
            ClientMessage::Start { experiment } => match self.build(*experiment) {
                Ok(command) => command,
                Err(message) => return self.error(id, &message),
            },
            ClientMessage::Hello { .. } => unreachable!("handled before"),
        };
        // The loop reports what it did (an event) or why it refused (an error frame).
        if self.ends.commands.push(command).is_err() {
            self.error(id, "the core is busy: command queue full");
        }
    }

    /// Validates a start request against this rig and builds the experiment off the real-time thread.
    fn build(&mut self, mut spec: ExperimentSpec) -> Result<RtCommand, String> {
        if spec.muscle != self.rig.muscle {
            return Err(format!("this rig has {} muscles, not {}", self.rig.muscle, spec.muscle));
        }
        if spec.plant != PlantSpec::default() {
            return Err(PLANT_ON_A_RIG.to_string());
        }
        match spec.rate_hz {
            Some(rate) if rate != self.rig.rate_hz => {
                return Err(format!("rate_hz: this rig runs at {} Hz, not {rate}", self.rig.rate_hz));
            }
            _ => spec.rate_hz = Some(self.rig.rate_hz),
        }
        let config = spec.resolve().map_err(|e| e.to_string())?;
        self.rig.check_envelope(&config.envelope).map_err(|e| e.to_string())?;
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
                        CoreEvent::Tripped { trip } => self.trip = Some(trip),
                        CoreEvent::TripCleared => self.trip = None,
                        _ => {}
                    }
                    self.broadcast(&CoreMessage::Event { event });
                }
                Telemetry::Reading(reading) => self.reading = reading,
                Telemetry::Refused { command, why } => {
                    if let Some(id) = self.controller {
                        self.error(id, &format!("{command}: {}", why.message()));
                    }
                }
                Telemetry::Accepted { command } => {
                    if let Some(id) = self.controller {
                        self.reply(id, CoreMessage::Ack { command: command.to_string() });
                    }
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
            },
        }
    }

    fn error(&mut self, id: ConnId, message: &str) {
        self.reply(id, CoreMessage::Error { message: message.to_string() });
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
