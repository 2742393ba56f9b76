//! The archive's database: SQLite (the default, a file in the data folder) or PostgreSQL (one
//! archive for a lab's many rig servers), behind one pool type, sqlx's `Any` driver.
//!
//! Every query elsewhere is written once, with `$1, $2, …` placeholders, which both engines read
//! (SQLite takes `$N` as parameter N). The few phrases the engines spell differently are
//! [`Engine`]'s methods; the schemas are `migrations/` (SQLite) and `migrations/postgres/`, one
//! file per version in each, held to the same tables and columns by `tests/tests/postgres.rs`.

use std::fmt::Write as _;
use std::path::Path;

use sqlx::any::{AnyArguments, AnyPoolOptions};
use sqlx::{Arguments, Encode, Type};

pub use sqlx::AnyPool as Pool;
pub use sqlx::any::{Any, AnyRow as Row};

/// Which database an archive lives in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    Sqlite,
    Postgres,
}

impl Engine {
    /// The engine of a connection URL: `postgres://` or `postgresql://` is PostgreSQL; anything
    /// else is refused.
    pub fn of_url(url: &str) -> Option<Engine> {
        let scheme = url.split_once(':')?.0;
        match scheme {
            "postgres" | "postgresql" => Some(Engine::Postgres),
            "sqlite" => Some(Engine::Sqlite),
            _ => None,
        }
    }

    /// The engine a pool talks to.
    pub fn of(pool: &Pool) -> Engine {
        Engine::of_url(pool.connect_options().database_url.as_str()).unwrap_or(Engine::Sqlite)
    }

    /// A condition: `column` (a JSON array of strings, stored as text) holds the string `param`.
    pub fn json_array_holds(self, column: &str, param: &str) -> String {
        match self {
            Engine::Sqlite => format!("EXISTS (SELECT 1 FROM json_each({column}) WHERE json_each.value = {param})"),
            Engine::Postgres => {
                format!("EXISTS (SELECT 1 FROM json_array_elements_text({column}::json) v WHERE v = {param})")
            }
        }
    }

    /// The number of elements of `column`, a JSON array stored as text, as an integer.
    pub fn json_array_length(self, column: &str) -> String {
        match self {
            Engine::Sqlite => format!("json_array_length({column})"),
            Engine::Postgres => format!("json_array_length({column}::json)"),
        }
    }

    /// The last element of `column`, a JSON array of integers stored as text, as an integer (NULL
    /// for an empty array).
    pub fn json_array_last_int(self, column: &str) -> String {
        match self {
            Engine::Sqlite => format!("json_extract({column}, '$[#-1]')"),
            Engine::Postgres => format!("(({column}::json) ->> (json_array_length({column}::json) - 1))::BIGINT"),
        }
    }

    /// A JSON array (text) of `expression` over the rows of `from` (a `FROM … ORDER BY …` tail).
    pub fn json_array_of(self, expression: &str, from_ordered: &str) -> String {
        match self {
            Engine::Sqlite => {
                format!("(SELECT json_group_array({expression}) FROM (SELECT {expression} {from_ordered}))")
            }
            Engine::Postgres => {
                format!("(SELECT COALESCE(json_agg(x)::text, '[]') FROM (SELECT {expression} AS x {from_ordered}) j)")
            }
        }
    }

    /// The table tower-sessions' store keeps sign-in sessions in.
    pub fn sessions_table(self) -> &'static str {
        match self {
            Engine::Sqlite => "tower_sessions",
            Engine::Postgres => "tower_sessions.session",
        }
    }

    /// A case-insensitive (for ASCII) `LIKE`, as SQLite's is.
    pub fn like(self) -> &'static str {
        match self {
            Engine::Sqlite => "LIKE",
            Engine::Postgres => "ILIKE",
        }
    }

    /// `text` (an RFC 3339 time) as something that compares by instant, whatever its offset or
    /// digits of seconds.
    pub fn instant(self, text: &str) -> String {
        match self {
            Engine::Sqlite => format!("julianday({text})"),
            Engine::Postgres => format!("({text})::timestamptz"),
        }
    }

    /// The byte length of a blob column.
    pub fn blob_length(self, column: &str) -> String {
        match self {
            Engine::Sqlite => format!("length({column})"),
            Engine::Postgres => format!("octet_length({column})"),
        }
    }

    /// A condition that is never true but makes the engine read the whole blob `column` (its
    /// overflow pages; PostgreSQL's TOAST), so that a damaged one fails the query.
    pub fn blob_read_fails(self, column: &str) -> String {
        match self {
            Engine::Sqlite => format!("substr({column}, -1) IS NULL"),
            Engine::Postgres => format!("md5({column}) IS NULL"),
        }
    }
}

/// A query whose text grows with its filters, numbering its placeholders `$1, $2, …` (sqlx's
/// `QueryBuilder` writes `?` for the `Any` driver, which PostgreSQL does not read).
pub struct Statement {
    sql: String,
    args: AnyArguments,
}

impl Statement {
    pub fn new(sql: impl Into<String>) -> Statement {
        Statement { sql: sql.into(), args: AnyArguments::default() }
    }

    pub fn push(&mut self, sql: &str) -> &mut Statement {
        self.sql.push_str(sql);
        self
    }

    /// Appends the next placeholder, bound to `value`.
    pub fn push_bind<T>(&mut self, value: T) -> &mut Statement
    where
        T: for<'q> Encode<'q, Any> + Type<Any>,
    {
        // Encoding into `Any`'s buffer only copies the value; it cannot fail for our types.
        let _ = self.args.add(value);
        let _ = write!(self.sql, "${}", self.args.len());
        self
    }

    /// The next placeholder's text (`$N`), bound to `value`, for a phrase built around it.
    pub fn bind<T>(&mut self, value: T) -> String
    where
        T: for<'q> Encode<'q, Any> + Type<Any>,
    {
        let _ = self.args.add(value);
        format!("${}", self.args.len())
    }

    pub fn build(self) -> sqlx::query::Query<'static, Any, AnyArguments> {
        sqlx::query_with(sqlx::AssertSqlSafe(self.sql), self.args)
    }
}

/// Where an archive lives, as `--database` names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// `archive.sqlite` in the data folder (no `--database`).
    Folder,
    /// A PostgreSQL database: `postgres://user@host:port/database`.
    Postgres(String),
}

impl Location {
    /// Reads `--database`: a PostgreSQL URL, or nothing for the data folder's SQLite file.
    pub fn parse(database: Option<&str>) -> Result<Location, String> {
        match database {
            None => Ok(Location::Folder),
            Some(url) => match Engine::of_url(url) {
                Some(Engine::Postgres) => Ok(Location::Postgres(url.to_string())),
                _ => Err(format!(
                    "--database takes a PostgreSQL URL (postgres://USER@HOST:PORT/DATABASE), not {:?}; without \
                     --database the archive is the data folder's SQLite file",
                    redacted(url)
                )),
            },
        }
    }

    /// How the archive is named in logs: a URL without its password.
    pub fn describe(&self, dir: &Path) -> String {
        match self {
            Location::Folder => dir.join("archive.sqlite").display().to_string(),
            Location::Postgres(url) => redacted(url),
        }
    }
}

/// `url` with any password replaced by `***`, for messages and logs.
pub fn redacted(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut parsed) if parsed.password().is_some() => {
            let _ = parsed.set_password(Some("***"));
            parsed.to_string()
        }
        Ok(parsed) => parsed.to_string(),
        Err(_) => "(not a URL)".to_string(),
    }
}

/// The SQLite file `path` as the `Any` driver's URL (percent-encoded, so that any folder name
/// works), created when missing.
pub fn sqlite_url(path: &Path, read_only: bool) -> Result<String, String> {
    let file = url::Url::from_file_path(path).map_err(|()| format!("{} is not an absolute path", path.display()))?;
    Ok(format!("sqlite://{}?mode={}", file.path(), if read_only { "ro" } else { "rwc" }))
}

/// A pool of `max_connections` to `url`, each connection set up by `setup` (SQLite's pragmas).
pub async fn connect(url: &str, max_connections: u32, setup: &'static str) -> sqlx::Result<Pool> {
    sqlx::any::install_default_drivers();
    AnyPoolOptions::new()
        .max_connections(max_connections)
        .after_connect(move |conn, _| {
            Box::pin(async move {
                if !setup.is_empty() {
                    sqlx::raw_sql(sqlx::AssertSqlSafe(setup)).execute(conn).await?;
                }
                Ok(())
            })
        })
        .connect(url)
        .await
}

/// The engine's own pool beside the `Any` one, for a library that needs one: tower-sessions'
/// store of sign-in sessions.
#[derive(Debug, Clone)]
pub enum Native {
    Sqlite(sqlx::SqlitePool),
    Postgres(sqlx::PgPool),
}

impl Native {
    /// Two connections to the SQLite file `path`, set up with the same pragmas as the `Any` pool's
    /// ([`SQLITE_SETUP`], or [`SQLITE_READ_ONLY_SETUP`]), so the settings are stated once.
    pub async fn sqlite(path: &Path, read_only: bool) -> sqlx::Result<Native> {
        let url = sqlite_url(path, read_only).map_err(|e| sqlx::Error::Configuration(e.into()))?;
        let setup = if read_only { SQLITE_READ_ONLY_SETUP } else { SQLITE_SETUP };
        let pool = sqlx::sqlite::SqlitePoolOptions::new()
            .max_connections(2)
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    sqlx::raw_sql(sqlx::AssertSqlSafe(setup)).execute(conn).await?;
                    Ok(())
                })
            })
            .connect(&url)
            .await?;
        Ok(Native::Sqlite(pool))
    }

    /// Two connections to the PostgreSQL database `url`.
    pub async fn postgres(url: &str) -> sqlx::Result<Native> {
        Ok(Native::Postgres(sqlx::postgres::PgPoolOptions::new().max_connections(2).connect(url).await?))
    }

    /// tower-sessions' store of sign-in sessions on this pool.
    pub fn session_store(&self) -> SessionStore {
        match self {
            Native::Sqlite(pool) => SessionStore::Sqlite(tower_sessions_sqlx_store::SqliteStore::new(pool.clone())),
            Native::Postgres(pool) => {
                SessionStore::Postgres(tower_sessions_sqlx_store::PostgresStore::new(pool.clone()))
            }
        }
    }

    pub async fn close(&self) {
        match self {
            Native::Sqlite(pool) => pool.close().await,
            Native::Postgres(pool) => pool.close().await,
        }
    }
}

/// The session store: the archive's database (SQLite's table `tower_sessions`, PostgreSQL's
/// `tower_sessions.session`), through tower-sessions' own stores.
#[derive(Debug, Clone)]
pub enum SessionStore {
    Sqlite(tower_sessions_sqlx_store::SqliteStore),
    Postgres(tower_sessions_sqlx_store::PostgresStore),
}

impl SessionStore {
    /// Creates the store's table, as its library defines it.
    pub async fn migrate(&self) -> sqlx::Result<()> {
        match self {
            SessionStore::Sqlite(store) => store.migrate().await,
            SessionStore::Postgres(store) => store.migrate().await,
        }
    }
}

#[async_trait::async_trait]
impl tower_sessions::SessionStore for SessionStore {
    async fn create(&self, record: &mut tower_sessions::session::Record) -> tower_sessions::session_store::Result<()> {
        match self {
            SessionStore::Sqlite(store) => store.create(record).await,
            SessionStore::Postgres(store) => store.create(record).await,
        }
    }

    async fn save(&self, record: &tower_sessions::session::Record) -> tower_sessions::session_store::Result<()> {
        match self {
            SessionStore::Sqlite(store) => store.save(record).await,
            SessionStore::Postgres(store) => store.save(record).await,
        }
    }

    async fn load(
        &self,
        id: &tower_sessions::session::Id,
    ) -> tower_sessions::session_store::Result<Option<tower_sessions::session::Record>> {
        match self {
            SessionStore::Sqlite(store) => store.load(id).await,
            SessionStore::Postgres(store) => store.load(id).await,
        }
    }

    async fn delete(&self, id: &tower_sessions::session::Id) -> tower_sessions::session_store::Result<()> {
        match self {
            SessionStore::Sqlite(store) => store.delete(id).await,
            SessionStore::Postgres(store) => store.delete(id).await,
        }
    }
}

#[async_trait::async_trait]
impl tower_sessions::ExpiredDeletion for SessionStore {
    async fn delete_expired(&self) -> tower_sessions::session_store::Result<()> {
        match self {
            SessionStore::Sqlite(store) => store.delete_expired().await,
            SessionStore::Postgres(store) => store.delete_expired().await,
        }
    }
}

/// The settings of every connection to a PostgreSQL archive. No JIT: the archive's queries are
/// short, and a filter over many runs that the planner costs high (JSON tags) spent more time
/// compiling than scanning (EXPLAIN ANALYZE over `--bench list_runs`' 100,000 runs: 16 ms of 106).
pub const POSTGRES_SETUP: &str = "SET jit = off";

/// The pragmas of every connection to a writable SQLite archive: WAL (a crash of this process
/// loses no commit), foreign keys, and 5 s of waiting for another writer.
pub const SQLITE_SETUP: &str =
    "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 5000;";
/// The pragmas of a read-only SQLite connection: nothing that writes (the journal mode is left).
pub const SQLITE_READ_ONLY_SETUP: &str = "PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 5000;";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_names_its_engine_and_only_postgresql_is_taken_by_database() {
        assert_eq!(Engine::of_url("postgres://u@h/db"), Some(Engine::Postgres));
        assert_eq!(Engine::of_url("postgresql://u@h/db"), Some(Engine::Postgres));
        assert_eq!(Engine::of_url("sqlite:///x"), Some(Engine::Sqlite));
        assert_eq!(Location::parse(None), Ok(Location::Folder));
        let refused = Location::parse(Some("mysql://root:hunter2@h/db")).unwrap_err();
        assert!(refused.contains("PostgreSQL URL") && !refused.contains("hunter2"), "{refused}");
    }

    #[test]
    fn a_password_never_reaches_a_message() {
        assert_eq!(redacted("postgres://lab:secret@db:5432/archive"), "postgres://lab:***@db:5432/archive");
        assert_eq!(redacted("postgres://lab@db/archive"), "postgres://lab@db/archive");
    }

    #[test]
    fn a_statement_numbers_its_placeholders_in_order() {
        let mut q = Statement::new("SELECT 1 WHERE a = ");
        q.push_bind(1_i64).push(" AND b = ").push_bind("x".to_string());
        let c = q.bind(2.5_f64);
        q.push(&format!(" AND c = {c}"));
        assert_eq!(q.sql, "SELECT 1 WHERE a = $1 AND b = $2 AND c = $3");
    }

    #[test]
    fn a_folder_with_odd_characters_is_one_sqlite_url() {
        let url = sqlite_url(Path::new("/tmp/lab #1/50% ?/archive.sqlite"), false).unwrap();
        assert_eq!(url, "sqlite:///tmp/lab%20%231/50%25%20%3F/archive.sqlite?mode=rwc");
    }
}
