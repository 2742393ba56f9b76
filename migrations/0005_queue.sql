-- Each rig's experiment queue, kept in the archive so that it survives restarts.

CREATE TABLE queue_items (
    id          INTEGER PRIMARY KEY,
    rig         TEXT NOT NULL,
    position    REAL NOT NULL,            -- the order; a move puts an item between its new neighbours
    status      TEXT NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed', 'skipped', 'removed')),
    request     TEXT NOT NULL,            -- what was queued (JSON), as given
    experiments TEXT NOT NULL,            -- the realtime descriptions it expands to, repeats included (JSON)
    next_index  INTEGER NOT NULL DEFAULT 0, -- how many of them have been launched
    run_ids     TEXT NOT NULL DEFAULT '[]', -- the runs launched, in order (JSON)
    rest_s      REAL NOT NULL DEFAULT 0,  -- the rig held at rest between runs
    tag         TEXT,
    owner       TEXT NOT NULL,            -- who queued it; its runs are launched as them
    owner_role  TEXT NOT NULL,
    created_at  TEXT NOT NULL,
    ended_at    TEXT,
    detail      TEXT                      -- why it failed or was skipped
);
CREATE INDEX queue_items_by_rig ON queue_items (rig, status, position);

CREATE TABLE queue_state (
    rig           TEXT PRIMARY KEY,
    state         TEXT NOT NULL CHECK (state IN ('idle', 'running', 'paused')),
    paused_reason TEXT
);

-- The queue item a run was launched for, so that a restart between its launch and the queue's
-- record of it neither loses nor repeats it.
ALTER TABLE runs ADD COLUMN queue_item INTEGER REFERENCES queue_items (id);
