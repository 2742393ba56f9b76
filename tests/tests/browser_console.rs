//! End-to-end tests of the browser console in a real headless Chromium against the real
//! `muscle-lab` (and its simulated rig): what a technician does on each page, checked the way they
//! would see it. Every page is screenshotted into the artifacts folder, and no page may log an
//! error to the browser's console.
//!
//! The tests take turns (one browser and one server at a time), so that the live plot's frame
//! rate is measured on a machine that is not also running the other tests' browsers.

use std::time::Duration;

use fantoccini::actions::{InputSource, MOUSE_BUTTON_LEFT, MouseActions, PointerAction};
use fantoccini::key::Key;
use serde_json::{Value, json};
use system_tests::Server;
use system_tests::browser::Browser;
use system_tests::console::*;

/// One browser test at a time.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

#[tokio::test]
async fn console_loads_the_reports_gains_runs_a_step_live_and_archives_it() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };

    // The page's own transfer size, on a first visit with an empty cache: the console the one-time
    // sign-in link landed on.
    browser.wait_until("the first console page loaded", "document.readyState === 'complete'", SHORT).await;
    let sizes = browser
        .eval(
            "const nav = performance.getEntriesByType('navigation')[0];
             const res = performance.getEntriesByType('resource').filter(r => !['fetch', 'xmlhttprequest'].includes(r.initiatorType));
             return {html: nav.transferSize, assets: res.reduce((s, r) => s + r.transferSize, 0),
                     decoded: nav.decodedBodySize + res.reduce((s, r) => s + r.decodedBodySize, 0), files: res.length + 1};",
        )
        .await;
    let transfer = sizes["html"].as_f64().unwrap_or(0.0) + sizes["assets"].as_f64().unwrap_or(0.0);
    eprintln!(
        "FIGURE console page transfer: {transfer:.0} bytes in {} files ({} bytes decoded)",
        sizes["files"], sizes["decoded"]
    );
    assert!(transfer > 10_000.0, "the page, uPlot and the scripts were transferred: {sizes}");
    assert!(transfer < 150_000.0, "the console page stays light: {sizes}");
    open_console(&browser, &server).await;

    // Inline validation, then the report's tables for the rig's muscle (RUB-125).
    browser.fill("#g-kp", "-5").await;
    browser
        .wait_until("Kp is flagged", "document.querySelector('#g-kp-error').textContent.includes('at least 0')", SHORT)
        .await;
    assert_eq!(browser.eval("return document.querySelector('#g-kp').getAttribute('aria-invalid')").await, "true");
    // A mistyped number is refused, never silently read as another one.
    browser.fill("#g-kp", "6.5.5").await;
    let kp = browser
        .wait_until(
            "6.5.5 is refused",
            "document.querySelector('#g-kp-error').textContent !== '' && document.querySelector('#g-kp-error').textContent",
            SHORT,
        )
        .await;
    assert_eq!(kp, "not a number", "6.5.5 is not read as 6.55");
    browser.click("#load-table-42").await;
    assert_eq!(value_of(&browser, "#controller-kind").await, "pi_ff");
    assert_eq!(value_of(&browser, "#g-kp").await, "100");
    assert_eq!(value_of(&browser, "#g-kfp").await, "100");
    assert_eq!(value_of(&browser, "#g-kfv").await, "20");
    browser.click("#load-table-41").await;
    assert_eq!(value_of(&browser, "#controller-kind").await, "pi");
    assert_eq!(value_of(&browser, "#g-kp").await, "65");
    assert_eq!(value_of(&browser, "#g-ki").await, "1000");
    assert_eq!(browser.eval("return document.querySelector('#g-kp').getAttribute('aria-invalid')").await, "false");
    // The stability check beside the gains: Table 4.1 at 1 ms of valve lag has PM 8.8°, GM 5.1 dB,
    // stable but far below practice's margins: a caution that says how little delay it survives.
    wait_for_verdict(&browser, "caution").await;
    let pm = browser.text("#an-pm").await;
    assert!(pm.starts_with("8.8"), "phase margin {pm}");
    let said = browser.text("#stability-verdict").await;
    assert!(said.contains("phase margin is small") && said.contains("Lightly damped: an extra delay of 2"), "{said}");
    let ms: f64 = browser.text("#an-ms").await.parse().expect("Ms is shown");
    assert!(ms > 2.0, "Ms {ms}");
    browser.screenshot("console-gains").await;
    // With no saved parameters their checkbox is not shown (a hidden row once showed it).
    let shown = browser.eval("return getComputedStyle(document.querySelector('#identified-row')).display").await;
    assert_eq!(shown, "none");
    // Every plotted colour stands out from the white page (at least 3:1).
    let contrasts = browser
        .eval(
            "const lum = (c) => { const [r, g, b] = c.match(/\\d+/g).slice(0, 3).map(Number).map((v) => v / 255)
                 .map((v) => v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4); return 0.2126 * r + 0.7152 * g + 0.0722 * b; };
             return [...document.querySelectorAll('.u-legend .u-marker')].map((m) => 1.05 / (lum(getComputedStyle(m).borderColor) + 0.05));",
        )
        .await;
    let contrasts: Vec<f64> = contrasts.as_array().expect("legend markers").iter().filter_map(Value::as_f64).collect();
    assert!(!contrasts.is_empty() && contrasts.iter().all(|c| *c >= 3.0), "contrast against white: {contrasts:?}");
    // 5 ms of valve lag is past the 2.2 ms delay margin: the check says so, and a launch asks first.
    browser.fill("#valve-lag", "5").await;
    wait_for_verdict(&browser, "unsafe").await;
    browser.click("#start").await;
    browser.wait_until("the launch asks first", "document.querySelector('#unstable-dialog').open", SHORT).await;
    browser.screenshot("console-unstable-warning").await;
    browser.click("#unstable-dialog button[value=cancel]").await;
    browser.wait_until("the dialog closes", "!document.querySelector('#unstable-dialog').open", SHORT).await;
    let runs = server.get_json(&http, "/api/v1/runs").await;
    assert_eq!(runs["total"], 0, "a cancelled launch starts nothing: {runs}");
    browser.fill("#valve-lag", "1").await;
    wait_for_verdict(&browser, "caution").await;

    // A 5° step for 4 s: the live plot receives data while it runs.
    browser.fill("#duration", "4").await;
    browser.click("#start").await;
    browser
        .wait_until("run shows as running", "document.querySelector('#st-run').textContent.includes('running')", SHORT)
        .await;
    let first = browser
        .wait_until(
            "samples arrive",
            "window.mlLive.samplesReceived > 0 && window.mlLive.pointsPlotted > 0 && window.mlLive.samplesReceived",
            SHORT,
        )
        .await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let live = browser.eval("return window.mlLive").await;
    eprintln!("FIGURE live plot during a 1 kHz run: {} frames/s (page counter), {live}", live["fps"]);
    assert!(live["samplesReceived"].as_f64() > first.as_f64(), "the plotted point count grows: {first} then {live}");
    // The frame rate is a figure (it depends on the machine's load), not a pass mark: the plot must
    // keep redrawing as data arrives.
    assert!(live["redraws"].as_f64().unwrap_or(0.0) >= 5.0, "the live plot redraws as data arrives: {live}");
    assert!(
        live["predictedPoints"].as_f64().unwrap_or(0.0) > 10.0,
        "the predicted θ is drawn from the first frames: {live}"
    );
    browser.screenshot("console-live").await;

    // When the run ends: its metrics, and a link to it.
    browser.wait_until("the run's result", "!document.querySelector('#result').hidden && document.querySelector('#result-metrics [data-metric=overshoot_pct]')", LONG).await;
    let href = browser.eval("return document.querySelector('#result-link').getAttribute('href')").await;
    let run_id: i64 =
        href.as_str().and_then(|h| h.strip_prefix("/runs/")).and_then(|s| s.parse().ok()).expect("link to the run");
    let run = server.get_json(&http, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["status"], "completed", "{}", server.explain(&http, &run).await);
    assert_eq!(run["spec"]["controller"]["kp"], 65.0, "the loaded gains were used: {run}");
    browser.screenshot("console-result").await;
    assert_page_is_clean(&browser, "console").await;

    // The archive lists it with its headline metric.
    browser.goto(&server.url("/runs")).await;
    let row = format!("#runs-table tr[data-run='{run_id}']");
    browser.wait_for(&row, SHORT).await;
    let text = browser.text(&row).await;
    assert!(text.contains("Overshoot") && text.contains("rub-125") && text.contains("completed"), "{text}");
    browser.screenshot("runs").await;
    assert_page_is_clean(&browser, "runs").await;

    // Its page: description, gains, metrics, plots downsampled, then full resolution when zoomed.
    browser.goto(&server.url(&format!("/runs/{run_id}"))).await;
    browser.wait_until("the run's plots", "Number(document.querySelector('#run').dataset.points) > 0", SHORT).await;
    let gains = browser.text("#run-gains").await;
    assert!(gains.contains("65 psi/rad"), "{gains}");
    let predicted = browser.eval("return Number(document.querySelector('#run').dataset.predicted)").await;
    assert!(predicted.as_f64().unwrap_or(0.0) > 100.0, "measured against predicted on the run page: {predicted}");
    let model_error = browser.text("#run-metrics tr[data-metric=model_error_rms_deg]").await;
    assert!(model_error.contains("Model error"), "{model_error}");
    let metrics = browser.text("#run-metrics").await;
    assert!(metrics.contains("Overshoot"), "{metrics}");
    let order =
        browser.eval("return [...document.querySelectorAll('#run-metrics tr')].map((r) => r.dataset.metric)").await;
    assert_eq!(order[0], "delay_s", "metrics in the report's order (delay, rise, overshoot, …): {order}");
    let events = browser.text("#run-events").await;
    assert!(
        events.contains("t = 0.") && events.contains("pre-flight check for the launch"),
        "events in words at run time: {events}"
    );
    browser.screenshot("run").await;
    zoom(&browser, "#plot-angle").await;
    browser.wait_until("zoomed at full resolution", "document.querySelector('#run').dataset.zoomed === 'true' && document.querySelector('#zoom-info').textContent.includes('full resolution')", SHORT).await;
    browser.screenshot("run-zoomed").await;
    // A scope, not a picture: fixed y-limits, and exports of what a plot shows.
    browser.fill("#plot-angle-tools-min", "-1").await;
    browser.fill("#plot-angle-tools-max", "8\n").await;
    browser.click("#plot-angle-tools-min").await; // change fires when the max field loses focus
    browser
        .wait_until("fixed y limits", "document.querySelector('#plot-angle').dataset.ylimits === '-1,8'", SHORT)
        .await;
    browser
        .eval(
            "window.downloads = []; HTMLAnchorElement.prototype.click = function () {
               window.downloads.push({name: this.download, href: this.href.slice(0, 40)}); }",
        )
        .await;
    browser.click("#plot-angle-tools button:nth-of-type(1)").await;
    browser.click("#plot-angle-tools button:nth-of-type(2)").await;
    let downloads = browser.eval("return window.downloads").await;
    assert_eq!(downloads[0]["name"], format!("run-{run_id}-angle.png"), "{downloads}");
    assert!(downloads[0]["href"].as_str().is_some_and(|h| h.starts_with("data:image/png")), "{downloads}");
    let csv = downloads[1]["name"].as_str().unwrap_or_default();
    assert!(csv.starts_with(&format!("run-{run_id}-angle-")) && csv.ends_with("s.csv"), "{downloads}");
    assert!(downloads[1]["href"].as_str().is_some_and(|h| h.starts_with("data:text/csv")), "{downloads}");
    assert_page_is_clean(&browser, "run").await;
    browser.close().await;
}

/// Drags the mouse across the middle fifth of a uPlot plot, as a user zooming in would.
async fn zoom(browser: &Browser, plot: &str) {
    let over = browser.wait_for(&format!("{plot} .u-over"), SHORT).await;
    let width = browser.eval(&format!("return document.querySelector('{plot} .u-over').clientWidth")).await;
    let fifth = width.as_f64().expect("plot width") / 10.0;
    let at = |x: f64| PointerAction::MoveToElement { element: over.clone(), duration: None, x, y: 0.0 };
    let drag = MouseActions::new("mouse".into())
        .then(at(-fifth))
        .then(PointerAction::Down { button: MOUSE_BUTTON_LEFT })
        .then(at(0.0))
        .then(at(fifth))
        .then(PointerAction::Up { button: MOUSE_BUTTON_LEFT });
    browser.client().perform_actions(drag).await.expect("drag to zoom");
}

#[tokio::test]
async fn runs_are_tagged_selected_and_compared() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let base = json!({"mode": "simulate", "muscle": "am-02", "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 4});
    // Six runs: PI and PI + FF on the report's AM-02 sine, then PI with four other Kp.
    let mut ids = Vec::new();
    for controller in [
        json!({"kind": "pi"}),
        json!({"kind": "pi_ff"}),
        json!({"kind": "pi", "kp": 60}),
        json!({"kind": "pi", "kp": 90}),
        json!({"kind": "pi", "kp": 150}),
        json!({"kind": "pi", "kp": 180}),
    ] {
        let mut body = base.clone();
        body["controller"] = controller;
        ids.push(simulate(&server, &http, body).await);
    }
    let (a, b) = (ids[0], ids[1]);

    browser.goto(&server.url("/runs")).await;
    browser.wait_for(&format!("#runs-table tr[data-run='{b}']"), SHORT).await;
    // Tags edited in place reach the archive, and the tag filter finds the run.
    browser.fill(&format!("tr[data-run='{a}'] input[data-edit=tags]"), "baseline, pi\n").await;
    browser
        .wait_until(
            "the tags are saved",
            &format!("document.querySelector(\"tr[data-run='{a}'] input[data-edit=tags]\").dataset.saved === 'true'"),
            SHORT,
        )
        .await;
    let run = server.get_json(&http, &format!("/api/v1/runs/{a}")).await;
    assert_eq!(run["tags"], json!(["baseline", "pi"]));
    browser.fill("#f-tag", "baseline").await;
    browser.click("#filters button[type=submit]").await;
    browser.wait_until("the filter applies", &format!("document.querySelectorAll('#runs-table tbody tr').length === 1 && document.querySelector(\"tr[data-run='{a}']\")"), SHORT).await;
    browser.click("#filters button[type=reset]").await;
    browser.wait_for(&format!("#runs-table tr[data-run='{b}']"), SHORT).await;
    // Sorting by a column orders the rows.
    browser.click("th[data-sort=controller_kind] button").await;
    let order = browser
        .eval("return [...document.querySelectorAll('#runs-table tbody tr')].map(r => r.children[5].textContent)")
        .await;
    let order: Vec<&str> = order.as_array().expect("rows").iter().filter_map(Value::as_str).collect();
    // Sweep runs are told apart by their gains in the list.
    let gains = browser.text(&format!("tr[data-run='{}'] .gains-cell", ids[2])).await;
    assert_eq!(gains, "Kp 60", "the launch gains a run was given");
    let mut sorted = order.clone();
    sorted.sort();
    assert_eq!(order, sorted, "rows sorted by controller");

    for id in &ids {
        browser.click(&format!("tr[data-run='{id}'] input[type=checkbox]")).await;
    }
    browser.click("#compare-selected").await;
    browser.wait_until("the comparison", "document.querySelector('#plot-overlay').dataset.runs === '6'", SHORT).await;
    let url = browser.client().current_url().await.expect("url");
    let list: Vec<String> = ids.iter().map(i64::to_string).collect();
    assert!(url.as_str().ends_with(&format!("/compare?runs={}", list.join(","))), "{url}");
    let columns = browser.eval("return document.querySelectorAll('#compare-metrics thead th').length").await;
    assert_eq!(columns, 7, "a metric column and one per run");
    let rms = browser.text("#compare-metrics tr[data-metric=rms_error_deg]").await;
    assert!(rms.contains('Δ'), "a delta against the first run: {rms}");
    let legend = browser.text("#plot-difference").await;
    assert!(legend.contains(&format!("run {b}")), "the difference signal of run {b}: {legend}");
    let overlay = browser.text("#plot-overlay").await;
    assert!(
        overlay.contains(&format!("run {} · pi kp 60", ids[2])) && overlay.contains(&format!("run {b} · pi_ff")),
        "legends tell the runs apart: {overlay}"
    );
    browser.screenshot("compare").await;
    assert_page_is_clean(&browser, "compare").await;
    browser.close().await;
}

#[tokio::test]
async fn a_three_by_three_sweep_shows_its_heat_map() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, _http)) = setup().await else { return };
    browser.goto(&server.url("/batches")).await;
    browser
        .wait_until(
            "the grid size",
            "document.querySelector('#batch-size').textContent.includes('3 × 3 = 9 runs')",
            SHORT,
        )
        .await;
    browser.click("#start-batch").await;
    let cells = browser
        .wait_until(
            "nine coloured cells",
            "document.querySelectorAll('#heatmap td a[data-value]').length === 9 && 9",
            LONG,
        )
        .await;
    assert_eq!(cells, 9);
    browser
        .wait_until("the batch completes", "document.querySelector('#batch-status').textContent === 'completed'", LONG)
        .await;
    let scale = browser.text("#heatmap-scale").await;
    assert!(scale.contains("Overshoot"), "a colour scale with its ends: {scale}");
    let caption = browser.text("#heatmap-caption").await;
    assert!(caption.starts_with("Overshoot (%): rows kp, columns ki"), "{caption}");
    // Overshoot grows with Kp at a fixed Ki: the first row's is below the last row's.
    let column = browser.eval("return [...document.querySelectorAll('#heatmap tbody tr')].map(r => Number(r.children[1].querySelector('a').dataset.value))").await;
    let column: Vec<f64> = column.as_array().expect("cells").iter().filter_map(Value::as_f64).collect();
    assert!(column.first() < column.last(), "overshoot rises with Kp: {column:?}");
    let href = browser.eval("return document.querySelector('#heatmap td a').getAttribute('href')").await;
    assert!(href.as_str().is_some_and(|h| h.starts_with("/runs/")), "{href}");
    browser
        .wait_until(
            "the sweep is listed among the recent ones",
            "document.querySelector('#recent-batches tbody').textContent.includes('9 / 9 completed')",
            SHORT,
        )
        .await;
    browser.screenshot("batches").await;
    assert_page_is_clean(&browser, "batches").await;
    browser.close().await;
}

#[tokio::test]
async fn estop_trips_the_rig_from_the_button_and_the_keyboard() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    open_console(&browser, &server).await;
    browser.wait_until("the gains are loaded", "document.querySelector('#g-kp').value === '65'", SHORT).await;
    browser.fill("#duration", "30").await;
    // Keyboard only: Tab from the duration field to Start, and Enter launches.
    let mut tabs = 0;
    while browser.eval("return document.activeElement.id").await != "start" {
        tabs += 1;
        assert!(tabs < 10, "Start is not reachable with Tab from the duration field");
        press(&browser, &[Key::Tab]).await;
    }
    press(&browser, &[Key::Enter]).await;
    browser.wait_until("samples arrive", "window.mlLive.samplesReceived > 100", SHORT).await;
    // A gain typed during the run is not sent per keystroke: nothing reaches the core before Apply.
    browser.fill("#g-kp", "60").await;
    browser
        .wait_until(
            "Apply is offered",
            "!document.querySelector('#apply-gains').hidden && !document.querySelector('#apply-gains').disabled",
            SHORT,
        )
        .await;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let live = server.get_json(&http, "/api/v1/runs?limit=1").await;
    let running = live["runs"][0]["id"].as_i64().expect("the running run");
    let events = server.get_json(&http, &format!("/api/v1/runs/{running}")).await["events"].clone();
    assert!(
        !events.as_array().expect("events").iter().any(|e| e["kind"] == "gains_changed"),
        "nothing applied before Apply: {events}"
    );
    let hint = browser.text("#gains-live").await;
    assert!(hint.contains("not applied"), "{hint}");
    // Enter in the field applies it, and the core confirms.
    browser.click("#g-kp").await;
    press(&browser, &[Key::Enter]).await;
    browser
        .wait_until(
            "the core applies the new gain",
            "document.querySelector('#gains-live').textContent.includes('applied by the core')",
            SHORT,
        )
        .await;
    // A risky value asks first; declining sends nothing.
    browser.fill("#g-kp", "650").await;
    browser.wait_until("Apply is offered", "!document.querySelector('#apply-gains').disabled", SHORT).await;
    browser.click("#apply-gains").await;
    browser.wait_until("the change asks first", "document.querySelector('#unstable-dialog').open", SHORT).await;
    browser.screenshot("console-risky-gain").await;
    browser.click("#unstable-dialog button[value=cancel]").await;
    browser
        .wait_until("declined", "document.querySelector('#gains-live').textContent.includes('Not applied')", SHORT)
        .await;
    browser.click("#estop").await;
    browser.wait_until("the trip shows", "document.querySelector('#st-trip').textContent.startsWith('TRIPPED') && document.body.classList.contains('tripped')", SHORT).await;
    let trip = browser.text("#st-trip").await;
    if !trip.contains("estop") {
        let last = server.get_json(&http, "/api/v1/runs?limit=1").await["runs"][0].clone();
        panic!("the trip is not the E-STOP's: {trip}; {}", server.explain(&http, &last).await);
    }
    browser.wait_until("marks on the live plots", "window.mlLive.markers >= 3 && window.mlLive.markers", SHORT).await; // the gain change, the trip and the end
    // A tripped rig says so first: Start is disabled until the trip is cleared.
    assert_eq!(browser.eval("return document.querySelector('#start').disabled").await, true);
    let said = browser.text("#launch-error").await;
    assert!(said.contains("Rig tripped") && said.contains("clear the trip"), "{said}");
    let rig = server.get_json(&http, "/api/v1/rigs/sim").await;
    assert_eq!(rig["tripped"], true, "{rig}");
    browser
        .wait_until(
            "the run ends tripped by the e-stop",
            "document.querySelector('#result-status').textContent === 'tripped: estop'",
            SHORT,
        )
        .await;
    let run = server.get_json(&http, "/api/v1/runs?limit=1").await;
    assert_eq!(
        (&run["runs"][0]["status"], &run["runs"][0]["end_reason"]),
        (&json!("tripped"), &json!("estop")),
        "{run}"
    );
    let id = run["runs"][0]["id"].as_i64().expect("run id");
    let events = server.get_json(&http, &format!("/api/v1/runs/{id}")).await["events"].clone();
    let kinds: Vec<&str> = events.as_array().expect("events").iter().filter_map(|e| e["kind"].as_str()).collect();
    assert!(kinds.contains(&"gains_changed"), "the live gain change is in the run's events: {kinds:?}");
    // The history holds the one applied change (Kp 60), not the declined one, with its run time.
    let history = server.get_json(&http, &format!("/api/v1/runs/{id}")).await["gain_history"].clone();
    let changes = history.as_array().expect("a gain history");
    assert_eq!(changes.len(), 1, "{history}");
    assert_eq!((&changes[0]["gains"]["kp"], &changes[0]["before"]["kp"]), (&json!(60.0), &json!(65.0)), "{history}");
    assert!(changes[0]["t_s"].as_f64().is_some_and(|t| t > 0.1), "{history}");
    browser.screenshot("console-estop").await;

    browser.click("#clear-trip").await;
    browser.wait_until("armed again", "document.querySelector('#st-trip').textContent === 'armed'", SHORT).await;
    assert_eq!(browser.eval("return document.querySelector('#start').disabled").await, false, "Start again");
    // Shift+Esc trips it again, wherever the focus is (here in a gain field).
    browser.click("#g-ki").await;
    press(&browser, &[Key::Shift, Key::Escape]).await;
    browser
        .wait_until(
            "the keyboard trip shows",
            "document.querySelector('#st-trip').textContent.startsWith('TRIPPED')",
            SHORT,
        )
        .await;
    assert_page_is_clean(&browser, "console").await;
    // The run's page lists the change beside the launch gains.
    browser.goto(&server.url(&format!("/runs/{id}"))).await;
    browser.wait_for("#gain-history li", SHORT).await;
    let changes = browser.text("#gain-changes").await;
    assert!(changes.contains("changed 1 time"), "{changes}");
    let change = browser.text("#gain-history li").await;
    assert!(change.contains("Kp 60 psi/rad"), "{change}");
    // The change and the e-stop's trip are marked on the plots.
    let marks = browser.eval("return Number(document.querySelector('#run').dataset.markers)").await;
    assert_eq!(marks, 2, "a gain change and the trip marked on the plots");
    browser.screenshot("run-gain-history").await;
    assert_page_is_clean(&browser, "run").await;
    browser.close().await;
}

#[tokio::test]
async fn identification_matches_table_3_2_and_is_saved_as_the_rigs_parameters() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    browser.goto(&server.url("/identify")).await;
    browser.wait_for("#identify-table tr[data-parameter=kd_nm_per_rad]", SHORT).await;
    browser.click("#run-identification").await;
    browser.wait_until("both tests identified", "!document.querySelector('#save-parameters').disabled", LONG).await;
    let identified = |key: &str| {
        format!(
            "return Number(document.querySelector('#identify-table tr[data-parameter={key}] .identified').textContent)"
        )
    };
    let kd = browser.eval(&identified("kd_nm_per_rad")).await.as_f64().expect("Kd");
    let c = browser.eval(&identified("c_nm_s_per_rad")).await.as_f64().expect("c");
    // Table 3.2, RUB-125: Kd = 82.2 N·m/rad, c = 0.476 N·m·s/rad.
    assert!((kd - 82.2).abs() / 82.2 < 0.02, "Kd {kd}");
    assert!((c - 0.476).abs() / 0.476 < 0.05, "c {c}");
    browser.click("#save-parameters").await;
    browser
        .wait_until(
            "the saved parameters show",
            "document.querySelector('#saved-parameters').textContent.includes('Rig sim has Kd')",
            SHORT,
        )
        .await;
    let saved = server.get_json(&http, "/api/v1/rigs/sim/parameters").await;
    assert!((saved["parameters"]["kd_nm_per_rad"].as_f64().unwrap_or(0.0) - kd).abs() < 0.01, "{saved}");
    assert_eq!(saved["source_runs"].as_array().map(Vec::len), Some(2), "{saved}");
    browser.screenshot("identify").await;

    // The same tests on the rig, in real time.
    browser.wait_for("#id-target", SHORT).await.select_by_value("rig:sim").await.expect("choose the rig");
    browser.click("#run-identification").await;
    browser.wait_until("the rig's tests start", "document.querySelector('#save-parameters').disabled", SHORT).await;
    browser
        .wait_until("the rig's tests identified", "!document.querySelector('#save-parameters').disabled", LONG)
        .await;
    let kd = browser.eval(&identified("kd_nm_per_rad")).await.as_f64().expect("Kd");
    assert!((kd - 82.2).abs() / 82.2 < 0.02, "Kd on the rig {kd}");
    let runs = server.get_json(&http, "/api/v1/runs?rig=sim").await;
    assert_eq!(runs["total"], 2, "both tests ran on the rig: {runs}");
    browser.screenshot("identify-rig").await;
    assert_page_is_clean(&browser, "identify").await;

    // The console's stability check uses the rig's saved parameters, by choice. With a much softer
    // spring saved (Kd 30 N·m/rad), its phase margin differs from Table 4.1's 8.8°.
    let soft = json!({"kd_nm_per_rad": 30.0, "c_nm_s_per_rad": 0.476, "kc_m3": 1.644e-4});
    let (status, saved) = server.put_json(&http, "/api/v1/rigs/sim/parameters", soft).await;
    assert_eq!(status, 200, "{saved}");
    open_console(&browser, &server).await;
    browser.wait_for("#identified-row", SHORT).await;
    let text = browser.text("#identified-row").await;
    assert!(text.contains("identified Kd 30.00"), "{text}");
    // A verdict on the soft spring (whatever it is), with other margins than Table 4.1's.
    let soft_verdict = verdict_now(&browser).await;
    assert!(["ok", "caution", "unsafe"].contains(&soft_verdict.as_str()), "{soft_verdict}");
    let with_identified = browser.text("#an-pm").await;
    assert!(!with_identified.starts_with("8.8"), "{with_identified}");
    browser.click("#use-identified").await;
    wait_for_verdict(&browser, "caution").await;
    let table = browser.text("#an-pm").await;
    assert!(table.starts_with("8.8"), "Table 4.1's margins again: {table}");
    browser.screenshot("console-identified").await;
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn the_console_says_loudly_when_it_only_observes_the_rig() {
    let _turn = SERIAL.lock().await;
    // A remote core that another client controls before the server connects.
    let core = system_tests::Core::start(&["--tcp", "127.0.0.1:0"]);
    let endpoint = core.tcp_endpoint().expect("a TCP core");
    let holder = rt_core::client::Client::connect(&endpoint, "another console").expect("control");
    let server = Server::start_with(&["--rig", &format!("sim={endpoint}")]);
    let http = server.client();
    server.poll(&http, "/api/v1/rigs/sim", SHORT, |r| r["role"] == "observer").await;
    let Some(browser) = Browser::start().await else { return };
    browser.sign_in(&server).await;
    browser.goto(&server.url("/")).await;
    browser
        .wait_until(
            "the observing banner",
            "!document.querySelector('#observing').hidden && document.querySelector('#st-connected').textContent === 'observing only'",
            SHORT,
        )
        .await;
    let banner = browser.text("#observing").await;
    assert!(banner.contains("another client controls") && banner.contains("E-STOP still works"), "{banner}");
    browser.screenshot("console-observing").await;
    // The other client leaves: the server takes control, and the banner goes.
    drop(holder);
    browser.wait_until("control taken", "document.querySelector('#observing').hidden", Duration::from_secs(20)).await;
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn a_run_that_did_not_settle_never_shows_a_green_badge() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let body = |controller: Value| {
        json!({"mode": "simulate", "muscle": "rub-125", "controller": controller,
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 5})
    };
    // Table 4.2 on RUB-125 limit-cycles; Table 4.1 settles.
    let oscillating = simulate(&server, &http, body(json!({"kind": "pi_ff"}))).await;
    let settled = simulate(&server, &http, body(json!({"kind": "pi"}))).await;
    browser.goto(&server.url("/runs")).await;
    browser.wait_for(&format!("#runs-table tr[data-run='{oscillating}']"), SHORT).await;
    let row = |id: i64, css: &str| format!("return !!document.querySelector(\"tr[data-run='{id}'] {css}\")");
    assert_eq!(browser.eval(&row(oscillating, ".badge.oscillating")).await, true, "a red oscillating badge");
    assert_eq!(browser.eval(&row(oscillating, ".badge.completed")).await, false, "and not the green completed one");
    assert_eq!(browser.eval(&row(settled, ".badge.completed")).await, true, "the settled run is green");
    assert_eq!(browser.eval(&row(settled, ".badge.oscillating, .badge.unsettled")).await, false);
    browser.screenshot("runs-settling-badges").await;
    assert_page_is_clean(&browser, "runs").await;
    browser.goto(&server.url(&format!("/runs/{oscillating}"))).await;
    browser.wait_for("#run-settling .badge.oscillating", SHORT).await;
    let metrics = browser.text("#run-metrics").await;
    assert!(metrics.contains("Sustained oscillation") && metrics.contains("Hz"), "{metrics}");
    assert_page_is_clean(&browser, "run").await;
    browser.goto(&server.url(&format!("/compare?runs={settled},{oscillating}"))).await;
    browser.wait_for("#compare-metrics thead .badge.oscillating", SHORT).await;
    assert_page_is_clean(&browser, "compare").await;
    browser.close().await;
}

#[tokio::test]
async fn when_the_server_goes_away_the_console_says_so_and_an_estop_it_cannot_deliver_alarms() {
    let _turn = SERIAL.lock().await;
    let dir = tempfile::tempdir().expect("a temp dir");
    let mut server = Server::start_in(dir.path());
    let http = server.client();
    server.wait_for_rig(&http).await;
    let Some(browser) = Browser::start().await else { return };
    browser.sign_in(&server).await;
    open_console(&browser, &server).await;
    let addr = server.addr().to_string();
    // The server dies (as a crash would) while the console is open.
    server.kill();
    let lost = std::time::Instant::now();
    browser
        .wait_until(
            "the link-lost banner",
            "!document.querySelector('#link-lost').hidden && document.querySelector('#st-theta').dataset.stale === 'true'",
            SHORT,
        )
        .await;
    let noticed = lost.elapsed();
    // How soon is a figure (the page reacts to the socket's close; a busy machine delays that);
    // that it says so within SHORT is the test.
    eprintln!("FIGURE console noticed the lost link after {} ms", noticed.as_millis());
    let banner = browser.text("#link-lost").await;
    assert!(banner.contains("stale") && banner.contains("watchdog"), "{banner}");
    browser.screenshot("console-link-lost").await;
    // An E-STOP that cannot be delivered raises a blocking alarm, not a toast.
    browser.click("#estop").await;
    browser.wait_until("the E-STOP alarm", "document.querySelector('#estop-failed').open", SHORT).await;
    let alarm = browser.text("#estop-failed").await;
    assert!(alarm.contains("hardware emergency stop"), "{alarm}");
    browser.screenshot("console-estop-not-delivered").await;
    browser.click("#estop-failed button").await;
    // The server comes back on the same address: the console recovers by itself.
    let server = Server::start_bound(dir.path(), &addr);
    browser
        .wait_until(
            "live again",
            "document.querySelector('#link-lost').hidden && document.querySelector('#st-connected').textContent === 'connected'",
            Duration::from_secs(20),
        )
        .await;
    let rig = server.get_json(&http, "/api/v1/rigs/sim").await;
    assert_eq!(rig["connected"], true, "{rig}");
    // While the server was gone the browser logged its refused connections, and nothing else.
    let during = browser.console_errors().await;
    assert!(during.iter().all(|e| e.contains("ERR_CONNECTION_REFUSED")), "{during:#?}");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn every_page_fits_a_phone_and_a_wide_screen_with_estop_in_view() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let id = simulate(
        &server,
        &http,
        json!({"mode": "simulate", "muscle": "am-02", "controller": {"kind": "pi"},
        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2}),
    )
    .await;
    for (width, height, name) in [(390u32, 844u32, "phone"), (1920, 1080, "wide")] {
        browser.client().set_window_size(width, height).await.expect("resize the window");
        for (path, page) in [
            ("/".to_string(), "console"),
            ("/runs".to_string(), "runs"),
            (format!("/runs/{id}"), "run"),
            ("/batches".to_string(), "batches"),
            ("/identify".to_string(), "identify"),
            ("/queue".to_string(), "queue"),
            ("/admin".to_string(), "admin"),
            ("/audit".to_string(), "audit"),
        ] {
            browser.goto(&server.url(&path)).await;
            // The page with its data (the admin pages fill their tables after loading).
            let ready = match page {
                "admin" => "#users-table tbody tr",
                "audit" => "#audit-table tbody tr",
                _ => "main",
            };
            browser.wait_for(ready, SHORT).await;
            tokio::time::sleep(Duration::from_millis(400)).await;
            let overflow = browser
                .eval("return document.documentElement.scrollWidth - document.documentElement.clientWidth")
                .await;
            if overflow.as_f64().unwrap_or(1.0) > 0.0 {
                let culprits = browser
                    .eval(
                        "return [...document.querySelectorAll('body *')]
                           .filter(e => !(e.parentElement && e.parentElement.closest('.table-wrap')) && e.getBoundingClientRect().right > innerWidth + 1)
                           .map(e => e.tagName + '#' + e.id + '.' + e.className + ' ' + Math.round(e.getBoundingClientRect().right)).slice(0, 8)
                           .concat([`inner ${innerWidth} client ${document.documentElement.clientWidth} body ${document.body.scrollWidth} main ${document.querySelector('main').scrollWidth}`],
                             [...document.querySelectorAll('main > *, body > *')].map(e => e.tagName + '#' + e.id + ' sw ' + e.scrollWidth + ' cw ' + e.clientWidth))",
                    )
                    .await;
                panic!("{page} scrolls sideways by {overflow} px at {width} px: {culprits}");
            }
            browser.screenshot(&format!("{page}-{name}")).await;
        }
        // On the console E-STOP stays in view wherever the page is scrolled.
        browser.goto(&server.url("/")).await;
        browser.wait_for("#estop", SHORT).await;
        for scroll in ["0", "document.body.scrollHeight / 2", "document.body.scrollHeight"] {
            let visible = browser
                .eval(&format!(
                    "window.scrollTo(0, {scroll}); const r = document.querySelector('#estop').getBoundingClientRect();
                     return r.top >= 0 && r.bottom <= window.innerHeight && r.left >= 0 && r.right <= window.innerWidth"
                ))
                .await;
            assert_eq!(visible, true, "E-STOP in view at {width} px scrolled to {scroll}");
        }
        assert_page_is_clean(&browser, "console").await;
    }
    browser.close().await;
}

#[tokio::test]
async fn the_live_plots_show_the_rig_at_rest_and_a_reload_its_last_seconds() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, _http)) = setup().await else { return };
    open_console(&browser, &server).await;
    // No run: the core still streams the rig at rest, and the plots draw it.
    browser
        .wait_until(
            "the rig at rest on the plots",
            "window.mlLive.samplesReceived >= 20 && window.mlLive.pointsPlotted >= 20",
            SHORT,
        )
        .await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    // A reload shows the last seconds at once (from the server's recent history), not a blank.
    browser.goto(&server.url("/")).await;
    let first = browser
        .wait_until("the recent past on reload", "window.mlLive.frames > 0 && window.mlLive.samplesReceived", SHORT)
        .await;
    assert!(first.as_f64().unwrap_or(0.0) >= 40.0, "seconds of history in the first frames: {first}");
    browser.screenshot("console-at-rest").await;
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn the_details_that_cost_trust() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    // An empty archive says how to start a run.
    browser.goto(&server.url("/runs")).await;
    let empty = browser.text("#runs-empty").await;
    assert!(empty.contains("No runs yet") && empty.contains("Console"), "{empty}");
    // A realtime run records its loop's overruns in its metrics.
    let run = server
        .run_to_end(
            &http,
            json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                                  "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}),
            LONG,
        )
        .await;
    assert!(run["metrics"]["overruns"].is_u64(), "{}", run["metrics"]);
    browser.goto(&server.url(&format!("/runs/{}", run["id"]))).await;
    browser.wait_for("#run-metrics tr[data-metric=overruns]", SHORT).await;
    // Compare says whether a delta is better or worse.
    let body = |kp: u32| {
        json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi", "kp": kp},
                                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3})
    };
    let (a, b) = (simulate(&server, &http, body(40)).await, simulate(&server, &http, body(80)).await);
    browser.goto(&server.url(&format!("/compare?runs={a},{b}"))).await;
    browser.wait_for("#compare-metrics tr[data-metric=overshoot_pct] .delta", SHORT).await;
    let overshoot = browser.text("#compare-metrics tr[data-metric=overshoot_pct]").await;
    assert!(overshoot.contains("worse"), "Kp 80 overshoots more than Kp 40: {overshoot}");
    assert_page_is_clean(&browser, "compare").await;
    // Sweep runs say which batch they belong to.
    let (status, created) = server
        .post_json(&http, "/api/v1/batches", json!({"base": {"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}, "grid": {"controller.kp": [30, 40]}}))
        .await;
    assert_eq!(status, reqwest::StatusCode::ACCEPTED, "{created}");
    let batch = created["batch_id"].as_i64().expect("a batch id");
    server.poll(&http, &format!("/api/v1/batches/{batch}"), LONG, |b| b["status"] == "completed").await;
    browser.goto(&server.url("/runs")).await;
    browser.wait_until("the batch column", &format!("[...document.querySelectorAll('#runs-table tbody td a')].filter(a => a.textContent === 'batch {batch}').length === 2"), SHORT).await;
    browser.screenshot("runs-details").await;
    assert_page_is_clean(&browser, "runs").await;
    browser.close().await;
}

#[tokio::test]
async fn a_starved_loop_is_flagged_and_every_signal_reads_out_at_the_cursor() {
    let _turn = SERIAL.lock().await;
    // A remote core at 10 kHz: wake-ups late by a tenth of its 100 µs period are the rule on this
    // machine kind (`rt-core bench-loop --rate 10000`: p50 33 µs, p99 200–280 µs).
    let core = system_tests::Core::start(&["--tcp", "127.0.0.1:0", "--rate", "10000"]);
    let endpoint = core.tcp_endpoint().expect("a TCP core");
    let server = Server::start_with(&["--rig", &format!("sim={endpoint}")]);
    let http = server.client();
    server.poll(&http, "/api/v1/rigs/sim", SHORT, |r| r["connected"] == true).await;
    let Some(browser) = Browser::start().await else { return };
    browser.sign_in(&server).await;
    browser.goto(&server.url("/")).await;
    let rig = server.get_json(&http, "/api/v1/rigs/sim").await;
    browser
        .wait_until(
            "the loop chip's lateness warning",
            "document.querySelector('#st-loop').classList.contains('warn') && document.querySelector('#st-loop').textContent",
            Duration::from_secs(15),
        )
        .await;
    let chip = browser.text("#st-loop").await;
    assert!(chip.contains("late wake-ups"), "{chip} ({})", rig["loop"]);
    // The legend reads every signal out where the cursor is, and a click hides a signal.
    browser.wait_until("the rig at rest on the plots", "window.mlLive.pointsPlotted >= 20", SHORT).await;
    let over = browser.wait_for("#plot-angle .u-over", SHORT).await;
    let hover = MouseActions::new("mouse".into()).then(PointerAction::MoveToElement {
        element: over,
        duration: None,
        x: 0.0,
        y: 0.0,
    });
    browser.client().perform_actions(hover).await.expect("hover the plot");
    let values = browser
        .eval("return [...document.querySelectorAll('#plot-angle .u-legend .u-value')].map((v) => v.textContent)")
        .await;
    let values: Vec<&str> = values.as_array().expect("legend values").iter().filter_map(Value::as_str).collect();
    assert!(
        values.len() >= 3 && values.iter().skip(1).take(2).all(|v| !v.is_empty() && *v != "--"),
        "read-outs: {values:?}"
    );
    browser.click("#plot-angle .u-legend .u-series:nth-child(3)").await;
    let hidden = browser
        .eval(
            "return document.querySelector('#plot-angle .u-legend .u-series:nth-child(3)').classList.contains('u-off')",
        )
        .await;
    assert_eq!(hidden, true, "a click on a legend entry hides its signal");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn a_technician_signs_in_with_a_password_and_sees_who_controls_the_rig() {
    let _turn = SERIAL.lock().await;
    let server = Server::start();
    let http = server.client();
    server.wait_for_rig(&http).await;
    for (name, role) in [("tech", "operator"), ("alice", "operator")] {
        let user = json!({"name": name, "role": role, "password": format!("{name}-lab-day")});
        assert_eq!(server.post_json(&http, "/api/v1/users", user).await.0, reqwest::StatusCode::CREATED);
    }
    let Some(browser) = Browser::start().await else { return };
    // Not signed in: the console sends the technician to sign in, and back.
    browser.goto(&server.url("/")).await;
    browser.wait_for("#login-form", SHORT).await;
    browser.fill("#login-user", "tech").await;
    browser.fill("#login-password", "wrong password").await;
    browser.click("#login-submit").await;
    browser.wait_until("the refusal", "!document.querySelector('#login-error').hidden", SHORT).await;
    assert!(browser.text("#login-error").await.contains("Wrong user name or password"));
    browser.fill("#login-password", "tech-lab-day").await;
    browser.click("#login-submit").await;
    browser
        .wait_until(
            "signed in",
            "location.pathname === '/' && document.querySelector('#who')?.dataset.user === 'tech'",
            SHORT,
        )
        .await;
    assert!(browser.text("#who").await.contains("operator"), "the nav shows who you are");
    browser
        .wait_until("the rig free", "document.querySelector('#st-control').textContent.startsWith('free')", SHORT)
        .await;
    // Alice's script takes the rig with a launch: the console says who has it.
    let (status, token) = server
        .post_json(&http, "/api/v1/tokens", json!({"name": "alice's", "role": "operator", "user": "alice"}))
        .await;
    assert_eq!(status, reqwest::StatusCode::CREATED);
    let alice = system_tests::client_with_token(token["token"].as_str().expect("a token"));
    let run = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 30});
    let (status, created) = server.post_json(&alice, "/api/v1/experiments", run).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
    browser
        .wait_until(
            "alice's lease shown",
            "!document.querySelector('#held').hidden && document.querySelector('#held-by').textContent === 'alice'",
            SHORT,
        )
        .await;
    browser.screenshot("console-held-by-another").await;
    // Stop is hers: refused, saying so. E-STOP is everyone's.
    browser.click("#stop").await;
    browser.wait_until("the refusal", "document.querySelector('#toast').textContent.includes('alice')", SHORT).await;
    browser.click("#estop").await;
    browser
        .wait_until("the E-STOP", "document.querySelector('#toast').textContent.includes('E-STOP acknowledged')", SHORT)
        .await;
    let ended = server.wait_for_run(&http, created["run_id"].as_i64().expect("a run"), LONG).await;
    assert_eq!(ended["end_reason"], "estop", "{}", ended["end_reason"]);
    // The browser logged the two refusals it was given (the wrong password, the held Stop), nothing else.
    let errors = browser.console_errors().await;
    assert!(
        errors.iter().all(|e| (e.contains("/api/v1/session") && e.contains("401")) || (e.contains("/stop") && e.contains("409"))),
        "{errors:#?}"
    );
    // Signing out ends the session: the console is behind the sign-in page again.
    browser.click("#sign-out").await;
    browser.wait_until("signed out", "location.pathname === '/login'", SHORT).await;
    browser.goto(&server.url("/runs")).await;
    browser.wait_until("sent to sign in", "location.pathname === '/login'", SHORT).await;
    assert_page_is_clean(&browser, "sign-in").await;
    browser.close().await;
}

#[tokio::test]
async fn a_hardware_rig_is_zeroed_from_the_console() {
    let _turn = SERIAL.lock().await;
    let file = system_tests::workspace_root().join("examples/rigs/virtual-rub-125.toml");
    let server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let http = server.client();
    server
        .poll(&http, "/api/v1/rigs/virtual-rub-125", LONG, |rig| {
            rig["connected"] == true && rig["loop"]["ticks"].as_u64().unwrap_or(0) > 0
        })
        .await;
    let Some(browser) = Browser::start().await else { return };
    browser.sign_in(&server).await;
    // The simulated rig has nothing to zero: no button.
    browser.wait_for("#rig", SHORT).await;
    browser.eval("document.querySelector('#rig').value = 'sim'; document.querySelector('#rig').dispatchEvent(new Event('change')); return true").await;
    browser.wait_until("the simulator selected", "document.querySelector('#zero-rig').hidden === true", SHORT).await;
    browser
        .eval("document.querySelector('#rig').value = 'virtual-rub-125'; document.querySelector('#rig').dispatchEvent(new Event('change')); return true")
        .await;
    browser.wait_until("the Zero button", "document.querySelector('#zero-rig').hidden === false", SHORT).await;
    browser.click("#zero-rig").await;
    browser.wait_until("the question", "document.querySelector('#unstable-dialog').open", SHORT).await;
    assert!(browser.text("#unstable-text").await.contains("rest position"));
    browser.click("#launch-anyway").await;
    browser.wait_until("the measurement shown", "!document.querySelector('#zero-result').hidden", SHORT).await;
    let shown = browser.text("#zero-result").await;
    assert!(shown.contains("Zeroed") && shown.contains("encoder count"), "{shown}");
    let audit = server.get_json(&http, "/api/v1/audit?action=zero").await;
    assert_eq!(audit["entries"][0]["actor"], "admin", "the console's user is recorded: {audit}");
    browser.screenshot("console-zeroed").await;
    browser.close().await;
}

/// A rig file's hardware safety lines on the virtual board, as the console shows them: the E-STOP
/// chain closed and valve power on; when the chain opens (4 s into the board's life) the chain reads
/// OPEN with an alarm banner, the valves' power off, and Clear trip is disabled until it closes
/// again (8 s), after which a click clears the trip.
#[tokio::test]
async fn the_console_shows_a_hardware_rigs_estop_chain_and_valve_power() {
    let _turn = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    // The chain opens 10 s after the core starts and closes at 20 s, in the core's time: the browser
    // (the slow part to start on a busy machine) is ready before the server and its core start.
    let Some(browser) = Browser::start().await else { return };
    let file = system_tests::virtual_rig_with_safety_lines(dir.path(), 10.0, 20.0);
    let server = Server::start_with(&["--rig-file", file.to_str().expect("utf-8 path")]);
    let http = server.client();
    server.poll(&http, "/api/v1/rigs/virtual-rub-125", LONG, |rig| rig["estop_input"] == "closed").await;
    browser.sign_in(&server).await;
    browser.wait_for("#rig", SHORT).await;
    browser
        .eval("document.querySelector('#rig').value = 'virtual-rub-125'; document.querySelector('#rig').dispatchEvent(new Event('change')); return true")
        .await;
    let text = |css: &str| format!("document.querySelector('{css}').textContent");
    let chain = text("#st-estop");
    let power = text("#st-power");
    // Before the chain opens (it may already have, on a slow machine: then straight on).
    let shown = browser
        .wait_until(
            "the safety lines shown",
            &format!(
                "!document.querySelector('#st-estop-chip').hidden && ({chain} === 'closed' || {chain} === 'OPEN')"
            ),
            SHORT,
        )
        .await;
    assert_eq!(shown, true);
    browser
        .wait_until(
            "the chain OPEN, an alarm, the valves' power off",
            &format!("{chain} === 'OPEN' && !document.querySelector('#estop-open').hidden && {power} === 'off'"),
            LONG,
        )
        .await;
    assert_eq!(browser.eval("return document.querySelector('#clear-trip').disabled").await, true, "Clear trip waits");
    browser.screenshot("console-estop-chain-open").await;
    browser
        .wait_until(
            "the chain closed again, the alarm gone",
            &format!("{chain} === 'closed' && document.querySelector('#estop-open').hidden && !document.querySelector('#clear-trip').disabled"),
            LONG,
        )
        .await;
    browser.click("#clear-trip").await;
    browser.wait_until("armed, the valves' power on", &format!("{power} === 'on'"), SHORT).await;
    let rig = server.get_json(&http, "/api/v1/rigs/virtual-rub-125").await;
    assert_eq!((&rig["tripped"], &rig["valve_power"]), (&json!(false), &json!("enabled")), "{rig}");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn the_console_queues_an_experiment_and_shows_the_queue_run_it() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    open_console(&browser, &server).await;
    browser
        .wait_until("the queue panel", "document.querySelector('#queue-panel').dataset.state === 'idle'", SHORT)
        .await;
    browser.click("#queue-add").await;
    browser
        .wait_until("queued", "document.querySelector('#toast').textContent.includes('Queued as item')", SHORT)
        .await;
    // It runs on its own (an idle queue starts when given work) and the panel follows it to the end.
    browser
        .wait_until(
            "the item done, with its run",
            "[...document.querySelectorAll('#queue-panel tbody tr')].some(r => r.classList.contains('done') && r.querySelector('a[href^=\"/runs/\"]'))",
            LONG,
        )
        .await;
    let queue = server.get_json(&http, "/api/v1/rigs/sim/queue").await;
    assert_eq!(queue["items"][0]["status"], "done", "{queue}");
    // The /queue page shows the same, and pausing there is what the API says.
    browser.goto(&server.url("/queue")).await;
    browser.wait_for("#queue-panel tbody tr.done", SHORT).await;
    browser.click("#queue-panel .queue-pause").await;
    browser.wait_until("paused", "document.querySelector('#queue-panel').dataset.state === 'paused'", SHORT).await;
    assert_eq!(server.get_json(&http, "/api/v1/rigs/sim/queue").await["state"], "paused");
    browser.screenshot("queue-page").await;
    assert_page_is_clean(&browser, "queue").await;
    browser.close().await;
}

#[tokio::test]
async fn a_realtime_sweep_shows_its_heat_map_like_a_simulated_one() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let sweep = json!({"mode": "realtime", "rig": "sim",
                       "base": {"controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2.5},
                       "grid": {"reference.amplitude_deg": [5, 7], "duration_s": [2.5, 3]}});
    let (status, created) = server.post_json(&http, "/api/v1/batches", sweep).await;
    assert_eq!(status, reqwest::StatusCode::ACCEPTED, "{created}");
    let id = created["batch_id"].as_i64().expect("a batch");
    browser.goto(&server.url(&format!("/batches?id={id}&rows=reference.amplitude_deg&cols=duration_s"))).await;
    let cells = browser
        .wait_until(
            "four coloured cells",
            "document.querySelectorAll('#heatmap td a[data-value]').length === 4 && 4",
            LONG,
        )
        .await;
    assert_eq!(cells, 4);
    browser
        .wait_until("the batch completes", "document.querySelector('#batch-status').textContent === 'completed'", LONG)
        .await;
    browser.screenshot("batch-realtime-heatmap").await;
    assert_page_is_clean(&browser, "batches").await;
    browser.close().await;
}

#[tokio::test]
async fn a_run_replays_in_the_console_labelled_as_a_replay() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let id = simulate(
        &server,
        &http,
        json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3}),
    )
    .await;
    browser.goto(&server.url(&format!("/runs/{id}"))).await;
    browser.wait_for("#replay-link", SHORT).await;
    browser.click("#replay-link").await;
    browser.wait_until("the replay banner", "!document.querySelector('#replay-banner').hidden", SHORT).await;
    assert!(browser.text("#replay-banner").await.contains("REPLAY"), "it says so");
    browser
        .wait_until(
            "the run played on the plots",
            "window.mlLive.samplesReceived >= 1500 && window.mlLive.pointsPlotted > 0",
            LONG,
        )
        .await;
    browser.click("#replay-toggle").await;
    browser.wait_until("paused", "document.querySelector('#replay-banner').dataset.state === 'paused'", SHORT).await;
    browser.screenshot("console-replay").await;
    // The rig itself stays live beside the replay.
    assert_eq!(browser.text("#st-connected").await, "connected");
    assert_page_is_clean(&browser, "console (replay)").await;
    browser.close().await;
}

/// A run the console did not launch (a script's, another user's) is followed with its own gains:
/// the form's Table 4.1 is no change from a run launched with the table's gains, so nothing says
/// "not applied" and Apply is not offered until a gain really differs.
#[tokio::test]
async fn a_run_launched_elsewhere_shows_no_change_until_a_gain_differs() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 20});
    let (status, created) = server.post_json(&http, "/api/v1/experiments", body).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
    open_console(&browser, &server).await;
    browser.wait_until("the run is followed", "!document.querySelector('#apply-gains').hidden", SHORT).await;
    tokio::time::sleep(std::time::Duration::from_millis(700)).await;
    let state =
        "return [document.querySelector('#apply-gains').disabled, document.querySelector('#gains-live').textContent]";
    let shown = browser.eval(state).await;
    assert_eq!(shown[0], true, "nothing to apply: {shown}");
    assert!(!shown[1].as_str().unwrap_or_default().contains("not applied"), "{shown}");
    browser.fill("#g-kp", "70").await;
    browser.wait_until("Apply is offered", "!document.querySelector('#apply-gains').disabled", SHORT).await;
    assert!(browser.text("#gains-live").await.contains("Changed: not applied"));
    browser.fill("#g-kp", "65").await;
    browser.wait_until("no change again", "document.querySelector('#apply-gains').disabled", SHORT).await;
    let said = browser.eval("return document.querySelector('#gains-live').textContent").await;
    assert!(!said.as_str().unwrap_or_default().contains("not applied"), "{said}");
    let (status, _) = server.post_json(&http, "/api/v1/rigs/sim/stop", json!({})).await;
    assert!(status.is_success());
    browser.close().await;
}

/// The rig bar never shows a run running beside TRIPPED: at the moment the trip shows, the run
/// reads as ended; and θ follows the sample frames, not only the once-a-second status.
/// Apply judges the change the core would make: the running run's own experiment (another
/// user's sine, whatever the form says) from its time now. Kp 100 on RUB-125 is unsafe for the
/// form's 5° step and a caution on the running sine, so it is applied without a question; Kp 1500
/// is unsafe on both, so Apply asks, naming the reasons, and declined nothing reaches the core.
#[tokio::test]
async fn apply_judges_the_running_run_from_its_time_now_not_the_form() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let body = json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
                      "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 25});
    let (status, created) = server.post_json(&http, "/api/v1/experiments", body).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
    let id = created["run_id"].as_i64().expect("a run id");
    open_console(&browser, &server).await;
    assert_eq!(value_of(&browser, "#ref-kind").await, "step", "the form says step");
    browser.wait_until("the run is followed", "!document.querySelector('#apply-gains').hidden", SHORT).await;
    // The run's launcher (the tests' token) holds the rig: this admin takes it over.
    browser.click("#take-over").await;
    browser.wait_until("asked to take over", "document.querySelector('#unstable-dialog').open", SHORT).await;
    browser.click("#launch-anyway").await;
    browser.wait_until("in control", "document.querySelector('#take-over').hidden", SHORT).await;
    let history = || async {
        let run = server.get_json(&http, &format!("/api/v1/runs/{id}")).await;
        run["gain_history"].as_array().map(Vec::len).unwrap_or_default()
    };
    let open = "document.querySelector('#unstable-dialog').open";

    browser.fill("#g-kp", "100").await;
    wait_for_verdict(&browser, "unsafe").await;
    browser.wait_until("Apply is offered", "!document.querySelector('#apply-gains').disabled", SHORT).await;
    browser.click("#apply-gains").await;
    browser
        .wait_until(
            "applied without a question",
            "document.querySelector('#gains-live').textContent.match(/applied by the core|Acknowledged by the core/)",
            SHORT,
        )
        .await;
    assert_eq!(browser.eval(&format!("return {open}")).await, false, "no confirmation for a caution");
    assert_eq!(history().await, 1, "the change reached the core");

    browser.fill("#g-kp", "1500").await;
    browser.wait_until("Apply is offered again", "!document.querySelector('#apply-gains').disabled", SHORT).await;
    browser.click("#apply-gains").await;
    browser.wait_until("Apply asks first", open, SHORT).await;
    let (title, text) = (browser.text("#unstable-title").await, browser.text("#unstable-text").await);
    assert!(title.contains(&format!("run {id}")), "{title}");
    assert!(text.starts_with("Unsafe: "), "the confirmation names the verdict and its reasons: {text}");
    browser.screenshot("console-confirm-apply").await;
    browser.click("#unstable-dialog button[value=cancel]").await;
    browser
        .wait_until("declined", "document.querySelector('#gains-live').textContent.includes('keeps its gains')", SHORT)
        .await;
    assert_eq!(history().await, 1, "a declined change is not sent");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

/// Another user's console follows who runs the rig and how their runs end: control shows the
/// launcher soon after their run starts (5 s, well inside the 10 s poll it once waited for, and
/// loose enough for a busy machine), not "free" until the next poll; and "Last run" is the
/// run that just tripped, even one that started and tripped between two status frames.
#[tokio::test]
async fn another_users_run_shows_its_holder_at_once_and_its_trip_as_the_last_run() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    open_console(&browser, &server).await;
    browser
        .wait_until("control is free", "document.querySelector('#st-control').textContent.startsWith('free')", SHORT)
        .await;
    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
    let step = |duration_s: f64| {
        json!({"rig": "sim", "mode": "realtime", "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": 3}, "duration_s": duration_s})
    };
    let (status, created) = server.post_json(&http, "/api/v1/experiments", step(20.0)).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
    let first = created["run_id"].as_i64().expect("a run id");
    browser
        .wait_until(
            "the launcher shown in control",
            "document.querySelector('#st-control').textContent.includes('tests-admin')",
            std::time::Duration::from_secs(5),
        )
        .await;
    let (status, stopped) = server.post_json(&http, "/api/v1/rigs/sim/stop", json!({})).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{stopped}");
    let shows = |id: i64| format!("document.querySelector('#result-link').textContent === 'run {id}'");
    browser.wait_until("the stopped run is the last run", &shows(first), SHORT).await;

    // A run that trips at once: launched and E-STOPped within one status frame.
    let (status, created) = server.post_json(&http, "/api/v1/experiments", step(5.0)).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{created}");
    let (status, _) = server.post_json(&http, "/api/v1/rigs/sim/estop", json!({})).await;
    assert_eq!(status, reqwest::StatusCode::OK);
    let second = created["run_id"].as_i64().expect("a run id");
    browser.wait_until("the tripped run is the last run", &shows(second), SHORT).await;
    let badge = browser.text("#result-status").await;
    assert!(badge.contains("tripped") || badge.contains("aborted"), "{badge}");
    assert_eq!(browser.eval("return document.querySelector('#st-run').textContent").await, "none");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn the_rig_bar_never_shows_a_run_running_beside_a_trip() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    open_console(&browser, &server).await;
    browser.fill("#duration", "30").await;
    browser.click("#start").await;
    browser.wait_until("samples arrive", "window.mlLive.samplesReceived > 200", SHORT).await;
    browser
        .wait_until("the run shows", "document.querySelector('#st-run').textContent.includes('running')", SHORT)
        .await;
    browser
        .eval(
            "window.mlSeen = { atTrip: null, thetaChanges: 0 };
             const trip = document.querySelector('#st-trip');
             new MutationObserver(() => {
               if (window.mlSeen.atTrip === null && trip.textContent.startsWith('TRIPPED'))
                 window.mlSeen.atTrip = document.querySelector('#st-run').textContent;
             }).observe(trip, { childList: true, characterData: true, subtree: true });
             new MutationObserver(() => { window.mlSeen.thetaChanges += 1; })
               .observe(document.querySelector('#st-theta'), { childList: true, characterData: true, subtree: true });
             return 1",
        )
        .await;
    tokio::time::sleep(std::time::Duration::from_millis(2500)).await;
    let changes = browser.eval("return window.mlSeen.thetaChanges").await.as_i64().unwrap_or_default();
    assert!(changes >= 4, "θ follows the frames (the status alone comes once a second): {changes} changes in 2.5 s");
    browser.click("#estop").await;
    browser
        .wait_until("the trip shows", "document.querySelector('#st-trip').textContent.startsWith('TRIPPED')", SHORT)
        .await;
    let at_trip = browser.eval("return window.mlSeen.atTrip").await;
    assert!(!at_trip.as_str().unwrap_or("running").contains("running"), "beside TRIPPED the bar said {at_trip}");
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    assert!(!browser.text("#st-run").await.contains("running"), "a status frame did not bring the run back");
    let rig = server.get_json(&http, "/api/v1/rigs/sim").await;
    assert_eq!(rig["running_run"], json!(null), "the run did end: {rig}");
    browser.close().await;
}

/// Every way the console actuates passes one gate: with an unsafe verdict on screen, Start and Add to
/// queue each show the confirmation naming the reasons, a declined one sends nothing, and only the
/// click on it acknowledges them (the request then carries exactly the reasons shown). Apply's
/// confirmation is `estop_is_fixed_in_place_and_works_while_a_confirmation_is_open`'s.
#[tokio::test]
async fn every_actuating_path_asks_before_an_unsafe_experiment_and_only_a_click_acknowledges() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    // The queue waits, so the item is looked at, not run.
    let (status, paused) = server.post_json(&http, "/api/v1/rigs/sim/queue/pause", json!({})).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{paused}");
    open_console(&browser, &server).await;
    browser.fill("#g-kp", "1500").await;
    wait_for_verdict(&browser, "unsafe").await;
    let open = "document.querySelector('#unstable-dialog').open";
    let queued = || async { server.get_json(&http, "/api/v1/rigs/sim/queue").await["items"].as_array().map(Vec::len) };
    let runs = || async { server.get_json(&http, "/api/v1/runs?limit=1").await["total"].as_i64() };
    let runs_before = runs().await;

    // Add to queue asks, names the reasons and that it runs unattended; declined, nothing is queued.
    browser.click("#queue-add").await;
    browser.wait_until("Add to queue asks first", open, SHORT).await;
    let (title, text) = (browser.text("#unstable-title").await, browser.text("#unstable-text").await);
    assert!(title.contains("queue") && title.contains("unattended"), "{title}");
    assert!(text.starts_with("Unsafe: "), "the confirmation names the verdict and its reasons: {text}");
    browser.screenshot("console-confirm-queue").await;
    browser.click("#unstable-dialog button[value=cancel]").await;
    browser.wait_until("declined", "document.querySelector('#toast').textContent.includes('Not queued')", SHORT).await;
    assert_eq!(queued().await, Some(0), "a declined item is not queued");

    // Start asks the same; declined, nothing is launched.
    browser.click("#start").await;
    browser.wait_until("Start asks first", open, SHORT).await;
    assert!(browser.text("#unstable-text").await.starts_with("Unsafe: "));
    browser.screenshot("console-confirm-launch").await;
    browser.click("#unstable-dialog button[value=cancel]").await;
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    assert_eq!(runs().await, runs_before, "a declined launch launches nothing");

    // Accepted, the item carries the reasons the person accepted: those of the verdict shown.
    browser.click("#queue-add").await;
    browser.wait_until("Add to queue asks again", open, SHORT).await;
    browser.click("#launch-anyway").await;
    browser
        .wait_until("queued", "document.querySelector('#toast').textContent.includes('Queued as item')", SHORT)
        .await;
    assert_eq!(queued().await, Some(1));
    // What the console checked, checked again by the API: its reasons are the ones to accept.
    let checked = browser.eval("return window.mlConsole.analysisKey()").await;
    let checked: Value = serde_json::from_str(checked.as_str().expect("the form as JSON")).expect("JSON");
    let (status, verdict) = server.post_json(&http, "/api/v1/analysis", checked).await;
    assert_eq!((status, verdict["verdict"].as_str()), (reqwest::StatusCode::OK, Some("unsafe")), "{verdict}");
    let audit = server.get_json(&http, "/api/v1/audit?action=queue_add").await;
    let request = &audit["entries"][0]["request"];
    let acknowledged = request["experiment"]["acknowledge"].as_array().cloned().unwrap_or_default();
    assert!(!acknowledged.is_empty(), "the accepted reasons are sent: {request}");
    assert_eq!(Some(&acknowledged), verdict["reasons"].as_array(), "exactly the reasons of the verdict shown");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

/// The E-STOP button is at one fixed place at both widths whatever banner shows, and a click on it
/// while the confirmation of a risky gain change is open stops the rig, closes the dialog and
/// applies nothing.
#[tokio::test]
async fn estop_is_fixed_in_place_and_works_while_a_confirmation_is_open() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let where_is = "const r = document.querySelector('#estop').getBoundingClientRect(); \
                    return [Math.round(innerWidth - r.right), Math.round(innerHeight - r.bottom)]";
    for (width, height) in [(1440, 900), (390, 844)] {
        browser.client().set_window_size(width, height).await.expect("resize the window");
        open_console(&browser, &server).await;
        let plain = browser.eval(where_is).await;
        // A banner appears (the rig held by another user): the button does not move.
        browser.eval("document.querySelector('#held').hidden = false; return 1").await;
        let with_banner = browser.eval(where_is).await;
        assert_eq!(plain, with_banner, "at {width} px the E-STOP moved when a banner appeared");
        browser.eval("document.querySelector('#held').hidden = true; return 1").await;
    }
    browser.client().set_window_size(1440, 900).await.expect("resize the window");
    open_console(&browser, &server).await;
    browser.fill("#duration", "30").await;
    browser.click("#start").await;
    browser.wait_until("samples arrive", "window.mlLive.samplesReceived > 100", SHORT).await;
    browser.fill("#g-kp", "650").await;
    browser.wait_until("Apply is offered", "!document.querySelector('#apply-gains').disabled", SHORT).await;
    browser.click("#apply-gains").await;
    browser.wait_until("the change asks first", "document.querySelector('#unstable-dialog').open", SHORT).await;
    browser.screenshot("console-estop-over-dialog").await;
    // A real click at the button's place (WebDriver refuses clicks on elements under others).
    browser.click("#estop").await;
    browser
        .wait_until("the trip shows", "document.querySelector('#st-trip').textContent.startsWith('TRIPPED')", SHORT)
        .await;
    assert_eq!(browser.eval("return document.querySelector('#unstable-dialog').open").await, false, "closed");
    let rig = server.get_json(&http, "/api/v1/rigs/sim").await;
    assert_eq!(rig["state"]["trip"]["reason"], "estop", "{rig}");
    let run = server.get_json(&http, "/api/v1/runs?limit=1").await["runs"][0].clone();
    let id = run["id"].as_i64().expect("the run");
    let history = server.get_json(&http, &format!("/api/v1/runs/{id}")).await["gain_history"].clone();
    assert_eq!(history, json!([]), "the declined change was not applied");
    assert_page_is_clean(&browser, "console").await;
}
