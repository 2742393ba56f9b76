//! The PostgreSQL archive against the SQLite one: the same schema (tables, columns, kinds of
//! value, nullability, indexes) after each engine's migrations, and the same answers, byte for
//! byte, from two real servers, one on each engine, asked the same things. (CI also runs the
//! contract tests on PostgreSQL: `MUSCLE_LAB_TEST_ENGINE=postgres`, see `system_tests::engine`.)

use std::collections::BTreeMap;

use serde_json::{Value, json};
use system_tests::Server;
use system_tests::postgres::Postgres;

/// A column as both engines can state it: its name, its kind of value, and whether it may be null.
type Columns = BTreeMap<String, (String, bool)>;

/// The kind of value a declared type holds, in words both engines share.
fn kind(declared: &str) -> String {
    let declared = declared.to_ascii_lowercase();
    match declared.as_str() {
        "integer" | "bigint" => "integer",
        "real" | "double precision" => "real",
        "text" => "text",
        "blob" | "bytea" => "blob",
        other => other,
    }
    .to_string()
}

fn sqlite(file: &std::path::Path, sql: &str) -> String {
    let out = std::process::Command::new("sqlite3").arg(file).arg(sql).output().expect("sqlite3 runs");
    assert!(out.status.success(), "sqlite3 {sql}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// The archive's tables (not the migrator's or the session store's) and their columns in SQLite.
fn sqlite_schema(file: &std::path::Path) -> BTreeMap<String, Columns> {
    let tables = sqlite(
        file,
        "SELECT name FROM sqlite_schema WHERE type = 'table' AND name NOT LIKE 'sqlite_%'
         AND name NOT IN ('_sqlx_migrations', 'tower_sessions') ORDER BY name",
    );
    tables
        .lines()
        .map(|table| {
            let columns =
                sqlite(file, &format!("SELECT name, type, \"notnull\", pk FROM pragma_table_info('{table}')"))
                    .lines()
                    .map(|line| {
                        let f: Vec<&str> = line.split('|').collect();
                        // SQLite lets a primary key's column be null unless it is declared NOT NULL;
                        // PostgreSQL never does, and no row of ours has one.
                        let not_null = f[2] == "1" || f[3] != "0";
                        (f[0].to_string(), (kind(f[1]), not_null))
                    })
                    .collect();
            (table.to_string(), columns)
        })
        .collect()
}

fn postgres_schema(pg: &Postgres, db: &str) -> BTreeMap<String, Columns> {
    let rows = pg.psql(
        db,
        "SELECT table_name, column_name, data_type, is_nullable FROM information_schema.columns
         WHERE table_schema = 'public' AND table_name <> '_sqlx_migrations' ORDER BY table_name, column_name",
    );
    let mut schema: BTreeMap<String, Columns> = BTreeMap::new();
    for line in rows.lines() {
        let f: Vec<&str> = line.split('|').collect();
        schema.entry(f[0].to_string()).or_default().insert(f[1].to_string(), (kind(f[2]), f[3] == "NO"));
    }
    schema
}

fn index_names_sqlite(file: &std::path::Path) -> Vec<String> {
    sqlite(file, "SELECT name FROM sqlite_schema WHERE type = 'index' AND name NOT LIKE 'sqlite_%' ORDER BY name")
        .lines()
        .map(str::to_string)
        .collect()
}

fn index_names_postgres(pg: &Postgres, db: &str) -> Vec<String> {
    // PostgreSQL names every primary key's and unique constraint's index; SQLite's are automatic.
    pg.psql(
        db,
        "SELECT indexname FROM pg_indexes WHERE schemaname = 'public'
         AND indexname NOT LIKE '%_pkey' AND indexname NOT LIKE '%_key' ORDER BY indexname",
    )
    .lines()
    .map(str::to_string)
    .collect()
}

#[test]
fn both_engines_migrate_to_the_same_tables_columns_and_indexes() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.create_database("schema");
    let dir = tempfile::tempdir().unwrap();
    // `token create` opens and migrates the archive, as a server's start does.
    for args in [vec![], vec!["--database".to_string(), url.clone()]] {
        let out = std::process::Command::new(system_tests::binary("muscle-lab"))
            .arg("--data-dir")
            .arg(dir.path())
            .args(&args)
            .args(["token", "create", "--name", "schema", "--role", "viewer"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let file = dir.path().join("archive.sqlite");
    let (lite, post) = (sqlite_schema(&file), postgres_schema(&pg, "schema"));
    assert!(lite.contains_key("runs") && lite.contains_key("sample_chunks"), "{lite:?}");
    for table in lite.keys().chain(post.keys()) {
        assert_eq!(lite.get(table), post.get(table), "table {table}: SQLite (left) and PostgreSQL (right) differ");
    }
    assert_eq!(index_names_sqlite(&file), index_names_postgres(&pg, "schema"));
    // Both apply the same migration versions.
    let versions_lite =
        sqlite(&file, "SELECT group_concat(version) FROM (SELECT version FROM _sqlx_migrations ORDER BY version)");
    let versions_post =
        pg.psql("schema", "SELECT string_agg(version::text, ',' ORDER BY version) FROM _sqlx_migrations");
    assert_eq!(versions_lite, versions_post);
}

/// What differs between two servers by nature: when things happened, and secrets.
fn masked(mut value: Value) -> Value {
    fn walk(v: &mut Value) {
        match v {
            Value::Object(map) => {
                for (key, field) in map.iter_mut() {
                    let volatile = key.ends_with("_at") || key == "at" || key == "token" || key == "remote";
                    if volatile && !field.is_null() {
                        *field = json!("(masked)");
                    } else {
                        walk(field);
                    }
                }
            }
            Value::Array(items) => items.iter_mut().for_each(walk),
            _ => {}
        }
    }
    walk(&mut value);
    value
}

async fn wait_ended(server: &Server, id: i64) {
    let client = server.client();
    for _ in 0..200 {
        let run: Value =
            client.get(server.url(&format!("/api/v1/runs/{id}"))).send().await.unwrap().json().await.unwrap();
        if !matches!(run["status"].as_str(), Some("queued" | "running")) {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("run {id} did not end");
}

/// The same requests, in order, to one server; each answer's status and body (masked where the
/// servers differ by nature) and the raw bytes of the downloads.
async fn conversation(server: &Server) -> Vec<(String, u16, String)> {
    let client = server.client();
    let mut said = Vec::new();
    let step = |kp: f64, seed: u64| {
        json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi", "kp": kp},
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1.5, "seed": seed})
    };
    for (kp, seed) in [(40.0, 1), (60.0, 2), (80.0, 3)] {
        let r = client.post(server.url("/api/v1/experiments")).json(&step(kp, seed)).send().await.unwrap();
        let body: Value = r.json().await.unwrap();
        wait_ended(server, body["run_id"].as_i64().unwrap()).await;
    }
    let patch = json!({"notes": "Good Step, 50% overshoot_ok", "tags": ["lab-a", "step"]});
    client.patch(server.url("/api/v1/runs/2")).json(&patch).send().await.unwrap();
    let mut base = step(40.0, 4);
    base.as_object_mut().unwrap().remove("mode");
    let batch = json!({"base": base, "grid": {"controller.kp": [30, 50]}});
    let r = client.post(server.url("/api/v1/batches")).json(&batch).send().await.unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    for id in [4, 5] {
        wait_ended(server, id).await;
    }
    let user = json!({"name": "tech", "role": "operator", "password": "a long password"});
    client.post(server.url("/api/v1/users")).json(&user).send().await.unwrap();
    let gets = [
        "/api/v1/runs",
        "/api/v1/runs?tag=lab-a",
        "/api/v1/runs?text=good%20step",
        "/api/v1/runs?text=50%25",
        "/api/v1/runs?text=_ok",
        "/api/v1/runs?status=completed&limit=2&offset=1",
        "/api/v1/runs?controller=pi&reference=step&muscle=rub-125",
        "/api/v1/runs?batch_id=1",
        "/api/v1/runs/2",
        "/api/v1/runs/2/samples?format=csv",
        "/api/v1/runs/2/samples",
        "/api/v1/runs/99",
        "/api/v1/compare?runs=1,2",
        "/api/v1/batches",
        "/api/v1/batches/1",
        "/api/v1/users",
        "/api/v1/audit?action=launch",
        "/api/v1/audit?from=2000-01-01T00:00:00Z&to=2999-01-01T00:00:00%2B01:00",
        "/api/v1/rigs/sim/queue",
    ];
    for path in gets {
        let r = client.get(server.url(path)).send().await.unwrap();
        let status = r.status().as_u16();
        let bytes = r.bytes().await.unwrap();
        let text = match serde_json::from_slice::<Value>(&bytes) {
            Ok(json) => masked(json).to_string(),
            Err(_) => String::from_utf8_lossy(&bytes).to_string(),
        };
        said.push((path.to_string(), status, text));
    }
    said
}

#[tokio::test]
async fn a_server_on_postgresql_answers_as_one_on_sqlite_byte_for_byte() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.create_database("answers");
    let on_sqlite = Server::start();
    let dir = tempfile::tempdir().unwrap();
    system_tests::engine::keep_archive_in(dir.path(), &url);
    let on_postgres = Server::start_in(dir.path());
    let (lite, post) = (conversation(&on_sqlite).await, conversation(&on_postgres).await);
    for ((path, status_l, body_l), (_, status_p, body_p)) in lite.iter().zip(&post) {
        assert_eq!((status_l, body_l), (status_p, body_p), "GET {path}: SQLite (left) and PostgreSQL (right) differ");
    }
    // The conversation really looked at something: runs, a filter that matched, samples.
    let runs: Value = serde_json::from_str(&lite[0].2).unwrap();
    assert_eq!(runs["total"], 5, "{runs}");
    let tagged: Value = serde_json::from_str(&lite[1].2).unwrap();
    assert_eq!(tagged["total"], 1);
    let underscore: Value = serde_json::from_str(&lite[4].2).unwrap();
    assert_eq!(underscore["total"], 1, "a `_` in the text is a character, not a wildcard");
    assert!(lite[9].2.lines().count() > 1000, "the CSV holds the run's samples");
    // And the archive is PostgreSQL's: the rows are there.
    assert_eq!(pg.psql("answers", "SELECT COUNT(*) FROM runs"), "5");
    assert!(pg.psql("answers", "SELECT SUM(count) FROM sample_chunks").parse::<i64>().unwrap() > 5000);
}
