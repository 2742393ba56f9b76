-- As ../0011_token_creator.sql.
ALTER TABLE api_tokens ADD COLUMN created_by TEXT;
