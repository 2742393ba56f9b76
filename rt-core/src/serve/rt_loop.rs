//! The fixed-rate loop: one thread that owns the rig and the running experiment, and talks to the rest
//! of the process only through bounded lock-free SPSC queues (rtrb) and one atomic stop flag.
//!
//! Per tick: read the hardware E-STOP chain (a rig that has one), take queued commands, check the
//! watchdog, tick the experiment (or hold the safe command when idle), drive the valves' power enable
//! (a rig that has one: its charge pump runs only while the loop runs and no trip is latched), let
//! the rig's time pass, push the sample and any event, then sleep to the next absolute deadline. An
//! open chain ends a running experiment on that very tick (its sample commands the safe outputs),
//! latches the trip `hardware_estop` and refuses `clear_trip` until the chain closes again. Once running, nothing here allocates, locks, logs or does I/O (start-up asks for real-time
//! scheduling and may warn): experiments arrive built and boxed, and
//! finished ones leave through a return queue to be freed elsewhere.
//!
//! Overrun policy: a tick that finishes after its period has ended counts as an overrun. With the
//! simulator ([`OverrunPolicy::CatchUp`]) no tick is skipped, so simulated time never loses a period:
//! late ticks run back to back until the loop is on schedule again. A hardware rig
//! ([`OverrunPolicy::Skip`]) skips the missed deadlines and resumes on the next one, because its
//! physics ran on in real time anyway.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use rtrb::{Consumer, Producer};

use crate::controller::Gains;
use crate::experiment::{Experiment, Sample, Status, StopReason, Trip, TripReason};
use crate::protocol::{CoreEvent, EndReason, ErrorCode};
use crate::rig::{ChainState, PressureCommand, Rig, SensorReading, ZeroError, ZeroResult};

use super::clock;

/// Who asked for a command: the connection and the request's id, carried through the loop so that
/// its answer (accepted or refused) goes back to the asker, naming the request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Tag {
    pub conn: u64,
    pub id: Option<u64>,
}

/// A command and who asked for it.
pub struct RtRequest {
    pub tag: Tag,
    pub command: RtCommand,
}

impl RtRequest {
    /// A request nobody waits an answer for (the hub's own, a benchmark's).
    pub fn untagged(command: RtCommand) -> RtRequest {
        RtRequest { tag: Tag::default(), command }
    }
}

/// What the I/O side asks of the loop.
pub enum RtCommand {
    Start {
        run: u64,
        experiment: Box<Experiment>,
        place_link_rad: Option<f64>,
    },
    SetGains(Gains),
    Stop,
    Estop,
    ClearTrip,
    Heartbeat,
    /// The zero procedure at these rest pressures, or at the rig's safe command, which it holds at
    /// rest (refused while a run is going).
    Zero {
        rest: Option<PressureCommand>,
    },
    /// Ends the loop (process shutdown): the running experiment, if any, ends with reason `shutdown`
    /// on the next tick, whose sample commands the safe state; then the loop returns.
    Shutdown,
}

/// Why the loop refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    Running,
    Tripped,
    NotRunning,
    OpenLoop,
    ShuttingDown,
    NoZero,
    ZeroFault,
    ZeroOffset,
    /// `clear_trip` while the hardware E-STOP chain is open.
    EstopOpen,
}

impl Refusal {
    pub fn message(self) -> &'static str {
        match self {
            Refusal::Running => "an experiment is already running",
            Refusal::Tripped => "the rig is tripped: clear the trip first",
            Refusal::NotRunning => "no experiment is running",
            Refusal::OpenLoop => "the running experiment is open loop and has no gains",
            Refusal::ShuttingDown => "the core is shutting down",
            Refusal::NoZero => "this rig has no zero procedure (it is simulated)",
            Refusal::ZeroFault => "a channel read failed or a sensor read outside its physical range",
            Refusal::ZeroOffset => {
                "a sensor's offset would move by more than its zero-point tolerance (7.25 psi): are the muscles at \
                 the rest pressure?"
            }
            Refusal::EstopOpen => "the hardware E-STOP chain is open: release the E-STOP button first",
        }
    }

    pub fn code(self) -> ErrorCode {
        match self {
            Refusal::Running => ErrorCode::Busy,
            Refusal::Tripped => ErrorCode::Tripped,
            Refusal::NotRunning => ErrorCode::NoRun,
            Refusal::OpenLoop => ErrorCode::OpenLoop,
            Refusal::ShuttingDown => ErrorCode::ShuttingDown,
            Refusal::NoZero => ErrorCode::WrongRig,
            Refusal::ZeroFault => ErrorCode::DaqError,
            Refusal::ZeroOffset => ErrorCode::Invalid,
            Refusal::EstopOpen => ErrorCode::Tripped,
        }
    }
}

/// What the loop reports.
#[derive(Debug, Clone, Copy)]
pub enum Telemetry {
    Sample {
        run: u64,
        sample: Sample,
    },
    Event(CoreEvent),
    /// A sensor reading while idle (every `idle_report_ticks`), at that tick.
    Reading {
        tick: u64,
        reading: SensorReading,
    },
    Refused {
        command: &'static str,
        why: Refusal,
        tag: Tag,
    },
    /// The zero procedure `tag` asked for was recorded.
    Zeroed {
        tag: Tag,
        zero: ZeroResult,
    },
    /// The command was taken; for a start, `run` is the run it started.
    Accepted {
        command: &'static str,
        tag: Tag,
        run: Option<u64>,
    },
}

/// Timing of one tick: how late it woke (ns) and whether it overran its period.
#[derive(Debug, Clone, Copy)]
pub struct TickTiming {
    pub late_ns: u64,
    /// Time since the previous tick woke (0 on the first).
    pub period_ns: u64,
    pub overrun: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OverrunPolicy {
    CatchUp,
    Skip,
}

/// The queues' far ends, held by the I/O side.
pub struct LoopEnds {
    pub commands: Producer<RtRequest>,
    pub telemetry: Consumer<Telemetry>,
    pub timing: Consumer<TickTiming>,
    pub finished: Consumer<Box<Experiment>>,
}

/// Queue sizes: telemetry holds 2 s at 10 kHz so a briefly stalled I/O thread loses nothing.
pub const TELEMETRY_CAPACITY: usize = 1 << 15;
const COMMAND_CAPACITY: usize = 64;
const TIMING_CAPACITY: usize = 1 << 15;
const FINISHED_CAPACITY: usize = 16;

pub struct RtLoop<R: Rig> {
    rig: R,
    period_ns: u64,
    dt_s: f64,
    policy: OverrunPolicy,
    /// Heartbeat silence (monotonic clock, ns) after which a running experiment is stopped. Wall
    /// time, not ticks: after a stall the catch-up ticks run back to back, and a tick count would
    /// call the heartbeats that arrived during the stall late.
    watchdog_ns: u64,
    idle_report_ticks: u64,
    commands: Consumer<RtRequest>,
    telemetry: Producer<Telemetry>,
    timing: Producer<TickTiming>,
    finished: Producer<Box<Experiment>>,
    active: Option<(u64, Box<Experiment>)>,
    trip: Option<Trip>,
    tick: u64,
    /// When this tick woke (monotonic clock, ns), and when the last heartbeat (or the start) was
    /// taken from the queue.
    now_ns: u64,
    last_heartbeat_ns: u64,
    /// How long the heartbeats had been silent when the watchdog stopped the running experiment.
    watchdog_silence_s: f64,
    dropped: u64,
    /// The run that ended on this tick, announced once the tick's own timing is counted.
    ended: Option<Ended>,
    /// Overruns and worst wake-up lateness of the ticks of the run in progress (or just ended).
    run_overruns: u64,
    run_worst_late_ns: u64,
    /// Told to end: the running experiment has been stopped and the loop returns once it has ended.
    shutting_down: bool,
    /// The hardware E-STOP chain as read this tick (false for a rig without one), and as last
    /// reported (`estop_input` events go out on its edges).
    chain_open: bool,
    chain_reported: Option<bool>,
    /// The valves' power enable as last reported (`valve_power` events on its edges).
    enable_reported: Option<bool>,
}

/// How a run ended, before its timing totals are added.
#[derive(Debug, Clone, Copy)]
struct Ended {
    run: u64,
    reason: EndReason,
    samples: u64,
    trip: Option<Trip>,
}

impl<R: Rig> RtLoop<R> {
    /// A loop at `rate_hz` over `rig`, with its queues' other ends.
    pub fn new(rig: R, rate_hz: f64, watchdog_s: f64, policy: OverrunPolicy) -> (RtLoop<R>, LoopEnds) {
        let (cmd_tx, cmd_rx) = rtrb::RingBuffer::new(COMMAND_CAPACITY);
        let (tele_tx, tele_rx) = rtrb::RingBuffer::new(TELEMETRY_CAPACITY);
        let (timing_tx, timing_rx) = rtrb::RingBuffer::new(TIMING_CAPACITY);
        let (fin_tx, fin_rx) = rtrb::RingBuffer::new(FINISHED_CAPACITY);
        let rt = RtLoop {
            rig,
            period_ns: (1e9 / rate_hz).round() as u64,
            dt_s: 1.0 / rate_hz,
            policy,
            watchdog_ns: (watchdog_s * 1e9).round().max(1.0) as u64,
            idle_report_ticks: (rate_hz / 20.0).round().max(1.0) as u64,
            commands: cmd_rx,
            telemetry: tele_tx,
            timing: timing_tx,
            finished: fin_tx,
            active: None,
            trip: None,
            tick: 0,
            now_ns: 0,
            last_heartbeat_ns: 0,
            watchdog_silence_s: 0.0,
            dropped: 0,
            ended: None,
            run_overruns: 0,
            run_worst_late_ns: 0,
            shutting_down: false,
            chain_open: false,
            chain_reported: None,
            enable_reported: None,
        };
        (rt, LoopEnds { commands: cmd_tx, telemetry: tele_rx, timing: timing_rx, finished: fin_rx })
    }

    /// Starts with `trip` latched (a trip kept across restarts, or `core_restarted`): nothing runs
    /// until a `clear_trip`.
    pub fn start_tripped(&mut self, trip: Trip) {
        self.trip = Some(trip);
    }

    /// Runs until `stop` is set or a Shutdown command arrives; then a running experiment ends (reason
    /// `shutdown`) on one last tick that commands the safe state and reports it, like every other
    /// end of a run, and the loop returns with the rig in its safe state.
    pub fn run(mut self, stop: &Arc<AtomicBool>) -> R {
        let mut deadline = clock::now_ns() + self.period_ns;
        let mut last_woke = None;
        loop {
            clock::sleep_until_ns(deadline);
            if stop.load(Ordering::Relaxed) {
                self.begin_shutdown();
            }
            let woke = clock::now_ns();
            let late_ns = woke.saturating_sub(deadline);
            let period_ns = last_woke.map_or(0, |last| woke - last);
            last_woke = Some(woke);
            if !self.step(woke) {
                break;
            }
            let done = clock::now_ns();
            let overrun = done > deadline + self.period_ns;
            // The hub reports overruns from these, coalesced (at most one event a second).
            let _ = self.timing.push(TickTiming { late_ns, period_ns, overrun });
            self.count_run_timing(late_ns, overrun);
            deadline += self.period_ns;
            if overrun && self.policy == OverrunPolicy::Skip && done > deadline {
                let missed = (done - deadline) / self.period_ns + 1;
                deadline += missed * self.period_ns;
                // The rig's world ran on over the skipped periods (a no-op on real hardware; a
                // virtual board's simulator integrates them).
                self.rig.advance(missed as f64 * self.dt_s);
            }
        }
        self.rig_to_safe_state();
        // The valves' power relay drops: nothing drives the charge pump any more.
        let _ = self.rig.drive_enable(false);
        self.rig
    }

    /// Adds a tick's timing to the run's totals, and announces a run that ended on this tick with them.
    fn count_run_timing(&mut self, late_ns: u64, overrun: bool) {
        if self.active.is_none() && self.ended.is_none() {
            return;
        }
        self.run_overruns += u64::from(overrun);
        self.run_worst_late_ns = self.run_worst_late_ns.max(late_ns);
        if let Some(Ended { run, reason, samples, trip }) = self.ended.take() {
            let overruns = std::mem::take(&mut self.run_overruns);
            let worst_lateness_us = std::mem::take(&mut self.run_worst_late_ns) as f64 / 1000.0;
            let event = CoreEvent::ExperimentEnded { run, reason, samples, trip, overruns, worst_lateness_us };
            self.emit(Telemetry::Event(event));
        }
    }

    fn rig_to_safe_state(&mut self) {
        let safe = self.rig.safe_command();
        let _ = self.rig.write_valves(safe);
    }

    fn emit(&mut self, item: Telemetry) {
        if self.telemetry.push(item).is_err() {
            self.dropped += 1;
        }
    }

    /// Stops the running experiment (if any) for good: no tick is skipped, so the next one ends it with
    /// the safe command and its sample and `experiment_ended` go out.
    fn begin_shutdown(&mut self) {
        self.shutting_down = true;
        if let Some((_, experiment)) = &mut self.active {
            experiment.stop(StopReason::Shutdown);
        }
    }

    /// One tick at `now_ns` (the monotonic clock when it woke). Returns false, ticking nothing,
    /// once shutting down with no experiment left.
    fn step(&mut self, now_ns: u64) -> bool {
        self.now_ns = now_ns;
        // First, so that a start or a clear_trip taken on this tick sees the chain as it is now.
        self.check_estop_chain();
        while let Ok(command) = self.commands.pop() {
            self.handle(command);
        }
        if self.shutting_down && self.active.is_none() {
            return false;
        }
        if self.dropped > 0 && self.telemetry.slots() > 1 {
            let count = std::mem::take(&mut self.dropped);
            self.emit(Telemetry::Event(CoreEvent::SamplesDropped { count }));
        }

        let silence_ns = now_ns.saturating_sub(self.last_heartbeat_ns);
        if let Some((_, experiment)) = &mut self.active
            && silence_ns > self.watchdog_ns
            && experiment.is_running()
        {
            experiment.stop(StopReason::Watchdog);
            self.watchdog_silence_s = silence_ns as f64 * 1e-9;
        }

        match self.active.take() {
            Some((run, mut experiment)) => {
                let outcome = experiment.tick(&mut self.rig);
                self.emit(Telemetry::Sample { run, sample: outcome.sample });
                match outcome.ended {
                    Some(status) => self.finish(run, experiment, status, outcome.sample),
                    None => self.active = Some((run, experiment)),
                }
            }
            None => {
                let reading = self.rig.read_sensors();
                self.rig_to_safe_state();
                if self.tick.is_multiple_of(self.idle_report_ticks)
                    && let Ok(reading) = reading
                {
                    self.emit(Telemetry::Reading { tick: self.tick, reading });
                }
            }
        }
        self.drive_enable();
        self.rig.advance(self.dt_s);
        self.tick += 1;
        true
    }

    /// Reads the hardware E-STOP chain (if the rig has one). Open, or a failed read: a running
    /// experiment is stopped so that this tick ends it with the safe command, and at rest the trip
    /// `hardware_estop` latches.
    fn check_estop_chain(&mut self) {
        let Some(chain) = self.rig.estop_chain() else { return };
        let open = !matches!(chain, Ok(ChainState::Closed));
        self.chain_open = open;
        if self.chain_reported != Some(open) {
            self.chain_reported = Some(open);
            self.emit(Telemetry::Event(CoreEvent::EstopInput { open }));
        }
        if !open {
            return;
        }
        self.stop_or_latch(StopReason::HardwareEstop, TripReason::HardwareEstop);
    }

    /// A safety line's fault: the running experiment stops (this tick ends it with the safe
    /// command and its trip), or at rest the trip latches at once.
    fn stop_or_latch(&mut self, stop: StopReason, trip: TripReason) {
        match &mut self.active {
            Some((_, experiment)) => experiment.stop(stop),
            None => {
                let t_s = self.tick as f64 * self.dt_s;
                self.latch(Trip::without_value(trip, t_s));
            }
        }
    }

    /// Drives the valves' power enable (if the rig has one): its charge pump runs while the loop
    /// runs with no trip latched, and is held low otherwise. A failed write ends a running
    /// experiment (`daq_error`, on the next tick) or latches `daq_error` at rest.
    fn drive_enable(&mut self) {
        let armed = self.trip.is_none() && !self.shutting_down;
        let Some(driven) = self.rig.drive_enable(armed) else { return };
        if self.enable_reported != Some(armed) {
            self.enable_reported = Some(armed);
            self.emit(Telemetry::Event(CoreEvent::ValvePower { enabled: armed }));
        }
        if driven.is_err() {
            self.stop_or_latch(StopReason::DaqError, TripReason::DaqError);
        }
    }

    fn finish(&mut self, run: u64, experiment: Box<Experiment>, status: Status, last: Sample) {
        let samples = last.seq + 1;
        let (reason, trip) = match status {
            Status::Completed | Status::Running => (EndReason::Completed, None),
            Status::Tripped { trip } => (EndReason::Tripped, Some(trip)),
            Status::Stopped { reason: StopReason::Stop } => (EndReason::Stopped, None),
            Status::Stopped { reason: StopReason::Estop } => {
                (EndReason::Estop, Some(Trip::without_value(TripReason::Estop, last.t_s)))
            }
            Status::Stopped { reason: StopReason::Watchdog } => {
                // The trip says how long the link was silent, against the watchdog's limit.
                let trip = Trip {
                    reason: TripReason::Watchdog,
                    t_s: last.t_s,
                    value: self.watchdog_silence_s,
                    limit: self.watchdog_ns as f64 * 1e-9,
                };
                (EndReason::Watchdog, Some(trip))
            }
            Status::Stopped { reason: StopReason::Shutdown } => (EndReason::Shutdown, None),
            // The hardware E-STOP ends a run as the console's does, with its own trip reason.
            Status::Stopped { reason: StopReason::HardwareEstop } => {
                (EndReason::Estop, Some(Trip::without_value(TripReason::HardwareEstop, last.t_s)))
            }
            Status::Stopped { reason: StopReason::DaqError } => {
                (EndReason::Tripped, Some(Trip::without_value(TripReason::DaqError, last.t_s)))
            }
        };
        if let Some(trip) = trip {
            self.latch(trip);
        }
        self.ended = Some(Ended { run, reason, samples, trip });
        // Freed on the I/O side; if that queue is full (it never should be) this tick pays the free.
        let _ = self.finished.push(experiment);
    }

    fn latch(&mut self, trip: Trip) {
        if self.trip.is_none() {
            self.trip = Some(trip);
            self.emit(Telemetry::Event(CoreEvent::Tripped { trip }));
        }
    }

    /// Answers every command but heartbeats (and the shutdown): accepted, or refused and why.
    fn handle(&mut self, RtRequest { tag, command }: RtRequest) {
        let answer = |command: &'static str, refused: Option<Refusal>, run: Option<u64>| match refused {
            Some(why) => Telemetry::Refused { command, why, tag },
            None => Telemetry::Accepted { command, tag, run },
        };
        match command {
            RtCommand::Heartbeat => self.last_heartbeat_ns = self.now_ns,
            RtCommand::Start { run, experiment, place_link_rad } => {
                let refused = if self.shutting_down {
                    Some(Refusal::ShuttingDown)
                } else if self.active.is_some() {
                    Some(Refusal::Running)
                } else if self.trip.is_some() || self.chain_open {
                    Some(Refusal::Tripped)
                } else {
                    None
                };
                if refused.is_some() {
                    let _ = self.finished.push(experiment);
                    self.emit(answer("start", refused, None));
                } else {
                    if let Some(theta) = place_link_rad {
                        self.rig.place_link(theta);
                    }
                    self.last_heartbeat_ns = self.now_ns;
                    let total_ticks = experiment.total_ticks();
                    self.active = Some((run, experiment));
                    self.emit(answer("start", None, Some(run)));
                    self.emit(Telemetry::Event(CoreEvent::ExperimentStarted { run, total_ticks }));
                }
            }
            RtCommand::SetGains(gains) => match &mut self.active {
                Some((run, experiment)) => {
                    let run = *run;
                    if experiment.set_gains(gains) {
                        self.emit(answer("set_gains", None, None));
                        self.emit(Telemetry::Event(CoreEvent::GainsChanged { run }));
                    } else {
                        self.emit(answer("set_gains", Some(Refusal::OpenLoop), None));
                    }
                }
                None => self.emit(answer("set_gains", Some(Refusal::NotRunning), None)),
            },
            RtCommand::Stop => match &mut self.active {
                Some((_, experiment)) => {
                    experiment.stop(StopReason::Stop);
                    self.emit(answer("stop", None, None));
                }
                None => self.emit(answer("stop", Some(Refusal::NotRunning), None)),
            },
            RtCommand::Estop => {
                match &mut self.active {
                    Some((_, experiment)) => experiment.stop(StopReason::Estop),
                    None => {
                        let t_s = self.tick as f64 * self.dt_s;
                        self.latch(Trip::without_value(TripReason::Estop, t_s));
                    }
                }
                self.emit(answer("estop", None, None));
            }
            RtCommand::ClearTrip if self.chain_open => {
                self.emit(answer("clear_trip", Some(Refusal::EstopOpen), None));
            }
            RtCommand::ClearTrip => {
                self.emit(answer("clear_trip", None, None));
                if self.trip.take().is_some() {
                    self.emit(Telemetry::Event(CoreEvent::TripCleared));
                }
            }
            RtCommand::Zero { rest } => {
                let refused = if self.shutting_down {
                    Some(Refusal::ShuttingDown)
                } else if self.active.is_some() {
                    Some(Refusal::Running)
                } else {
                    let rest = rest.unwrap_or_else(|| self.rig.safe_command());
                    match self.rig.zero(rest) {
                        Ok(zero) => {
                            self.emit(Telemetry::Zeroed { tag, zero });
                            None
                        }
                        Err(ZeroError::Unsupported) => Some(Refusal::NoZero),
                        Err(ZeroError::Fault) => Some(Refusal::ZeroFault),
                        Err(ZeroError::OffsetTooLarge) => Some(Refusal::ZeroOffset),
                    }
                };
                if refused.is_some() {
                    self.emit(answer("zero", refused, None));
                }
            }
            RtCommand::Shutdown => self.begin_shutdown(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::muscle::MuscleId;
    use crate::plant::{PlantConfig, SimRig};
    use std::time::{Duration, Instant};

    /// A 1 kHz loop on the simulated RUB-125 with a 30 s step queued to start, at this watchdog.
    fn loop_running_a_step(watchdog_s: f64) -> (RtLoop<SimRig>, LoopEnds) {
        let rig = SimRig::new(PlantConfig::from_preset(MuscleId::Rub125.preset()));
        let (rt, mut ends) = RtLoop::new(rig, 1000.0, watchdog_s, OverrunPolicy::CatchUp);
        let spec: crate::spec::ExperimentSpec = serde_json::from_value(serde_json::json!({
            "muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30
        }))
        .unwrap();
        let experiment = Box::new(Experiment::new(&spec.resolve().unwrap()));
        let start = RtCommand::Start { run: 1, experiment, place_link_rad: None };
        assert!(ends.commands.push(RtRequest::untagged(start)).is_ok());
        (rt, ends)
    }

    /// Runs a 30 s step on the real loop, ends it by `shutdown` after 100 samples, and returns the
    /// samples, events and command answers it reported.
    fn run_then(
        shutdown: impl FnOnce(&mut LoopEnds, &Arc<AtomicBool>),
    ) -> (Vec<Sample>, Vec<CoreEvent>, Vec<Telemetry>) {
        let (rt, mut ends) = loop_running_a_step(60.0);
        let stop = Arc::new(AtomicBool::new(false));
        let loop_stop = stop.clone();
        let handle = std::thread::spawn(move || rt.run(&loop_stop));
        let (mut samples, mut events, mut answers) = (Vec::new(), Vec::new(), Vec::new());
        let mut drain = |ends: &mut LoopEnds, samples: &mut Vec<Sample>| {
            while let Ok(item) = ends.telemetry.pop() {
                match item {
                    Telemetry::Sample { sample, .. } => samples.push(sample),
                    Telemetry::Event(event) => events.push(event),
                    Telemetry::Reading { .. } => {}
                    answer => answers.push(answer),
                }
            }
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        let mut shutdown = Some(shutdown);
        while !ends.telemetry.is_abandoned() {
            assert!(Instant::now() < deadline, "the loop did not end");
            drain(&mut ends, &mut samples);
            if samples.len() >= 100
                && let Some(shutdown) = shutdown.take()
            {
                shutdown(&mut ends, &stop);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        drain(&mut ends, &mut samples);
        handle.join().expect("the loop returns its rig");
        (samples, events, answers)
    }

    /// The watchdog counts wall time, not ticks: heartbeats that arrived while the loop was stalled
    /// count when it catches up (its late ticks run back to back), and a real silence trips it
    /// with how long it lasted. Driven tick by tick with the time given, so it holds on any host.
    #[test]
    fn the_watchdog_measures_silence_by_the_clock_so_catching_up_after_a_stall_does_not_trip() {
        const MS: u64 = 1_000_000;
        let (mut rt, mut ends) = loop_running_a_step(0.25);
        let mut now = 1000 * MS;
        for _ in 0..100 {
            assert!(rt.step(now));
            now += MS;
        }
        // A 400 ms stall; the client's heartbeats (every 50 ms) wait in the queue meanwhile.
        now += 400 * MS;
        for _ in 0..8 {
            assert!(ends.commands.push(RtRequest::untagged(RtCommand::Heartbeat)).is_ok());
        }
        // The 400 missed ticks run back to back at the same instant: no trip.
        for _ in 0..400 {
            assert!(rt.step(now));
        }
        assert!(rt.active.is_some(), "the run goes on after the catch-up");
        // Then the heartbeats really stop: it trips once 250 ms have passed, saying how long.
        for _ in 0..300 {
            now += MS;
            assert!(rt.step(now));
        }
        assert!(rt.active.is_none(), "the watchdog ended the run");
        let trip = rt.trip.expect("latched");
        assert_eq!(trip.reason, TripReason::Watchdog);
        assert!((trip.value - 0.251).abs() < 0.002 && trip.limit == 0.25, "{trip:?}");
        assert!(trip.to_string().contains("no heartbeat from the controlling client for 251 ms"), "{trip}");
    }

    /// Told to end, by command or by the stop flag, the loop ends the run with reason `shutdown` on
    /// one more tick, whose sample commands the rig's safe state, then returns.
    #[test]
    fn a_shutdown_ends_the_run_on_a_tick_commanding_the_safe_state() {
        let safe = SimRig::new(PlantConfig::from_preset(MuscleId::Rub125.preset())).safe_command();
        let by_command = |ends: &mut LoopEnds, _: &Arc<AtomicBool>| {
            assert!(ends.commands.push(RtRequest::untagged(RtCommand::Shutdown)).is_ok());
            // A start behind it is refused, not run.
            let spec: crate::spec::ExperimentSpec = serde_json::from_value(serde_json::json!({
                "muscle": "rub-125", "controller": {"kind": "pi"},
                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1
            }))
            .unwrap();
            let experiment = Box::new(Experiment::new(&spec.resolve().unwrap()));
            let start = RtCommand::Start { run: 2, experiment, place_link_rad: None };
            assert!(ends.commands.push(RtRequest { tag: Tag { conn: 3, id: Some(9) }, command: start }).is_ok());
        };
        let by_flag = |_: &mut LoopEnds, stop: &Arc<AtomicBool>| stop.store(true, Ordering::Relaxed);
        for (how, (samples, events, answers)) in [("command", run_then(by_command)), ("flag", run_then(by_flag))] {
            let last = samples.last().unwrap();
            assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (safe.p1_pa, safe.p2_pa), "{how}");
            assert!(samples[samples.len() - 2].p1_cmd_pa != safe.p1_pa, "{how}: commanding until then");
            let Some(CoreEvent::ExperimentEnded { run: 1, reason, samples: count, .. }) = events.last() else {
                panic!("{how}: {events:?}");
            };
            assert_eq!((*reason, *count), (EndReason::Shutdown, samples.len() as u64), "{how}");
            assert!(samples.len() < 1000, "{how}: ended promptly, {} samples", samples.len());
            if how == "command" {
                let refused = answers.iter().any(|a| {
                    matches!(a, Telemetry::Refused { why: Refusal::ShuttingDown, tag: Tag { id: Some(9), .. }, .. })
                });
                assert!(refused, "{answers:?}");
            }
        }
    }

    /// A simulator whose 100th sensor read takes 10 periods, counting the time it is let pass.
    struct SlowOnce {
        inner: SimRig,
        reads: u64,
        advanced_s: f64,
    }

    impl Rig for SlowOnce {
        fn read_sensors(&mut self) -> Result<SensorReading, crate::rig::RigFault> {
            self.reads += 1;
            if self.reads == 101 {
                std::thread::sleep(Duration::from_millis(10));
            }
            self.inner.read_sensors()
        }
        fn write_valves(
            &mut self,
            command: crate::rig::PressureCommand,
        ) -> Result<crate::rig::ValveOutput, crate::rig::RigFault> {
            self.inner.write_valves(command)
        }
        fn safe_command(&self) -> crate::rig::PressureCommand {
            self.inner.safe_command()
        }
        fn advance(&mut self, dt_s: f64) {
            self.advanced_s += dt_s;
            self.inner.advance(dt_s);
        }
    }

    /// Runs 300 idle ticks at 1 kHz over [`SlowOnce`]; returns the ticks' timings and the time the
    /// rig was let pass.
    fn run_slow_once(policy: OverrunPolicy) -> (Vec<TickTiming>, f64) {
        let rig = SlowOnce {
            inner: SimRig::new(PlantConfig::from_preset(MuscleId::Rub125.preset())),
            reads: 0,
            advanced_s: 0.0,
        };
        let (rt, mut ends) = RtLoop::new(rig, 1000.0, 60.0, policy);
        let stop = Arc::new(AtomicBool::new(false));
        let loop_stop = stop.clone();
        let handle = std::thread::spawn(move || rt.run(&loop_stop));
        let mut timings = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        while timings.len() < 300 {
            assert!(Instant::now() < deadline, "the loop did not tick");
            while let Ok(t) = ends.timing.pop() {
                timings.push(t);
            }
            while ends.telemetry.pop().is_ok() {}
            std::thread::sleep(Duration::from_millis(1));
        }
        stop.store(true, Ordering::Relaxed);
        let rig = handle.join().expect("the loop returns its rig");
        while let Ok(t) = ends.timing.pop() {
            timings.push(t);
        }
        (timings, rig.advanced_s)
    }

    /// Skip (hardware): after an overrun the loop resumes on the next deadline, one period apart, and
    /// the rig is let pass the skipped periods too. CatchUp (simulator): the late ticks run back to
    /// back and the rig's time is exactly the ticks' periods.
    #[test]
    fn skip_resumes_on_the_next_deadline_and_catch_up_runs_late_ticks_back_to_back() {
        let (skip, skip_advanced_s) = run_slow_once(OverrunPolicy::Skip);
        let (catch_up, catch_up_advanced_s) = run_slow_once(OverrunPolicy::CatchUp);
        for (name, t) in [("skip", &skip), ("catch_up", &catch_up)] {
            assert!(t[100].overrun, "{name}: the slow tick overran");
            assert!(t[101].period_ns >= 9_000_000, "{name}: {:?}", t[101]);
        }
        let gaps = |t: &[TickTiming]| t[102..106].iter().map(|t| t.period_ns).collect::<Vec<_>>();
        assert!(gaps(&skip).iter().all(|&p| p >= 200_000), "skip keeps the period: {:?}", gaps(&skip));
        assert!(gaps(&catch_up).iter().all(|&p| p < 200_000), "catch-up runs back to back: {:?}", gaps(&catch_up));
        let ticks_s = |t: &[TickTiming]| t.len() as f64 * 1e-3;
        assert!((catch_up_advanced_s - ticks_s(&catch_up)).abs() < 1e-9, "no simulated period lost");
        let skipped_s = skip_advanced_s - ticks_s(&skip);
        assert!(skipped_s >= 0.008, "the skipped periods passed on the rig: {skipped_s} s");
    }

    /// Steps `rt` once at `now` and announces a run that ended on it (as `run` does after each
    /// tick), collecting what the loop reported into `out`.
    fn step_and_collect<R: Rig>(rt: &mut RtLoop<R>, ends: &mut LoopEnds, now: u64, out: &mut Vec<Telemetry>) {
        assert!(rt.step(now));
        rt.count_run_timing(0, false);
        while let Ok(item) = ends.telemetry.pop() {
            out.push(item);
        }
    }

    fn events(out: &[Telemetry]) -> Vec<CoreEvent> {
        out.iter().filter_map(|t| if let Telemetry::Event(e) = t { Some(*e) } else { None }).collect()
    }

    /// A 1 kHz loop over the virtual board with both safety lines wired and the chain open between
    /// these board times.
    fn loop_on_safety_lines(
        open_between_s: [f64; 2],
    ) -> (RtLoop<crate::daq::HardwareRig<crate::daq::virtual_board::VirtualBoard>>, LoopEnds, crate::rigfile::RigConfig)
    {
        use crate::daq::virtual_board::{test_rig, with_safety_lines};
        let example = include_str!("../../../examples/rigs/virtual-rub-125.toml");
        let [a, b] = open_between_s;
        let (config, rig) = test_rig(&with_safety_lines(example, &format!("estop_open_between_s = [{a}, {b}]")), None);
        let (rt, ends) = RtLoop::new(rig, 1000.0, 60.0, OverrunPolicy::Skip);
        (rt, ends, config)
    }

    /// The hardware E-STOP chain opening ends a running step on the very tick it is read open, with
    /// the safe outputs, reason `estop` and trip `hardware_estop`; the enable line toggled every tick
    /// until then and is held low after, so the valves lose power and the muscles vent; clear_trip
    /// (and start) are refused while the chain is open and clear_trip works once it has closed.
    #[test]
    fn an_open_estop_chain_ends_the_run_on_that_tick_and_holds_the_trip_until_it_closes() {
        const MS: u64 = 1_000_000;
        // Half a tick past 300 ms and 600 ms of board time, away from the ticks' rounding.
        let (mut rt, mut ends, config) = loop_on_safety_lines([0.3005, 0.6005]);
        let safe = config.calibration.safe;
        let spec: crate::spec::ExperimentSpec = serde_json::from_value(serde_json::json!({
            "muscle": "rub-125", "controller": {"kind": "pi"},
            "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30
        }))
        .unwrap();
        let step_experiment = || Box::new(Experiment::new(&spec.resolve().unwrap()));
        let start = RtCommand::Start { run: 1, experiment: step_experiment(), place_link_rad: None };
        assert!(ends.commands.push(RtRequest::untagged(start)).is_ok());
        let mut now = 1000 * MS;
        let mut out = Vec::new();
        let mut enable = Vec::new();
        for _ in 0..400 {
            step_and_collect(&mut rt, &mut ends, now, &mut out);
            now += MS;
            enable.push(rt.rig.daq().digital_output(1));
        }
        let samples: Vec<Sample> = out
            .iter()
            .filter_map(|t| if let Telemetry::Sample { sample, .. } = t { Some(*sample) } else { None })
            .collect();
        // Read open on the tick at board time 0.301 s: the run's sample 301, its last.
        assert_eq!(samples.len(), 302, "the run ended on the tick the chain read open");
        let last = samples.last().unwrap();
        assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (safe.p1_pa, safe.p2_pa), "its sample commands the safe outputs");
        assert!(samples[300].p1_cmd_pa != safe.p1_pa, "controlling until then");
        let seen = events(&out);
        let ended = seen.iter().find_map(|e| match e {
            CoreEvent::ExperimentEnded { run: 1, reason, samples, trip, .. } => Some((*reason, *samples, *trip)),
            _ => None,
        });
        let Some((EndReason::Estop, 302, Some(trip))) = ended else { panic!("{seen:?}") };
        assert_eq!((trip.reason, trip.reason.as_str()), (TripReason::HardwareEstop, "hardware_estop"));
        assert_eq!(trip.to_string(), "the hardware E-STOP chain opened at t = 0.3010 s");
        assert_eq!(rt.trip.map(|t| t.reason), Some(TripReason::HardwareEstop), "latched");
        // The edges, in order: the first readings, then the chain opening and the power going off.
        let edges: Vec<&CoreEvent> = seen
            .iter()
            .filter(|e| {
                matches!(e, CoreEvent::EstopInput { .. } | CoreEvent::ValvePower { .. } | CoreEvent::Tripped { .. })
            })
            .collect();
        assert!(
            matches!(
                edges[..],
                [
                    CoreEvent::EstopInput { open: false },
                    CoreEvent::ValvePower { enabled: true },
                    CoreEvent::EstopInput { open: true },
                    CoreEvent::Tripped { .. },
                    CoreEvent::ValvePower { enabled: false },
                ]
            ),
            "{edges:?}"
        );
        // The charge pump: an edge on every tick while armed (ticks 0..=300, the first one high),
        // then held low.
        assert!(enable[..301].iter().enumerate().all(|(k, high)| *high == (k % 2 == 0)), "{:?}", &enable[..301]);
        assert!(enable[301..].iter().all(|high| !high), "held low once tripped");
        assert!(!rt.rig.daq().valves_powered(), "the watchdog relay dropped the valves' power");

        // While the chain is open: clear_trip is refused, and so is a start.
        out.clear();
        let tag = |id| Tag { conn: 1, id: Some(id) };
        assert!(ends.commands.push(RtRequest { tag: tag(1), command: RtCommand::ClearTrip }).is_ok());
        let start = RtCommand::Start { run: 2, experiment: step_experiment(), place_link_rad: None };
        assert!(ends.commands.push(RtRequest { tag: tag(2), command: start }).is_ok());
        step_and_collect(&mut rt, &mut ends, now, &mut out);
        now += MS;
        let refused: Vec<(&str, Refusal, Option<u64>)> = out
            .iter()
            .filter_map(|t| match t {
                Telemetry::Refused { command, why, tag } => Some((*command, *why, tag.id)),
                _ => None,
            })
            .collect();
        assert_eq!(refused, [("clear_trip", Refusal::EstopOpen, Some(1)), ("start", Refusal::Tripped, Some(2))]);
        assert_eq!(Refusal::EstopOpen.code(), ErrorCode::Tripped);
        assert_eq!(Refusal::EstopOpen.message(), "the hardware E-STOP chain is open: release the E-STOP button first");
        assert!(rt.trip.is_some() && rt.active.is_none());

        // Released at 0.6005 s: the chain reads closed, the trip stays until cleared. (By 1.1 s the
        // muscles, without power since about 0.32 s, have vented: the valves' flow limit takes
        // about 0.65 s from 30 psi.)
        out.clear();
        for _ in 0..700 {
            step_and_collect(&mut rt, &mut ends, now, &mut out);
            now += MS;
        }
        assert!(events(&out).contains(&CoreEvent::EstopInput { open: false }), "{:?}", events(&out));
        assert_eq!(rt.trip.map(|t| t.reason), Some(TripReason::HardwareEstop), "a closed chain clears nothing");
        assert!(!rt.rig.daq().digital_output(1), "still held low");
        let vented = rt.rig.daq().sim().state();
        assert!(vented.p1_pa < 0.1 * safe.p1_pa && vented.p2_pa < 0.1 * safe.p2_pa, "the muscles vented: {vented:?}");

        out.clear();
        assert!(ends.commands.push(RtRequest { tag: tag(3), command: RtCommand::ClearTrip }).is_ok());
        let mut enable = Vec::new();
        for _ in 0..10 {
            step_and_collect(&mut rt, &mut ends, now, &mut out);
            now += MS;
            enable.push(rt.rig.daq().digital_output(1));
        }
        assert!(matches!(out[..], [Telemetry::Accepted { command: "clear_trip", .. }, ..]), "{out:?}");
        assert_eq!(rt.trip, None);
        let seen = events(&out);
        assert!(
            seen.contains(&CoreEvent::TripCleared) && seen.contains(&CoreEvent::ValvePower { enabled: true }),
            "{seen:?}"
        );
        assert!(enable.windows(2).all(|w| w[0] != w[1]), "the charge pump runs again: {enable:?}");
        assert!(rt.rig.daq().valves_powered());
    }

    /// At rest, an open chain latches `hardware_estop` at once (one `tripped` event), and the loop's
    /// end holds the enable line low.
    #[test]
    fn an_open_estop_chain_at_rest_latches_the_trip() {
        const MS: u64 = 1_000_000;
        let (mut rt, mut ends, _) = loop_on_safety_lines([0.0505, 0.2]);
        let mut out = Vec::new();
        for k in 0..100 {
            step_and_collect(&mut rt, &mut ends, (1000 + k) * MS, &mut out);
        }
        let trip = rt.trip.expect("latched");
        assert_eq!(trip.reason, TripReason::HardwareEstop);
        assert!((trip.t_s - 0.051).abs() < 1e-9, "on the tick it read open: {trip:?}");
        let trips = events(&out).iter().filter(|e| matches!(e, CoreEvent::Tripped { .. })).count();
        assert_eq!(trips, 1);
        assert!(!rt.rig.daq().digital_output(1));
        // The loop's end, from an armed pump, leaves the line low.
        let (rt, _ends, _) = loop_on_safety_lines([10.0, 11.0]);
        let stop = Arc::new(AtomicBool::new(false));
        let loop_stop = stop.clone();
        let handle = std::thread::spawn(move || rt.run(&loop_stop));
        std::thread::sleep(Duration::from_millis(30));
        stop.store(true, Ordering::Relaxed);
        let rig = handle.join().expect("the loop returns its rig");
        assert!(!rig.daq().digital_output(1), "low when the loop ends");
    }
}
