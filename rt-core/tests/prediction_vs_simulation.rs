//! The pre-flight prediction agrees with the simulator: Table 4.2's RUB-125 step limit-cycles and is
//! called unsafe although its linear margins look fine; each muscle's Table 4.1 PI verdict agrees with
//! a long full simulation; a lag past the delay margin is unsafe; the archived run's step metrics say
//! the same as the prediction.

use rt_core::analysis::analyze;
use rt_core::metrics;
use rt_core::muscle::MuscleId;
use rt_core::predict::{Level, Outcome, Reason, predict, verdict};
use rt_core::runner::simulate;
use rt_core::spec::{ExperimentConfig, ExperimentSpec};

fn config(json: &str) -> ExperimentConfig {
    serde_json::from_str::<ExperimentSpec>(json).expect(json).resolve().expect(json)
}

fn step(muscle: MuscleId, controller: &str, duration_s: f64, plant: &str) -> ExperimentConfig {
    config(&format!(
        r#"{{"muscle": "{muscle}", "controller": {{"kind": "{controller}"}},
            "reference": {{"kind": "step", "amplitude_deg": 5}}, "duration_s": {duration_s}, "plant": {{{plant}}}}}"#
    ))
}

/// The lightly damped mode of the linearized loop: the closed-loop pole pair with the largest real
/// part among the complex ones, as (natural frequency, damped frequency) in Hz.
fn lightly_damped_mode_hz(c: &ExperimentConfig) -> (f64, f64) {
    let a = analyze(c);
    let pole = a.poles.iter().find(|p| p.im > 1.0).expect("an oscillatory pair");
    (pole.re.hypot(pole.im) / std::f64::consts::TAU, pole.im / std::f64::consts::TAU)
}

/// Table 4.2 (PI + FF) on RUB-125, 5°: the linear loop is stable with GM ≈ 9 dB and PM ≈ 12.8°, but
/// the flow limit turns the lightly damped mode into a limit cycle of about 0° to 10.5°.
///
/// Frequency: a rate limiter's describing function lags, so the cycle runs where the loop's phase
/// plus that lag reaches −180°, below the linear loop's phase crossover and below the closed-loop
/// pair's frequency (≈ 13 Hz, the mode the report's T = 0.0704 s gives ≈ 14 Hz). The model gives
/// ≈ 9 Hz (the issue saw ~8 Hz on the rig's console). Asserted: within 0.55–0.8 of the linear
/// closed-loop pair's natural frequency, and 7–11 Hz absolute.
#[test]
fn table_4_2_rub125_step_is_a_sustained_oscillation_and_unsafe() {
    let c = step(MuscleId::Rub125, "pi_ff", 10.0, "");
    let analysis = analyze(&c);
    assert!(analysis.stable, "the linear loop calls it stable: {analysis:?}");
    assert!(analysis.gain_margin_db.unwrap() > 8.0 && analysis.phase_margin_deg.unwrap() > 12.0);
    let p = predict(&c);
    let Outcome::SustainedOscillation { amplitude_deg, frequency_hz } = p.outcome else {
        panic!("{:?} (metrics {:?})", p.outcome, p.metrics)
    };
    let (wn_hz, wd_hz) = lightly_damped_mode_hz(&c);
    eprintln!(
        "RUB-125 4.2: amplitude {amplitude_deg:.2}°, {frequency_hz:.2} Hz (mode {wn_hz:.2} Hz, damped {wd_hz:.2}), \
         saturated {:.3}, verdict {:?}",
        p.saturated_fraction,
        verdict(&analysis, &p)
    );
    let ratio = frequency_hz / wn_hz;
    assert!((0.55..=0.8).contains(&ratio) && (7.0..=11.0).contains(&frequency_hz), "{frequency_hz} Hz vs {wn_hz}");
    // Between ~0° and ~10.9°: half that peak-to-peak.
    assert!((4.5..=6.0).contains(&amplitude_deg), "{amplitude_deg}");
    assert!(p.saturated_fraction > 0.1, "the flow limit is what makes it: {}", p.saturated_fraction);
    let v = verdict(&analysis, &p);
    assert_eq!(v.verdict, Level::Unsafe);
    assert!(v.reasons.contains(&Reason::SustainedOscillation), "{v:?}");
    assert!(!v.reasons.contains(&Reason::UnstableLinear));
}

/// On the linear plant too (the dry run forces the nonlinear one, but the full simulation of the
/// description as given, linear, limit-cycles alike): the run's own metrics say so.
#[test]
fn table_4_2_rub125_run_metrics_carry_the_oscillation_on_either_plant() {
    for plant in [r#""model": "nonlinear""#, r#""model": "linear""#] {
        let c = step(MuscleId::Rub125, "pi_ff", 10.0, plant);
        let run = simulate(&c);
        let m = metrics::compute(&c, &run.samples);
        assert_eq!(m.settled, Some(false), "{plant}: {m:?}");
        let o = m.sustained_oscillation.unwrap_or_else(|| panic!("{plant}: {m:?}"));
        assert!((7.0..=11.0).contains(&o.frequency_hz) && o.amplitude_deg > 4.0, "{plant}: {o:?}");
    }
}

/// Table 4.1 PI gains: the verdict is consistent with a 20 s full simulation on the default plant.
#[test]
fn table_4_1_verdicts_agree_with_long_simulations() {
    for m in MuscleId::ALL {
        let c = step(m, "pi", 20.0, "");
        let p = predict(&c);
        let v = verdict(&analyze(&c), &p);
        let run = simulate(&c);
        let long = metrics::compute(&c, &run.samples);
        let settles = long.settled == Some(true) && long.sustained_oscillation.is_none();
        eprintln!("{m} 4.1: {:?} saturated {:.3} -> {v:?}; long run {long:?}", p.outcome, p.saturated_fraction);
        if settles {
            assert_ne!(v.verdict, Level::Unsafe, "{m}: the long run settles but {v:?}");
        } else {
            assert_eq!(v.verdict, Level::Unsafe, "{m}: the long run does not settle but {v:?}");
        }
        // The report's PI loops did settle on the rig, and do here.
        assert!(settles, "{m}: {long:?}");
    }
}

/// A 5 ms valve lag is past RUB-125's Table 4.1 delay margin (≈ 2.1 ms beyond its 1 ms lag): the
/// linear loop is unstable, and the dry run agrees the step does not settle. The saturations bound
/// the growth, so the run is a bounded limit cycle (sustained oscillation), not a divergence.
#[test]
fn a_lag_past_the_delay_margin_is_unsafe() {
    let c = step(MuscleId::Rub125, "pi", 10.0, r#""pressure_lag_s": 0.005"#);
    let analysis = analyze(&c);
    assert!(!analysis.stable, "{analysis:?}");
    let p = predict(&c);
    let v = verdict(&analysis, &p);
    eprintln!("RUB-125 4.1 with 5 ms: {:?} -> {v:?}", p.outcome);
    assert_eq!(v.verdict, Level::Unsafe);
    assert!(v.reasons.contains(&Reason::UnstableLinear), "{v:?}");
    assert!(
        matches!(p.outcome, Outcome::SustainedOscillation { .. } | Outcome::Diverges | Outcome::Trips { .. }),
        "the prediction must not settle: {:?}",
        p.outcome
    );
    assert_eq!(p.metrics.settled, Some(false));
}

#[test]
fn the_same_config_gives_the_same_prediction() {
    for json in [
        r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3, "seed": 4, "plant": {"noise": true}}"#,
        r#"{"muscle": "am-04", "controller": {"kind": "pi_ff"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 4}, "duration_s": 8}"#,
    ] {
        let c = config(json);
        let (a, b) = (predict(&c), predict(&c));
        assert_eq!(a, b, "{json}");
        assert_eq!(serde_json::to_string(&a).unwrap(), serde_json::to_string(&b).unwrap());
    }
}

/// A Table 4.1 AM-02 step settles, and its metrics say so.
#[test]
fn a_table_4_1_am02_step_is_settled() {
    let c = step(MuscleId::Am02, "pi", 8.0, "");
    let run = simulate(&c);
    let m = metrics::compute(&c, &run.samples);
    assert_eq!(m.settled, Some(true), "{m:?}");
    assert_eq!(m.sustained_oscillation, None);
    let p = predict(&c);
    assert!(matches!(p.outcome, Outcome::Settles | Outcome::Saturated { .. }), "{:?}", p.outcome);
}

/// The prediction's step class is read off the same metrics the archive computes from the samples.
#[test]
fn the_prediction_and_the_run_metrics_agree_on_the_dry_run() {
    for (m, controller) in [(MuscleId::Rub125, "pi_ff"), (MuscleId::Am04, "pi"), (MuscleId::Am02, "pi_ff")] {
        let c = step(m, controller, 6.0, "");
        let p = predict(&c);
        let run = simulate(&rt_core::predict::dry_run_config(&c));
        let archived = metrics::compute(&c, &run.samples);
        assert_eq!(p.metrics, archived, "{m} {controller}");
        let oscillates = matches!(p.outcome, Outcome::SustainedOscillation { .. });
        assert_eq!(oscillates, archived.sustained_oscillation.is_some(), "{m} {controller}: {:?}", p.outcome);
    }
}

/// Tracking: the prediction's class is the archived metrics' `sustained_oscillation`, one detector.
#[test]
fn the_prediction_and_the_run_metrics_agree_on_tracking_oscillations() {
    for kp in [65, 300] {
        let c = config(&format!(
            r#"{{"muscle": "rub-125", "controller": {{"kind": "pi", "kp": {kp}}}, "reference": {{"kind": "sine", "amplitude_deg": 5, "period_s": 4}}, "duration_s": 8}}"#
        ));
        let p = predict(&c);
        let run = simulate(&rt_core::predict::dry_run_config(&c));
        let archived = metrics::compute(&c, &run.samples);
        assert_eq!(p.metrics, archived, "Kp {kp}");
        let oscillates = matches!(p.outcome, Outcome::SustainedOscillation { .. });
        assert_eq!(oscillates, archived.sustained_oscillation.is_some(), "Kp {kp}: {:?}", p.outcome);
        assert_eq!(oscillates, kp == 300, "Kp {kp}: {:?}", p.outcome);
    }
}

/// Tracking: the report's sines track without an oscillation for PI + FF on AM-02; RUB-125's Table 4.2
/// gains on a slow sine carry the same limit cycle in the error, well above the reference's frequency.
#[test]
fn tracking_is_classified_on_the_error() {
    let ok = config(
        r#"{"muscle": "am-02", "controller": {"kind": "pi_ff"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2}, "duration_s": 8}"#,
    );
    let p = predict(&ok);
    eprintln!("AM-02 sine: {:?} {:.3}", p.outcome, p.saturated_fraction);
    assert!(matches!(p.outcome, Outcome::Settles | Outcome::Saturated { .. }), "{:?}", p.outcome);
    let bad = config(
        r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"}, "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 4}, "duration_s": 8}"#,
    );
    let p = predict(&bad);
    eprintln!("RUB-125 sine: {:?} {:.3}", p.outcome, p.saturated_fraction);
    let run = simulate(&rt_core::predict::dry_run_config(&bad));
    let tail = &run.samples[run.samples.len() * 2 / 3..];
    let swing = tail.iter().map(|s| s.error_rad).fold(f64::MIN, f64::max)
        - tail.iter().map(|s| s.error_rad).fold(f64::MAX, f64::min);
    eprintln!("RUB-125 sine error p-p over the last third: {:.2}°", swing.to_degrees());
    if swing.to_degrees() > 2.0 {
        assert!(
            matches!(p.outcome, Outcome::SustainedOscillation { frequency_hz, .. } if frequency_hz > 1.0),
            "{:?}",
            p.outcome
        );
    }
}
