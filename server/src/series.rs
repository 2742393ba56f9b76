//! Turning archived samples into what clients plot: columnar series in the report's units,
//! downsampling that keeps extremes, and comparisons of runs on a common time base.

use rt_core::experiment::Sample;
use rt_core::units::{pa_to_psi, rad_to_deg};
use serde_json::{Map, Value, json};

/// A named series and how to compute it from a sample.
pub type Series = (&'static str, fn(&Sample) -> f64);

/// Columns of the JSON sample series, with their conversion from a sample.
pub const SERIES: [Series; 14] = [
    ("t_s", |s| s.t_s),
    ("theta_deg", |s| rad_to_deg(s.theta_rad)),
    ("theta_ref_deg", |s| rad_to_deg(s.theta_ref_rad)),
    ("error_deg", |s| rad_to_deg(s.error_rad)),
    ("p1_psi", |s| pa_to_psi(s.p1_pa)),
    ("p2_psi", |s| pa_to_psi(s.p2_pa)),
    ("p1_cmd_psi", |s| pa_to_psi(s.p1_cmd_pa)),
    ("p2_cmd_psi", |s| pa_to_psi(s.p2_cmd_pa)),
    ("v1_volts", |s| s.v1_volts),
    ("v2_volts", |s| s.v2_volts),
    ("u_p_psi", |s| pa_to_psi(s.u_p_pa)),
    ("u_i_psi", |s| pa_to_psi(s.u_i_pa)),
    ("u_ff_psi", |s| pa_to_psi(s.u_ff_pa)),
    ("seq", |s| s.seq as f64),
];

/// Samples as columns (`{"t_s": [...], "theta_deg": [...], ...}`).
pub fn columns(samples: &[Sample]) -> Map<String, Value> {
    SERIES
        .iter()
        .map(|(name, f)| (name.to_string(), Value::from(samples.iter().map(f).collect::<Vec<f64>>())))
        .collect()
}

/// At most `max_points` samples that keep each bucket's extremes of θ (min and max) in time order,
/// plus the first and last sample, so peaks survive downsampling.
pub fn downsample(samples: &[Sample], max_points: usize) -> Vec<Sample> {
    if samples.len() <= max_points || max_points < 4 {
        return samples.to_vec();
    }
    let buckets = (max_points - 2) / 2;
    let size = samples.len().div_ceil(buckets);
    let mut out = Vec::with_capacity(max_points);
    out.push(samples[0]);
    for bucket in samples[1..samples.len() - 1].chunks(size) {
        let (mut lo, mut hi) = (0, 0);
        for (i, s) in bucket.iter().enumerate() {
            if s.theta_rad < bucket[lo].theta_rad {
                lo = i;
            }
            if s.theta_rad > bucket[hi].theta_rad {
                hi = i;
            }
        }
        let (a, b) = (lo.min(hi), lo.max(hi));
        out.push(bucket[a]);
        if b != a {
            out.push(bucket[b]);
        }
    }
    out.push(samples[samples.len() - 1]);
    out
}

/// Linear interpolation of `f` over samples (sorted by t) at `t`.
fn interpolate(samples: &[Sample], t: f64, f: fn(&Sample) -> f64) -> f64 {
    let i = samples.partition_point(|s| s.t_s < t);
    if i == 0 {
        return f(&samples[0]);
    }
    if i >= samples.len() {
        return f(&samples[samples.len() - 1]);
    }
    let (a, b) = (&samples[i - 1], &samples[i]);
    let w = if b.t_s > a.t_s { (t - a.t_s) / (b.t_s - a.t_s) } else { 0.0 };
    f(a) + w * (f(b) - f(a))
}

/// One run to compare.
pub struct Compared<'a> {
    pub id: i64,
    pub samples: &'a [Sample],
    pub metrics: &'a Value,
}

/// Runs aligned at experiment start on a common time base (the coarsest sample period, over the
/// shortest run, at most `max_points` points), with every signal's difference against the first run
/// that has samples, and a metrics table with deltas against the first run.
pub fn compare(runs: &[Compared<'_>], max_points: usize) -> Value {
    let plotted = ["theta_deg", "theta_ref_deg", "error_deg", "p1_psi", "p2_psi", "p1_cmd_psi", "p2_cmd_psi"];
    let usable: Vec<&Compared> = runs.iter().filter(|r| r.samples.len() >= 2).collect();
    let duration = usable.iter().map(|r| r.samples[r.samples.len() - 1].t_s).fold(f64::INFINITY, f64::min);
    let dt = usable.iter().map(|r| r.samples[1].t_s - r.samples[0].t_s).fold(0.0, f64::max);
    let mut t = Vec::new();
    if duration.is_finite() && dt > 0.0 {
        let n = ((duration / dt).floor() as usize + 1).max(2);
        let step = n.div_ceil(max_points.max(2));
        t = (0..n).step_by(step).map(|k| k as f64 * dt).collect();
    }
    // Each usable run's plotted signals on the common time base, in `plotted` order.
    let columns: Vec<(i64, Vec<Vec<f64>>)> = usable
        .iter()
        .map(|r| {
            let resampled = plotted
                .iter()
                .map(|name| {
                    let f = SERIES.iter().find(|(n, _)| n == name).expect("a known series").1;
                    t.iter().map(|&t| interpolate(r.samples, t, f)).collect()
                })
                .collect();
            (r.id, resampled)
        })
        .collect();
    let named = |values: &[Vec<f64>]| -> Map<String, Value> {
        plotted.iter().zip(values).map(|(name, v)| (name.to_string(), json!(v))).collect()
    };
    // Every signal minus the first usable run's.
    let differences: Vec<Value> = match columns.split_first() {
        None => Vec::new(),
        Some(((first_id, first), rest)) => rest
            .iter()
            .map(|(id, values)| {
                let diff: Vec<Vec<f64>> =
                    values.iter().zip(first).map(|(a, b)| a.iter().zip(b).map(|(x, y)| x - y).collect()).collect();
                let mut row = named(&diff);
                row.insert("run".into(), json!(id));
                row.insert("against".into(), json!(first_id));
                Value::Object(row)
            })
            .collect(),
    };
    let base = runs.first().map(|r| r.metrics.clone()).unwrap_or(Value::Null);
    let metrics: Vec<Value> = runs
        .iter()
        .map(|r| {
            let deltas: Map<String, Value> = r
                .metrics
                .as_object()
                .map(|m| {
                    m.iter()
                        .filter_map(|(k, v)| Some((k.clone(), json!(v.as_f64()? - base.get(k)?.as_f64()?))))
                        .collect()
                })
                .unwrap_or_default();
            json!({"run": r.id, "metrics": r.metrics, "delta": deltas})
        })
        .collect();
    json!({
        "t_s": t,
        "runs": columns.iter().map(|(id, values)| json!({"run": id, "series": named(values)})).collect::<Vec<_>>(),
        "differences": differences,
        "metrics": metrics,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(n: usize, dt: f64, slope: f64) -> Vec<Sample> {
        (0..n)
            .map(|i| Sample {
                seq: i as u64,
                t_s: i as f64 * dt,
                theta_rad: slope * i as f64 * dt,
                ..Sample::default()
            })
            .collect()
    }

    #[test]
    fn downsampling_keeps_the_extremes() {
        let mut s = ramp(10_000, 1e-3, 0.0);
        s[4321].theta_rad = 1.0;
        s[7000].theta_rad = -2.0;
        let d = downsample(&s, 100);
        assert!(d.len() <= 100);
        assert!(d.iter().any(|x| x.seq == 4321) && d.iter().any(|x| x.seq == 7000));
        assert!(d.windows(2).all(|w| w[0].seq < w[1].seq));
    }

    #[test]
    fn comparison_aligns_runs_of_different_rates_and_differences_them() {
        let a = ramp(1001, 1e-3, 1.0);
        let b = ramp(201, 5e-3, 2.0);
        let (ma, mb) = (json!({"rms_error_deg": 1.0}), json!({"rms_error_deg": 0.25}));
        let out = compare(
            &[Compared { id: 1, samples: &a, metrics: &ma }, Compared { id: 2, samples: &b, metrics: &mb }],
            10_000,
        );
        let t = out["t_s"].as_array().unwrap();
        assert_eq!(t.len(), 201, "the coarser 5 ms base over 1 s");
        let diff = out["differences"][0]["theta_deg"].as_array().unwrap();
        let last = diff.last().unwrap().as_f64().unwrap();
        assert!((last - 1f64.to_degrees()).abs() < 1e-9, "2 rad/s − 1 rad/s after 1 s: {last}");
        assert_eq!(out["metrics"][1]["delta"]["rms_error_deg"], json!(-0.75));
    }
}
