//! Sweeps beyond one machine: on a PostgreSQL archive, each simulated run of a batch is a job
//! (`sim_jobs`, migration 0014) that the server and any number of `muscle-lab worker` processes,
//! on any machine that reaches the database, take with `FOR UPDATE SKIP LOCKED`. No scheduler of
//! our own: the database hands out the work.
//!
//! A taker keeps its job alive with a heartbeat every [`HEARTBEAT`]; a job whose holder has been
//! silent longer than the taker's `retake_after` (a killed worker, a lost machine) is taken
//! again. Each take bumps the job's `attempt`, and a run's samples, its end and the job's close
//! are written in one transaction that first checks the attempt is still the writer's: a worker
//! that was given up on and answers late writes nothing, so every run is archived exactly once.
//! A SQLite archive's batches simulate in its server (`simulate::start_batch`); none of this
//! runs there.

use std::time::Duration;

use anyhow::Context;
use rt_core::spec::WrittenSpec;
use sqlx::Row;

use crate::archive::Archive;
use crate::archive::{RunClose, insert_samples, now, write_finish};
use crate::db::Pool;
use crate::error::ApiError;
use crate::simulate::{self, PreparedBatch, SimQueue, Simulated, prepare, simulate_off_runtime};
use crate::status::{RunEnd, RunStatus};

/// How often a job's holder says it is still at it.
pub const HEARTBEAT: Duration = Duration::from_secs(2);
/// How long a job's holder may be silent before another takes the job again (`--retake-after-s`).
pub const RETAKE_AFTER: Duration = Duration::from_secs(15);
/// How long an idle taker waits before it looks for work again.
const IDLE_POLL: Duration = Duration::from_millis(200);

/// A job as its taker holds it: the run, and which take of it this is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Job {
    pub run_id: i64,
    pub attempt: i64,
}

/// Who takes jobs, and how.
#[derive(Debug, Clone)]
pub struct Taker {
    /// Recorded as the job's `taken_by` and `done_by`: a worker's `--name`, or the server's.
    pub name: String,
    /// Jobs run at once (each simulates on a core of its own).
    pub slots: usize,
    pub retake_after: Duration,
}

/// A worker's name when it is given none: HOST:worker-PID.
pub fn default_name() -> String {
    format!("{}:worker-{}", crate::ownership::hostname(), std::process::id())
}

/// Jobs a taker runs at once unless told: two a core, so that one job's round trips to the
/// database overlap another's simulation (measured: 82 → 92 runs/s for the server alone in
/// `DATABASE=postgres cargo bench -p muscle-lab --bench sweep`).
pub fn default_slots() -> usize {
    2 * std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Connects a worker to the PostgreSQL archive `url` and migrates it as a server would (a worker
/// older than the archive is refused by the migrations it does not know).
pub async fn connect(url: &str, slots: usize) -> anyhow::Result<Pool> {
    let named = crate::db::redacted(url);
    let pool = crate::db::connect(url, slots as u32 + 2, crate::db::POSTGRES_SETUP)
        .await
        .with_context(|| format!("connecting to {named}"))?;
    sqlx::migrate!("../migrations/postgres").run(&pool).await.with_context(|| format!("migrating {named}"))?;
    Ok(pool)
}

/// Starts a batch as jobs: admitted against the jobs still to do (the caps hold for the whole
/// archive's queue), the batch and its runs recorded `queued`, a job for each.
pub async fn start_batch(
    archive: &Archive,
    request: &serde_json::Value,
    batch: PreparedBatch,
    queue: &std::sync::Arc<SimQueue>,
    launched_by: &str,
) -> Result<i64, ApiError> {
    let waiting = pending(&archive.pool).await?;
    // Admission's places are given back at once: the jobs table counts them from here.
    queue.admit_beside(archive, &batch.configs(), Some(batch.field), waiting)?;
    let batch_id = archive.create_batch(batch.runs.len() as i64, request).await?;
    let mut jobs = Vec::with_capacity(batch.runs.len());
    for (spec_json, spec, config) in &batch.runs {
        let run_id =
            simulate::record(archive, spec_json, spec, config, Some(batch_id), launched_by, RunStatus::Queued).await?;
        jobs.push((run_id, config.total_ticks));
    }
    enqueue(&archive.pool, &jobs).await?;
    Ok(batch_id)
}

/// Makes recorded runs jobs: `(run id, samples)` each, in one transaction.
pub async fn enqueue(pool: &Pool, runs: &[(i64, u64)]) -> sqlx::Result<()> {
    let created = now();
    let mut tx = pool.begin().await?;
    for &(run_id, samples) in runs {
        sqlx::query("INSERT INTO sim_jobs (run_id, samples, created_at) VALUES ($1, $2, $3)")
            .bind(run_id)
            .bind(samples as i64)
            .bind(&created)
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await
}

/// The jobs still to do, as (runs, samples): work the server has admitted and no one has finished.
pub async fn pending(pool: &Pool) -> sqlx::Result<(u64, u64)> {
    let row =
        sqlx::query("SELECT COUNT(*), CAST(COALESCE(SUM(samples), 0) AS BIGINT) FROM sim_jobs WHERE done_at IS NULL")
            .fetch_one(pool)
            .await?;
    let (runs, samples): (i64, i64) = (row.try_get(0)?, row.try_get(1)?);
    Ok((runs.max(0) as u64, samples.max(0) as u64))
}

/// Takes the oldest job no one holds, or one whose holder has been silent for `retake_after`;
/// none when there is no such job. Two takers never get the same job (`SKIP LOCKED`), and the
/// clock that judges silence is the database's, the same for every machine.
pub async fn take(pool: &Pool, taker: &str, retake_after: Duration) -> sqlx::Result<Option<Job>> {
    let row = sqlx::query(
        "UPDATE sim_jobs SET attempt = attempt + 1, taken_by = $1,
                heartbeat_s = EXTRACT(EPOCH FROM clock_timestamp())::float8
         WHERE run_id = (SELECT run_id FROM sim_jobs
                         WHERE done_at IS NULL
                           AND (taken_by IS NULL OR heartbeat_s < EXTRACT(EPOCH FROM clock_timestamp())::float8 - $2)
                         ORDER BY run_id LIMIT 1 FOR UPDATE SKIP LOCKED)
         RETURNING run_id, attempt",
    )
    .bind(taker)
    .bind(retake_after.as_secs_f64())
    .fetch_optional(pool)
    .await?;
    let Some(row) = row else { return Ok(None) };
    let job = Job { run_id: row.try_get(0)?, attempt: row.try_get(1)? };
    sqlx::query("UPDATE runs SET status = 'running', started_at = $1 WHERE id = $2 AND status = 'queued'")
        .bind(now())
        .bind(job.run_id)
        .execute(pool)
        .await?;
    Ok(Some(job))
}

/// Says the job's holder is still at it; false when the job is no longer its (taken again, or done).
pub async fn beat(pool: &Pool, job: Job) -> sqlx::Result<bool> {
    let done = sqlx::query(
        "UPDATE sim_jobs SET heartbeat_s = EXTRACT(EPOCH FROM clock_timestamp())::float8
         WHERE run_id = $1 AND attempt = $2 AND done_at IS NULL",
    )
    .bind(job.run_id)
    .bind(job.attempt)
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Archives a job's run (its samples and end) and closes the job, all or nothing, if the job is
/// still this take's; false, writing nothing, when another take or close came first.
pub async fn close(
    pool: &Pool,
    job: Job,
    taker: &str,
    samples: &[rt_core::experiment::Sample],
    end: &RunClose<'_>,
) -> sqlx::Result<bool> {
    let mut tx = pool.begin().await?;
    // A worker that hangs inside this transaction (a frozen machine) would hold the job's row lock,
    // which every other taker skips: PostgreSQL ends such a session after this long, and the job
    // is taken again.
    sqlx::query("SET LOCAL idle_in_transaction_session_timeout = '10s'").execute(&mut *tx).await?;
    let attempt: Option<i64> =
        sqlx::query_scalar("SELECT attempt FROM sim_jobs WHERE run_id = $1 AND done_at IS NULL FOR UPDATE")
            .bind(job.run_id)
            .fetch_optional(&mut *tx)
            .await?;
    if attempt != Some(job.attempt) {
        return Ok(false);
    }
    if !samples.is_empty() {
        insert_samples(&mut tx, job.run_id, samples).await?;
    }
    write_finish(&mut tx, job.run_id, end).await?;
    sqlx::query("UPDATE sim_jobs SET done_at = $1, done_by = $2 WHERE run_id = $3")
        .bind(now())
        .bind(taker)
        .bind(job.run_id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(true)
}

/// Runs a taken job: its run's description, simulated here, archived if the job is still ours.
/// A description that no longer parses (recorded by another version, say) ends the run `aborted`.
pub async fn run_job(pool: &Pool, job: Job, taker: &str) -> anyhow::Result<bool> {
    let beating = tokio::spawn(keep_alive(pool.clone(), job));
    let outcome = simulate_run(pool, job.run_id).await;
    let closed = match outcome {
        Ok(run) => close(pool, job, taker, &run.samples, &run.close()).await,
        Err(e) => {
            let detail = format!("{e:#}");
            tracing::error!(run_id = job.run_id, "simulation job failed: {detail}");
            let empty = serde_json::json!({});
            let end = RunClose {
                status: RunStatus::Aborted,
                end: RunEnd::SimulationFailed,
                detail: Some(&detail),
                metrics: &empty,
                identification: &empty,
            };
            close(pool, job, taker, &[], &end).await
        }
    };
    beating.abort();
    Ok(closed?)
}

async fn simulate_run(pool: &Pool, run_id: i64) -> anyhow::Result<Simulated> {
    let spec: String = sqlx::query_scalar("SELECT spec FROM runs WHERE id = $1").bind(run_id).fetch_one(pool).await?;
    let value: serde_json::Value = serde_json::from_str(&spec).context("the run's recorded description")?;
    let written = WrittenSpec::try_from(value).map_err(|e| anyhow::anyhow!("the run's description: {e}"))?;
    let (_, config) = prepare(&written).map_err(|e| anyhow::anyhow!("the run's description: {e}"))?;
    simulate_off_runtime(config).await
}

async fn keep_alive(pool: Pool, job: Job) {
    let mut every = tokio::time::interval(HEARTBEAT);
    every.tick().await;
    loop {
        every.tick().await;
        match beat(&pool, job).await {
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!(
                    run_id = job.run_id,
                    "simulation job was taken again: this take's result will be dropped"
                );
                return;
            }
            Err(e) => tracing::warn!(run_id = job.run_id, "simulation job's heartbeat failed: {e}"),
        }
    }
}

/// Takes and runs jobs on `taker.slots` slots until `stop` says so; each slot finishes the job it
/// holds first. Returns the number of runs archived.
pub async fn work(pool: Pool, taker: Taker, stop: tokio::sync::watch::Receiver<bool>) -> u64 {
    let mut slots = tokio::task::JoinSet::new();
    for _ in 0..taker.slots.max(1) {
        let (pool, taker, mut stop) = (pool.clone(), taker.clone(), stop.clone());
        slots.spawn(async move {
            let mut archived = 0u64;
            while !*stop.borrow() {
                match take(&pool, &taker.name, taker.retake_after).await {
                    Ok(Some(job)) => match run_job(&pool, job, &taker.name).await {
                        Ok(true) => archived += 1,
                        Ok(false) => tracing::warn!(run_id = job.run_id, "simulation job was closed by another take"),
                        Err(e) => {
                            tracing::warn!(run_id = job.run_id, "simulation job not closed (taken again later): {e:#}")
                        }
                    },
                    Ok(None) => idle(&mut stop, IDLE_POLL).await,
                    Err(e) => {
                        tracing::warn!("taking a simulation job: {e}");
                        idle(&mut stop, Duration::from_secs(1)).await;
                    }
                }
            }
            archived
        });
    }
    let mut archived = 0;
    while let Some(done) = slots.join_next().await {
        archived += done.unwrap_or(0);
    }
    archived
}

async fn idle(stop: &mut tokio::sync::watch::Receiver<bool>, wait: Duration) {
    if let Ok(Err(_)) = tokio::time::timeout(wait, stop.changed()).await {
        // No one can say stop any more: wait out the pause all the same.
        tokio::time::sleep(wait).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::archive::NewRun;

    /// A short simulated run recorded as a job, and the samples it must end with.
    async fn a_job(archive: &Archive, kp: f64) -> (i64, i64) {
        let spec = serde_json::json!({"muscle": "rub-125", "controller": {"kind": "pi", "kp": kp},
                                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 0.5});
        let written = WrittenSpec::try_from(spec.clone()).expect("a description");
        let (parsed, config) = prepare(&written).expect("a valid description");
        let run_id = archive
            .create_run(NewRun {
                rig: None,
                muscle: config.muscle.name(),
                mode: "simulate",
                spec: &spec,
                controller_kind: parsed.controller.as_ref().map(|c| c.kind()),
                reference_kind: parsed.reference.kind(),
                rate_hz: config.rate_hz,
                status: RunStatus::Queued,
                batch_id: None,
                launched_by: Some("test"),
                queue_item: None,
                core_version: None,
                rig_file_sha256: None,
            })
            .await
            .expect("a run");
        enqueue(&archive.pool, &[(run_id, config.total_ticks)]).await.expect("its job");
        (run_id, config.total_ticks as i64)
    }

    async fn archived(archive: &Archive, run_id: i64) -> (String, i64, i64, i64) {
        let row = sqlx::query(
            "SELECT status, sample_count, (SELECT COUNT(*) FROM sample_chunks WHERE run_id = $1),
                    (SELECT CAST(COALESCE(SUM(count), 0) AS BIGINT) FROM sample_chunks WHERE run_id = $1)
             FROM runs WHERE id = $1",
        )
        .bind(run_id)
        .fetch_one(&archive.pool)
        .await
        .unwrap();
        (row.get(0), row.get(1), row.get(2), row.get(3))
    }

    #[tokio::test]
    async fn a_silent_workers_job_is_taken_again_and_its_late_answer_writes_nothing() {
        let Some(pg) = system_tests::postgres::Postgres::start() else { return };
        let url = pg.create_database("jobs_retake");
        let dir = tempfile::tempdir().unwrap();
        let archive = Archive::open_postgres(&url, dir.path()).await.expect("an archive");
        let (run_id, samples) = a_job(&archive, 40.0).await;
        assert_eq!(pending(&archive.pool).await.unwrap(), (1, samples as u64));

        let first = take(&archive.pool, "silent", RETAKE_AFTER).await.unwrap().expect("the job");
        assert_eq!(first, Job { run_id, attempt: 1 });
        assert_eq!(archived(&archive, run_id).await.0, "running", "a taken job's run is running");
        assert_eq!(take(&archive.pool, "other", RETAKE_AFTER).await.unwrap(), None, "a held job is not taken twice");

        tokio::time::sleep(Duration::from_millis(400)).await;
        let second = take(&archive.pool, "other", Duration::from_millis(200)).await.unwrap().expect("taken again");
        assert_eq!(second, Job { run_id, attempt: 2 });
        assert!(!beat(&archive.pool, first).await.unwrap(), "the silent worker is told the job is no longer its");

        // The silent worker wakes up and answers: nothing of its is written.
        assert!(!run_job(&archive.pool, first, "silent").await.unwrap());
        assert_eq!(archived(&archive, run_id).await, ("running".into(), 0, 0, 0));

        assert!(run_job(&archive.pool, second, "other").await.unwrap());
        let (status, count, chunks, in_chunks) = archived(&archive, run_id).await;
        assert_eq!((status.as_str(), count, in_chunks), ("completed", samples, samples), "archived once");
        assert_eq!(chunks as u64, (samples as u64).div_ceil(1000));
        let done_by: Option<String> = sqlx::query_scalar("SELECT done_by FROM sim_jobs WHERE run_id = $1")
            .bind(run_id)
            .fetch_one(&archive.pool)
            .await
            .unwrap();
        assert_eq!(done_by.as_deref(), Some("other"));
        assert!(!run_job(&archive.pool, second, "other").await.unwrap(), "a closed job is not closed twice");
        assert_eq!(archived(&archive, run_id).await.1, samples);
        assert_eq!(take(&archive.pool, "other", Duration::ZERO).await.unwrap(), None, "a done job is never taken");
        assert_eq!(pending(&archive.pool).await.unwrap(), (0, 0));
    }

    #[tokio::test]
    async fn two_takers_racing_for_a_hundred_jobs_take_each_once() {
        let Some(pg) = system_tests::postgres::Postgres::start() else { return };
        let url = pg.create_database("jobs_race");
        let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let one = Archive::open_postgres(&url, d1.path()).await.expect("one's archive");
        let two = Archive::open_postgres(&url, d2.path()).await.expect("two's archive");
        let mut ids = Vec::new();
        for i in 0..100 {
            ids.push(a_job(&one, 10.0 + i as f64).await.0);
        }
        let race = |pool: Pool, name: &'static str| async move {
            let mut got = Vec::new();
            while let Some(job) = take(&pool, name, RETAKE_AFTER).await.unwrap() {
                got.push(job.run_id);
            }
            got
        };
        let (a, b) = tokio::join!(race(one.pool.clone(), "a"), race(two.pool.clone(), "b"));
        assert!(!a.is_empty() && !b.is_empty(), "both took some: {} and {}", a.len(), b.len());
        let mut all: Vec<i64> = a.into_iter().chain(b).collect();
        all.sort_unstable();
        assert_eq!(all, ids, "every job taken by exactly one of them");
    }
}
