//! What the console's browser tests share: a signed-in browser beside a server with its rig
//! connected, and the few steps every such test takes (open the console, wait for a verdict, press
//! keys, check a page is clean).

use std::time::Duration;

use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use serde_json::{Value, json};

use crate::Server;
use crate::browser::Browser;

pub const SHORT: Duration = Duration::from_secs(10);
pub const LONG: Duration = Duration::from_secs(60);

/// A server whose rig is connected, a browser, and an HTTP client; `None` when the browser is
/// missing outside CI.
pub async fn setup() -> Option<(Server, Browser, reqwest::Client)> {
    let server = Server::start();
    let http = server.client();
    server.wait_for_rig(&http).await;
    let browser = Browser::start().await?;
    browser.sign_in(&server).await;
    Some((server, browser, http))
}

/// Asserts the page logged no console errors since the last check, and that every input on it
/// has a label (a `<label for>`, an enclosing `<label>` or an `aria-label`).
pub async fn assert_page_is_clean(browser: &Browser, page: &str) {
    let errors = browser.console_errors().await;
    assert!(errors.is_empty(), "the {page} page logged errors: {errors:#?}");
    let unlabelled = browser
        .eval(
            "return [...document.querySelectorAll('input, select, textarea')]
               .filter(i => !(i.labels && i.labels.length) && !i.getAttribute('aria-label'))
               .map(i => i.outerHTML.slice(0, 120))",
        )
        .await;
    assert_eq!(unlabelled, json!([]), "inputs without a label on the {page} page");
}

/// Opens the console and waits until it shows the rig connected with its muscle's Table 4.1 gains.
pub async fn open_console(browser: &Browser, server: &Server) {
    browser.goto(&server.url("/")).await;
    browser
        .wait_until(
            "the rig shows connected",
            "document.querySelector('#st-connected').textContent === 'connected'",
            SHORT,
        )
        .await;
    browser.wait_until("the gains are loaded", "document.querySelector('#g-kp').value !== ''", SHORT).await;
}

/// Presses `keys` together (down in order, up in reverse), as a keyboard would.
pub async fn press(browser: &Browser, keys: &[Key]) {
    let mut actions = KeyActions::new("keyboard".into());
    for key in keys {
        actions = actions.then(KeyAction::Down { value: (*key).into() });
    }
    for key in keys.iter().rev() {
        actions = actions.then(KeyAction::Up { value: (*key).into() });
    }
    browser.client().perform_actions(actions).await.expect("keys");
}

/// Waits until the console's stability check says `verdict` (stable, marginal or unstable) about
/// the form as it is now: the verdict echoes the request it answers (`data-key`), so the verdict
/// on the gains shown before an edit cannot be mistaken for the answer to it.
pub async fn wait_for_verdict(browser: &Browser, verdict: &str) {
    assert_eq!(verdict_now(browser).await, verdict, "the stability verdict on the gains shown");
}

/// The verdict (ok, caution, unsafe) on the form as it is now, once the check has answered it.
pub async fn verdict_now(browser: &Browser) -> String {
    let js = "(() => { const v = document.querySelector('#stability-verdict');
                return v.dataset.key === window.mlConsole.analysisKey() && v.dataset.verdict; })()";
    let now = browser.wait_until("a verdict on the gains shown", js, SHORT).await;
    now.as_str().unwrap_or_default().to_string()
}

pub async fn value_of(browser: &Browser, css: &str) -> String {
    let js = format!("return document.querySelector({css:?}).value");
    browser.eval(&js).await.as_str().unwrap_or_default().to_string()
}

pub async fn simulate(server: &Server, http: &reqwest::Client, body: Value) -> i64 {
    server.run_to_end(http, body, LONG).await["id"].as_i64().expect("run id")
}
