//! `GET /api/v1/openapi.json`: the real server's OpenAPI 3.1 document describes exactly the routes
//! the router serves, with their methods, and its schemas are the ones the code uses. There is no
//! list of routes here: the server registers each route once (one `OpenApiRouter` builds the router
//! and the document), and this test asks the running router about every documented path and method.

use serde_json::Value;
use system_tests::Server;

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
    let client = server.client();
    let doc = document(&client, &server).await;
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"), "{}", doc["openapi"]);

    let paths = doc["paths"].as_object().expect("paths");
    assert!(paths.len() >= 17, "{} paths", paths.len());
    // The router answers every documented method of every documented path (whatever its answer, it
    // is not axum's 405 nor the API's fallback 404), and refuses every other method with 405.
    for (path, item) in paths {
        assert!(path.starts_with("/api/v1/"), "{path}");
        let concrete = path
            .replace("{rig}", "no-such-rig")
            .replace("{command}", "no-such-command")
            .replace("{id}", "999999")
            .replace("{name}", "no-such-user")
            .replace("{item_id}", "999999");
        assert!(!concrete.contains('{'), "a path parameter this test does not know: {path}");
        for method in METHODS {
            // axum answers HEAD wherever it answers GET; the document lists GET.
            let documented = item.get(*method).is_some() || (*method == "head" && item.get("get").is_some());
            let method = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            let response = client.request(method.clone(), server.url(&concrete)).send().await.unwrap();
            let status = response.status();
            let body = response.text().await.unwrap();
            if documented {
                assert_ne!(
                    status,
                    reqwest::StatusCode::METHOD_NOT_ALLOWED,
                    "{method} {path} is documented, not served"
                );
                assert!(!body.contains("no such API route"), "{method} {path} is documented, not routed: {body}");
            } else {
                assert_eq!(
                    status,
                    reqwest::StatusCode::METHOD_NOT_ALLOWED,
                    "{method} {path} is served, not documented"
                );
            }
        }
    }
    // And a path the document does not have is the API's problem-document 404.
    let response = client.get(server.url("/api/v1/no-such-route")).send().await.unwrap();
    assert_eq!(response.status(), reqwest::StatusCode::NOT_FOUND);
    assert!(response.text().await.unwrap().contains("no such API route"));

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
    // A query parameter is a string, number, boolean or enum: never an object (a schema named like
    // another one, e.g. an `Outcome`, once made `?outcome=` an object of rt-core's prediction).
    for (path, item) in paths {
        for (method, op) in item.as_object().unwrap() {
            for parameter in op["parameters"].as_array().into_iter().flatten() {
                let mut schema = &parameter["schema"];
                if let Some(one_of) = schema["oneOf"].as_array() {
                    schema = one_of.iter().find(|s| s["type"] != "null").unwrap_or(schema);
                }
                if let Some(r) = schema["$ref"].as_str() {
                    schema = &schemas[r.trim_start_matches("#/components/schemas/")];
                }
                let kind = schema["type"].to_string();
                assert!(
                    !kind.contains("object") && !kind.contains("array") || parameter["in"] != "query",
                    "{method} {path} ?{}: {schema}",
                    parameter["name"]
                );
            }
        }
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
    let client = server.client();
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
    // /rigs, /presets, /runs, /batches, /compare, /openapi.json, /session, /users, /tokens, /audit.
    assert_eq!(checked, 10);
}
