-- As ../0013_servers.sql.
ALTER TABLE runs ADD COLUMN server TEXT;

CREATE TABLE rig_owners (
    rig    TEXT PRIMARY KEY,
    server TEXT NOT NULL,
    url    TEXT NOT NULL,
    pid    BIGINT NOT NULL,
    since  TEXT NOT NULL
);

ALTER TABLE queue_items ADD COLUMN claimed_index BIGINT;
