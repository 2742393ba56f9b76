//! End-to-end tests of the console's pages in a real headless Chromium against the real
//! `muscle-lab`: that every page's tables fit a phone and a wide screen (nothing clipped or hidden
//! in a sideways scroll), and the pages' own tools (Admin, Batches, Identify). Every page is
//! screenshotted into the artifacts folder.
//!
//! The tests take turns (one browser and one server at a time), like `browser_console`.

use std::time::Duration;

use serde_json::json;
use system_tests::Server;
use system_tests::console::*;

/// One browser test at a time.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Every visible table on the page, and what of it is hidden: a table past the window or past a
/// box that clips or scrolls it, a box that scrolls it sideways, or a cell whose content is cut.
const CLIPPED_TABLES: &str = "
  const shown = (e) => e.getClientRects().length > 0;
  const name = (e) => e.tagName.toLowerCase() + (e.id ? '#' + e.id : '') + (e.className ? '.' + String(e.className).split(' ').join('.') : '');
  const problems = [];
  let tables = 0;
  for (const t of document.querySelectorAll('main table')) {
    if (!shown(t)) continue;
    tables += 1;
    const r = t.getBoundingClientRect();
    if (r.left < -0.5 || r.right > innerWidth + 0.5) problems.push(`${name(t)} spans ${r.left}..${r.right} of a ${innerWidth} px window`);
    for (let box = t.parentElement; box && box !== document.body; box = box.parentElement) {
      if (getComputedStyle(box).overflowX === 'visible') continue;
      const b = box.getBoundingClientRect();
      const right = b.left + box.clientLeft + box.clientWidth;
      if (box.scrollWidth > box.clientWidth + 0.5) problems.push(`${name(t)}: ${name(box)} scrolls it sideways (${box.scrollWidth} > ${box.clientWidth} px)`);
      if (r.right > right + 0.5) problems.push(`${name(t)} ends at ${r.right}, past the edge of ${name(box)} at ${right}`);
    }
    const cut = [...t.querySelectorAll('th, td')].filter((c) => shown(c)
      && (c.getBoundingClientRect().right > innerWidth + 0.5 || c.scrollWidth > c.clientWidth + 1));
    if (cut.length) {
      const c = cut[0];
      problems.push(`${name(t)}: ${cut.length} cells cut, as '${c.textContent.trim().slice(0, 30)}' (right ${Math.round(c.getBoundingClientRect().right)}, ${c.scrollWidth} > ${c.clientWidth} px)`);
    }
  }
  const sideways = document.documentElement.scrollWidth - document.documentElement.clientWidth;
  if (sideways > 0) problems.push(`the page scrolls sideways by ${sideways} px`);
  return {tables, problems};";

/// A finished 2 × 2 simulated sweep of Kp and Ki; its id.
async fn sweep(server: &Server, http: &reqwest::Client) -> i64 {
    let body = json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1},
                      "grid": {"controller.kp": [40, 80], "controller.ki": [500, 1000]}});
    let (status, created) = server.post_json(http, "/api/v1/batches", body).await;
    assert!(status.is_success(), "{status} {created}");
    let id = created["batch_id"].as_i64().expect("a batch id");
    server.poll(http, &format!("/api/v1/batches/{id}"), LONG, |b| b["status"] != "running").await;
    id
}

#[tokio::test]
async fn every_table_on_every_page_fits_a_phone_and_a_wide_screen() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    // Data, so that every table has rows: runs to list and compare, a sweep, a token.
    let run = |kp: u32| {
        json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi", "kp": kp},
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2})
    };
    let (a, b) = (simulate(&server, &http, run(40)).await, simulate(&server, &http, run(80)).await);
    let batch = sweep(&server, &http).await;
    let (status, token) = server
        .post_json(
            &http,
            "/api/v1/tokens",
            json!({"name": "a script with a long descriptive name", "role": "operator"}),
        )
        .await;
    assert!(status.is_success(), "{status} {token}");
    let pages: Vec<(String, &str, &str)> = vec![
        ("/".into(), "console", "#start"),
        ("/runs".into(), "runs", "#runs-table tbody tr"),
        (format!("/runs/{a}"), "run", "#run-metrics tbody tr"),
        (format!("/compare?runs={a},{b}"), "compare", "#compare-metrics tbody tr"),
        (
            format!("/batches?id={batch}&rows=controller.kp&cols=controller.ki"),
            "batches",
            "#recent-batches tbody tr a, #heatmap td a[data-value]",
        ),
        ("/identify".into(), "identify", "#identify-table tbody tr"),
        ("/queue".into(), "queue", "main"),
        ("/admin".into(), "admin", "#tokens-table tbody tr"),
        ("/audit".into(), "audit", "#audit-table tbody tr"),
    ];
    let mut problems = Vec::new();
    for (width, height, size) in [(390u32, 844u32, "phone"), (1440, 900, "wide")] {
        browser.client().set_window_size(width, height).await.expect("resize the window");
        for (path, page, ready) in &pages {
            browser.goto(&server.url(path)).await;
            browser.wait_for(ready, LONG).await;
            if *page == "console" {
                // The console's last run again: launched from this page, after the resize.
                browser.wait_until("the gains are loaded", "document.querySelector('#g-kp').value !== ''", SHORT).await;
                browser.fill("#duration", "1").await;
                verdict_now(&browser).await;
                // A click from script: at 390 px the fixed E-STOP may cover the button.
                browser.eval("document.querySelector('#start').click(); return true").await;
                browser
                    .wait_until(
                        "the console's last run",
                        "!document.querySelector('#result').hidden && document.querySelector('#result-metrics tbody tr')",
                        LONG,
                    )
                    .await;
            }
            if *page == "batches" {
                browser
                    .wait_until(
                        "the sweep's heat map",
                        "document.querySelectorAll('#heatmap td a[data-value]').length === 4",
                        LONG,
                    )
                    .await;
                // Every run's metrics too (the widest table on the page).
                browser.eval("document.querySelector('#batch-result details').open = true; return true").await;
            }
            tokio::time::sleep(Duration::from_millis(400)).await;
            browser.screenshot(&format!("page-{page}-{size}")).await;
            let found = browser.eval(CLIPPED_TABLES).await;
            if *page != "queue" {
                assert!(found["tables"].as_u64().unwrap_or(0) > 0, "{page} at {width} px shows a table: {found}");
            }
            for problem in found["problems"].as_array().into_iter().flatten() {
                problems.push(format!("{page} at {width} px: {}", problem.as_str().unwrap_or_default()));
            }
            assert_page_is_clean(&browser, page).await;
        }
    }
    assert!(problems.is_empty(), "tables hidden or clipped:\n{}", problems.join("\n"));
    browser.close().await;
}
