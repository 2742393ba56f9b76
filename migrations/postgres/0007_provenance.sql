-- As ../0007_provenance.sql.
ALTER TABLE runs ADD COLUMN git_commit TEXT;
ALTER TABLE runs ADD COLUMN core_version TEXT;
ALTER TABLE runs ADD COLUMN rig_file_sha256 TEXT;
