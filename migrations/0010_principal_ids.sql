-- Principals are ids, not names: who queued an item (its user, and the token it came with), so
-- that two tokens of one name, or a token named like a user, never act for each other.
ALTER TABLE queue_items ADD COLUMN owner_user_id INTEGER;   -- NULL: a token without a user, or before ids
ALTER TABLE queue_items ADD COLUMN owner_token_id INTEGER;  -- NULL: queued from a signed-in session

-- A counter that moves whenever who may do what may have shrunk: a user's role, password or
-- disable changed, a user deleted, a token revoked or changed, a session ended. Whoever changes it
-- (this server, another on the folder, the command line) moves it in the same transaction; the
-- server watches it and open sockets check their sign-in again.
CREATE TABLE authority_epoch (
    id    INTEGER PRIMARY KEY CHECK (id = 1),
    epoch INTEGER NOT NULL
);
INSERT INTO authority_epoch (id, epoch) VALUES (1, 0);
CREATE TRIGGER authority_user_changed AFTER UPDATE OF role, disabled, password_hash ON users
BEGIN UPDATE authority_epoch SET epoch = epoch + 1; END;
CREATE TRIGGER authority_user_deleted AFTER DELETE ON users
BEGIN UPDATE authority_epoch SET epoch = epoch + 1; END;
CREATE TRIGGER authority_token_changed AFTER UPDATE OF role, revoked_at, expires_at, owner ON api_tokens
BEGIN UPDATE authority_epoch SET epoch = epoch + 1; END;
CREATE TRIGGER authority_token_deleted AFTER DELETE ON api_tokens
BEGIN UPDATE authority_epoch SET epoch = epoch + 1; END;
