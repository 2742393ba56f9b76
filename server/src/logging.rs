//! The server's log on standard error (standard output is the listening line's and the first
//! start's link's): `--log-format text` (the default, tracing-subscriber's human lines) or `json`
//! (one JSON object a line, the event's fields flattened beside `timestamp`, `level`, `target` and
//! `message`), filtered by `RUST_LOG` (default `info`).
//!
//! What operators act on is one structured event each, with named fields, logged after the act it
//! tells of: a run launched (`launch`), a launch or gain change refused (`launch::refused`), a run
//! ended (`rigs::ingest`), a queue paused (`queue`), an E-STOP (`api::rigs`). Text a client chose is
//! cut to [`NAME_BYTES`] (names) or [`WHY_BYTES`] (reasons, which quote it) first, so no request
//! can write more than a line's worth of log.

use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::MakeWriter;

/// How the log is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human lines: `TIME LEVEL target: message field=value ...`.
    #[default]
    Text,
    /// One JSON object a line, the event's fields at its top level.
    Json,
}

/// The most of a name (a user's, a token's) a log line keeps.
pub const NAME_BYTES: usize = 64;
/// The most of a reason (an error's words, a queue's pause) a log line keeps.
pub const WHY_BYTES: usize = 256;

/// A name as a log line keeps it.
pub fn name(text: &str) -> String {
    crate::coalesce::truncated(text, NAME_BYTES)
}

/// A reason as a log line keeps it.
pub fn why(text: &str) -> String {
    crate::coalesce::truncated(text, WHY_BYTES)
}

/// The subscriber that writes events passing `filter` to `writer` in `format` (text in colour when
/// `ansi`; JSON never is).
pub fn subscriber<W>(
    format: LogFormat,
    filter: EnvFilter,
    writer: W,
    ansi: bool,
) -> Box<dyn tracing::Subscriber + Send + Sync>
where
    W: for<'w> MakeWriter<'w> + Send + Sync + 'static,
{
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(writer).with_ansi(ansi);
    match format {
        LogFormat::Text => Box::new(builder.finish()),
        LogFormat::Json => Box::new(builder.json().flatten_event(true).finish()),
    }
}

/// Installs the process's log: `format` on standard error, filtered by `RUST_LOG` (default `info`);
/// text is coloured only on a terminal (never in the journal or a file). Lines are written by a
/// thread of their own (`tracing_appender::non_blocking`, lossy past its buffer), so a log call never
/// waits for the reader of stderr and never delays what it records; keep the guard for the
/// process's life, so the lines still buffered are written at exit.
pub fn init(format: LogFormat) -> tracing_appender::non_blocking::WorkerGuard {
    use std::io::IsTerminal;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let ansi = std::io::stderr().is_terminal();
    let (writer, guard) = tracing_appender::non_blocking(std::io::stderr());
    // `try_init` also takes the `log` crate's records (sqlx's, hyper's), as `fmt().init()` does.
    use tracing_subscriber::util::SubscriberInitExt;
    let _ = subscriber(format, filter, writer, ansi).try_init();
    guard
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;

    /// A writer into a shared buffer.
    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Buffer {
        fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(bytes);
            Ok(bytes.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'w> MakeWriter<'w> for Buffer {
        type Writer = Buffer;
        fn make_writer(&'w self) -> Buffer {
            self.clone()
        }
    }

    fn logged(format: LogFormat) -> String {
        let buffer = Buffer::default();
        let subscriber = subscriber(format, EnvFilter::new("info"), buffer.clone(), false);
        tracing::subscriber::with_default(subscriber, || {
            let by = name(&format!("alice\nFORGED LINE{}", "x".repeat(500)));
            tracing::info!(
                rig = "sim",
                run_id = 3_i64,
                launched_by = by.as_str(),
                queue_item = None::<i64>,
                "run launched"
            );
            tracing::debug!("not at info");
        });
        String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap()
    }

    #[test]
    fn text_is_one_human_line_an_event() {
        let text = logged(LogFormat::Text);
        assert_eq!(text.lines().count(), 1, "{text}");
        assert!(text.contains("INFO") && text.contains("run launched") && text.contains("rig=\"sim\""), "{text}");
        assert!(text.contains("run_id=3"), "{text}");
        assert!(text.len() < 64 + 200, "a client's name is cut: {text}");
    }

    #[test]
    fn json_is_one_flat_object_a_line() {
        let text = logged(LogFormat::Json);
        assert_eq!(text.lines().count(), 1, "{text}");
        let line: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
        assert_eq!(line["level"], "INFO");
        assert_eq!(line["message"], "run launched");
        assert_eq!(line["rig"], "sim");
        assert_eq!(line["run_id"], 3);
        assert!(line["timestamp"].is_string() && line["target"].is_string(), "{line}");
        assert!(line.get("queue_item").is_none(), "an absent field is left out: {line}");
        assert!(line["launched_by"].as_str().unwrap().starts_with("alice\nFORGED"), "{line}");
        assert!(line["launched_by"].as_str().unwrap().len() <= NAME_BYTES);
    }
}
