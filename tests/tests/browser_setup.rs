//! The console keeps what the technician set up, and the run pages say plainly what a run did, in a
//! real headless Chromium against the real `muscle-lab`: the experiment form and the gains survive
//! a visit to another page and a reload, per signed-in user and rig; a tracking run that rings is
//! badged as oscillating; Compare overlays several signals at once.

use fantoccini::actions::{InputSource, MouseActions, PointerAction};
use serde_json::json;
use system_tests::console::*;

/// One browser test at a time.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The form as the console shows it: reference kind, period, duration, law and Kp.
async fn form_shown(browser: &system_tests::browser::Browser) -> serde_json::Value {
    browser
        .eval(
            "const v = (id) => document.querySelector(id)?.value ?? null;
             return [v('#ref-kind'), v('#r-period_s'), v('#duration'), v('#controller-kind'), v('#g-kp')]",
        )
        .await
}

#[tokio::test]
async fn the_console_keeps_the_form_per_user_and_rig_across_pages() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let tech = json!({"name": "tech", "role": "operator", "password": "tech-lab-day"});
    assert_eq!(server.post_json(&http, "/api/v1/users", tech).await.0, reqwest::StatusCode::CREATED);
    open_console(&browser, &server).await;
    let table = form_shown(&browser).await;
    assert_eq!(table[0], "step", "{table}");
    let table_kp = table[4].as_str().unwrap_or_default().to_string();
    assert_ne!(table_kp, "80", "Table 4.1's Kp is not the one typed here");

    // A 12 s sine with Kp 80, as a technician types it.
    browser
        .eval(
            "const k = document.querySelector('#ref-kind'); k.value = 'sine';
             k.dispatchEvent(new Event('change'))",
        )
        .await;
    browser.wait_for("#r-period_s", SHORT).await;
    browser.fill("#r-period_s", "12").await;
    browser.fill("#duration", "24").await;
    browser.fill("#g-kp", "80").await;
    browser.goto(&server.url("/runs")).await;
    browser.wait_for("#runs-table", SHORT).await;
    open_console(&browser, &server).await;
    let kept = "document.querySelector('#ref-kind').value === 'sine'";
    browser.wait_until("the sine kept", kept, SHORT).await;
    assert_eq!(
        form_shown(&browser).await,
        json!(["sine", "12", "24", "pi", "80"]),
        "the form came back as it was left"
    );
    // The verdict answers the form shown, not Table 4.1.
    let verdict = verdict_now(&browser).await;
    assert!(["ok", "caution", "unsafe"].contains(&verdict.as_str()), "{verdict}");
    let key = browser.eval("return window.mlConsole.analysisKey()").await;
    assert!(key.as_str().unwrap_or_default().contains("\"kp\":80"), "{key}");
    // The report's gains are one click away.
    browser.click("#load-table-41").await;
    let back = format!("document.querySelector('#g-kp').value === {table_kp:?}");
    browser.wait_until("Table 4.1 again", &back, SHORT).await;
    browser.fill("#g-kp", "80").await;
    assert_page_is_clean(&browser, "console").await;

    // Another user on the same browser and rig starts from the report's, not from these.
    browser.click("#sign-out").await;
    browser.wait_until("signed out", "location.pathname === '/login'", SHORT).await;
    browser.fill("#login-user", "tech").await;
    browser.fill("#login-password", "tech-lab-day").await;
    browser.click("#login-submit").await;
    let signed_in = "location.pathname === '/' && document.querySelector('#who')?.dataset.user === 'tech'";
    browser.wait_until("signed in as tech", signed_in, SHORT).await;
    browser.wait_until("the gains are loaded", "document.querySelector('#g-kp').value !== ''", SHORT).await;
    let theirs = form_shown(&browser).await;
    assert_eq!(theirs[0], "step", "{theirs}");
    assert_eq!(theirs[4].as_str(), Some(table_kp.as_str()), "{theirs}");
    browser.close().await;
}

/// A sine whose loop rings at 8.5 Hz (RUB-125 with 300 psi/rad of Kp, the valves' lag) gets the
/// same red "oscillating" badge as a step that does, in the API's metrics and the runs list; Table
/// 4.1's calm sine stays green.
#[tokio::test]
async fn a_sine_that_oscillates_is_listed_as_oscillating_and_a_calm_one_is_not() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let sine = |controller: serde_json::Value| {
        json!({"mode": "simulate", "muscle": "rub-125", "controller": controller,
               "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 4}, "duration_s": 8})
    };
    let ringing = simulate(&server, &http, sine(json!({"kind": "pi", "kp": 300}))).await;
    let calm = simulate(&server, &http, sine(json!({"kind": "pi"}))).await;
    let run = server.get_json(&http, &format!("/api/v1/runs/{ringing}")).await;
    let hz = run["metrics"]["sustained_oscillation"]["frequency_hz"].as_f64();
    assert!(hz.is_some_and(|f| (f - 8.5).abs() < 1.0), "the ringing in the run's metrics: {run}");
    let run = server.get_json(&http, &format!("/api/v1/runs/{calm}")).await;
    assert!(run["metrics"].get("sustained_oscillation").is_none(), "{run}");
    browser.goto(&server.url("/runs")).await;
    browser.wait_for(&format!("#runs-table tr[data-run='{ringing}']"), SHORT).await;
    let row = |id: i64, css: &str| format!("return !!document.querySelector(\"tr[data-run='{id}'] {css}\")");
    assert_eq!(browser.eval(&row(ringing, ".badge.oscillating")).await, true, "a red oscillating badge");
    assert_eq!(browser.eval(&row(ringing, ".badge.completed")).await, false, "and not the green completed one");
    assert_eq!(browser.eval(&row(calm, ".badge.completed")).await, true, "the calm sine is green");
    assert_eq!(browser.eval(&row(calm, ".badge.oscillating, .badge.unsettled")).await, false);
    assert_page_is_clean(&browser, "runs").await;
    browser.close().await;
}

/// Compare overlays several signals at once, one plot each with a shared cursor, and names each
/// run by its id, law, reference amplitude and muscle.
#[tokio::test]
async fn compare_overlays_several_signals_each_run_named_by_amplitude_and_muscle() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let step = |muscle: &str, amplitude_deg: f64| {
        json!({"mode": "simulate", "muscle": muscle, "controller": {"kind": "pi"},
               "reference": {"kind": "step", "amplitude_deg": amplitude_deg}, "duration_s": 2})
    };
    let a = simulate(&server, &http, step("am-02", 5.0)).await;
    let b = simulate(&server, &http, step("rub-125", 3.0)).await;
    browser.goto(&server.url(&format!("/compare?runs={a},{b}"))).await;
    browser.wait_until("the comparison", "document.querySelector('#plot-overlay').dataset.runs === '2'", SHORT).await;
    for signal in ["error_deg", "p1_psi"] {
        browser.click(&format!("#compare-signals input[value={signal}]")).await;
    }
    let three = "document.querySelector('#plot-overlay').dataset.signals === 'theta_deg,error_deg,p1_psi'";
    browser.wait_until("three signals overlaid", three, SHORT).await;
    let plots = browser
        .eval(
            "return ['#plot-overlay', '#plot-difference'].map(box =>
               [...document.querySelectorAll(`${box} > .plot`)].map(p => [p.dataset.signal, !!p.querySelector('canvas'), p.textContent]))",
        )
        .await;
    let (legend_a, legend_b) =
        (format!("run {a} · pi · step 5.0° · AM-02"), format!("run {b} · pi · step 3.0° · RUB-125"));
    for (i, signal) in ["theta_deg", "error_deg", "p1_psi"].into_iter().enumerate() {
        let overlay = &plots[0][i];
        assert_eq!(overlay[0], signal, "{plots}");
        assert_eq!(overlay[1], true, "drawn: {plots}");
        let text = overlay[2].as_str().unwrap_or_default();
        assert!(text.contains(&legend_a) && text.contains(&legend_b), "each run named in the {signal} plot: {text}");
        assert_eq!(plots[1][i][0], signal, "a difference plot per signal: {plots}");
    }
    // One cursor: hovering the θ plot reads every plot out at that time.
    let over = browser.wait_for("#plot-overlay > .plot[data-signal=theta_deg] .u-over", SHORT).await;
    let mouse = MouseActions::new("mouse".into()).then(PointerAction::MoveToElement {
        element: over,
        duration: None,
        x: 20.0,
        y: 10.0,
    });
    browser.client().perform_actions(mouse).await.expect("hover");
    let cursor = "const left = (s) => document.querySelector(`#plot-overlay > .plot[data-signal=${s}] .u-cursor-x`)?.style.transform || '';
                  return left('p1_psi') !== '' && left('p1_psi') === left('theta_deg')";
    browser.wait_until("the cursor shared by every plot", &format!("(() => {{ {cursor} }})()"), SHORT).await;
    browser.screenshot("compare-several-signals").await;
    // The signals stay in the address: a reload (or a shared link) shows the same plots.
    browser.client().refresh().await.expect("reload");
    browser.wait_until("the same three signals after a reload", three, SHORT).await;
    assert_page_is_clean(&browser, "compare").await;
    browser.close().await;
}

/// One format per quantity: the runs list's headline sort keeps each metric (and so each unit)
/// together; a run page writes its degrees alike; a free vibration's two Kd say which is which.
#[tokio::test]
async fn headlines_sort_within_their_unit_and_the_two_kd_say_which_is_which() {
    let _turn = SERIAL.lock().await;
    let Some((server, browser, http)) = setup().await else { return };
    let run = |controller: serde_json::Value, reference: serde_json::Value, duration_s: f64| json!({"mode": "simulate", "muscle": "rub-125", "controller": controller, "reference": reference, "duration_s": duration_s});
    let step = json!({"kind": "step", "amplitude_deg": 5});
    let sine = json!({"kind": "sine", "amplitude_deg": 5, "period_s": 4});
    let mut ids = Vec::new();
    for (controller, reference) in [
        (json!({"kind": "pi"}), &sine),
        (json!({"kind": "pi", "kp": 40}), &step),
        (json!({"kind": "pi", "kp": 300}), &sine),
        (json!({"kind": "pi"}), &step),
        // Soft enough not to overshoot: 0 % sorts among the sines' degrees by value alone.
        (json!({"kind": "pi", "kp": 10, "ki": 100}), &step),
    ] {
        // A sine's errors are measured after its first period.
        let duration_s = if reference["kind"] == "sine" { 8.0 } else { 3.0 };
        ids.push(simulate(&server, &http, run(controller, reference.clone(), duration_s)).await);
    }
    let free = json!({"mode": "simulate", "muscle": "rub-125",
                      "reference": {"kind": "free_vibration", "initial_deg": 10}, "duration_s": 3});
    let free = simulate(&server, &http, free).await;
    browser.goto(&server.url("/runs")).await;
    browser.wait_for(&format!("#runs-table tr[data-run='{free}']"), SHORT).await;
    let headlines =
        "return [...document.querySelectorAll('#runs-table tbody tr .headline')].map(c => c.textContent.split(' ')[0])";
    for direction in ["ascending", "descending"] {
        browser.click("th[data-sort=headline] button").await;
        let sorted =
            format!("document.querySelector('th[data-sort=headline]').getAttribute('aria-sort') === '{direction}'");
        browser.wait_until("sorted by headline", &sorted, SHORT).await;
        let shown = browser.eval(headlines).await;
        let shown: Vec<&str> = shown.as_array().expect("rows").iter().filter_map(serde_json::Value::as_str).collect();
        // Each metric in one block: a unit never interleaves with another.
        let mut blocks = shown.clone();
        blocks.dedup();
        assert_eq!(blocks, ["Overshoot", "RMS", "Kd"], "{direction}: {shown:?}");
    }
    // The step's degrees on its page are written alike (three decimals, never 4.00e-5).
    browser.goto(&server.url(&format!("/runs/{}", ids[3]))).await;
    browser.wait_for("#run-metrics tr[data-metric=steady_state_error_deg]", SHORT).await;
    let degrees = browser
        .eval(
            "return ['steady_state_error_deg', 'model_error_rms_deg'].map(k =>
               document.querySelector(`#run-metrics tr[data-metric=${k}] td`)?.textContent).filter(Boolean)",
        )
        .await;
    for text in degrees.as_array().expect("cells").iter().filter_map(serde_json::Value::as_str) {
        let (whole, decimals) = text.trim_start_matches('-').split_once('.').unwrap_or_default();
        assert!(!whole.is_empty() && decimals.len() == 3 && !decimals.contains('e'), "{degrees}");
    }
    // The free vibration's two Kd: which formula each is.
    browser.goto(&server.url(&format!("/runs/{free}"))).await;
    browser.wait_for("#run-identification tr[data-metric=kd_report_formula_nm_per_rad]", SHORT).await;
    let kd = browser.text("#run-identification tr[data-metric=kd_nm_per_rad]").await;
    let report = browser.text("#run-identification tr[data-metric=kd_report_formula_nm_per_rad]").await;
    assert!(
        kd.contains("Kd = J·ωn²") && report.contains("Kd = 4π²J/T²") && report.contains("report"),
        "{kd} / {report}"
    );
    assert_page_is_clean(&browser, "run").await;
    browser.close().await;
}
