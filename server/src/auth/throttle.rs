//! Password guessing, slowed: sign-in attempts are counted per user name and per client address
//! (governor's keyed token buckets), and past the quota a sign-in is a 429 with `Retry-After`
//! before any password is checked. The one-time links and API tokens are 256-bit secrets and need
//! no such limit.

use std::num::NonZeroU32;

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};

use crate::error::ApiError;

/// Attempts a minute (and in a burst) for one user name.
pub const PER_USER_PER_MINUTE: u32 = 10;
/// Attempts a minute (and in a burst) from one client address.
pub const PER_ADDRESS_PER_MINUTE: u32 = 30;
/// Keys kept before the idle ones are dropped (user names are the caller's to choose); past it
/// even after that, new names share one bucket, so memory is bounded whatever is sent.
pub const MAX_KEYS: usize = 10_000;

/// A limiter's key: 16 bytes of the SHA-256 of the name or address, so a 2 MiB user name costs
/// what a short one does.
type Key = [u8; 16];

/// The key that names and addresses share once a limiter holds [`MAX_KEYS`].
const OVERFLOW: Key = [0xff; 16];

fn key_of(text: &str) -> Key {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(text.as_bytes());
    let mut key = [0; 16];
    key.copy_from_slice(&digest[..16]);
    key
}

pub struct SignInThrottle {
    users: DefaultKeyedRateLimiter<Key>,
    addresses: DefaultKeyedRateLimiter<Key>,
    clock: DefaultClock,
}

fn per_minute(n: u32) -> Quota {
    Quota::per_minute(NonZeroU32::new(n).unwrap_or(NonZeroU32::MIN))
}

impl Default for SignInThrottle {
    fn default() -> SignInThrottle {
        SignInThrottle {
            users: RateLimiter::keyed(per_minute(PER_USER_PER_MINUTE)),
            addresses: RateLimiter::keyed(per_minute(PER_ADDRESS_PER_MINUTE)),
            clock: DefaultClock::default(),
        }
    }
}

impl SignInThrottle {
    /// Counts an attempt to sign in as `user` from `address`; a 429 once either is over its quota.
    pub fn attempt(&self, user: &str, address: Option<&str>) -> Result<(), ApiError> {
        for limiter in [&self.users, &self.addresses] {
            if limiter.len() > MAX_KEYS {
                limiter.retain_recent();
            }
        }
        let over = |limiter: &DefaultKeyedRateLimiter<Key>, text: &str| {
            // Still full after the idle keys went: a flood of names (or addresses) is under way,
            // and they all share one bucket until it is over.
            let key = if limiter.len() > MAX_KEYS { OVERFLOW } else { key_of(text) };
            limiter.check_key(&key).err().map(|n| n.wait_time_from(self.clock.now()))
        };
        let wait = over(&self.users, user)
            .map(|w| (w, format!("too many sign-in attempts for {:?}", crate::coalesce::truncated(user, 64))))
            .or_else(|| {
                let address = address?;
                over(&self.addresses, address).map(|w| (w, format!("too many sign-in attempts from {address}")))
            });
        match wait {
            None => Ok(()),
            Some((wait, why)) => Err(ApiError::TooBusy {
                detail: format!("{why}: try again in {} s", wait.as_secs() + 1),
                retry_after_s: wait.as_secs() + 1,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_user_name_is_refused_past_its_quota_and_others_are_not() {
        let throttle = SignInThrottle::default();
        for _ in 0..PER_USER_PER_MINUTE {
            assert!(throttle.attempt("alice", Some("10.0.0.1")).is_ok());
        }
        let refused = throttle.attempt("alice", Some("10.0.0.2")).unwrap_err();
        assert!(
            matches!(&refused, ApiError::TooBusy { retry_after_s, .. } if (1..=7).contains(retry_after_s)),
            "{refused:?}"
        );
        assert!(throttle.attempt("bob", Some("10.0.0.1")).is_ok());
    }

    #[test]
    fn a_flood_of_huge_names_keeps_a_bounded_table_of_fixed_size_keys() {
        let throttle = SignInThrottle::default();
        let huge = "n".repeat(1 << 20);
        for i in 0..(MAX_KEYS + 500) {
            // Each from its own address, so the per-address quota does not stop the flood first.
            let name = if i % 1000 == 0 { format!("{i}{huge}") } else { format!("{i}{}", &huge[..4096]) };
            let _ = throttle.attempt(&name, Some(&format!("10.{}.{}.1", i / 256, i % 256)));
        }
        assert!(throttle.users.len() <= MAX_KEYS + 2, "{}", throttle.users.len());
        // The refusal quotes the name cut short.
        let refused = (0..20).find_map(|_| throttle.attempt(&huge, None).err()).expect("refused at last");
        assert!(format!("{refused:?}").len() < 1024);
    }

    #[test]
    fn an_address_is_refused_past_its_quota_whatever_names_it_tries() {
        let throttle = SignInThrottle::default();
        for i in 0..PER_ADDRESS_PER_MINUTE {
            assert!(throttle.attempt(&format!("user{i}"), Some("10.0.0.9")).is_ok());
        }
        assert!(throttle.attempt("someone-else", Some("10.0.0.9")).is_err());
        assert!(throttle.attempt("someone-else", Some("10.0.0.8")).is_ok());
    }
}
