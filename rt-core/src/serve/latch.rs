//! The trip latch, kept on disk (`rt-core serve --latch-file PATH`), so a trip outlives the
//! process: only `clear_trip` clears it, whether the core is restarted, respawned or the machine
//! rebooted. The file also says whether the core ended cleanly; one that did not (a crash, a kill,
//! its server gone) comes back tripped `core_restarted`, so nothing runs until someone has looked.
//!
//! Written by the hub thread (never the real-time loop) when a trip latches or clears, and at a
//! clean exit (SIGTERM, SIGINT). The file is one block ([`LATCH_BYTES`]) allocated when the core
//! starts and overwritten in place (then fsync), so a trip is kept even once the disk is full;
//! a write torn by a power cut does not parse, and an unreadable file starts the core tripped.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::experiment::{Trip, TripReason};

/// What the file holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatchState {
    /// The core is (or was, when it last wrote) running: true from start until a clean exit.
    pub running: bool,
    /// The latched trip, if any.
    pub trip: Option<Trip>,
}

/// The latch file's size: its JSON, padded with spaces (a trip is about 100 bytes).
pub const LATCH_BYTES: usize = 512;

/// The latch file of a running core.
pub struct LatchFile {
    path: PathBuf,
    state: Mutex<LatchState>,
}

/// The trip a core starts with: the file's latched one, else `core_restarted` if the last core did
/// not end cleanly (or the file cannot be read: failing safe), else none.
pub fn trip_at_start(saved: Result<Option<LatchState>, String>) -> (Option<Trip>, Option<String>) {
    let restarted = Trip::without_value(TripReason::CoreRestarted, 0.0);
    match saved {
        Ok(None) => (None, None),
        Ok(Some(LatchState { trip: Some(trip), .. })) => (Some(trip), None),
        Ok(Some(LatchState { running: true, trip: None })) => {
            (Some(restarted), Some("the last core did not end cleanly: starting tripped (core_restarted)".into()))
        }
        Ok(Some(LatchState { running: false, trip: None })) => (None, None),
        Err(why) => (Some(restarted), Some(format!("{why}: starting tripped (core_restarted)"))),
    }
}

impl LatchFile {
    /// Reads `path` (absent: a first start) and returns the latch with the trip to start with and a
    /// warning to print, if any; the file then says running, with that trip.
    pub fn open(path: &Path) -> std::io::Result<(LatchFile, Option<Trip>, Option<String>)> {
        let saved = match std::fs::read(path) {
            Ok(bytes) => serde_json::from_slice::<LatchState>(&bytes)
                .map(Some)
                .map_err(|e| format!("latch file {} is unreadable ({e})", path.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(format!("latch file {}: {e}", path.display())),
        };
        let (trip, warning) = trip_at_start(saved);
        // Its block, allocated now, while there is room.
        let file = std::fs::OpenOptions::new().write(true).create(true).truncate(false).open(path)?;
        file.set_len(LATCH_BYTES as u64)?;
        let latch = LatchFile { path: path.to_path_buf(), state: Mutex::new(LatchState { running: true, trip }) };
        latch.write()?;
        Ok((latch, trip, warning))
    }

    /// A trip latched (`Some`) or cleared (`None`).
    pub fn record(&self, trip: Option<Trip>) {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).trip = trip;
        if let Err(e) = self.write() {
            eprintln!("rt-core: warning: writing the latch file {}: {e}", self.path.display());
        }
    }

    /// A clean exit: the trip stays, and the next start is not a restart after a crash.
    pub fn clean_exit(&self) {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).running = false;
        if let Err(e) = self.write() {
            eprintln!("rt-core: warning: writing the latch file {}: {e}", self.path.display());
        }
    }

    fn write(&self) -> std::io::Result<()> {
        use std::os::unix::fs::FileExt;
        let state = *self.state.lock().unwrap_or_else(|e| e.into_inner());
        let mut bytes = serde_json::to_vec(&state).map_err(std::io::Error::other)?;
        if bytes.len() > LATCH_BYTES {
            return Err(std::io::Error::other("the latch state is larger than its block"));
        }
        bytes.resize(LATCH_BYTES, b' ');
        let file = std::fs::OpenOptions::new().write(true).open(&self.path)?;
        file.write_all_at(&bytes, 0)?;
        file.sync_data()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trip_outlives_the_process_and_an_unclean_end_comes_back_core_restarted() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sim.latch");
        // A first start: armed.
        let (latch, trip, warning) = LatchFile::open(&path).unwrap();
        assert_eq!((trip, warning), (None, None));
        // An E-STOP, then the process dies (no clean exit): the next start is tripped estop.
        latch.record(Some(Trip::without_value(TripReason::Estop, 1.5)));
        drop(latch);
        let (latch, trip, _) = LatchFile::open(&path).unwrap();
        assert_eq!(trip.map(|t| t.reason), Some(TripReason::Estop));
        // Cleared, then killed: core_restarted.
        latch.record(None);
        drop(latch);
        let (latch, trip, warning) = LatchFile::open(&path).unwrap();
        assert_eq!(trip.map(|t| t.reason), Some(TripReason::CoreRestarted));
        assert!(warning.unwrap().contains("did not end cleanly"));
        // Cleared, then a clean exit: armed.
        latch.record(None);
        latch.clean_exit();
        let (_, trip, _) = LatchFile::open(&path).unwrap();
        assert_eq!(trip, None);
        // Overwritten in place: one block, whatever was written.
        assert_eq!(std::fs::metadata(&path).unwrap().len(), LATCH_BYTES as u64);
        // A damaged file fails safe.
        std::fs::write(&path, b"{not json").unwrap();
        let (_, trip, warning) = LatchFile::open(&path).unwrap();
        assert_eq!(trip.map(|t| t.reason), Some(TripReason::CoreRestarted));
        assert!(warning.unwrap().contains("unreadable"));
    }

    /// A trip of the hardware E-STOP chain is kept like any other: written, read back the same.
    #[test]
    fn a_hardware_estop_trip_round_trips_through_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rig.latch");
        let (latch, _, _) = LatchFile::open(&path).unwrap();
        let trip = Trip::without_value(TripReason::HardwareEstop, 12.345);
        latch.record(Some(trip));
        latch.clean_exit();
        drop(latch);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"hardware_estop\""), "{text}");
        let (_, again, warning) = LatchFile::open(&path).unwrap();
        assert_eq!((again, warning), (Some(trip), None));
    }
}
