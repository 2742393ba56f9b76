//! Who may touch the rig: accounts with roles, API tokens for scripts, one-time sign-in codes, and
//! the principal every `/api/v1` request acts as.
//!
//! Passwords are argon2id PHC strings; tokens and sign-in codes are 256-bit secrets from the OS,
//! stored only as SHA-256 (they are random, so a fast hash is enough). The submodules: `policy` (which
//! role each route needs, the one table the guard and the OpenAPI document read), `guard` (the
//! middleware that enforces it, checks Host and Origin, and writes the audit log), `audit`, `lease`
//! (one operator per rig) and `routes` (sessions, users, tokens, audit, leases).

pub mod audit;
pub mod authority;
pub mod guard;
pub mod lease;
pub mod policy;
pub mod routes;
pub mod throttle;

use crate::db::Pool;
use argon2::{Argon2, PasswordHasher, PasswordVerifier};
use serde::{Deserialize, Serialize};
use sha2::Digest;
use sqlx::Row;

use crate::error::ApiError;

/// The session key holding the signed-in user's id.
pub const SESSION_USER_ID: &str = "user_id";
/// The session key saying the session was signed in by a one-time link (its user may then set a
/// password without the current one: the way back for a user who lost theirs).
pub const SESSION_BY_LINK: &str = "by_link";

/// What a user or token may do; each role may do everything the ones before it may.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, utoipa::ToSchema, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads everything, watches live, and presses E-STOP (a safety stop is never gated by role).
    Viewer,
    /// Launches, changes gains, stops, clears trips, edits runs' notes and tags, holds a rig's lease.
    Operator,
    /// Users, tokens, the audit log, rig parameters, taking over a lease.
    Admin,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "viewer" => Some(Role::Viewer),
            "operator" => Some(Role::Operator),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

/// How a request proved who it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Via {
    Session,
    Token,
}

/// Who a request acts as: a signed-in user, or an API token (named `token:NAME` unless a user
/// created it, when it acts as that user with at most the token's role).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Principal {
    /// For display and the audit log; two tokens may share one. Identity is [`Principal::id`].
    pub name: String,
    pub role: Role,
    pub via: Via,
    #[serde(skip)]
    pub id: PrincipalId,
    /// The token the request came with, if any (a user's token acts as the user, but revoking it
    /// still ends what it queued).
    #[serde(skip)]
    pub token_id: Option<i64>,
}

/// Who a principal is, by id: leases, queue items and live seats belong to one, so two tokens of
/// one name, or a token named like a user, never share them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub enum PrincipalId {
    User(i64),
    Token(i64),
    /// Nobody: a queue item archived before principals had ids acts by its owner's name.
    #[default]
    Legacy,
}

/// The principal the guard put in the request (a 401 if it did not, which the policy prevents).
pub struct Caller(pub Principal);

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut axum::http::request::Parts, _state: &S) -> Result<Caller, ApiError> {
        parts
            .extensions
            .get::<Principal>()
            .cloned()
            .map(Caller)
            .ok_or_else(|| ApiError::Unauthorized("sign in, or send Authorization: Bearer <token>".into()))
    }
}

/// A user as the API shows it (never the password hash).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct User {
    pub id: i64,
    pub name: String,
    pub role: Role,
    pub disabled: bool,
    /// Whether a password is set (the first admin signs in with a one-time code until one is).
    pub has_password: bool,
    pub created_at: String,
}

/// An API token as the API lists it (never the secret).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct TokenInfo {
    pub id: i64,
    pub name: String,
    pub role: Role,
    /// The user it acts as (never above their role); null when it acts as `token:NAME`.
    pub owner: Option<String>,
    /// Who made it: the user (or token principal) that called `POST /tokens`; null when made on
    /// the command line.
    pub created_by: Option<String>,
    pub created_at: String,
    pub expires_at: Option<String>,
    pub last_used_at: Option<String>,
    pub revoked_at: Option<String>,
}

/// Errors of account administration (the command line and the admin API share them).
#[derive(Debug, thiserror::Error)]
pub enum AccountError {
    #[error("user name {0:?} must be 1 to 64 letters, digits, '.', '_' or '-'")]
    BadName(String),
    #[error("a password must have at least 8 characters")]
    WeakPassword,
    #[error("there is already a user named {0:?}")]
    Exists(String),
    #[error("no user named {0:?}")]
    NoSuchUser(String),
    #[error("token name must be 1 to 64 characters")]
    BadTokenName,
    #[error("expires_days must be 1..=3650")]
    BadExpiry,
    #[error("user {0:?} is disabled")]
    Disabled(String),
    #[error("the last admin cannot be demoted or disabled")]
    LastAdmin,
    #[error("hashing the password failed: {0}")]
    Hash(String),
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

impl From<AccountError> for ApiError {
    fn from(e: AccountError) -> ApiError {
        match e {
            AccountError::Db(e) => ApiError::from(e),
            AccountError::Hash(e) => ApiError::Internal(anyhow::anyhow!("hashing a password: {e}")),
            AccountError::Exists(_) | AccountError::LastAdmin | AccountError::Disabled(_) => {
                ApiError::Conflict { detail: e.to_string(), running_run: None }
            }
            AccountError::NoSuchUser(name) => ApiError::invalid(format!("no user named {name:?}"), Some("user".into())),
            AccountError::BadName(_) => ApiError::invalid(e.to_string(), Some("name".into())),
            AccountError::WeakPassword => ApiError::invalid(e.to_string(), Some("password".into())),
            AccountError::BadTokenName => ApiError::invalid(e.to_string(), Some("name".into())),
            AccountError::BadExpiry => ApiError::invalid(e.to_string(), Some("expires_days".into())),
        }
    }
}

/// A time as the account tables store it: RFC 3339 in UTC to the second, always the same length,
/// so SQL compares them as text.
pub fn timestamp(at: time::OffsetDateTime) -> String {
    let at = at.to_offset(time::UtcOffset::UTC);
    format!(
        "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}Z",
        at.year(),
        u8::from(at.month()),
        at.day(),
        at.hour(),
        at.minute(),
        at.second()
    )
}

fn now_ts() -> String {
    timestamp(time::OffsetDateTime::now_utc())
}

/// A fresh 256-bit secret (`crate::secret`), as an account error when the OS cannot give one.
pub fn secret_hex() -> Result<String, AccountError> {
    crate::secret::secret_hex().map_err(|e| AccountError::Hash(e.to_string()))
}

fn sha256_hex(secret: &str) -> String {
    sha2::Sha256::digest(secret.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

/// An argon2id hash compared against when the user does not exist, so that a wrong name takes as
/// long as a wrong password.
static DUMMY_HASH: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    Argon2::default().hash_password(b"not anybody's password").map(|h| h.to_string()).unwrap_or_default()
});

fn valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len()) && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

fn hash_password(password: &str) -> Result<String, AccountError> {
    if password.chars().count() < 8 {
        return Err(AccountError::WeakPassword);
    }
    Argon2::default()
        .hash_password(password.as_bytes())
        .map(|h| h.to_string())
        .map_err(|e| AccountError::Hash(e.to_string()))
}

fn user_from(row: &crate::db::Row) -> User {
    User {
        id: row.get("id"),
        name: row.get("name"),
        role: Role::parse(row.get::<&str, _>("role")).unwrap_or(Role::Viewer),
        disabled: row.get::<i64, _>("disabled") != 0,
        has_password: row.get::<Option<String>, _>("password_hash").is_some(),
        created_at: row.get("created_at"),
    }
}

fn token_from(row: &crate::db::Row) -> TokenInfo {
    TokenInfo {
        id: row.get("id"),
        name: row.get("name"),
        role: Role::parse(row.get::<&str, _>("role")).unwrap_or(Role::Viewer),
        owner: row.get("owner"),
        created_by: row.get("created_by"),
        created_at: row.get("created_at"),
        expires_at: row.get("expires_at"),
        last_used_at: row.get("last_used_at"),
        revoked_at: row.get("revoked_at"),
    }
}

/// A change to a user (`PATCH /users/{name}`).
#[derive(Debug, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct UserChange {
    pub role: Option<Role>,
    /// At least 8 characters.
    #[schema(min_length = 8)]
    pub password: Option<String>,
    pub disabled: Option<bool>,
}

/// The account tables, on the archive's database.
#[derive(Clone)]
pub struct Accounts {
    pool: Pool,
    /// Note tokens' last use (off on the read-only rescue server, which writes nothing).
    bookkeeping: bool,
}

impl Accounts {
    pub fn new(pool: Pool) -> Accounts {
        Accounts { pool, bookkeeping: true }
    }

    /// The same accounts, but a token's use is not noted (`last_used_at`): for `--read-only`.
    pub fn without_bookkeeping(self) -> Accounts {
        Accounts { bookkeeping: false, ..self }
    }

    pub async fn user_count(&self) -> sqlx::Result<i64> {
        sqlx::query("SELECT COUNT(*) FROM users").fetch_one(&self.pool).await.map(|r| r.get(0))
    }

    /// Adds a user; without a password it can sign in only with a one-time code.
    pub async fn add_user(&self, name: &str, role: Role, password: Option<&str>) -> Result<User, AccountError> {
        if !valid_name(name) {
            return Err(AccountError::BadName(name.to_string()));
        }
        let hash = match password {
            Some(p) => Some(spawn_hash(p.to_string()).await?),
            None => None,
        };
        let row = sqlx::query(
            "INSERT INTO users (name, role, password_hash, created_at) VALUES ($1, $2, $3, $4)
             ON CONFLICT (name) DO NOTHING RETURNING *",
        )
        .bind(name)
        .bind(role.as_str())
        .bind(hash)
        .bind(now_ts())
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| user_from(&r)).ok_or_else(|| AccountError::Exists(name.to_string()))
    }

    pub async fn users(&self) -> sqlx::Result<Vec<User>> {
        let rows = sqlx::query("SELECT * FROM users ORDER BY name").fetch_all(&self.pool).await?;
        Ok(rows.iter().map(user_from).collect())
    }

    pub async fn user_by_id(&self, id: i64) -> sqlx::Result<Option<User>> {
        let row = sqlx::query("SELECT * FROM users WHERE id = $1").bind(id).fetch_optional(&self.pool).await?;
        Ok(row.as_ref().map(user_from))
    }

    pub async fn user_by_name(&self, name: &str) -> sqlx::Result<Option<User>> {
        let row = sqlx::query("SELECT * FROM users WHERE name = $1").bind(name).fetch_optional(&self.pool).await?;
        Ok(row.as_ref().map(user_from))
    }

    /// Changes a user's role, password or disabled flag; the last enabled admin stays one. A new
    /// password or a disable ends the user's sessions, but for the session `keep` (the caller's).
    pub async fn change_user(&self, name: &str, change: &UserChange, keep: Option<&str>) -> Result<User, AccountError> {
        let user = self.user_by_name(name).await?.ok_or_else(|| AccountError::NoSuchUser(name.to_string()))?;
        let demoted = change.role.is_some_and(|r| r != Role::Admin) || change.disabled == Some(true);
        if user.role == Role::Admin && !user.disabled && demoted {
            let admins: i64 = sqlx::query("SELECT COUNT(*) FROM users WHERE role = 'admin' AND disabled = 0")
                .fetch_one(&self.pool)
                .await?
                .get(0);
            if admins <= 1 {
                return Err(AccountError::LastAdmin);
            }
        }
        let hash = match &change.password {
            Some(p) => Some(spawn_hash(p.clone()).await?),
            None => None,
        };
        let row = sqlx::query(
            "UPDATE users SET role = COALESCE($1, role), password_hash = COALESCE($2, password_hash),
             disabled = COALESCE($3, disabled) WHERE id = $4 RETURNING *",
        )
        .bind(change.role.map(Role::as_str))
        .bind(hash)
        .bind(change.disabled.map(i64::from))
        .bind(user.id)
        .fetch_one(&self.pool)
        .await?;
        if change.password.is_some() || change.disabled == Some(true) {
            self.end_sessions(user.id, keep).await?;
        }
        Ok(user_from(&row))
    }

    /// Sets user `user_id`'s password and ends their sessions but `keep` (the one that set it).
    pub async fn set_password(&self, user_id: i64, password: &str, keep: Option<&str>) -> Result<User, AccountError> {
        let hash = spawn_hash(password.to_string()).await?;
        let row = sqlx::query("UPDATE users SET password_hash = $1 WHERE id = $2 RETURNING *")
            .bind(hash)
            .bind(user_id)
            .fetch_optional(&self.pool)
            .await?;
        let user = row.as_ref().map(user_from).ok_or_else(|| AccountError::NoSuchUser(format!("#{user_id}")))?;
        self.end_sessions(user_id, keep).await?;
        Ok(user)
    }

    /// Sets `name`'s password and ends every session of theirs (`muscle-lab user passwd`).
    pub async fn set_password_of(&self, name: &str, password: &str) -> Result<User, AccountError> {
        let user = self.user_by_name(name).await?.ok_or_else(|| AccountError::NoSuchUser(name.to_string()))?;
        self.set_password(user.id, password, None).await
    }

    /// Deletes every stored session signed in as `user_id` but the one whose id is `keep`; how
    /// many. The store (tower-sessions' SQLite store) keeps each session as a MessagePack record,
    /// read here; a record that does not decode is left to expire.
    pub async fn end_sessions(&self, user_id: i64, keep: Option<&str>) -> sqlx::Result<u64> {
        let table = crate::db::Engine::of(&self.pool).sessions_table();
        let rows =
            sqlx::query(sqlx::AssertSqlSafe(format!("SELECT id, data FROM {table}"))).fetch_all(&self.pool).await?;
        let mut ended = 0;
        for row in rows {
            let id: String = row.get("id");
            if keep == Some(id.as_str()) {
                continue;
            }
            let data: Vec<u8> = row.get("data");
            let Ok(record) = rmp_serde::from_slice::<tower_sessions::session::Record>(&data) else { continue };
            if record.data.get(SESSION_USER_ID).and_then(serde_json::Value::as_i64) == Some(user_id) {
                ended += sqlx::query(sqlx::AssertSqlSafe(format!("DELETE FROM {table} WHERE id = $1")))
                    .bind(&id)
                    .execute(&self.pool)
                    .await?
                    .rows_affected();
            }
        }
        Ok(ended)
    }

    /// The user if `password` is theirs (and they are not disabled). Takes as long for a name that
    /// does not exist.
    pub async fn check_password(&self, name: &str, password: &str) -> sqlx::Result<Option<User>> {
        let row = sqlx::query("SELECT * FROM users WHERE name = $1").bind(name).fetch_optional(&self.pool).await?;
        let stored = row.as_ref().and_then(|r| r.get::<Option<String>, _>("password_hash"));
        let hash = stored.clone().unwrap_or_else(|| DUMMY_HASH.clone());
        let password = password.to_string();
        let matches = tokio::task::spawn_blocking(move || {
            Argon2::default().verify_password(password.as_bytes(), hash.as_str()).is_ok()
        })
        .await
        .unwrap_or(false);
        let user = row.as_ref().map(user_from);
        Ok(user.filter(|u| matches && stored.is_some() && !u.disabled))
    }

    /// Creates an API token acting as `owner` (a user's name) or as `token:NAME`, made by
    /// `created_by` (None: on the command line); the secret is returned once and stored only as
    /// its hash.
    pub async fn create_token(
        &self,
        name: &str,
        role: Role,
        owner: Option<&str>,
        created_by: Option<&str>,
        expires_days: Option<u32>,
    ) -> Result<(TokenInfo, String), AccountError> {
        if name.trim().is_empty() || name.chars().count() > 64 {
            return Err(AccountError::BadTokenName);
        }
        if expires_days.is_some_and(|d| !(1..=3650).contains(&d)) {
            return Err(AccountError::BadExpiry);
        }
        if let Some(owner) = owner
            && self.user_by_name(owner).await?.is_none()
        {
            return Err(AccountError::NoSuchUser(owner.to_string()));
        }
        let secret = format!("mlt_{}", secret_hex()?);
        let expires_at =
            expires_days.map(|d| timestamp(time::OffsetDateTime::now_utc() + time::Duration::days(i64::from(d))));
        let row = sqlx::query(
            "INSERT INTO api_tokens (name, role, secret_sha256, owner, created_by, created_at, expires_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7) RETURNING *",
        )
        .bind(name)
        .bind(role.as_str())
        .bind(sha256_hex(&secret))
        .bind(owner)
        .bind(created_by)
        .bind(now_ts())
        .bind(expires_at)
        .fetch_one(&self.pool)
        .await?;
        Ok((token_from(&row), secret))
    }

    pub async fn tokens(&self) -> sqlx::Result<Vec<TokenInfo>> {
        let rows = sqlx::query("SELECT * FROM api_tokens ORDER BY id").fetch_all(&self.pool).await?;
        Ok(rows.iter().map(token_from).collect())
    }

    /// Revokes a token at once; `None` if there is no such token.
    pub async fn revoke_token(&self, id: i64) -> sqlx::Result<Option<TokenInfo>> {
        let row = sqlx::query("UPDATE api_tokens SET revoked_at = COALESCE(revoked_at, $1) WHERE id = $2 RETURNING *")
            .bind(now_ts())
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.as_ref().map(token_from))
    }

    /// Who a bearer token acts as, or why it is refused (401).
    pub async fn token_principal(&self, secret: &str) -> Result<Principal, ApiError> {
        let row = sqlx::query(
            "SELECT t.*, u.id AS owner_id, u.role AS owner_role, u.disabled AS owner_disabled FROM api_tokens t
             LEFT JOIN users u ON u.name = t.owner WHERE t.secret_sha256 = $1",
        )
        .bind(sha256_hex(secret))
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else {
            return Err(ApiError::Unauthorized("the bearer token is not one this server issued".into()));
        };
        let token = token_from(&row);
        let now = now_ts();
        if token.revoked_at.is_some() {
            return Err(ApiError::Unauthorized(format!("token {:?} was revoked", token.name)));
        }
        if token.expires_at.as_deref().is_some_and(|e| e <= now.as_str()) {
            return Err(ApiError::Unauthorized(format!("token {:?} has expired", token.name)));
        }
        let mut role = token.role;
        let mut id = PrincipalId::Token(token.id);
        let name = match &token.owner {
            Some(owner) => {
                // A user's token never outlives the user's own rights.
                if row.get::<Option<i64>, _>("owner_disabled").unwrap_or(1) != 0 {
                    return Err(ApiError::Unauthorized(format!("token {:?}: its user is disabled", token.name)));
                }
                let owner_role = row.get::<Option<String>, _>("owner_role").as_deref().and_then(Role::parse);
                role = role.min(owner_role.unwrap_or(Role::Viewer));
                if let Some(owner_id) = row.get::<Option<i64>, _>("owner_id") {
                    id = PrincipalId::User(owner_id);
                }
                owner.clone()
            }
            None => format!("token:{}", token.name),
        };
        // Last use to the minute: one write a minute per token, not one a request. Bookkeeping, so
        // it runs apart from the request: a full disk must not turn an E-STOP into a 500.
        let stale = token.last_used_at.as_deref().is_none_or(|t| t.get(..16) != now.get(..16));
        if stale && self.bookkeeping {
            let pool = self.pool.clone();
            tokio::spawn(async move {
                let touched =
                    sqlx::query("UPDATE api_tokens SET last_used_at = $1 WHERE id = $2").bind(&now).bind(token.id);
                if let Err(e) = touched.execute(&pool).await {
                    crate::coalesce::error("noting a token's last use failed", || e.to_string());
                }
            });
        }
        Ok(Principal { name, role, via: Via::Token, id, token_id: Some(token.id) })
    }

    /// A one-time sign-in code for `user_id`, valid for `ttl`.
    pub async fn create_sign_in_code(&self, user_id: i64, ttl: time::Duration) -> Result<String, AccountError> {
        let code = secret_hex()?;
        sqlx::query("INSERT INTO sign_in_codes (code_sha256, user_id, expires_at) VALUES ($1, $2, $3)")
            .bind(sha256_hex(&code))
            .bind(user_id)
            .bind(timestamp(time::OffsetDateTime::now_utc() + ttl))
            .execute(&self.pool)
            .await?;
        Ok(code)
    }

    /// A one-time sign-in code for the enabled user `name` (`muscle-lab sign-in-link`).
    pub async fn sign_in_code_for(&self, name: &str, ttl: time::Duration) -> Result<String, AccountError> {
        match self.user_by_name(name).await? {
            Some(user) if user.disabled => Err(AccountError::Disabled(name.to_string())),
            Some(user) => self.create_sign_in_code(user.id, ttl).await,
            None => Err(AccountError::NoSuchUser(name.to_string())),
        }
    }

    /// Uses up a sign-in code: the user it signs in, if it is valid, unused and unexpired.
    pub async fn redeem_sign_in_code(&self, code: &str) -> sqlx::Result<Option<User>> {
        let now = now_ts();
        let row = sqlx::query(
            "UPDATE sign_in_codes SET used_at = $1 WHERE code_sha256 = $2 AND used_at IS NULL AND expires_at > $3
             RETURNING user_id",
        )
        .bind(&now)
        .bind(sha256_hex(code))
        .bind(&now)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => Ok(self.user_by_id(row.get(0)).await?.filter(|u| !u.disabled)),
            None => Ok(None),
        }
    }
}

/// Where a browser may be sent after signing in (`/login?next=…`): a path on this server, else `/`.
/// `next` is parsed as a URL against this server's base (the `url` crate, which removes tabs and
/// newlines and reads a backslash as `/`, as browsers do), and accepted only if it stays on the same origin
/// and its path starts with one `/`; any control character or backslash refuses it outright. The
/// answer is the parsed path, query and fragment, so what a browser is sent to is what was checked.
pub fn local_path(next: Option<&str>) -> String {
    const HOME: &str = "/";
    let Some(next) = next else { return HOME.into() };
    let plain = next.len() <= 2048 && !next.chars().any(|c| c.is_control() || c == '\\');
    let one_slash = next.starts_with('/') && !next.starts_with("//");
    if !plain || !one_slash {
        return HOME.into();
    }
    let Ok(base) = url::Url::parse("http://this-server.invalid/") else { return HOME.into() };
    match base.join(next) {
        Ok(url) if url.origin() == base.origin() && url.path().starts_with('/') && !url.path().starts_with("//") => {
            url[url::Position::BeforePath..].to_string()
        }
        _ => HOME.into(),
    }
}

/// The session store: the archive's database (SQLite's table `tower_sessions`, PostgreSQL's
/// `tower_sessions.session`), through tower-sessions' own stores.
pub use crate::db::SessionStore;

pub fn session_store(native: &crate::db::Native) -> SessionStore {
    native.session_store()
}

/// How often [`watch_authority`] reads the epoch: a revocation reaches open sockets within it.
pub const AUTHORITY_POLL: std::time::Duration = std::time::Duration::from_millis(250);

/// Watches the authority epoch for as long as the server runs and bumps `changed` when it moves,
/// whoever moved it (this server, the command line, another server on the folder): open sockets
/// then check their sign-in again, within [`AUTHORITY_POLL`].
pub async fn watch_authority(pool: Pool, changed: std::sync::Arc<tokio::sync::watch::Sender<u64>>) {
    let mut seen: Option<i64> = None;
    let mut tick = tokio::time::interval(AUTHORITY_POLL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        match sqlx::query_scalar::<_, i64>("SELECT epoch FROM authority_epoch WHERE id = 1").fetch_one(&pool).await {
            Ok(epoch) if seen.is_some_and(|s| s != epoch) => {
                seen = Some(epoch);
                changed.send_modify(|e| *e += 1);
            }
            Ok(epoch) => seen = Some(epoch),
            Err(e) => crate::coalesce::error("reading the authority epoch failed", || e.to_string()),
        }
    }
}

/// The user a stored session is signed in as, read from the store now (a socket's [`Session`]
/// keeps what it loaded when it opened); `None` if the session ended or expired.
pub async fn session_user_now(
    native: &crate::db::Native,
    id: &tower_sessions::session::Id,
) -> sqlx::Result<Option<i64>> {
    use tower_sessions::SessionStore;
    let record =
        session_store(native).load(id).await.map_err(|e| sqlx::Error::Protocol(format!("session store: {e}")))?;
    Ok(record.and_then(|r| r.data.get(SESSION_USER_ID).and_then(serde_json::Value::as_i64)))
}

/// Sessions in memory, for the read-only rescue server (`--read-only`), which cannot write them
/// into the archive: sign-in works, and every session ends when that server stops. Expired ones are
/// dropped whenever a session is created (sign-ins are throttled, so the map stays small).
#[derive(Debug, Clone, Default)]
pub struct MemorySessions(
    std::sync::Arc<
        std::sync::Mutex<std::collections::HashMap<tower_sessions::session::Id, tower_sessions::session::Record>>,
    >,
);

impl MemorySessions {
    fn map(
        &self,
    ) -> std::sync::MutexGuard<
        '_,
        std::collections::HashMap<tower_sessions::session::Id, tower_sessions::session::Record>,
    > {
        // A panic while holding it leaves only session records: keep using them.
        self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

#[async_trait::async_trait]
impl tower_sessions::SessionStore for MemorySessions {
    async fn create(&self, record: &mut tower_sessions::session::Record) -> tower_sessions::session_store::Result<()> {
        let now = time::OffsetDateTime::now_utc();
        let mut map = self.map();
        map.retain(|_, r| r.expiry_date > now);
        while map.contains_key(&record.id) {
            record.id = tower_sessions::session::Id::default();
        }
        map.insert(record.id, record.clone());
        Ok(())
    }

    async fn save(&self, record: &tower_sessions::session::Record) -> tower_sessions::session_store::Result<()> {
        self.map().insert(record.id, record.clone());
        Ok(())
    }

    async fn load(
        &self,
        id: &tower_sessions::session::Id,
    ) -> tower_sessions::session_store::Result<Option<tower_sessions::session::Record>> {
        let now = time::OffsetDateTime::now_utc();
        Ok(self.map().get(id).filter(|r| r.expiry_date > now).cloned())
    }

    async fn delete(&self, id: &tower_sessions::session::Id) -> tower_sessions::session_store::Result<()> {
        self.map().remove(id);
        Ok(())
    }
}

/// Deletes expired sessions every hour, for as long as the server runs.
pub async fn delete_expired_sessions(native: crate::db::Native) {
    use tower_sessions::ExpiredDeletion;
    if let Err(e) = session_store(&native).continuously_delete_expired(std::time::Duration::from_secs(3600)).await {
        tracing::warn!("deleting expired sessions stopped: {e}");
    }
}

/// On a data folder with no users: creates `admin` (no password yet) and returns a one-time
/// sign-in link for them, valid 24 h.
pub async fn bootstrap_admin(accounts: &Accounts, base_url: &str) -> Result<Option<String>, AccountError> {
    if accounts.user_count().await? > 0 {
        return Ok(None);
    }
    let admin = accounts.add_user("admin", Role::Admin, None).await?;
    let code = accounts.create_sign_in_code(admin.id, time::Duration::hours(24)).await?;
    Ok(Some(format!("{base_url}/sign-in?code={code}")))
}

/// Argon2id is deliberately slow: off the async threads.
async fn spawn_hash(password: String) -> Result<String, AccountError> {
    tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| AccountError::Hash(e.to_string()))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_sort_as_text() {
        let a = time::Date::from_calendar_date(2026, time::Month::December, 16)
            .unwrap()
            .with_hms(9, 5, 3)
            .unwrap()
            .assume_utc();
        let b = a + time::Duration::seconds(7);
        assert_eq!(timestamp(a), "2026-12-16T09:05:03Z");
        assert!(timestamp(a) < timestamp(b));
    }

    #[test]
    fn only_same_origin_paths_are_where_a_sign_in_leads() {
        for evil in [
            "/\t/evil.example/x",
            "/\n/evil.example/x",
            "/\r/evil.example",
            "/\\evil.example",
            "\\\\evil.example",
            "//evil.example",
            "///evil.example",
            "https://evil.example/",
            "http:evil.example",
            "javascript:alert(1)",
            "evil.example",
            " /x",
            "",
        ] {
            assert_eq!(local_path(Some(evil)), "/", "{evil:?}");
        }
        assert_eq!(local_path(None), "/");
        assert_eq!(local_path(Some("/runs?x=1#top")), "/runs?x=1#top");
        assert_eq!(local_path(Some("/runs/../admin")), "/admin");
        assert_eq!(local_path(Some("/%2F%2Fevil.example")), "/%2F%2Fevil.example");
    }

    #[test]
    fn roles_are_ordered_by_what_they_may_do() {
        assert!(Role::Viewer < Role::Operator && Role::Operator < Role::Admin);
        assert_eq!(Role::parse("operator"), Some(Role::Operator));
        assert_eq!(Role::parse("root"), None);
    }

    #[test]
    fn passwords_hash_as_argon2id_and_verify() {
        let hash = hash_password("correct horse").unwrap();
        assert!(hash.starts_with("$argon2id$"), "{hash}");
        assert!(Argon2::default().verify_password(b"correct horse", hash.as_str()).is_ok());
        assert!(Argon2::default().verify_password(b"wrong horse", hash.as_str()).is_err());
        assert!(matches!(hash_password("short"), Err(AccountError::WeakPassword)));
    }
}
