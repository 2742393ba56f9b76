//! The virtual board's output log: every output write (t_s, channel, volts) goes from the
//! real-time thread through a lock-free SPSC ring (rtrb) to a writer thread that appends it to a CSV
//! file. The channel is an analog output's number (`0`, `1`: the valves), a digital line's `dioN`
//! (0 or 5 V: the valves' power enable), or `valve_power`, the simulated watchdog relay's contact
//! (0 or 24 V: the valves' supply), on its edges. Pushing allocates nothing and never blocks; a full ring counts the lost entries, which the
//! file's last line then reports. Dropping the log drains the ring, flushes the file and joins the
//! writer, so the rig's last writes (its safe outputs) are on disk when the process exits.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use rtrb::{Producer, RingBuffer};

/// What a logged write went to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogChannel {
    /// An analog output, by its channel number (written as the number).
    Analog(u32),
    /// A digital line, by its channel number (written `dioN`).
    Digital(u32),
    /// The watchdog relay's contact feeding the valves (written `valve_power`).
    ValvePower,
}

impl std::fmt::Display for LogChannel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LogChannel::Analog(n) => write!(f, "{n}"),
            LogChannel::Digital(n) => write!(f, "dio{n}"),
            LogChannel::ValvePower => f.write_str("valve_power"),
        }
    }
}

/// One output write.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputWrite {
    pub t_s: f64,
    pub channel: LogChannel,
    pub volts: f64,
}

/// 30 s of two outputs at 1 kHz (20 s with the enable line toggling every tick).
const CAPACITY: usize = 1 << 16;
/// How often the writer wakes to drain the ring.
const DRAIN_EVERY: Duration = Duration::from_millis(5);

pub struct CsvLog {
    producer: Option<Producer<OutputWrite>>,
    dropped: Arc<AtomicU64>,
    writer: Option<JoinHandle<()>>,
}

impl CsvLog {
    /// Creates (truncates) `path`, writes the header and starts the writer thread.
    pub fn create(path: &Path) -> std::io::Result<CsvLog> {
        let mut out = BufWriter::new(File::create(path)?);
        writeln!(out, "t_s,channel,volts")?;
        out.flush()?;
        let (producer, mut consumer) = RingBuffer::<OutputWrite>::new(CAPACITY);
        let dropped = Arc::new(AtomicU64::new(0));
        let lost = dropped.clone();
        let writer = std::thread::Builder::new().name("daq-log".into()).spawn(move || {
            loop {
                let abandoned = consumer.is_abandoned();
                let mut wrote = false;
                while let Ok(w) = consumer.pop() {
                    // A failing disk cannot be told to anyone from here; the entries are lost.
                    let _ = writeln!(out, "{:.6},{},{:.6}", w.t_s, w.channel, w.volts);
                    wrote = true;
                }
                if wrote {
                    let _ = out.flush();
                }
                if abandoned {
                    break;
                }
                std::thread::sleep(DRAIN_EVERY);
            }
            let lost = lost.load(Ordering::Relaxed);
            if lost > 0 {
                let _ = writeln!(out, "# {lost} writes not logged (the log's ring was full)");
            }
            let _ = out.flush();
        })?;
        Ok(CsvLog { producer: Some(producer), dropped, writer: Some(writer) })
    }

    /// Records one write (real-time safe: no allocation, no lock, no I/O).
    #[inline]
    pub fn push(&mut self, write: OutputWrite) {
        if let Some(producer) = &mut self.producer
            && producer.push(write).is_err()
        {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl Drop for CsvLog {
    fn drop(&mut self) {
        self.producer = None;
        if let Some(writer) = self.writer.take() {
            let _ = writer.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_write_is_in_the_file_once_the_log_is_dropped() {
        let dir = std::env::temp_dir().join(format!("rt-core-csv-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("log.csv");
        let mut log = CsvLog::create(&path).unwrap();
        for i in 0..5000 {
            log.push(OutputWrite { t_s: f64::from(i) * 1e-3, channel: LogChannel::Analog((i % 2) as u32), volts: 3.0 });
        }
        log.push(OutputWrite { t_s: 5.0, channel: LogChannel::Analog(1), volts: 2.5 });
        log.push(OutputWrite { t_s: 5.0, channel: LogChannel::Digital(1), volts: 5.0 });
        log.push(OutputWrite { t_s: 5.02, channel: LogChannel::ValvePower, volts: 0.0 });
        drop(log);
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "t_s,channel,volts");
        assert_eq!(lines.len(), 5004);
        assert_eq!(lines[5001], "5.000000,1,2.500000");
        assert_eq!(lines[5002], "5.000000,dio1,5.000000");
        assert_eq!(lines[5003], "5.020000,valve_power,0.000000");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
