-- As ../0010_principal_ids.sql: principals are ids, and a counter moves whenever who may do what
-- may have shrunk (the server watches it; so do the other servers on this database).
ALTER TABLE queue_items ADD COLUMN owner_user_id BIGINT;
ALTER TABLE queue_items ADD COLUMN owner_token_id BIGINT;

CREATE TABLE authority_epoch (
    id    BIGINT PRIMARY KEY CHECK (id = 1),
    epoch BIGINT NOT NULL
);
INSERT INTO authority_epoch (id, epoch) VALUES (1, 0);
CREATE FUNCTION authority_moved() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    UPDATE authority_epoch SET epoch = epoch + 1;
    RETURN NULL;
END $$;
CREATE TRIGGER authority_user_changed AFTER UPDATE OF role, disabled, password_hash ON users
FOR EACH ROW EXECUTE FUNCTION authority_moved();
CREATE TRIGGER authority_user_deleted AFTER DELETE ON users
FOR EACH ROW EXECUTE FUNCTION authority_moved();
CREATE TRIGGER authority_token_changed AFTER UPDATE OF role, revoked_at, expires_at, owner ON api_tokens
FOR EACH ROW EXECUTE FUNCTION authority_moved();
CREATE TRIGGER authority_token_deleted AFTER DELETE ON api_tokens
FOR EACH ROW EXECUTE FUNCTION authority_moved();
