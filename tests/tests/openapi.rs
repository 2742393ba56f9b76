//! `GET /api/v1/openapi.json`: the real server's OpenAPI 3.1 document describes exactly the routes
//! the router serves, with their methods, and its schemas are the ones the code uses.

use std::collections::BTreeSet;

use serde_json::Value;
use system_tests::Server;

/// Every API route of `app()` in `server/src/lib.rs`, with its methods.
const ROUTES: &[(&str, &[&str])] = &[
    ("/api/v1/rigs", &["get"]),
    ("/api/v1/rigs/{rig}", &["get"]),
    ("/api/v1/rigs/{rig}/gains", &["put"]),
    ("/api/v1/rigs/{rig}/live", &["get"]),
    ("/api/v1/rigs/{rig}/parameters", &["get", "put"]),
    ("/api/v1/rigs/{rig}/{command}", &["post"]),
    ("/api/v1/presets", &["get"]),
    ("/api/v1/experiments", &["post"]),
    ("/api/v1/runs", &["get"]),
    ("/api/v1/runs/{id}", &["get", "patch"]),
    ("/api/v1/runs/{id}/samples", &["get"]),
    ("/api/v1/runs/{id}/mcap", &["get"]),
    ("/api/v1/batches", &["get", "post"]),
    ("/api/v1/batches/{id}", &["get"]),
    ("/api/v1/analysis", &["post"]),
    ("/api/v1/compare", &["get"]),
    ("/api/v1/openapi.json", &["get"]),
];

const METHODS: &[&str] = &["get", "put", "post", "delete", "options", "head", "patch", "trace"];

async fn document(client: &reqwest::Client, server: &Server) -> Value {
    let response = client.get(server.url("/api/v1/openapi.json")).send().await.unwrap();
    assert_eq!(response.status(), reqwest::StatusCode::OK);
    assert!(response.headers()["content-type"].to_str().unwrap().starts_with("application/json"));
    response.json().await.unwrap()
}

fn refs<'a>(value: &'a Value, out: &mut Vec<&'a str>) {
    match value {
        Value::Object(map) => {
            if let Some(Value::String(r)) = map.get("$ref") {
                out.push(r);
            }
            map.values().for_each(|v| refs(v, out));
        }
        Value::Array(items) => items.iter().for_each(|v| refs(v, out)),
        _ => {}
    }
}

#[tokio::test]
async fn the_document_lists_exactly_the_served_routes_and_the_experiment_schema() {
    let server = Server::start();
    let client = reqwest::Client::new();
    let doc = document(&client, &server).await;
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"), "{}", doc["openapi"]);

    let paths = doc["paths"].as_object().expect("paths");
    let documented: BTreeSet<(String, String)> = paths
        .iter()
        .flat_map(|(path, item)| {
            METHODS.iter().filter(|m| item.get(**m).is_some()).map(move |m| (path.clone(), m.to_string()))
        })
        .collect();
    let served: BTreeSet<(String, String)> =
        ROUTES.iter().flat_map(|(path, methods)| methods.iter().map(|m| (path.to_string(), m.to_string()))).collect();
    assert_eq!(documented, served);

    let schemas = doc["components"]["schemas"].as_object().expect("component schemas");
    let spec = &schemas["ExperimentSpec"]["properties"];
    for field in ["muscle", "controller", "reference", "duration_s", "rate_hz", "seed", "plant", "limits"] {
        assert!(spec.get(field).is_some(), "ExperimentSpec lacks {field}: {spec}");
    }
    let problem = &schemas["Problem"]["properties"];
    for field in ["type", "title", "status", "detail", "field", "running_run"] {
        assert!(problem.get(field).is_some(), "Problem lacks {field}: {problem}");
    }

    // Every reference resolves, and every 4xx answer of the API's own making is a problem document.
    let mut all = Vec::new();
    refs(&doc, &mut all);
    for r in all {
        let name = r.strip_prefix("#/components/schemas/").unwrap_or_else(|| panic!("unexpected $ref {r}"));
        assert!(schemas.contains_key(name), "dangling $ref {r}");
    }
    for (path, item) in paths {
        for (method, op) in item.as_object().unwrap() {
            for (status, response) in op["responses"].as_object().unwrap() {
                if status.starts_with('4') {
                    assert!(
                        response["content"].get("application/problem+json").is_some(),
                        "{method} {path} {status} is not a problem document"
                    );
                }
            }
        }
    }
}

#[tokio::test]
async fn every_documented_get_without_parameters_is_served_as_documented() {
    let server = Server::start();
    let client = reqwest::Client::new();
    let doc = document(&client, &server).await;
    let mut checked = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        let Some(op) = item.get("get") else { continue };
        if path.contains('{') {
            continue;
        }
        let response = client.get(server.url(path)).send().await.unwrap();
        let status = response.status();
        assert_ne!(status, reqwest::StatusCode::NOT_FOUND, "GET {path}");
        let documented = &op["responses"][status.as_str()];
        assert!(documented.is_object(), "GET {path} answered {status}, which is not documented");
        let content_type = response.headers()["content-type"].to_str().unwrap().to_string();
        let media = content_type.split(';').next().unwrap().trim();
        assert!(documented["content"].get(media).is_some(), "GET {path} answered {media}, documented {documented}");
        checked += 1;
    }
    // /rigs, /presets, /runs, /batches, /compare, /openapi.json.
    assert_eq!(checked, 6);
}
