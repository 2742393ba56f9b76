//! The simulator and the library against the report's tables and the issue's definition of done:
//! identification back to Table 3.2, stable Table 4.1 steps, AM-04's flow limit, feed-forward vs PI,
//! envelope trips and determinism. Data-driven: one `spec` helper, one row per case.

use rt_core::experiment::Status;
use rt_core::identify;
use rt_core::metrics;
use rt_core::muscle::{AM04_MAX_CONTRACTION_SPEED_M_PER_S, ENCODER_COUNT_RAD, MuscleId};
use rt_core::runner::{RunSummary, simulate};
use rt_core::spec::{ExperimentConfig, ExperimentSpec};

fn config(json: &str) -> ExperimentConfig {
    serde_json::from_str::<ExperimentSpec>(json).expect(json).resolve().expect(json)
}

fn rel_err(got: f64, want: f64) -> f64 {
    ((got - want) / want).abs()
}

/// Free vibration and static tests on the quantized simulator identify Table 3.2 within 3 %.
#[test]
fn free_vibration_and_static_tests_identify_table_3_2_within_3_percent() {
    for m in MuscleId::ALL {
        let preset = m.preset();
        let initial = (preset.default_max_angle_deg() * 0.6).round();
        let fv = config(&format!(
            r#"{{"muscle": "{m}", "reference": {{"kind": "free_vibration", "initial_deg": {initial}}}, "duration_s": 3}}"#
        ));
        assert!(fv.plant.quantization);
        let run = simulate(&fv);
        let fit = identify::free_vibration(&run.samples, preset.pi.j_kg_m2).unwrap();
        let table = preset.free_vibration;
        let (kd_err, c_err) =
            (rel_err(fit.kd_nm_per_rad, table.kd_nm_per_rad), rel_err(fit.c_nm_s_per_rad, table.c_nm_s_per_rad));
        eprintln!(
            "{m}: Kd {:.2} ({:.2} %), c {:.4} ({:.2} %), T {:.4} s, ζ {:.4}",
            fit.kd_nm_per_rad,
            kd_err * 100.0,
            fit.c_nm_s_per_rad,
            c_err * 100.0,
            fit.period_s,
            fit.damping_ratio
        );
        assert!(kd_err < 0.03, "{m}: Kd {} vs {}", fit.kd_nm_per_rad, table.kd_nm_per_rad);
        assert!(c_err < 0.03, "{m}: c {} vs {}", fit.c_nm_s_per_rad, table.c_nm_s_per_rad);

        let st = config(&format!(
            r#"{{"muscle": "{m}", "reference": {{"kind": "static", "dp_psi": [-12, -8, -4, 0, 4, 8, 12], "hold_s": 2}}}}"#
        ));
        let run = simulate(&st);
        let summary = RunSummary::new(&st, &run.samples, run.status);
        let slope = summary.identification.theta_per_dp_rad_per_pa.unwrap();
        let err = rel_err(slope, table.theta_per_dp_rad_per_pa.abs());
        eprintln!(
            "{m}: θ/ΔP {slope:.4e} rad/Pa ({:.2} %), Kc {:.4e} m³",
            err * 100.0,
            summary.identification.kc_m3.unwrap()
        );
        assert!(err < 0.03, "{m}: θ/ΔP {slope} vs {}", table.theta_per_dp_rad_per_pa);
        assert!(rel_err(summary.identification.kc_m3.unwrap(), preset.pi.kc_m3) < 0.03);
        assert_eq!(summary.identification.static_points.unwrap().len(), 7);
    }
}

/// PI steps with the Table 4.1 gains settle with a steady-state error below one encoder count.
#[test]
fn table_4_1_pi_steps_are_stable_to_within_one_encoder_count() {
    for m in MuscleId::ALL {
        let c = config(&format!(
            r#"{{"muscle": "{m}", "controller": {{"kind": "pi"}}, "reference": {{"kind": "step", "amplitude_deg": 5}}, "duration_s": 8}}"#
        ));
        let run = simulate(&c);
        assert_eq!(run.status, Status::Completed, "{m}");
        let summary = RunSummary::new(&c, &run.samples, run.status);
        let sse = summary.metrics.steady_state_error_deg.unwrap().to_radians().abs();
        eprintln!("{m}: {:?}", summary.metrics);
        assert!(sse < ENCODER_COUNT_RAD, "{m}: steady-state error {sse} rad");
        // Stable: the last second stays within a few counts of the reference.
        let tail = &run.samples[run.samples.len() - 1000..];
        let worst = tail.iter().map(|s| s.error_rad.abs()).fold(0.0, f64::max);
        assert!(worst < 0.01, "{m}: still moving by {worst} rad at the end");
    }
}

/// AM-04's step is flow-limited: the link never moves faster than §4.1's 8.64 mm/s at the pulley.
#[test]
fn am04_step_is_flow_limited() {
    let limit = AM04_MAX_CONTRACTION_SPEED_M_PER_S / MuscleId::Am04.preset().pi.r_m;
    let c = config(
        r#"{"muscle": "am-04", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 8}"#,
    );
    let run = simulate(&c);
    let speed = metrics::max_speed_rad_s(&run.samples, c.dt_s()).unwrap();
    eprintln!("AM-04 peak link speed {speed:.4} rad/s, limit {limit:.4} rad/s");
    assert!(speed <= limit, "{speed} > {limit}");
    // Without the flow limit the same step is much faster: the limit is what holds it back.
    let free = config(
        r#"{"muscle": "am-04", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 8, "plant": {"flow_limit": false}}"#,
    );
    let run = simulate(&free);
    assert!(metrics::max_speed_rad_s(&run.samples, free.dt_s()).unwrap() > 2.0 * limit);
}

/// PI + feed-forward (Table 4.2) tracks the report's sines better than PI alone (Table 4.1).
#[test]
fn feed_forward_beats_pi_on_the_report_sines() {
    for (m, period) in [(MuscleId::Rub125, 2.0), (MuscleId::Am02, 2.0), (MuscleId::Am04, 4.0)] {
        let run_with = |controller: &str| {
            let c = config(&format!(
                r#"{{"muscle": "{m}", "controller": {controller}, "reference": {{"kind": "sine", "amplitude_deg": 5, "period_s": {period}}}, "duration_s": {}}}"#,
                3.0 * period
            ));
            let run = simulate(&c);
            RunSummary::new(&c, &run.samples, run.status).metrics
        };
        let pi = run_with(r#"{"kind": "pi"}"#);
        let ff = run_with(r#"{"kind": "pi_ff"}"#);
        eprintln!(
            "{m} sine {period} s: PI max {:.3}° rms {:.3}° lag {:.3} s | PI+FF max {:.3}° rms {:.3}° lag {:.3} s",
            pi.max_error_deg.unwrap(),
            pi.rms_error_deg.unwrap(),
            pi.phase_lag_s.unwrap(),
            ff.max_error_deg.unwrap(),
            ff.rms_error_deg.unwrap(),
            ff.phase_lag_s.unwrap()
        );
        assert!(ff.rms_error_deg.unwrap() < pi.rms_error_deg.unwrap(), "{m}: {ff:?} vs {pi:?}");
        assert!(ff.phase_lag_s.unwrap().abs() < pi.phase_lag_s.unwrap().abs(), "{m}");
    }
}

/// Crossing the angle or the pressure envelope trips the rig to P0 and says why.
#[test]
fn crossing_an_envelope_trips_to_the_safe_state() {
    let cases = [
        (r#""limits": {"max_angle_deg": 3}"#, "angle_limit"),
        (r#""limits": {"max_pressure_psi": 32}"#, "pressure_limit"),
    ];
    for (limits, reason) in cases {
        // AM-02 overshoots a 2.9° step by about 40 % (past 3°) and needs about ±5 psi (past 32 psi).
        let c = config(&format!(
            r#"{{"muscle": "am-02", "controller": {{"kind": "pi"}}, "reference": {{"kind": "step", "amplitude_deg": 2.9}}, "duration_s": 3, {limits}}}"#
        ));
        let run = simulate(&c);
        let Status::Tripped { trip } = run.status else { panic!("{limits}: {:?}", run.status) };
        assert_eq!(trip.reason.as_str(), reason);
        let last = run.samples.last().unwrap();
        let p0 = c.plant.basic_pressure_pa;
        assert_eq!((last.p1_cmd_pa, last.p2_cmd_pa), (p0, p0), "safe state commands P0");
        assert!(run.samples.len() < c.total_ticks as usize);
        let summary = RunSummary::new(&c, &run.samples, run.status);
        assert_eq!((summary.status, summary.trip), ("tripped", Some(reason)));
        assert!(summary.trip_message.unwrap().contains("limit"));
    }
}

/// The same seed gives bit-identical samples (noise on); another seed gives others.
#[test]
fn the_same_seed_gives_bit_identical_samples() {
    let with_seed = |seed: u64| {
        let c = config(&format!(
            r#"{{"muscle": "rub-125", "controller": {{"kind": "pi_ff"}}, "reference": {{"kind": "sine", "amplitude_deg": 5, "period_s": 2}}, "duration_s": 2, "seed": {seed}, "plant": {{"noise": true}}}}"#
        ));
        simulate(&c).samples
    };
    let (a, b, other) = (with_seed(7), with_seed(7), with_seed(8));
    assert_eq!(a.len(), 2000);
    let bits = |s: &[rt_core::experiment::Sample]| -> Vec<u64> {
        s.iter()
            .flat_map(|x| [x.theta_rad.to_bits(), x.p1_pa.to_bits(), x.p2_pa.to_bits(), x.p1_cmd_pa.to_bits()])
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_ne!(bits(&a), bits(&other));
}

/// Every reference kind runs end to end and yields its metrics.
#[test]
fn every_reference_kind_runs_and_reports_its_metrics() {
    let cases = [
        (r#"{"kind": "ramp", "amplitude_deg": 4, "slope_deg_per_s": 8, "delay_s": 0.5}"#, "rms_error_deg"),
        (r#"{"kind": "square", "amplitude_deg": 3, "period_s": 2}"#, "max_error_deg"),
        (r#"{"kind": "chirp", "amplitude_deg": 2, "f0_hz": 0.2, "f1_hz": 2}"#, "rms_error_deg"),
        (r#"{"kind": "sine", "amplitude_deg": 3, "period_s": 1, "offset_deg": 1}"#, "amplitude_ratio"),
        (r#"{"kind": "step", "amplitude_deg": -4, "delay_s": 0.2}"#, "overshoot_pct"),
    ];
    for (reference, metric) in cases {
        let c = config(&format!(
            r#"{{"muscle": "rub-125", "controller": {{"kind": "pi"}}, "reference": {reference}, "duration_s": 4}}"#
        ));
        let run = simulate(&c);
        assert_eq!(run.samples.len(), 4000);
        let summary = serde_json::to_value(RunSummary::new(&c, &run.samples, run.status)).unwrap();
        assert_eq!(summary["status"], "completed", "{reference}");
        assert!(summary["metrics"][metric].as_f64().unwrap().is_finite(), "{reference}: {summary}");
    }
}
