-- As ../0006_queue_batches.sql.
ALTER TABLE queue_items ADD COLUMN batch_id BIGINT REFERENCES batches (id);
