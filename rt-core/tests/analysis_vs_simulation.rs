//! The loop analysis predicts what the simulator does: over a grid of muscles, proportional gains and
//! pressure lags, a loop the analysis calls stable settles after a small step and one it calls unstable
//! diverges (or trips), on the linear plant without quantization or flow limit.

use rt_core::analysis::analyze;
use rt_core::experiment::Status;
use rt_core::muscle::MuscleId;
use rt_core::runner::simulate;
use rt_core::spec::{ExperimentConfig, ExperimentSpec};

const AMPLITUDE_DEG: f64 = 0.5;
const DURATION_S: f64 = 4.0;

fn config(muscle: MuscleId, kp: f64, ki: f64, lag_s: f64) -> ExperimentConfig {
    let json = format!(
        r#"{{"muscle":"{muscle}","controller":{{"kind":"pi","kp":{kp},"ki":{ki}}},
            "reference":{{"kind":"step","amplitude_deg":{AMPLITUDE_DEG}}},"duration_s":{DURATION_S},
            "plant":{{"model":"linear","quantization":false,"flow_limit":false,"pressure_lag_s":{lag_s}}}}}"#
    );
    let spec: ExperimentSpec = serde_json::from_str(&json).expect("valid JSON");
    spec.resolve().expect("valid experiment")
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Observed {
    Settled,
    Diverged,
    Unclear,
}

/// Classifies a step response from the error over the last 20 % of the run.
fn observe(config: &ExperimentConfig) -> (Observed, f64) {
    let run = simulate(config);
    let amplitude = AMPLITUDE_DEG.to_radians();
    let tail_from = run.samples.len() * 4 / 5;
    let tail_error = run.samples[tail_from..].iter().map(|s| s.error_rad.abs()).fold(0.0, f64::max);
    let tripped = matches!(run.status, Status::Tripped { .. });
    let observed = if tripped || tail_error > 0.5 * amplitude || !tail_error.is_finite() {
        Observed::Diverged
    } else if tail_error < 0.02 * amplitude {
        Observed::Settled
    } else {
        Observed::Unclear
    };
    (observed, tail_error / amplitude)
}

#[test]
fn analysis_predicts_the_simulated_step_response() {
    let mut counts = [0usize; 2];
    let mut skipped = 0;
    let mut failures = Vec::new();
    for muscle in MuscleId::ALL {
        let table = &muscle.preset().pi;
        for kp_mul in [0.5, 1.0, 2.0, 4.0] {
            for lag_ms in [0.0, 1.0, 2.0, 4.0, 8.0, 16.0] {
                let kp = table.kp_psi_per_rad * kp_mul;
                let cfg = config(muscle, kp, table.ki_psi_per_rad_s, lag_ms / 1000.0);
                let analysis = analyze(&cfg);
                // Too close to call in 4 s: a mode at |z| = 1 ± 0.002 changes by only e^{±8}.
                if (analysis.spectral_radius - 1.0).abs() < 0.002 {
                    skipped += 1;
                    continue;
                }
                let (observed, tail) = observe(&cfg);
                let expected = if analysis.stable { Observed::Settled } else { Observed::Diverged };
                if observed != expected {
                    failures.push(format!(
                        "{muscle} kp {kp} lag {lag_ms} ms: analysis {} (radius {:.5}), simulation {observed:?} \
                         (tail error {tail:.3} of the step)",
                        if analysis.stable { "stable" } else { "unstable" },
                        analysis.spectral_radius
                    ));
                }
                counts[analysis.stable as usize] += 1;
            }
        }
    }
    assert!(failures.is_empty(), "{} disagreements:\n{}", failures.len(), failures.join("\n"));
    assert!(counts[0] >= 5 && counts[1] >= 5, "grid too one-sided: {counts:?} (unstable, stable), {skipped} skipped");
    // Slow integrator poles (AM-02's small Kc) put many cases too close to call in 4 s.
    assert!(counts[0] + counts[1] >= 30, "only {} of 72 cases decided", counts[0] + counts[1]);
}

/// Open-loop programs are analysed as the plant alone: stable, no margins.
#[test]
fn open_loop_programs_have_plant_poles_and_no_margins() {
    let json = r#"{"muscle":"am-02","reference":{"kind":"free_vibration","initial_deg":3},"duration_s":2,
                   "plant":{"model":"linear","pressure_lag_s":0.002}}"#;
    let cfg = serde_json::from_str::<ExperimentSpec>(json).unwrap().resolve().unwrap();
    let a = analyze(&cfg);
    assert!(a.stable && a.spectral_radius < 1.0);
    assert_eq!(a.poles.len(), 3);
    assert_eq!((a.gain_margin_db, a.phase_margin_deg, a.delay_margin_s), (None, None, None));
    // The link's damped oscillation J·θ'' + c·θ' + Kd·θ = 0.
    let (j, c, kd) = (cfg.plant.j_kg_m2, cfg.plant.c_nm_s_per_rad, cfg.plant.kd_nm_per_rad);
    let pair = a.poles.iter().find(|p| p.im > 0.0).unwrap();
    let wd = (kd / j - (c / (2.0 * j)).powi(2)).sqrt();
    assert!((pair.re + c / (2.0 * j)).abs() < 1e-6 && (pair.im - wd).abs() < 1e-6, "{pair:?}");
    // About the report's period (Table 4.1 rounds it).
    let period = std::f64::consts::TAU / pair.im;
    assert!((period - MuscleId::Am02.preset().pi.period_s).abs() < 0.05 * period, "{period}");
}
