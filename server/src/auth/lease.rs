//! One operator per rig: a lease held by one user, renewed by each of their actuating requests (or
//! the console's heartbeat) and lapsing after a silence (30 s unless `--lease-timeout-s`).
//!
//! Actuating requests (a realtime launch, gains, stop, clear-trip) call [`Leases::claim`]: a free
//! rig is taken for the caller, their own lease is renewed, anyone else's is a 409 naming the
//! holder. E-STOP never asks. An admin may take a lease over (`POST /rigs/{rig}/lease` with
//! `take_over`), which the audit log records.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{Principal, PrincipalId, Role};
use crate::error::ApiError;

/// A rig's lease as the API shows it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct LeaseView {
    pub rig: String,
    /// Who holds it: a user name, or `token:NAME`.
    pub holder: String,
    /// `console` (renewed by a console's heartbeat) or `request` (by the holder's requests).
    pub kind: LeaseKind,
    /// When it was taken (RFC 3339).
    pub since: String,
    /// Seconds until it lapses unless renewed.
    pub expires_in_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum LeaseKind {
    Console,
    Request,
}

#[derive(Debug, Clone)]
struct Lease {
    holder: String,
    /// Who holds it: names are for showing (two tokens may share one).
    holder_id: PrincipalId,
    kind: LeaseKind,
    since: String,
    renewed: Instant,
}

/// The leases of every rig.
pub struct Leases {
    timeout: Duration,
    held: Mutex<HashMap<String, Lease>>,
}

/// What [`Leases::take_over`] did.
pub struct TakeOver {
    pub lease: LeaseView,
    /// The holder it was taken from, if somebody else held it.
    pub from: Option<String>,
}

impl Leases {
    pub fn new(timeout: Duration) -> Leases {
        Leases { timeout, held: Mutex::new(HashMap::new()) }
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    fn view(&self, rig: &str, lease: &Lease, now: Instant) -> LeaseView {
        let left = self.timeout.saturating_sub(now.duration_since(lease.renewed));
        LeaseView {
            rig: rig.to_string(),
            holder: lease.holder.clone(),
            kind: lease.kind,
            since: lease.since.clone(),
            expires_in_s: left.as_secs_f64(),
        }
    }

    fn live<'a>(&self, held: &'a mut HashMap<String, Lease>, rig: &str, now: Instant) -> Option<&'a mut Lease> {
        if held.get(rig).is_some_and(|l| now.duration_since(l.renewed) >= self.timeout) {
            held.remove(rig);
        }
        held.get_mut(rig)
    }

    /// The rig's lease, if anybody holds it.
    pub fn current(&self, rig: &str) -> Option<LeaseView> {
        let now = Instant::now();
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        let lease = self.live(&mut held, rig, now)?.clone();
        Some(self.view(rig, &lease, now))
    }

    /// Takes the rig for `who` if nobody holds it, renews it if they do; 409 naming the holder if
    /// somebody else does. A console claim keeps the kind `console` until released.
    pub fn claim(&self, rig: &str, who: &Principal, kind: LeaseKind) -> Result<LeaseView, ApiError> {
        let now = Instant::now();
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        match self.live(&mut held, rig, now) {
            Some(lease) if lease.holder_id == who.id => {
                lease.renewed = now;
                if kind == LeaseKind::Console {
                    lease.kind = LeaseKind::Console;
                }
                let lease = lease.clone();
                Ok(self.view(rig, &lease, now))
            }
            Some(lease) => {
                let holder = lease.holder.clone();
                let left = self.timeout.saturating_sub(now.duration_since(lease.renewed));
                Err(ApiError::Held {
                    detail: format!(
                        "rig {rig} is controlled by {holder} (their lease lapses {:.0} s after their last request \
                         unless renewed); ask them to release it{}",
                        left.as_secs_f64().ceil(),
                        if who.role >= Role::Admin { ", or take it over" } else { ", or an admin to take it over" }
                    ),
                    holder,
                })
            }
            None => {
                let lease = Lease {
                    holder: who.name.clone(),
                    holder_id: who.id,
                    kind,
                    since: crate::archive::now(),
                    renewed: now,
                };
                held.insert(rig.to_string(), lease.clone());
                Ok(self.view(rig, &lease, now))
            }
        }
    }

    /// An admin takes the rig whoever holds it.
    pub fn take_over(&self, rig: &str, who: &Principal) -> TakeOver {
        let now = Instant::now();
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        let from = self.live(&mut held, rig, now).filter(|l| l.holder_id != who.id).map(|l| l.holder.clone());
        let lease = Lease {
            holder: who.name.clone(),
            holder_id: who.id,
            kind: LeaseKind::Console,
            since: crate::archive::now(),
            renewed: now,
        };
        held.insert(rig.to_string(), lease.clone());
        TakeOver { lease: self.view(rig, &lease, now), from }
    }

    /// Gives the rig back if `who` holds it (and only then); whether it did. An admin who resumes
    /// somebody else's queue hands the rig to it this way.
    pub fn release_own(&self, rig: &str, who: &Principal) -> bool {
        let now = Instant::now();
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        if self.live(&mut held, rig, now).is_some_and(|l| l.holder_id == who.id) {
            held.remove(rig);
            return true;
        }
        false
    }

    /// Gives the rig back: the holder may, and an admin may release anybody's. Whether a lease was
    /// released.
    pub fn release(&self, rig: &str, who: &Principal) -> Result<bool, ApiError> {
        let now = Instant::now();
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        match self.live(&mut held, rig, now) {
            None => Ok(false),
            Some(lease) if lease.holder_id == who.id || who.role >= Role::Admin => {
                held.remove(rig);
                Ok(true)
            }
            Some(lease) => Err(ApiError::Held {
                detail: format!("rig {rig} is controlled by {}, not by you", lease.holder),
                holder: lease.holder.clone(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auth::Via;

    fn user(name: &str, role: Role) -> Principal {
        let id = PrincipalId::User(name.bytes().map(i64::from).sum());
        Principal { name: name.into(), role, via: Via::Token, id, token_id: None }
    }

    #[test]
    fn two_tokens_of_one_name_are_two_holders() {
        let leases = Leases::new(Duration::from_secs(30));
        let token = |id| Principal {
            name: "token:lab".into(),
            role: Role::Operator,
            via: Via::Token,
            id: PrincipalId::Token(id),
            token_id: Some(id),
        };
        leases.claim("sim", &token(1), LeaseKind::Request).unwrap();
        assert!(matches!(leases.claim("sim", &token(2), LeaseKind::Request), Err(ApiError::Held { .. })));
        assert!(leases.release("sim", &token(2)).is_err(), "nor may it release the other's");
        assert!(leases.claim("sim", &token(1), LeaseKind::Request).is_ok());
    }

    #[test]
    fn one_holder_at_a_time_until_the_lease_lapses() {
        let leases = Leases::new(Duration::from_millis(200));
        let (alice, bob) = (user("alice", Role::Operator), user("bob", Role::Operator));
        assert_eq!(leases.claim("sim", &alice, LeaseKind::Request).unwrap().holder, "alice");
        assert!(leases.claim("sim", &alice, LeaseKind::Request).is_ok(), "the holder renews");
        match leases.claim("sim", &bob, LeaseKind::Request) {
            Err(ApiError::Held { holder, .. }) => assert_eq!(holder, "alice"),
            other => panic!("bob got {other:?}"),
        }
        assert!(leases.claim("other-rig", &bob, LeaseKind::Request).is_ok(), "leases are per rig");
        std::thread::sleep(Duration::from_millis(250));
        assert!(leases.current("sim").is_none(), "lapsed after the silence");
        assert_eq!(leases.claim("sim", &bob, LeaseKind::Request).unwrap().holder, "bob");
    }

    #[test]
    fn only_the_holder_or_an_admin_releases_and_an_admin_takes_over() {
        let leases = Leases::new(Duration::from_secs(30));
        let (alice, bob, root) =
            (user("alice", Role::Operator), user("bob", Role::Operator), user("root", Role::Admin));
        leases.claim("sim", &alice, LeaseKind::Console).unwrap();
        assert!(leases.release("sim", &bob).is_err());
        let taken = leases.take_over("sim", &root);
        assert_eq!((taken.lease.holder.as_str(), taken.from.as_deref()), ("root", Some("alice")));
        assert!(leases.release("sim", &root).unwrap());
        assert!(!leases.release("sim", &root).unwrap(), "nothing left to release");
    }
}
