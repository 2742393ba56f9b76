-- Parameters saved as a rig's own (the Identify page's identified Kd, c, Kc, θ/ΔP): one row per rig,
-- replaced by each save.

CREATE TABLE rig_parameters (
    rig         TEXT PRIMARY KEY,
    parameters  TEXT NOT NULL,                  -- JSON object, SI names as rt-core's identification
    source_runs TEXT NOT NULL,                  -- JSON array of the run ids they were identified from
    saved_at    TEXT NOT NULL                   -- RFC 3339, UTC
);
