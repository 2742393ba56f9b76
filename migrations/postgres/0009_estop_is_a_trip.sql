-- As ../0009_estop_is_a_trip.sql.
UPDATE runs SET status = 'tripped' WHERE status = 'stopped' AND end_reason = 'estop';
