-- A chunk's blob is stored out of line but no longer compressed. Samples are binary floats that
-- pglz shrinks little, at a cost that dominated a PostgreSQL sweep's CPU (pglz_compress was 31 % of
-- the machine's busy time in `cargo bench -p muscle-lab --bench sweep` with DATABASE=postgres).
-- Chunks written before this migration keep their form; reads are the same either way.
ALTER TABLE sample_chunks ALTER COLUMN data SET STORAGE EXTERNAL;
