-- Sweeps beyond one machine: on a PostgreSQL archive, each simulated run of a batch is a job that
-- any `muscle-lab worker` (or the server itself) takes with `FOR UPDATE SKIP LOCKED`, keeps alive
-- with heartbeats, and closes in the same transaction as the run's samples; a job whose worker
-- went silent is taken again, and its `attempt` fences off the silent worker's late answer. A
-- SQLite archive has one server, which simulates its batches in process: the table stays empty
-- there, and exists so that both engines hold the same tables.
CREATE TABLE sim_jobs (
    run_id       INTEGER PRIMARY KEY REFERENCES runs (id) ON DELETE CASCADE,
    samples      INTEGER NOT NULL,     -- the run's samples, for the server's admission of more work
    created_at   TEXT NOT NULL,        -- RFC 3339, UTC
    attempt      INTEGER NOT NULL DEFAULT 0,  -- times taken; a worker's close must carry the latest
    taken_by     TEXT,                 -- the worker (--name) that holds it or last held it
    heartbeat_s  REAL,                 -- the archive's clock (Unix seconds) at its holder's last heartbeat
    done_at      TEXT,                 -- RFC 3339, UTC; NULL while it is to do
    done_by      TEXT                  -- the worker whose run was archived
);
CREATE INDEX sim_jobs_to_do ON sim_jobs(run_id) WHERE done_at IS NULL;
