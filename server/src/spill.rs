//! Room outside the archive, taken before a realtime run starts, so that a run that has started
//! can always keep its samples and be closed however full the disk gets meanwhile; and the next
//! start's recovery of what waited there.
//!
//! - **A run's spill file**, `SPILL_DIR/run-N-samples.csv`, is made when the run is launched, with
//!   room for every sample the run can produce allocated *beyond the file's end*
//!   (`fallocate(FALLOC_FL_KEEP_SIZE)`): the file reads as an ordinary CSV at every moment, and
//!   appending to it takes blocks it already owns. A run whose samples the archive refuses is
//!   stopped and writes them here (one row per [`Sample`], its fields in SI units, floats
//!   round-tripping exactly), and so does every later sample of the run.
//! - **Its close record**, `run-N-close.json`, has its room kept the same way: the run's end
//!   (status, time, metrics, events) waits there if the archive cannot take it either.
//! - **The archive's reserve**, `DATA_DIR/archive.reserve` ([`ARCHIVE_RESERVE_BYTES`] on the
//!   archive's disk), is deleted when the archive refuses a run's close, so the close gets in.
//!
//! A run that ends with nothing spilled gives its room back at once. At the next start
//! (`crate::recovery`) waiting closes are applied and spilled samples imported into the archive,
//! after which their files go.

use std::fs::File;
use std::io::{self, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use rt_core::experiment::Sample;
use serde::{Deserialize, Serialize};

use crate::status::{RunEnd, RunStatus};

/// The longest CSV row a sample can take: 13 floats of at most 24 characters (the shortest
/// round-trip form, `ryu`'s), a `u64` of at most 20 digits, 13 commas and the newline.
pub const SPILL_ROW_MAX_BYTES: u64 = 13 * 24 + 20 + 13 + 1;
/// Room for a spill file's header row and a close record.
const SPILL_MARGIN_BYTES: u64 = 64 * 1024;
/// Room kept on the archive's disk for closing runs when that disk is full.
pub const ARCHIVE_RESERVE_BYTES: u64 = 8 << 20;
/// Spilled samples are imported this many at a time (memory: one batch, whatever the file's size).
pub const IMPORT_BATCH: usize = 10_000;

/// Why room could not be kept.
#[derive(Debug, thiserror::Error)]
pub enum SpillError {
    #[error(
        "the spill folder {dir} has no room for this run's {samples} samples ({mb} MB are kept for them until it \
         ends): free some space, shorten the run or point --spill-dir at another disk"
    )]
    NoRoom { dir: String, samples: u64, mb: u64 },
    #[error("the archive's disk has no room for its {mb} MB reserve (kept so that a run can always be closed)")]
    NoArchiveReserve { mb: u64 },
    #[error("the spill folder {dir}: {source}")]
    Io {
        dir: String,
        #[source]
        source: io::Error,
    },
}

/// The folder spill files go to (`--spill-dir`, by default `DATA_DIR/spill`), and the archive's
/// reserve.
#[derive(Debug, Clone)]
pub struct SpillDir {
    dir: PathBuf,
    archive_reserve: PathBuf,
}

impl SpillDir {
    /// Spill files in `dir`; the archive's reserve in `archive_dir`.
    pub fn new(dir: PathBuf, archive_dir: &Path) -> SpillDir {
        SpillDir { dir, archive_reserve: archive_dir.join("archive.reserve") }
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    fn io_error(&self, source: io::Error) -> SpillError {
        SpillError::Io { dir: self.dir.display().to_string(), source }
    }

    /// Keeps room for a run of at most `samples` samples and its close; the files are named for
    /// the run by [`Reservation::assign`] once it has an id.
    pub fn reserve(&self, samples: u64) -> Result<Reservation, SpillError> {
        use std::sync::atomic::{AtomicU64, Ordering};
        static NEXT: AtomicU64 = AtomicU64::new(0);
        use std::os::unix::fs::PermissionsExt;
        // The lab's data, as the archive's folder: the owner's alone.
        std::fs::create_dir_all(&self.dir)
            .and_then(|()| std::fs::set_permissions(&self.dir, std::fs::Permissions::from_mode(0o700)))
            .map_err(|e| self.io_error(e))?;
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let stem = format!(".reserve-{}-{n}", std::process::id());
        let samples_path = self.dir.join(format!("{stem}-samples.csv"));
        let close_path = self.dir.join(format!("{stem}-close.json"));
        let bytes = samples.saturating_mul(SPILL_ROW_MAX_BYTES).saturating_add(SPILL_MARGIN_BYTES);
        let kept = keep_room(&samples_path, bytes).and_then(|samples_file| {
            keep_room(&close_path, SPILL_MARGIN_BYTES).map(|close_file| (samples_file, close_file))
        });
        match kept {
            Ok((samples_file, close_file)) => Ok(Reservation {
                samples_path,
                close_path,
                files: Some((samples_file, close_file)),
                reserved_bytes: bytes,
            }),
            Err(e) => {
                let _ = std::fs::remove_file(&samples_path);
                let _ = std::fs::remove_file(&close_path);
                if e.raw_os_error() == Some(libc::ENOSPC) {
                    Err(SpillError::NoRoom {
                        dir: self.dir.display().to_string(),
                        samples,
                        mb: bytes.div_ceil(1_000_000),
                    })
                } else {
                    Err(self.io_error(e))
                }
            }
        }
    }

    /// Makes the archive's reserve if it is not there (after it was released, or on a first start).
    pub fn keep_archive_reserve(&self) -> Result<(), SpillError> {
        if std::fs::metadata(&self.archive_reserve).is_ok_and(|m| m.len() >= ARCHIVE_RESERVE_BYTES) {
            return Ok(());
        }
        use std::os::unix::fs::OpenOptionsExt;
        let created =
            std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(0o600).open(&self.archive_reserve);
        let made = created.and_then(|file| {
            rustix::fs::fallocate(&file, rustix::fs::FallocateFlags::empty(), 0, ARCHIVE_RESERVE_BYTES)?;
            file.sync_all()
        });
        made.map_err(|e| {
            let _ = std::fs::remove_file(&self.archive_reserve);
            if e.raw_os_error() == Some(libc::ENOSPC) {
                SpillError::NoArchiveReserve { mb: ARCHIVE_RESERVE_BYTES >> 20 }
            } else {
                self.io_error(e)
            }
        })
    }

    /// Gives the archive's reserve back to its disk; whether there was one.
    pub fn release_archive_reserve(&self) -> bool {
        std::fs::remove_file(&self.archive_reserve).is_ok()
    }

    /// The run ids that have a file named `run-N-{suffix}` here.
    pub fn runs_with(&self, suffix: &str) -> Vec<(i64, PathBuf)> {
        let Ok(entries) = std::fs::read_dir(&self.dir) else { return Vec::new() };
        let mut runs: Vec<(i64, PathBuf)> = entries
            .flatten()
            .filter_map(|entry| {
                let name = entry.file_name().into_string().ok()?;
                let id = name.strip_prefix("run-")?.strip_suffix(suffix)?.parse().ok()?;
                Some((id, entry.path()))
            })
            .collect();
        runs.sort();
        runs
    }

    /// Deletes reservations a previous process made for runs it never launched.
    pub fn remove_stale_reservations(&self) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else { return };
        for entry in entries.flatten() {
            if entry.file_name().to_string_lossy().starts_with(".reserve-") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

/// Opens `path` (new) with `bytes` allocated beyond its end.
fn keep_room(path: &Path, bytes: u64) -> io::Result<File> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new().read(true).write(true).create_new(true).mode(0o600).open(path)?;
    rustix::fs::fallocate(&file, rustix::fs::FallocateFlags::KEEP_SIZE, 0, bytes)?;
    Ok(file)
}

/// Room kept for a run that has no id yet; given back when dropped unassigned.
#[derive(Debug)]
pub struct Reservation {
    samples_path: PathBuf,
    close_path: PathBuf,
    /// Taken by [`Reservation::assign`].
    files: Option<(File, File)>,
    reserved_bytes: u64,
}

impl Reservation {
    /// Names the room for run `run_id`.
    pub fn assign(mut self, run_id: i64) -> io::Result<RunSpill> {
        let dir = self.samples_path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let samples_path = dir.join(format!("run-{run_id}-samples.csv"));
        let close_path = dir.join(format!("run-{run_id}-close.json"));
        std::fs::rename(&self.samples_path, &samples_path)?;
        if let Err(e) = std::fs::rename(&self.close_path, &close_path) {
            let _ = std::fs::rename(&samples_path, &self.samples_path);
            return Err(e);
        }
        let (samples_file, close_file) = self.files.take().ok_or_else(|| io::Error::other("assigned twice"))?;
        Ok(RunSpill {
            samples_path,
            close_path,
            samples_file,
            close_file,
            spilled: 0,
            reserved_bytes: self.reserved_bytes,
            finished: false,
        })
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        if self.files.is_some() {
            let _ = std::fs::remove_file(&self.samples_path);
            let _ = std::fs::remove_file(&self.close_path);
        }
    }
}

/// A run's spill file and close record, with their room.
#[derive(Debug)]
pub struct RunSpill {
    samples_path: PathBuf,
    close_path: PathBuf,
    samples_file: File,
    close_file: File,
    spilled: u64,
    reserved_bytes: u64,
    finished: bool,
}

impl RunSpill {
    pub fn samples_path(&self) -> &Path {
        &self.samples_path
    }

    /// How many samples are in the spill file.
    pub fn spilled(&self) -> u64 {
        self.spilled
    }

    /// Appends samples (after a header row when the file is empty) and syncs them to the disk.
    pub fn append(&mut self, samples: &[Sample]) -> io::Result<()> {
        let empty = self.samples_file.metadata()?.len() == 0;
        let mut rows = csv::WriterBuilder::new()
            .has_headers(empty)
            .terminator(csv::Terminator::Any(b'\n'))
            .from_writer(Vec::with_capacity(samples.len() * SPILL_ROW_MAX_BYTES as usize));
        for sample in samples {
            rows.serialize(sample).map_err(io::Error::other)?;
        }
        let rows = rows.into_inner().map_err(|e| io::Error::other(e.to_string()))?;
        self.samples_file.write_all(&rows)?;
        self.samples_file.sync_data()?;
        self.spilled += samples.len() as u64;
        Ok(())
    }

    /// Writes the run's close record into its kept room, synced, for the next start to apply if
    /// the archive never takes it.
    pub fn write_close(&mut self, record: &CloseRecord) -> io::Result<()> {
        let text = serde_json::to_vec(record).map_err(io::Error::other)?;
        self.close_file.write_all_at(&text, 0)?;
        self.close_file.set_len(text.len() as u64)?;
        self.close_file.sync_all()
    }

    /// After the archive has closed the run: the close record goes; the room beyond the spill
    /// file's samples goes back to the disk, and a spill file with no sample goes too. What was
    /// spilled stays for the next start to import.
    pub fn finish(&mut self) {
        if std::mem::replace(&mut self.finished, true) {
            return;
        }
        let _ = std::fs::remove_file(&self.close_path);
        if self.spilled == 0 {
            let _ = std::fs::remove_file(&self.samples_path);
            return;
        }
        let end = self.samples_file.metadata().map_or(0, |m| m.len());
        let punch = rustix::fs::FallocateFlags::PUNCH_HOLE | rustix::fs::FallocateFlags::KEEP_SIZE;
        if rustix::fs::fallocate(&self.samples_file, punch, end, self.reserved_bytes).is_err() {
            let _ = self.samples_file.set_len(end);
        }
    }
}

/// A run's end, as the archive would have recorded it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CloseRecord {
    pub run_id: i64,
    pub status: RunStatus,
    pub end_reason: RunEnd,
    pub end_detail: Option<String>,
    /// RFC 3339.
    pub ended_at: String,
    pub metrics: serde_json::Value,
    pub identification: serde_json::Value,
    /// The events of the run's end, recorded with the close.
    pub events: Vec<EndEvent>,
}

/// An event recorded with a run's close.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EndEvent {
    /// RFC 3339: when it happened (not when the archive took it).
    pub at: String,
    pub kind: String,
    pub body: serde_json::Value,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The room kept per sample holds the longest row a sample can make.
    #[test]
    fn no_sample_row_is_longer_than_the_room_kept_for_it() {
        let longest = -2.2250738585072014e-308; // 24 characters in shortest round-trip form
        let sample = Sample {
            seq: u64::MAX,
            t_s: longest,
            theta_ref_rad: longest,
            theta_rad: longest,
            error_rad: longest,
            p1_cmd_pa: longest,
            p2_cmd_pa: longest,
            p1_pa: longest,
            p2_pa: longest,
            v1_volts: longest,
            v2_volts: longest,
            u_p_pa: longest,
            u_i_pa: longest,
            u_ff_pa: f64::NAN,
        };
        let dir = tempfile::tempdir().unwrap();
        let spill = SpillDir::new(dir.path().to_path_buf(), dir.path());
        let mut run = spill.reserve(2).unwrap().assign(7).unwrap();
        run.append(&[sample, sample]).unwrap();
        let text = std::fs::read_to_string(run.samples_path()).unwrap();
        let rows: Vec<&str> = text.lines().collect();
        assert_eq!(rows.len(), 3, "a header and two rows");
        let row_bytes = rows[1].len() as u64 + 1; // with its newline
        assert!(row_bytes <= SPILL_ROW_MAX_BYTES, "{row_bytes} bytes: {}", rows[1]);
        assert!(row_bytes > SPILL_ROW_MAX_BYTES - 30, "the bound is tight: {}", rows[1]);
        // And it reads back exactly (NaN aside).
        let back: Sample = csv::Reader::from_path(run.samples_path()).unwrap().deserialize().next().unwrap().unwrap();
        assert_eq!((back.seq, back.t_s, back.u_i_pa), (sample.seq, sample.t_s, sample.u_i_pa));
        assert!(back.u_ff_pa.is_nan());
    }

    #[test]
    fn a_reservation_dropped_unassigned_leaves_nothing_and_a_finished_empty_run_neither() {
        let dir = tempfile::tempdir().unwrap();
        let spill = SpillDir::new(dir.path().to_path_buf(), dir.path());
        drop(spill.reserve(1000).unwrap());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(dir.path()).unwrap().permissions().mode() & 0o777, 0o700, "the owner's alone");
        let mut run = spill.reserve(1000).unwrap().assign(3).unwrap();
        let mode = std::fs::metadata(run.samples_path()).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "the owner's alone");
        run.finish();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
