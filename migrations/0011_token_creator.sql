-- Who made a token, apart from whom it acts as (`owner`): the user signed in on the Admin page (or
-- the principal that called POST /api/v1/tokens); NULL for a token made on the command line.
ALTER TABLE api_tokens ADD COLUMN created_by TEXT;
