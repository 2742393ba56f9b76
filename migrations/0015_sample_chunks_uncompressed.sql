-- On PostgreSQL (postgres/0015) a chunk's blob stops being compressed. SQLite never compresses a
-- blob, so nothing changes here: the migration exists so that both engines carry the same versions.
SELECT 1;
