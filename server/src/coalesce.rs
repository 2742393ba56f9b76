//! Log lines of repeated failures, coalesced: at most one a second per kind, each saying how many
//! of that kind were left out since the last, so a flood of failures (an attacker's requests on a
//! full disk) cannot flood the log. Kinds are `&'static str`, so the table is bounded by the code.

use std::collections::HashMap;
use std::sync::{LazyLock, Mutex};
use std::time::{Duration, Instant};

/// At most one line a kind in this long.
pub const EVERY: Duration = Duration::from_secs(1);

/// Per kind: when its last line went out, and how many were left out since.
static LAST: LazyLock<Mutex<HashMap<&'static str, (Instant, u64)>>> = LazyLock::new(Default::default);

/// Whether a line of `kind` may go out now, and how many were left out before it.
fn admit(kind: &'static str, now: Instant) -> Option<u64> {
    let mut last = LAST.lock().unwrap_or_else(|e| e.into_inner());
    match last.get_mut(kind) {
        Some((at, left_out)) if now.duration_since(*at) < EVERY => {
            *left_out += 1;
            None
        }
        Some((at, left_out)) => {
            *at = now;
            Some(std::mem::take(left_out))
        }
        None => {
            last.insert(kind, (now, 0));
            Some(0)
        }
    }
}

/// Logs `message()` as an error of `kind`, unless one went out less than [`EVERY`] ago; the
/// message is only made when it is logged.
pub fn error(kind: &'static str, message: impl FnOnce() -> String) {
    if let Some(left_out) = admit(kind, Instant::now()) {
        let more = if left_out > 0 { format!(" ({left_out} more like it left out)") } else { String::new() };
        tracing::error!("{kind}: {}{more}", message());
    }
}

/// The first `max` bytes of `text` (at a character boundary), with `…` when cut: what a log line
/// or an audit field keeps of text a client chose.
pub fn truncated(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_string();
    }
    let mut end = max.saturating_sub('…'.len_utf8());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &text[..end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_a_second_per_kind_counting_the_rest() {
        let t0 = Instant::now();
        assert_eq!(admit("test-kind-a", t0), Some(0));
        for _ in 0..5 {
            assert_eq!(admit("test-kind-a", t0 + Duration::from_millis(10)), None);
        }
        assert_eq!(admit("test-kind-b", t0), Some(0), "another kind is apart");
        assert_eq!(admit("test-kind-a", t0 + Duration::from_millis(1100)), Some(5));
    }

    #[test]
    fn text_is_cut_at_a_character_boundary() {
        assert_eq!(truncated("short", 256), "short");
        let long = "é".repeat(1000);
        let cut = truncated(&long, 256);
        assert!(cut.len() <= 256 && cut.ends_with('…'), "{}", cut.len());
        assert_eq!(truncated(&"x".repeat(300), 10), format!("{}…", "x".repeat(7)));
    }
}
