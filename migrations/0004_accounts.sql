-- Who may touch the rig: accounts, API tokens, one-time sign-in codes, and the append-only audit log.
-- Sessions live in `tower_sessions` (created by tower-sessions-sqlx-store's own migration).

CREATE TABLE users (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL UNIQUE,
    role          TEXT NOT NULL CHECK (role IN ('viewer', 'operator', 'admin')),
    password_hash TEXT,                 -- argon2id PHC string; NULL: signs in only with a one-time code
    disabled      INTEGER NOT NULL DEFAULT 0,
    created_at    TEXT NOT NULL         -- RFC 3339, UTC
);

CREATE TABLE api_tokens (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL,
    role          TEXT NOT NULL CHECK (role IN ('viewer', 'operator', 'admin')),
    secret_sha256 TEXT NOT NULL UNIQUE, -- hex SHA-256 of the token; the token itself is never stored
    owner         TEXT,                 -- the user who created it; NULL when made on the command line
    created_at    TEXT NOT NULL,
    expires_at    TEXT,                 -- NULL: never
    last_used_at  TEXT,
    revoked_at    TEXT
);

CREATE TABLE sign_in_codes (
    code_sha256 TEXT PRIMARY KEY,
    user_id     INTEGER NOT NULL REFERENCES users (id),
    expires_at  TEXT NOT NULL,
    used_at     TEXT
);

CREATE TABLE audit (
    id       INTEGER PRIMARY KEY,
    at       TEXT NOT NULL,             -- RFC 3339, UTC
    actor    TEXT,                      -- user name, or `token:NAME`; NULL when nobody was signed in
    role     TEXT,
    via      TEXT NOT NULL,             -- session, token, sign-in code, command line, or none
    remote   TEXT,                      -- the client's address
    action   TEXT NOT NULL,             -- launch, gains, stop, estop, clear-trip, sign_in, ...
    rig      TEXT,
    method   TEXT,
    path     TEXT,
    request  TEXT,                      -- what was asked (JSON, passwords removed, at most 4 KiB)
    status   INTEGER NOT NULL,          -- the HTTP status of the reply
    outcome  TEXT NOT NULL CHECK (outcome IN ('ok', 'refused', 'failed')),
    message  TEXT                       -- the reply's detail when refused or failed
);
CREATE INDEX audit_by_at ON audit (at);
CREATE TRIGGER audit_is_append_only_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
CREATE TRIGGER audit_is_append_only_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;

ALTER TABLE runs ADD COLUMN launched_by TEXT;
