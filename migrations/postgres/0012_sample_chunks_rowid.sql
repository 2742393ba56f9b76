-- As ../0012_sample_chunks_rowid.sql, where SQLite rebuilds sample_chunks as a rowid table whose
-- key is the unique index sample_chunks_by_run_seq. PostgreSQL always stores a large value out of
-- line (TOAST), so only the key changes form: the primary key becomes the same unique index.
ALTER TABLE sample_chunks DROP CONSTRAINT sample_chunks_pkey;
CREATE UNIQUE INDEX sample_chunks_by_run_seq ON sample_chunks (run_id, first_seq);
