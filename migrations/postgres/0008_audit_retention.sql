-- As ../0008_audit_retention.sql: a cutoff the server keeps, never within the last day; an audit
-- row may be deleted only when older than it and than a day.

CREATE TABLE audit_retention (
    id         BIGINT PRIMARY KEY CHECK (id = 1),
    keep_after TEXT NOT NULL
);
INSERT INTO audit_retention (id, keep_after) VALUES (1, '0001-01-01T00:00:00Z');

CREATE FUNCTION audit_retention_spares_the_last_day() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    cutoff timestamptz;
BEGIN
    BEGIN
        cutoff := NEW.keep_after::timestamptz;
    EXCEPTION WHEN others THEN
        cutoff := NULL;
    END;
    IF cutoff IS NULL OR cutoff > now() - interval '1 day' THEN
        RAISE EXCEPTION 'the audit retention cutoff must be an RFC 3339 time at least one day ago';
    END IF;
    RETURN NEW;
END $$;
CREATE TRIGGER audit_retention_spares_the_last_day_insert BEFORE INSERT ON audit_retention
FOR EACH ROW EXECUTE FUNCTION audit_retention_spares_the_last_day();
CREATE TRIGGER audit_retention_spares_the_last_day_update BEFORE UPDATE ON audit_retention
FOR EACH ROW EXECUTE FUNCTION audit_retention_spares_the_last_day();

DROP TRIGGER audit_is_append_only_delete ON audit;
CREATE FUNCTION audit_deletes_only_the_expired() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF NOT EXISTS (
        SELECT 1 FROM audit_retention
        WHERE id = 1 AND OLD.at::timestamptz < keep_after::timestamptz AND OLD.at::timestamptz <= now() - interval '1 day'
    ) THEN
        RAISE EXCEPTION 'the audit log is append-only: only rows older than the retention cutoff may be deleted';
    END IF;
    RETURN OLD;
END $$;
CREATE TRIGGER audit_is_append_only_delete BEFORE DELETE ON audit
FOR EACH ROW EXECUTE FUNCTION audit_deletes_only_the_expired();
