//! Authority as it is when a deferred action acts, not as it was when it was asked for: a queued
//! launch runs as its owner only if the owner's account, and the token it was queued with, may
//! still launch now.

use super::{Accounts, PrincipalId, Role, now_ts};

/// Who queued an action, as the queue keeps it.
#[derive(Debug, Clone)]
pub struct Owner {
    pub name: String,
    pub id: PrincipalId,
    /// The token it was queued with, if it came with one.
    pub token_id: Option<i64>,
    /// The role it had then: the most it acts with later.
    pub role: Role,
}

impl Accounts {
    /// The role `owner` may act with now, at most the role it had when it queued the action; or
    /// why it may not act at all: its user disabled, deleted or demoted since, or the token it
    /// queued with revoked or expired. Owners archived before principals had ids are looked up by
    /// name (`token:NAME`: any live token of that name).
    pub async fn authority_now(&self, owner: &Owner) -> sqlx::Result<Result<Role, String>> {
        let mut role = owner.role;
        if let Some(token_id) = owner.token_id {
            let row: Option<(String, String)> = sqlx::query_as(
                "SELECT name, role FROM api_tokens WHERE id = $1 AND revoked_at IS NULL
                 AND (expires_at IS NULL OR expires_at > $2)",
            )
            .bind(token_id)
            .bind(now_ts())
            .fetch_optional(&self.pool)
            .await?;
            match row.and_then(|(_, r)| Role::parse(&r)) {
                Some(token_role) => role = role.min(token_role),
                None => return Ok(Err(format!("the token {} queued it with was revoked or has expired", owner.name))),
            }
        }
        let user = match owner.id {
            PrincipalId::User(id) => self.user_by_id(id).await?,
            PrincipalId::Token(_) => return Ok(Ok(role)),
            PrincipalId::Legacy => match owner.name.strip_prefix("token:") {
                Some(token) => return self.legacy_token_authority(token, role).await,
                None => self.user_by_name(&owner.name).await?,
            },
        };
        let name = &owner.name;
        Ok(match user {
            None => Err(format!("user {name:?} no longer exists")),
            Some(user) if user.disabled => Err(format!("user {name:?} is disabled")),
            Some(user) => Ok(user.role.min(role)),
        })
    }

    async fn legacy_token_authority(&self, token: &str, queued_role: Role) -> sqlx::Result<Result<Role, String>> {
        let roles: Vec<String> = sqlx::query_scalar(
            "SELECT role FROM api_tokens WHERE name = $1 AND owner IS NULL AND revoked_at IS NULL
             AND (expires_at IS NULL OR expires_at > $2)",
        )
        .bind(token)
        .bind(now_ts())
        .fetch_all(&self.pool)
        .await?;
        let best = roles.iter().filter_map(|r| Role::parse(r)).max();
        Ok(match best {
            Some(role) => Ok(role.min(queued_role)),
            None => Err(format!("token {token:?} was revoked or has expired")),
        })
    }
}
