-- A run's end reason becomes a closed set of snake_case codes (server/src/status.rs, `RunEnd`);
-- what a person should read about it (a core's refusal, an error) moves to `end_detail`.

ALTER TABLE runs ADD COLUMN end_detail TEXT;

UPDATE runs SET end_reason = 'server_restarted' WHERE end_reason = 'server restarted';
UPDATE runs SET end_reason = 'core_connection_lost' WHERE end_reason = 'core connection lost';
UPDATE runs SET end_reason = 'simulation_failed' WHERE end_reason = 'simulation failed';
UPDATE runs SET end_reason = 'core_shutdown' WHERE end_reason = 'core shut down';
UPDATE runs SET end_reason = 'tripped' WHERE end_reason = 'tripped';
UPDATE runs SET end_detail = end_reason, end_reason = 'refused'
 WHERE end_reason IS NOT NULL AND end_reason NOT IN (
   'completed', 'stop', 'estop', 'watchdog', 'angle_limit', 'pressure_limit', 'rig_fault', 'tripped',
   'archive_failed', 'server_restarted', 'core_connection_lost', 'core_shutdown', 'simulation_failed');
