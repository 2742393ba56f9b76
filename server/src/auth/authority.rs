//! Authority as it is when a deferred action acts, not as it was when it was asked for: a queued
//! launch runs as its owner only if the owner's account (or token) may still launch now.

use super::{Accounts, Role, now_ts};

impl Accounts {
    /// The role principal `name` may act with now, at most `queued_role` (what it had when it queued
    /// the action); or why it may not act at all. A user's: disabled, deleted or demoted since. A
    /// token's own principal (`token:NAME`): no token of that name is live any more (revoked,
    /// expired).
    pub async fn authority_now(&self, name: &str, queued_role: Role) -> sqlx::Result<Result<Role, String>> {
        if let Some(token) = name.strip_prefix("token:") {
            let roles: Vec<String> = sqlx::query_scalar(
                "SELECT role FROM api_tokens WHERE name = ? AND owner IS NULL AND revoked_at IS NULL
                 AND (expires_at IS NULL OR expires_at > ?)",
            )
            .bind(token)
            .bind(now_ts())
            .fetch_all(&self.pool)
            .await?;
            let best = roles.iter().filter_map(|r| Role::parse(r)).max();
            return Ok(match best {
                Some(role) => Ok(role.min(queued_role)),
                None => Err(format!("token {token:?} was revoked or has expired")),
            });
        }
        Ok(match self.user_by_name(name).await? {
            None => Err(format!("user {name:?} no longer exists")),
            Some(user) if user.disabled => Err(format!("user {name:?} is disabled")),
            Some(user) => Ok(user.role.min(queued_role)),
        })
    }
}
