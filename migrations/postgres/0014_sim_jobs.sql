-- As ../0014_sim_jobs.sql.
CREATE TABLE sim_jobs (
    run_id       BIGINT PRIMARY KEY REFERENCES runs (id) ON DELETE CASCADE,
    samples      BIGINT NOT NULL,
    created_at   TEXT NOT NULL,
    attempt      BIGINT NOT NULL DEFAULT 0,
    taken_by     TEXT,
    heartbeat_s  DOUBLE PRECISION,
    done_at      TEXT,
    done_by      TEXT
);
CREATE INDEX sim_jobs_to_do ON sim_jobs(run_id) WHERE done_at IS NULL;
