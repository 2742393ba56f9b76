//! End-to-end tests of the console's pages in a real headless Chromium against the real
//! `muscle-lab`: that every page's tables fit a phone and a wide screen (nothing clipped or hidden
//! in a sideways scroll), and the pages' own tools (Admin, Batches, Identify). Every page is
//! screenshotted into the artifacts folder.
//!
//! The tests take turns (one browser and one server at a time), like `browser_console`.

use std::time::Duration;

use serde_json::{Value, json};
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
    // An item waiting in the rig's paused queue, for the queue's table.
    let (status, paused) = server.post_json(&http, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert!(status.is_success(), "{status} {paused}");
    let item = json!({"experiment": {"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1},
                      "tag": "a queued step with a long descriptive tag"});
    let (status, queued) = server.post_json(&http, "/api/v1/rigs/sim/queue", item).await;
    assert!(status.is_success(), "{status} {queued}");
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
        ("/queue".into(), "queue", ".queue-items tbody tr"),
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
                // The colour scale says its range in the metric's unit, from zero.
                let scale = browser
                    .eval("return [...document.querySelectorAll('#heatmap-scale .lo, #heatmap-scale .hi')].map(e => e.textContent)")
                    .await;
                let ends: Vec<&str> = scale.as_array().into_iter().flatten().filter_map(Value::as_str).collect();
                assert!(
                    ends.len() == 2 && ends[0].starts_with('0') && ends.iter().all(|e| e.ends_with(" %")),
                    "{scale}"
                );
                // Every run's metrics too (the widest table on the page).
                browser.eval("document.querySelector('#batch-result details').open = true; return true").await;
            }
            tokio::time::sleep(Duration::from_millis(400)).await;
            browser.screenshot(&format!("page-{page}-{size}")).await;
            let found = browser.eval(CLIPPED_TABLES).await;
            assert!(found["tables"].as_u64().unwrap_or(0) > 0, "{page} at {width} px shows a table: {found}");
            for problem in found["problems"].as_array().into_iter().flatten() {
                problems.push(format!("{page} at {width} px: {}", problem.as_str().unwrap_or_default()));
            }
            assert_page_is_clean(&browser, page).await;
        }
    }
    assert!(problems.is_empty(), "tables hidden or clipped:\n{}", problems.join("\n"));
    browser.close().await;
}

#[tokio::test]
async fn admin_sets_a_password_in_a_masked_dialog_and_a_token_made_there_names_its_maker() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let (status, user) = server
        .post_json(&http, "/api/v1/users", json!({"name": "tech", "role": "operator", "password": "first-pass-1"}))
        .await;
    assert!(status.is_success(), "{status} {user}");
    browser.goto(&server.url("/admin")).await;
    browser.wait_for("#users-table tbody tr[data-user=tech]", SHORT).await;
    let me = browser.eval("return document.querySelector('#who').dataset.user").await;
    let me = me.as_str().expect("who is signed in").to_string();

    // A token made on this page is listed as made by the admin signed in, acting as token:NAME.
    browser.fill("#t-name", "nightly sweep").await;
    browser.click("#token-form button[type=submit]").await;
    browser.wait_until("the new token's secret", "!document.querySelector('#token-secret').hidden", SHORT).await;
    let row = browser
        .wait_until(
            "the new token listed",
            "(() => { const r = [...document.querySelectorAll('#tokens-table tbody tr')].find(r => r.textContent.includes('nightly sweep'));
               return r && {made: r.querySelector('.made-by').textContent, acts: r.querySelector('.acts-as').textContent}; })()",
            SHORT,
        )
        .await;
    assert_eq!(row["made"], me.as_str(), "the token's maker: {row}");
    assert_eq!(row["acts"], "token:nightly sweep", "{row}");
    let tokens = server.get_json(&http, "/api/v1/tokens").await;
    let made = tokens["tokens"].as_array().into_iter().flatten().find(|t| t["name"] == "nightly sweep");
    assert_eq!(made.map(|t| t["created_by"].clone()), Some(json!(me)), "{tokens}");

    // Set password: the page's own dialog, with a masked, labelled field (never window.prompt).
    browser.eval("window.prompt = () => { window.prompted = true; return 'prompted-pass-1'; }; return true").await;
    browser.click("#users-table tbody tr[data-user=tech] button:nth-of-type(2)").await;
    browser.wait_until("the password dialog", "document.querySelector('#password-dialog').open", SHORT).await;
    let field = browser
        .eval("const i = document.activeElement; return {type: i.type, label: i.labels[0].textContent, dialog: !!i.closest('#password-dialog')}")
        .await;
    assert_eq!(field["type"], "password", "a masked field has the focus: {field}");
    assert!(field["dialog"] == true && field["label"].as_str().is_some_and(|l| l.contains("password")), "{field}");
    browser.screenshot("admin-password-dialog").await;
    // Two that differ are refused in the dialog; the same twice sets it.
    browser.fill("#pw-new", "second-pass-2").await;
    browser.fill("#pw-again", "second-pass-3").await;
    browser.click("#password-save").await;
    let error = browser.text("#password-error").await;
    assert!(error.contains("differ"), "{error}");
    browser.fill("#pw-again", "second-pass-2").await;
    browser.click("#password-save").await;
    browser.wait_until("the dialog closes", "!document.querySelector('#password-dialog').open", SHORT).await;
    browser
        .wait_until(
            "the password is set",
            "document.querySelector('#toast').textContent.includes('tech: password set')",
            SHORT,
        )
        .await;
    assert_eq!(browser.eval("return !!window.prompted").await, false, "the browser's prompt was not used");
    let sign_in = |password: &str| json!({"user": "tech", "password": password});
    let fresh = reqwest::Client::new();
    let (new, _) = server.post_json(&fresh, "/api/v1/session", sign_in("second-pass-2")).await;
    assert!(new.is_success(), "the new password signs in: {new}");
    let (old, _) = server.post_json(&fresh, "/api/v1/session", sign_in("first-pass-1")).await;
    assert!(!old.is_success(), "the old one no longer does: {old}");
    assert_page_is_clean(&browser, "admin").await;
    browser.close().await;
}

/// Sets a form field by script (a select, or a number input) and tells the page it changed.
async fn set_field(browser: &system_tests::browser::Browser, css: &str, value: &str) {
    let js = format!(
        "const e = document.querySelector({css:?}); e.value = {value:?};
         e.dispatchEvent(new Event('input', {{bubbles: true}})); e.dispatchEvent(new Event('change', {{bubbles: true}})); return e.value"
    );
    assert_eq!(browser.eval(&js).await, value, "{css} takes {value}");
}

#[tokio::test]
async fn a_realtime_sweep_of_unsafe_gains_asks_first_and_only_a_click_acknowledges() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    // The queue waits, so the item is looked at, not run.
    let (status, paused) = server.post_json(&http, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{paused}");
    let queued = || async { server.get_json(&http, "/api/v1/rigs/sim/queue").await["items"].as_array().map(Vec::len) };
    browser.goto(&server.url("/batches")).await;
    browser
        .wait_until("the grid size", "document.querySelector('#batch-size').textContent.includes('runs')", SHORT)
        .await;
    // One point, Kp 1500 (unsafe, as on the console), in real time on rig sim.
    set_field(&browser, "#b-target", "rig:sim").await;
    set_field(&browser, "#b-x-from", "1500").await;
    set_field(&browser, "#b-x-n", "1").await;
    set_field(&browser, "#b-y-n", "1").await;
    let open = "document.querySelector('#unstable-dialog').open";
    browser.click("#start-batch").await;
    browser.wait_until("the sweep asks first", open, LONG).await;
    let (title, text) = (browser.text("#unstable-title").await, browser.text("#unstable-text").await);
    assert!(title.contains("rig sim") && title.contains("unattended"), "{title}");
    assert!(text.starts_with("Unsafe: "), "the confirmation names the verdict and its reasons: {text}");
    browser.screenshot("batches-confirm-realtime").await;
    browser.click("#unstable-dialog button[value=cancel]").await;
    browser
        .wait_until("declined", "document.querySelector('#batch-error').textContent.includes('Not queued')", SHORT)
        .await;
    assert_eq!(queued().await, Some(0), "a declined sweep is not queued");

    // Accepted, the sweep is queued with the reasons of the verdict shown, acknowledged by the click.
    browser.click("#start-batch").await;
    browser.wait_until("the sweep asks again", open, LONG).await;
    browser.click("#launch-anyway").await;
    browser.wait_until("the batch is shown", "!document.querySelector('#batch-result').hidden", SHORT).await;
    assert_eq!(queued().await, Some(1), "the sweep is one queue item");
    let audit = server.get_json(&http, "/api/v1/audit?action=batch").await;
    let request = &audit["entries"][0]["request"];
    assert_eq!(request["mode"], "realtime", "{request}");
    assert_eq!(request["rig"], "sim", "{request}");
    let acknowledged = request["base"]["acknowledge"].as_array().cloned().unwrap_or_default();
    let mut point = request["base"].clone();
    point["controller"]["kp"] = json!(1500);
    point["controller"]["ki"] = request["grid"]["controller.ki"][0].clone();
    if let Some(p) = point.as_object_mut() {
        p.remove("acknowledge");
        p.insert("muscle".into(), json!("rub-125"));
    }
    let (status, verdict) = server.post_json(&http, "/api/v1/analysis", point).await;
    assert_eq!((status, verdict["verdict"].as_str()), (reqwest::StatusCode::OK, Some("unsafe")), "{verdict}");
    assert_eq!(Some(&acknowledged), verdict["reasons"].as_array(), "exactly the reasons shown: {request}");
    // A simulated sweep of the same gains actuates nothing, and asks nothing.
    let realtime = browser.eval("return document.querySelector('#batch-id').textContent").await;
    set_field(&browser, "#b-target", "simulate").await;
    browser.click("#start-batch").await;
    let another = format!("document.querySelector('#batch-id').textContent !== {realtime}");
    browser.wait_until("a simulated batch", &another, SHORT).await;
    assert_eq!(browser.eval(&format!("return {open}")).await, false, "a simulation is not gated");
    assert_page_is_clean(&browser, "batches").await;
    browser.close().await;
}

#[tokio::test]
async fn identify_runs_one_test_shows_its_decay_and_keeps_its_results_across_a_reload() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    browser.goto(&server.url("/identify")).await;
    browser.wait_for("#identify-table tbody tr[data-parameter=kd_nm_per_rad]", SHORT).await;
    let identified = |key: &str| {
        format!("document.querySelector('#identify-table tr[data-parameter={key}] .identified').textContent")
    };
    // The free vibration alone: one run, its Kd and c, and the decay they were fitted to.
    set_field(&browser, "#id-tests", "free_vibration").await;
    assert_eq!(browser.text("#run-identification").await, "Run the free vibration");
    browser.click("#run-identification").await;
    let decay = "(() => { const d = document.querySelector('#decay');
                   return !d.hidden && Number(d.dataset.points) > 100 && Number(d.dataset.envelope) > 100 && d.dataset.run; })()";
    let run = browser.wait_until("the free decay with its envelope", decay, LONG).await;
    let kd = browser.eval(&format!("return {}", identified("kd_nm_per_rad"))).await;
    assert!(kd.as_str().is_some_and(|k| k != "–" && !k.is_empty()), "Kd identified: {kd}");
    assert_eq!(browser.eval(&format!("return {}", identified("kc_m3"))).await, "–", "no static test ran");
    let runs = server.get_json(&http, "/api/v1/runs").await;
    assert_eq!(runs["total"], 1, "one test, one run: {runs}");
    assert_eq!(runs["runs"][0]["reference_kind"], "free_vibration", "{runs}");
    browser.screenshot("identify-free-decay").await;

    // A reload shows the same results from the archive, the decay, and the run among the past ones.
    browser.goto(&server.url("/identify")).await;
    browser.wait_until("the decay again", decay, SHORT).await;
    let again = browser.eval(&format!("return {}", identified("kd_nm_per_rad"))).await;
    assert_eq!(again, kd, "the table after a reload");
    assert_eq!(browser.eval("return document.querySelector('#decay').dataset.run").await, run);
    let listed =
        format!("document.querySelector('#identify-history li[data-run=\"{}\"]')", run.as_str().unwrap_or_default());
    browser.wait_until("the run among the past identifications", &listed, SHORT).await;

    // The static staircase alone then adds Kc beside the archived Kd.
    set_field(&browser, "#id-tests", "static").await;
    set_field(&browser, "#id-hold", "0.5").await;
    browser.click("#run-identification").await;
    let kc = format!("{} !== '–' && {}", identified("kc_m3"), identified("kc_m3"));
    browser.wait_until("Kc identified", &kc, LONG).await;
    assert_eq!(browser.eval(&format!("return {}", identified("kd_nm_per_rad"))).await, kd, "Kd still shown");
    assert_eq!(server.get_json(&http, "/api/v1/runs").await["total"], 2, "one more run");
    browser.screenshot("identify-both").await;
    assert_page_is_clean(&browser, "identify").await;
    browser.close().await;
}

#[tokio::test]
async fn the_runs_list_filters_by_rig_and_offers_the_rigs_it_knows() {
    let _serial = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    // One realtime run on the rig `sim`, one simulated (no rig).
    let step = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 0.5});
    let (status, realtime) = server.post_json(&http, "/api/v1/experiments", step).await;
    assert_eq!(status, 201, "{realtime}");
    let realtime = realtime["run_id"].as_i64().unwrap();
    server.wait_for_run(&http, realtime, LONG).await;
    let simulated = json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
                           "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 0.5});
    simulate(&server, &http, simulated).await;
    browser.goto(&server.url("/runs")).await;
    browser
        .wait_until("both runs listed", "document.querySelectorAll('#runs-table tbody tr').length === 2", LONG)
        .await;
    let offered = browser.eval("return [...document.querySelectorAll('#rig-names option')].map(o => o.value)").await;
    assert_eq!(offered, json!(["sim"]));
    browser.fill("#f-rig", "sim").await;
    browser.click("#filters button[type=submit]").await;
    browser
        .wait_until("only the rig's run", "document.querySelectorAll('#runs-table tbody tr').length === 1", LONG)
        .await;
    let shown = browser.eval("return document.querySelector('#runs-table tbody tr td:nth-child(2)').textContent").await;
    assert!(shown.as_str().unwrap_or("").contains(&realtime.to_string()), "{shown}");
    // The filter is in the address, so the list can be linked and reloaded.
    let at = browser.eval("return location.search").await;
    assert!(at.as_str().unwrap_or("").contains("rig=sim"), "{at}");
    assert_page_is_clean(&browser, "runs").await;
    browser.close().await;
}
