-- A realtime sweep (`POST /batches` with `"mode": "realtime"`) is a queue item whose runs belong to
-- a batch, so the batch page and heat map show it as they show simulated ones.
ALTER TABLE queue_items ADD COLUMN batch_id INTEGER REFERENCES batches (id);
