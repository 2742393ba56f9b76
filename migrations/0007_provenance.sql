-- What produced a run: the server's git commit, the core's build (its hello's `core_version`) and
-- the SHA-256 of the rig file it drove. Runs archived before this migration have none (NULL).
ALTER TABLE runs ADD COLUMN git_commit TEXT;
ALTER TABLE runs ADD COLUMN core_version TEXT;
ALTER TABLE runs ADD COLUMN rig_file_sha256 TEXT;
