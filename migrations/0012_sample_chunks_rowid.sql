-- `sample_chunks` becomes an ordinary rowid table, its key a UNIQUE index. As a WITHOUT ROWID table
-- each ~112 KB chunk lived inside the primary key's b-tree, and SQLite moved whole blobs while it
-- sought and balanced that b-tree: most of a sweep's time (SQLite advises WITHOUT ROWID only for
-- rows under about a twentieth of a page). In a rowid table the index holds just the key and the
-- rowid, and the blob sits in the table's overflow pages, written once.
--
-- SQLite's table rebuild (https://sqlite.org/lang_altertable.html#otheralter), inside the one
-- transaction sqlx runs a migration in. Its first step, `PRAGMA foreign_keys = OFF`, is a no-op
-- inside a transaction, so the archive's connection keeps foreign keys on throughout, which is safe
-- here: no table references `sample_chunks` (dropping a child table deletes nothing elsewhere and
-- checks nothing), no trigger or view names it, and every row copied is checked against `runs` as
-- it is inserted. Only chunks of an existing run are copied: a chunk whose run is gone (possible
-- only if something wrote the file with foreign keys off) could never be read, and would make the
-- insert fail and the server refuse to start.
CREATE TABLE sample_chunks_new (
    run_id    INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    first_seq INTEGER NOT NULL,
    count     INTEGER NOT NULL,
    data      BLOB NOT NULL
);

-- In key order, so that a run's chunks get consecutive rowids and sit together in the file.
INSERT INTO sample_chunks_new (run_id, first_seq, count, data)
    SELECT run_id, first_seq, count, data FROM sample_chunks
    WHERE run_id IN (SELECT id FROM runs)
    ORDER BY run_id, first_seq;

DROP TABLE sample_chunks;
ALTER TABLE sample_chunks_new RENAME TO sample_chunks;

-- The old primary key: one chunk per (run, first sequence number), and the order every read uses.
CREATE UNIQUE INDEX sample_chunks_by_run_seq ON sample_chunks (run_id, first_seq);
