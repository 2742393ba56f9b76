//! The console's live scope in a real headless Chromium against the real `muscle-lab` and its
//! simulated rig: at rest it spans the rig's envelope, a run that ends or trips stays on screen
//! (its last window, frozen and labelled) until the next run starts, its legends always read the
//! latest values, and its plots follow the window's width (a resize, a phone's rotation).
//!
//! The uPlot instances are read where the console exposes them (`window.mlScope.plots`).

use std::time::Duration;

use serde_json::Value;
use system_tests::browser::Browser;
use system_tests::console::*;

/// One browser test at a time.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The live plots' x and y scales and their data's time span, by plot.
async fn scales(browser: &Browser) -> Value {
    browser
        .eval(
            "const out = {};
             for (const [name, u] of Object.entries(window.mlScope.plots)) {
               const t = u.data[0];
               out[name] = {x: [u.scales.x.min, u.scales.x.max], y: [u.scales.y.min, u.scales.y.max],
                            t: [t[0], t[t.length - 1]], points: t.length};
             }
             return out;",
        )
        .await
}

/// The legend read-outs of every live plot's signals (the time column left out), by plot.
async fn legends(browser: &Browser) -> Value {
    browser
        .eval(
            "const out = {};
             for (const name of ['angle', 'error', 'pressure']) {
               out[name] = [...document.querySelectorAll(`#plot-${name} .u-legend .u-series`)].slice(1)
                 .map((row) => [row.querySelector('.u-label').textContent, row.querySelector('.u-value').textContent]);
             }
             return out;",
        )
        .await
}

/// Asserts every measured signal's legend shows a number (the predicted θ may have none).
fn assert_legends_read_numbers(legends: &Value, when: &str) {
    for (plot, rows) in legends.as_object().expect("legends by plot") {
        let rows = rows.as_array().expect("legend rows");
        assert!(!rows.is_empty(), "{when}: no legend on the {plot} plot");
        for row in rows {
            let (label, value) = (row[0].as_str().unwrap_or_default(), row[1].as_str().unwrap_or_default());
            if label.contains("predicted") {
                continue;
            }
            assert!(
                value.trim().parse::<f64>().is_ok(),
                "{when}: the {plot} legend shows {label} = {value:?}: {legends}"
            );
        }
    }
}

fn pair(value: &Value) -> (f64, f64) {
    (value[0].as_f64().unwrap_or(f64::NAN), value[1].as_f64().unwrap_or(f64::NAN))
}

/// What the scope says it shows: its state (`rest`, `run`, `ended`), run and caption.
async fn scope_state(browser: &Browser) -> Value {
    browser
        .eval(
            "const s = document.querySelector('#scope-state');
             return {state: s.dataset.state, run: s.dataset.run, text: s.textContent, shown: !s.hidden};",
        )
        .await
}

#[tokio::test]
async fn at_rest_the_scope_spans_the_rigs_envelope_and_its_legends_read_the_latest_values() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let rig = server.get_json(&http, "/api/v1/rigs/sim").await;
    let max_angle_deg = rig["rig"]["max_angle_deg"].as_f64().expect("the rig's angle envelope");
    let max_pressure_psi = rig["rig"]["max_pressure_psi"].as_f64().expect("the rig's pressure limit");
    open_console(&browser, &server).await;
    browser.wait_until("the rig at rest on the plots", "window.mlLive.pointsPlotted >= 20", SHORT).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let at_rest = scales(&browser).await;
    // The envelope, not the few hundredths of a degree or psi the readings wander by.
    assert_eq!(pair(&at_rest["angle"]["y"]), (-max_angle_deg, max_angle_deg), "θ at rest: {at_rest}");
    assert_eq!(pair(&at_rest["error"]["y"]), (-max_angle_deg, max_angle_deg), "error at rest: {at_rest}");
    assert_eq!(pair(&at_rest["pressure"]["y"]), (0.0, max_pressure_psi), "pressures at rest: {at_rest}");
    // The last 10 s before now, in seconds: no core uptime like 1,160.5 on the time axis.
    for plot in ["angle", "error", "pressure"] {
        let (min, max) = pair(&at_rest[plot]["x"]);
        assert!((max - 0.0).abs() < 1e-9 && (min + 10.0).abs() < 1e-9, "{plot} spans the window: {at_rest}");
        let (first, last) = pair(&at_rest[plot]["t"]);
        assert!(first >= -10.0 && last <= 0.0, "{plot}'s readings within the window: {at_rest}");
    }
    let state = scope_state(&browser).await;
    assert_eq!(state["state"], "rest", "{state}");
    assert!(state["text"].as_str().unwrap_or_default().contains("at rest"), "{state}");
    // No cursor on a plot: every legend reads the latest value, not "–".
    assert_legends_read_numbers(&legends(&browser).await, "at rest");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

#[tokio::test]
async fn a_tripped_run_stays_on_the_scope_frozen_and_labelled_until_the_next_run() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    open_console(&browser, &server).await;
    browser.wait_until("the gains are loaded", "document.querySelector('#g-kp').value === '65'", SHORT).await;
    verdict_now(&browser).await;
    browser.fill("#duration", "30").await;
    browser.click("#start").await;
    let running = browser
        .wait_until(
            "the run shows as running",
            "document.querySelector('#st-run a') && document.querySelector('#st-run a').textContent",
            SHORT,
        )
        .await;
    let run: i64 = running
        .as_str()
        .and_then(|t| t.split_whitespace().nth(1))
        .and_then(|id| id.parse().ok())
        .unwrap_or_else(|| panic!("the running run's id in {running}"));
    browser
        .wait_until(
            "more than a window of the run on the scope",
            "window.mlScope.plots.angle.data[0].length > 0 && window.mlScope.plots.angle.data[0].at(-1) >= 11",
            Duration::from_secs(25),
        )
        .await;
    let state = scope_state(&browser).await;
    assert_eq!((&state["state"], &state["run"]), (&Value::from("run"), &Value::from(run.to_string())), "{state}");
    browser.click("#estop").await;
    browser
        .wait_until("the trip shows", "document.querySelector('#st-trip').textContent.startsWith('TRIPPED')", SHORT)
        .await;
    // The rig at rest streams again (20 readings a second): the run's window stays.
    tokio::time::sleep(Duration::from_millis(2000)).await;
    let frozen = scales(&browser).await;
    for plot in ["angle", "error", "pressure"] {
        let (min, max) = pair(&frozen[plot]["x"]);
        let (first, last) = pair(&frozen[plot]["t"]);
        assert!((max - min - 10.0).abs() < 1e-6, "{plot}: still the 10 s window: {frozen}");
        assert!((11.0..30.0).contains(&last) && (max - last).abs() < 1e-6, "{plot}: ends at the trip: {frozen}");
        assert!(first >= min && first < min + 0.1, "{plot}: the 10 s before the trip: {frozen}");
        assert!(frozen[plot]["points"].as_u64().unwrap_or(0) > 100, "{plot}: the run's samples: {frozen}");
    }
    // The window ends where the run did: at its trip, in run time (not the rig's readings since).
    let archived = server.get_json(&http, &format!("/api/v1/runs/{run}")).await;
    let trip_t_s = archived["events"]
        .as_array()
        .and_then(|events| events.iter().find(|e| e["kind"] == "tripped"))
        .and_then(|e| e["body"]["trip"]["t_s"].as_f64())
        .unwrap_or_else(|| panic!("the run's trip and its time: {}", archived["events"]));
    let (_, last) = pair(&frozen["angle"]["t"]);
    assert!((last - trip_t_s).abs() < 0.05, "the frozen window ends at the trip ({trip_t_s} s): {frozen}");
    let state = scope_state(&browser).await;
    let caption = state["text"].as_str().unwrap_or_default();
    assert_eq!(state["state"], "ended", "{state}");
    assert!(state["shown"] == true && caption.contains(&format!("Run {run}")), "{state}");
    assert!(caption.contains("tripped") && caption.contains("estop") && caption.contains("frozen"), "{state}");
    assert_legends_read_numbers(&legends(&browser).await, "frozen after the trip");
    browser.screenshot("scope-frozen-after-trip").await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(scales(&browser).await, frozen, "nothing moves on a frozen scope");

    // The next run takes the scope over, live, then stays on it when it completes.
    browser.click("#clear-trip").await;
    browser.wait_until("armed again", "document.querySelector('#st-trip').textContent === 'armed'", SHORT).await;
    browser.fill("#duration", "2").await;
    verdict_now(&browser).await;
    browser.click("#start").await;
    let next = browser
        .wait_until(
            "the next run on the scope",
            &format!(
                "document.querySelector('#scope-state').dataset.state === 'run'
                 && document.querySelector('#scope-state').dataset.run !== '{run}'
                 && document.querySelector('#scope-state').dataset.run"
            ),
            SHORT,
        )
        .await;
    let next = next.as_str().unwrap_or_default().to_string();
    browser
        .wait_until(
            "the completed run frozen on the scope",
            "document.querySelector('#scope-state').dataset.state === 'ended'
             && document.querySelector('#scope-state').textContent.includes('completed')",
            LONG,
        )
        .await;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let state = scope_state(&browser).await;
    assert!(state["text"].as_str().unwrap_or_default().contains(&format!("Run {next}")), "{state}");
    let ended = scales(&browser).await;
    let (min, max) = pair(&ended["angle"]["x"]);
    let (first, last) = pair(&ended["angle"]["t"]);
    assert!((min, max) == (0.0, 10.0), "a 2 s run on the 10 s window from its start: {ended}");
    assert!(first < 0.1 && (1.9..2.1).contains(&last), "the whole 2 s run: {ended}");
    assert_legends_read_numbers(&legends(&browser).await, "frozen after completing");
    assert_page_is_clean(&browser, "console").await;
    browser.close().await;
}

/// The width of each plot's canvas (CSS px), of its container, and how far the page scrolls sideways.
async fn widths(browser: &Browser) -> Value {
    browser
        .eval(
            "const plots = [...document.querySelectorAll('.plot')].map((c) => ({id: c.id, container: c.clientWidth,
               canvas: c.querySelector('canvas') ? c.querySelector('canvas').getBoundingClientRect().width : null}));
             return {plots, inner: innerWidth, overflow: document.documentElement.scrollWidth - document.documentElement.clientWidth};",
        )
        .await
}

/// Waits until every plot's canvas is as wide as its container (uPlot's minimum of 300 px aside)
/// and within the window, and the page does not scroll sideways; returns the widths.
async fn wait_for_plots_to_fit(browser: &Browser, page: &str, width: u32) -> Value {
    let fits = "[...document.querySelectorAll('.plot')].every((c) => { const canvas = c.querySelector('canvas');
                  const box = canvas && canvas.getBoundingClientRect();
                  return box && Math.abs(box.width - Math.max(300, c.clientWidth)) <= 2 && box.right <= innerWidth + 1; })
                && document.documentElement.scrollWidth <= document.documentElement.clientWidth";
    let deadline = std::time::Instant::now() + SHORT;
    while browser.eval(&format!("return {fits}")).await != true {
        assert!(
            std::time::Instant::now() < deadline,
            "the {page} plots never fit a {width} px window: {}",
            widths(browser).await
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    widths(browser).await
}

#[tokio::test]
async fn the_plots_follow_the_window_when_it_is_resized_or_rotated() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let run = simulate(
        &server,
        &http,
        serde_json::json!({"mode": "simulate", "muscle": "rub-125", "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2}),
    )
    .await;
    let pages =
        [("/".to_string(), "console"), (format!("/runs/{run}"), "run"), (format!("/compare?runs={run}"), "compare")];
    for (path, page) in pages {
        browser.client().set_window_size(1400, 900).await.expect("resize the window");
        browser.goto(&server.url(&path)).await;
        browser.wait_for(".plot canvas", SHORT).await;
        let wide = wait_for_plots_to_fit(&browser, page, 1400).await;
        // A phone turned from landscape to portrait, then back.
        browser.client().set_window_size(844, 390).await.expect("resize the window");
        wait_for_plots_to_fit(&browser, page, 844).await;
        browser.client().set_window_size(390, 844).await.expect("resize the window");
        let narrow = wait_for_plots_to_fit(&browser, page, 390).await;
        let canvas = |w: &Value| w["plots"][0]["canvas"].as_f64().unwrap_or(f64::NAN);
        assert!(canvas(&narrow) < 390.0 && canvas(&wide) > 600.0, "{page}: {wide} then {narrow}");
        browser.client().set_window_size(1400, 900).await.expect("resize the window");
        let again = wait_for_plots_to_fit(&browser, page, 1400).await;
        assert!((canvas(&again) - canvas(&wide)).abs() <= 2.0, "{page}: back to {wide}: {again}");
        assert_page_is_clean(&browser, page).await;
    }
    browser.close().await;
}
