//! Password guessing, slowed without locking the owner out. Failed sign-ins are counted, and a
//! sign-in is refused (429 with `Retry-After`) before any password is checked when:
//!
//! - this client address has failed for this user name [`FREE_FAILURES`] times or more and its
//!   back-off has not run out: 1 s after the fifth failure, doubling with each further one up to
//!   [`MAX_BACKOFF`] (per (name, address), so a guesser elsewhere never delays the owner);
//! - the user name has had [`PER_NAME_PER_HOUR`] failures within the hour from all addresses
//!   together (distributed guessing); a client already signed in as that user still signs in;
//! - this address has had [`PER_ADDRESS_PER_MINUTE`] failures within the minute whatever names it
//!   tried (one address spraying names).
//!
//! A sign-in counts as a failure from the moment it is let through (so parallel guesses are counted
//! too) until it turns out right, which forgets that pair's failures. Every table is keyed by 16
//! bytes of a SHA-256 (a 2 MiB name costs what a short one does) and holds at most [`MAX_KEYS`]
//! entries: stale ones go first, then the longest untouched. The one-time links and API tokens are
//! 256-bit secrets and need no such limit.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::error::ApiError;

/// Failures a (name, address) pair may have before it must wait.
pub const FREE_FAILURES: u32 = 5;
/// The longest wait a pair's back-off imposes.
pub const MAX_BACKOFF: Duration = Duration::from_secs(15 * 60);
/// A pair's failures are forgotten this long after its last one.
pub const FORGET_AFTER: Duration = Duration::from_secs(3600);
/// Failures an hour for one user name, from all addresses together.
pub const PER_NAME_PER_HOUR: u32 = 300;
/// Failures a minute from one client address, whatever names it tries.
pub const PER_ADDRESS_PER_MINUTE: u32 = 30;
/// Entries a table keeps at most (names are the caller's to choose).
pub const MAX_KEYS: usize = 10_000;

/// A table's key: 16 bytes of the SHA-256 of what it counts.
type Key = [u8; 16];

fn key_of(parts: &[&str]) -> Key {
    use sha2::Digest;
    let mut hasher = sha2::Sha256::new();
    for part in parts {
        hasher.update((part.len() as u64).to_le_bytes());
        hasher.update(part.as_bytes());
    }
    let digest = hasher.finalize();
    let mut key = [0; 16];
    key.copy_from_slice(&digest[..16]);
    key
}

/// A (name, address) pair's failures and the wait they impose.
#[derive(Clone, Copy)]
struct Backoff {
    failures: u32,
    last: Instant,
    until: Option<Instant>,
}

/// Failures in a fixed window (an hour for a name, a minute for an address).
#[derive(Clone, Copy)]
struct Window {
    started: Instant,
    failures: u32,
}

impl Backoff {
    fn touched(&self) -> Instant {
        self.last
    }

    fn stale(&self, now: Instant) -> bool {
        now.saturating_duration_since(self.last) >= FORGET_AFTER && self.until.is_none_or(|u| u <= now)
    }
}

/// A window's length, carried by its table.
struct Windowed {
    length: Duration,
    limit: u32,
    entries: HashMap<Key, Window>,
}

impl Windowed {
    fn new(length: Duration, limit: u32) -> Windowed {
        Windowed { length, limit, entries: HashMap::new() }
    }

    /// How long until `key` may fail again, if it is at its limit now.
    fn wait(&self, key: &Key, now: Instant) -> Option<Duration> {
        let window = self.entries.get(key)?;
        let ends = window.started + self.length;
        (window.failures >= self.limit && ends > now).then(|| ends - now)
    }

    fn fail(&mut self, key: Key, now: Instant) {
        let length = self.length;
        let stale = |w: &Window| now.saturating_duration_since(w.started) >= length;
        make_room(&mut self.entries, &key, |w| stale(w), |w| w.started);
        let window = self.entries.entry(key).or_insert(Window { started: now, failures: 0 });
        if stale(window) {
            *window = Window { started: now, failures: 0 };
        }
        window.failures = window.failures.saturating_add(1);
    }

    fn forgive(&mut self, key: &Key) {
        if let Some(window) = self.entries.get_mut(key) {
            window.failures = window.failures.saturating_sub(1);
        }
    }
}

/// Before `key` is inserted into a table at its bound: the stale entries go, and if none was, the
/// longest untouched one.
fn make_room<V>(entries: &mut HashMap<Key, V>, key: &Key, stale: impl Fn(&V) -> bool, touched: impl Fn(&V) -> Instant) {
    if entries.len() < MAX_KEYS || entries.contains_key(key) {
        return;
    }
    entries.retain(|_, v| !stale(v));
    if entries.len() >= MAX_KEYS
        && let Some(oldest) = entries.iter().min_by_key(|(_, v)| touched(v)).map(|(k, _)| *k)
    {
        entries.remove(&oldest);
    }
}

struct Tables {
    pairs: HashMap<Key, Backoff>,
    names: Windowed,
    addresses: Windowed,
}

pub struct SignInThrottle {
    tables: Mutex<Tables>,
}

impl Default for SignInThrottle {
    fn default() -> SignInThrottle {
        SignInThrottle {
            tables: Mutex::new(Tables {
                pairs: HashMap::new(),
                names: Windowed::new(Duration::from_secs(3600), PER_NAME_PER_HOUR),
                addresses: Windowed::new(Duration::from_secs(60), PER_ADDRESS_PER_MINUTE),
            }),
        }
    }
}

/// An attempt let through, counted as a failure until [`Attempt::succeeded`] says otherwise; a
/// failed one, dropped, starts its pair's back-off from the moment it is answered (a slow password
/// check does not eat into the wait).
#[must_use]
pub struct Attempt<'a> {
    throttle: &'a SignInThrottle,
    pair: Key,
    name: Key,
    address: Option<Key>,
    /// When it was let through, on the throttle's clock, and on the process's.
    admitted: Instant,
    admitted_real: Instant,
    succeeded: bool,
}

impl Attempt<'_> {
    /// The password was right: this pair's failures are forgotten, and this attempt is not counted
    /// against the name or the address.
    pub fn succeeded(mut self) {
        self.succeeded = true;
        let mut tables = self.throttle.lock();
        tables.pairs.remove(&self.pair);
        tables.names.forgive(&self.name);
        if let Some(address) = &self.address {
            tables.addresses.forgive(address);
        }
    }
}

impl Drop for Attempt<'_> {
    fn drop(&mut self) {
        if self.succeeded {
            return;
        }
        let answered = self.admitted + self.admitted_real.elapsed();
        let mut tables = self.throttle.lock();
        if let Some(backoff) = tables.pairs.get_mut(&self.pair) {
            backoff.last = backoff.last.max(answered);
            if let Some(wait) = backoff_after(backoff.failures) {
                backoff.until = backoff.until.max(Some(answered + wait));
            }
        }
    }
}

/// The wait after `failures` failures of one pair (none before [`FREE_FAILURES`]).
fn backoff_after(failures: u32) -> Option<Duration> {
    let doublings = failures.checked_sub(FREE_FAILURES)?;
    let wait = Duration::from_secs(1u64.checked_shl(doublings.min(32)).unwrap_or(u64::MAX));
    Some(wait.min(MAX_BACKOFF))
}

fn too_busy(why: String, wait: Duration) -> ApiError {
    // Whole seconds, rounded up: a client that waits as told is let in.
    let seconds = wait.as_secs() + u64::from(wait.subsec_nanos() > 0);
    let seconds = seconds.max(1);
    ApiError::TooBusy { detail: format!("{why}: try again in {seconds} s"), retry_after_s: seconds }
}

impl SignInThrottle {
    fn lock(&self) -> std::sync::MutexGuard<'_, Tables> {
        // The tables are counters: a panic elsewhere cannot leave them inconsistent.
        self.tables.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Lets an attempt to sign in as `user` from `address` through (counted as a failure until it
    /// succeeds), or refuses it with a 429 saying how long to wait. `signed_in_as_user`: the
    /// client already has a valid session of that user, so the name's own ceiling (which a
    /// distributed guesser may have reached) does not stop it.
    pub fn attempt(&self, user: &str, address: Option<&str>, signed_in_as_user: bool) -> Result<Attempt<'_>, ApiError> {
        self.attempt_at(user, address, signed_in_as_user, Instant::now())
    }

    fn attempt_at(
        &self,
        user: &str,
        address: Option<&str>,
        signed_in_as_user: bool,
        now: Instant,
    ) -> Result<Attempt<'_>, ApiError> {
        let shown = crate::coalesce::truncated(user, 64);
        let pair = key_of(&[user, address.unwrap_or("")]);
        let name = key_of(&[user]);
        let address_key = address.map(|a| key_of(&[a]));
        let mut tables = self.lock();
        if let Some(until) = tables.pairs.get(&pair).and_then(|b| b.until)
            && until > now
        {
            let from = address.map(|a| format!(" from {a}")).unwrap_or_default();
            return Err(too_busy(format!("too many failed sign-ins for {shown:?}{from}"), until - now));
        }
        if !signed_in_as_user && let Some(wait) = tables.names.wait(&name, now) {
            let why = format!("too many failed sign-ins for {shown:?} this hour ({PER_NAME_PER_HOUR})");
            return Err(too_busy(why, wait));
        }
        if let (Some(key), Some(address)) = (&address_key, address)
            && let Some(wait) = tables.addresses.wait(key, now)
        {
            return Err(too_busy(format!("too many failed sign-ins from {address}"), wait));
        }
        // Counted now, before the password is checked: guesses sent in parallel count too.
        make_room(&mut tables.pairs, &pair, |b| b.stale(now), Backoff::touched);
        let backoff = tables.pairs.entry(pair).or_insert(Backoff { failures: 0, last: now, until: None });
        if backoff.stale(now) {
            *backoff = Backoff { failures: 0, last: now, until: None };
        }
        backoff.failures = backoff.failures.saturating_add(1);
        backoff.last = now;
        backoff.until = backoff_after(backoff.failures).map(|wait| now + wait);
        tables.names.fail(name, now);
        if let Some(key) = address_key {
            tables.addresses.fail(key, now);
        }
        drop(tables);
        let admitted_real = Instant::now();
        Ok(Attempt { throttle: self, pair, name, address: address_key, admitted: now, admitted_real, succeeded: false })
    }

    #[cfg(test)]
    fn sizes(&self) -> (usize, usize, usize) {
        let tables = self.lock();
        (tables.pairs.len(), tables.names.entries.len(), tables.addresses.entries.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn retry_after(e: &ApiError) -> u64 {
        match e {
            ApiError::TooBusy { retry_after_s, .. } => *retry_after_s,
            other => panic!("not a 429: {other:?}"),
        }
    }

    #[test]
    fn a_pair_backs_off_exponentially_after_five_failures_up_to_the_cap() {
        let throttle = SignInThrottle::default();
        let mut now = Instant::now();
        for _ in 0..FREE_FAILURES - 1 {
            let _ = throttle.attempt_at("alice", Some("10.0.0.1"), false, now).expect("free");
        }
        // The fifth failure starts the back-off: 1 s, then 2, 4, ... up to 15 min.
        let _ = throttle.attempt_at("alice", Some("10.0.0.1"), false, now).expect("free");
        let mut expected: u64 = 1;
        for _ in 0..20 {
            let refused = throttle.attempt_at("alice", Some("10.0.0.1"), false, now).err().expect("waits");
            // Counted from the answer, a few microseconds after `now` here: rounded up, a second more.
            let retry = retry_after(&refused);
            assert!((expected.min(900)..=expected.min(900) + 1).contains(&retry), "{retry} after {expected}");
            let early = now + Duration::from_secs(expected.min(900)) - Duration::from_millis(1);
            assert!(throttle.attempt_at("alice", Some("10.0.0.1"), false, early).is_err(), "not before");
            now += Duration::from_secs(retry);
            let _ = throttle.attempt_at("alice", Some("10.0.0.1"), false, now).expect("after the wait");
            expected *= 2;
        }
    }

    #[test]
    fn a_guesser_elsewhere_never_delays_the_owner_and_success_forgets() {
        let throttle = SignInThrottle::default();
        let now = Instant::now();
        for _ in 0..30 {
            let _ = throttle.attempt_at("admin", Some("10.0.0.66"), false, now);
        }
        assert!(throttle.attempt_at("admin", Some("10.0.0.66"), false, now).is_err());
        throttle.attempt_at("admin", Some("127.0.0.1"), false, now).expect("the owner").succeeded();
        // Four wrong then a right one: no back-off starts.
        for _ in 0..4 {
            let _ = throttle.attempt_at("bob", Some("10.0.0.2"), false, now).expect("free");
        }
        throttle.attempt_at("bob", Some("10.0.0.2"), false, now).expect("right").succeeded();
        for _ in 0..4 {
            let _ = throttle.attempt_at("bob", Some("10.0.0.2"), false, now).expect("forgotten");
        }
    }

    #[test]
    fn a_name_guessed_from_everywhere_hits_its_hourly_ceiling_but_its_session_does_not() {
        let throttle = SignInThrottle::default();
        let now = Instant::now();
        for i in 0..PER_NAME_PER_HOUR {
            let _ = throttle.attempt_at("carol", Some(&format!("10.1.{}.{}", i / 256, i % 256)), false, now);
        }
        let refused = throttle.attempt_at("carol", Some("192.0.2.1"), false, now).err().expect("ceiling");
        assert!((3590..=3600).contains(&retry_after(&refused)), "{refused:?}");
        throttle.attempt_at("carol", Some("192.0.2.1"), true, now).expect("her own session").succeeded();
        let later = now + Duration::from_secs(3601);
        let _ = throttle.attempt_at("carol", Some("192.0.2.1"), false, later).expect("a new hour");
    }

    #[test]
    fn an_address_is_refused_past_its_quota_whatever_names_it_tries() {
        let throttle = SignInThrottle::default();
        let now = Instant::now();
        for i in 0..PER_ADDRESS_PER_MINUTE {
            let _ = throttle.attempt_at(&format!("user{i}"), Some("10.0.0.9"), false, now).expect("under");
        }
        assert!(throttle.attempt_at("someone-else", Some("10.0.0.9"), false, now).is_err());
        let _ = throttle.attempt_at("someone-else", Some("10.0.0.8"), false, now).expect("another address");
    }

    #[test]
    fn a_flood_of_huge_names_keeps_bounded_tables_of_fixed_size_keys() {
        let throttle = SignInThrottle::default();
        let huge = "n".repeat(1 << 20);
        let now = Instant::now();
        for i in 0..(MAX_KEYS + 500) {
            let name = if i % 1000 == 0 { format!("{i}{huge}") } else { format!("{i}{}", &huge[..4096]) };
            let _ = throttle.attempt_at(&name, Some(&format!("10.{}.{}.1", i / 256, i % 256)), false, now);
        }
        let (pairs, names, addresses) = throttle.sizes();
        assert!(pairs <= MAX_KEYS && names <= MAX_KEYS && addresses <= MAX_KEYS, "{pairs} {names} {addresses}");
        // The owner still gets in, and a refusal quotes a name cut short.
        throttle.attempt_at("admin", Some("127.0.0.1"), false, now).expect("the owner").succeeded();
        let refused = (0..20).find_map(|_| throttle.attempt_at(&huge, None, false, now).err()).expect("refused");
        assert!(format!("{refused:?}").len() < 1024);
    }
}
