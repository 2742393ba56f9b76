-- As ../0003_end_detail.sql (a new PostgreSQL archive has no older end reasons to rename).
ALTER TABLE runs ADD COLUMN end_detail TEXT;
