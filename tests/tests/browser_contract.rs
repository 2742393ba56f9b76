//! The console reads the server's contract: in a real headless Chromium against the real
//! `muscle-lab`, every filter the runs page offers is one `GET /api/v1/runs` accepts (so a status
//! such as `failed`, which is no `RunStatus`, cannot be offered), and the console's reference-kind
//! select lists exactly the kinds of the OpenAPI document's `ReferenceSpec`, each showing the
//! fields the schema gives it. Nothing here lists kinds, statuses or fields: both sides are read.

use std::collections::BTreeSet;
use std::time::Duration;

use serde_json::{Value, json};
use system_tests::Server;
use system_tests::browser::Browser;

/// One browser at a time (the tests share the machine with the other browser tests' binaries).
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const SHORT: Duration = Duration::from_secs(10);

async fn setup() -> Option<(Server, Browser, reqwest::Client, Value)> {
    let server = Server::start();
    let http = server.client();
    server.wait_for_rig(&http).await;
    let doc = server.get_json(&http, "/api/v1/openapi.json").await;
    let browser = Browser::start().await?;
    browser.sign_in(&server).await;
    Some((server, browser, http, doc))
}

/// The variants of the tagged union `name` in the document: (kind, its field names but the tag).
fn variants(doc: &Value, name: &str) -> Vec<(String, BTreeSet<String>)> {
    let union = &doc["components"]["schemas"][name]["oneOf"];
    let variants = union.as_array().unwrap_or_else(|| panic!("{name} is a oneOf: {union}"));
    variants
        .iter()
        .map(|v| {
            let properties =
                v["properties"].as_object().unwrap_or_else(|| panic!("a variant of {name} with properties: {v}"));
            let kind = properties["kind"]["enum"][0].as_str().unwrap_or_else(|| panic!("a tagged variant: {v}"));
            let fields = properties.keys().filter(|k| *k != "kind").cloned().collect();
            (kind.to_string(), fields)
        })
        .collect()
}

fn strings(value: &Value) -> Vec<String> {
    value.as_array().map(|a| a.iter().filter_map(Value::as_str).map(str::to_string).collect()).unwrap_or_default()
}

#[tokio::test]
async fn every_filter_the_runs_page_offers_is_accepted_by_the_api() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http, doc)) = setup().await else { return };
    browser.goto(&server.url("/runs")).await;
    browser
        .wait_until("the filters are filled", "document.querySelectorAll('#f-status option').length > 1", SHORT)
        .await;
    let offered = browser
        .eval(
            "return Object.fromEntries([...document.querySelectorAll('#filters select')]
               .map(s => [s.name, [...s.options].map(o => o.value).filter(v => v !== '')]))",
        )
        .await;
    let offered = offered.as_object().expect("the filter selects by name").clone();
    for name in ["muscle", "controller", "reference", "status"] {
        assert!(!strings(&offered[name]).is_empty(), "the {name} filter offers values: {offered:?}");
    }
    let statuses = strings(&offered["status"]);
    assert_eq!(statuses, strings(&doc["components"]["schemas"]["RunStatus"]["enum"]), "the statuses are RunStatus's");
    assert!(!statuses.contains(&"failed".to_string()), "failed is not a RunStatus");
    let kinds: Vec<String> = variants(&doc, "ReferenceSpec").into_iter().map(|(k, _)| k).collect();
    assert_eq!(strings(&offered["reference"]), kinds, "the reference kinds are ReferenceSpec's");
    let mut checked = 0;
    for (name, values) in &offered {
        for value in strings(values) {
            let params = [(name.as_str(), value.as_str()), ("limit", "1")];
            let url = url::Url::parse_with_params(&server.url("/api/v1/runs"), params).expect("a URL");
            let response = http.get(url).send().await.expect("the server answers");
            let status = response.status();
            let body = response.text().await.unwrap_or_default();
            assert_eq!(status, reqwest::StatusCode::OK, "the runs page offers {name}={value}, the API answers {body}");
            checked += 1;
        }
    }
    eprintln!("FIGURE runs page filter options accepted by GET /api/v1/runs: {checked}");
    // A value the page restores from the URL is kept once the options are filled.
    browser.goto(&server.url("/runs?status=tripped&reference=chirp")).await;
    browser
        .wait_until(
            "the URL's filters are shown",
            "document.querySelector('#f-status').value === 'tripped' && document.querySelector('#f-reference').value === 'chirp'",
            SHORT,
        )
        .await;
    let errors = browser.console_errors().await;
    assert!(errors.is_empty(), "the runs page logged errors: {errors:#?}");
    browser.close().await;
}

#[tokio::test]
async fn the_consoles_reference_kinds_and_their_fields_are_the_schemas() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, _http, doc)) = setup().await else { return };
    browser.goto(&server.url("/")).await;
    browser.wait_until("the gains are loaded", "document.querySelector('#g-kp').value !== ''", SHORT).await;
    let kinds = variants(&doc, "ReferenceSpec");
    let listed = browser.eval("return [...document.querySelectorAll('#ref-kind option')].map(o => o.value)").await;
    let expected: Vec<&str> = kinds.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(strings(&listed), expected, "the reference select lists exactly ReferenceSpec's kinds");
    for (kind, fields) in &kinds {
        let shown = browser
            .eval(&format!(
                "const select = document.querySelector('#ref-kind');
                 select.value = {kind};
                 select.dispatchEvent(new Event('change'));
                 return [...document.querySelectorAll('#ref-params input, #ref-params select')].map(i => i.name);",
                kind = json!(kind)
            ))
            .await;
        let shown: BTreeSet<String> = strings(&shown).into_iter().collect();
        assert_eq!(&shown, fields, "the {kind} reference shows its schema's fields");
        // Each field is labelled (the label table's words, or the field's own name).
        let unlabelled = browser
            .eval("return [...document.querySelectorAll('#ref-params input, #ref-params select')].filter(i => !(i.labels && i.labels.length && i.labels[0].textContent.trim())).map(i => i.name)")
            .await;
        assert_eq!(unlabelled, json!([]), "the {kind} fields have labels");
    }
    // The control laws and their gains come from ControllerSpec too.
    let laws = variants(&doc, "ControllerSpec");
    let listed =
        browser.eval("return [...document.querySelectorAll('#controller-kind option')].map(o => o.value)").await;
    let expected: Vec<&str> = laws.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(strings(&listed), expected, "the law select lists exactly ControllerSpec's laws");
    for (law, fields) in &laws {
        let shown = browser
            .eval(&format!(
                "const select = document.querySelector('#controller-kind');
                 select.value = {law};
                 select.dispatchEvent(new Event('change'));
                 return [...document.querySelectorAll('#gain-fields .field:not([hidden]) input, #gain-fields .field:not([hidden]) select')].map(i => i.name);",
                law = json!(law)
            ))
            .await;
        let shown: BTreeSet<String> = strings(&shown).into_iter().collect();
        assert_eq!(&shown, fields, "the {law} law shows its schema's gains and options");
    }
    browser.screenshot("console-contract").await;
    let errors = browser.console_errors().await;
    assert!(errors.is_empty(), "the console logged errors: {errors:#?}");
    browser.close().await;
}
