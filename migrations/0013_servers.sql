-- Many servers, one archive: which server ran each run (its `--server-name`), so that a server
-- coming back interrupts only the runs it left running, not another's; and which server drives each
-- rig now, so that a second one asking for it is told whose it is. On PostgreSQL an advisory lock
-- held for the server's life is the ownership itself; this row only names the holder.
ALTER TABLE runs ADD COLUMN server TEXT;    -- NULL: archived before servers were named

CREATE TABLE rig_owners (
    rig    TEXT PRIMARY KEY,
    server TEXT NOT NULL,                  -- the holder's --server-name
    url    TEXT NOT NULL,                  -- where it serves the console
    pid    INTEGER NOT NULL,
    since  TEXT NOT NULL                   -- RFC 3339, UTC
);

-- The experiment of a queue item whose launch a worker has claimed (its index): one worker launches
-- it, however many race for it. NULL: none claimed since the last restart.
ALTER TABLE queue_items ADD COLUMN claimed_index INTEGER;
