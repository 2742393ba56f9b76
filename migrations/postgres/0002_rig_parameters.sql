-- As ../0002_rig_parameters.sql.
CREATE TABLE rig_parameters (
    rig         TEXT PRIMARY KEY,
    parameters  TEXT NOT NULL,
    source_runs TEXT NOT NULL,
    saved_at    TEXT NOT NULL
);
