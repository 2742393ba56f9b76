-- The run archive: every run, its events and every sample at full rate.

CREATE TABLE runs (
    id              INTEGER PRIMARY KEY,
    rig             TEXT,
    muscle          TEXT NOT NULL,
    mode            TEXT NOT NULL CHECK (mode IN ('realtime', 'simulate')),
    spec            TEXT NOT NULL,              -- the experiment description as given (JSON)
    controller_kind TEXT,
    reference_kind  TEXT NOT NULL,
    software_version TEXT NOT NULL,
    rate_hz         REAL NOT NULL,
    created_at      TEXT NOT NULL,              -- RFC 3339, UTC
    started_at      TEXT,
    ended_at        TEXT,
    status          TEXT NOT NULL CHECK (status IN ('queued', 'running', 'completed', 'stopped', 'tripped', 'aborted', 'interrupted')),
    end_reason      TEXT,
    metrics         TEXT,                        -- JSON, names as `rt-core simulate`
    identification  TEXT,                        -- JSON
    notes           TEXT NOT NULL DEFAULT '',
    tags            TEXT NOT NULL DEFAULT '[]',  -- JSON array of strings
    sample_count    INTEGER NOT NULL DEFAULT 0,
    batch_id        INTEGER REFERENCES batches (id)
);
CREATE INDEX runs_by_created ON runs (created_at);
CREATE INDEX runs_by_status ON runs (status);
CREATE INDEX runs_by_batch ON runs (batch_id);

-- Samples in chunks of consecutive sequence numbers: each chunk holds `count` samples as
-- little-endian f64 columns in `rt_core::experiment::Sample` field order (see server/src/archive.rs).
CREATE TABLE sample_chunks (
    run_id    INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    first_seq INTEGER NOT NULL,
    count     INTEGER NOT NULL,
    data      BLOB NOT NULL,
    PRIMARY KEY (run_id, first_seq)
) WITHOUT ROWID;

CREATE TABLE events (
    id      INTEGER PRIMARY KEY,
    run_id  INTEGER REFERENCES runs (id) ON DELETE CASCADE,
    rig     TEXT,
    at      TEXT NOT NULL,
    kind    TEXT NOT NULL,
    body    TEXT NOT NULL                          -- JSON
);
CREATE INDEX events_by_run ON events (run_id);

CREATE TABLE batches (
    id          INTEGER PRIMARY KEY,
    created_at  TEXT NOT NULL,
    status      TEXT NOT NULL CHECK (status IN ('running', 'completed')),
    total       INTEGER NOT NULL,
    request     TEXT NOT NULL                      -- JSON
);
