-- A run ended by the E-STOP is `tripped` (with end_reason `estop`), as runs ended by the watchdog or
-- a limit are: `?status=tripped` finds every run a safety stop ended. Until now the archive called
-- them `stopped`, like a normal Stop.
UPDATE runs SET status = 'tripped' WHERE status = 'stopped' AND end_reason = 'estop';
