-- Audit retention (`muscle-lab --audit-retention-days N`): the server itself deletes audit rows older
-- than a cutoff it keeps here. A row may be deleted only when it is older than the cutoff; the
-- cutoff can never reach into the last day, so nobody (the server included) can erase the last 24 h.
-- UPDATE of an audit row stays refused (0004's `audit_is_append_only_update`).

CREATE TABLE audit_retention (
    id         INTEGER PRIMARY KEY CHECK (id = 1),
    keep_after TEXT NOT NULL            -- RFC 3339, UTC: rows whose `at` is older may be deleted
);
-- Keep all: no row is older than this.
INSERT INTO audit_retention (id, keep_after) VALUES (1, '0001-01-01T00:00:00Z');

CREATE TRIGGER audit_retention_spares_the_last_day_insert BEFORE INSERT ON audit_retention
WHEN julianday(NEW.keep_after) IS NULL OR julianday(NEW.keep_after) > julianday('now', '-1 day')
BEGIN SELECT RAISE(ABORT, 'the audit retention cutoff must be an RFC 3339 time at least one day ago'); END;
CREATE TRIGGER audit_retention_spares_the_last_day_update BEFORE UPDATE ON audit_retention
WHEN julianday(NEW.keep_after) IS NULL OR julianday(NEW.keep_after) > julianday('now', '-1 day')
BEGIN SELECT RAISE(ABORT, 'the audit retention cutoff must be an RFC 3339 time at least one day ago'); END;

-- A row goes only if it is older than the cutoff, and never one of the last day (even if the clock
-- went back after the cutoff was set).
DROP TRIGGER audit_is_append_only_delete;
CREATE TRIGGER audit_is_append_only_delete BEFORE DELETE ON audit
WHEN NOT EXISTS (
    SELECT 1 FROM audit_retention
    WHERE id = 1 AND julianday(OLD.at) < julianday(keep_after) AND julianday(OLD.at) <= julianday('now', '-1 day')
)
BEGIN
    SELECT RAISE(ABORT, 'the audit log is append-only: only rows older than the retention cutoff may be deleted');
END;
