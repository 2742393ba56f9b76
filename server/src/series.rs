//! Turning archived samples into what clients plot: columnar series in the report's units,
//! downsampling that keeps extremes, and comparisons of runs on a common time base.

use rt_core::experiment::Sample;
use rt_core::units::{pa_to_psi, rad_to_deg};
use std::collections::BTreeMap;

use serde::Serialize;
use serde_json::{Map, Value};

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

/// The CSV header row: the [`SERIES`] names.
pub fn csv_header(out: &mut Vec<u8>) {
    out.extend_from_slice(SERIES.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(",").as_bytes());
    out.push(b'\n');
}

/// One sample as a CSV row in [`SERIES`] order.
pub fn csv_row(out: &mut Vec<u8>, s: &Sample) {
    use std::io::Write;
    for (i, (_, value)) in SERIES.iter().enumerate() {
        let _ = write!(out, "{}{}", if i > 0 { "," } else { "" }, value(s));
    }
    out.push(b'\n');
}

/// At most `max_points` samples that keep each bucket's extremes of θ (min and max) in time order,
/// plus the first and last sample, so peaks survive downsampling.
pub fn downsample(samples: &[Sample], max_points: usize) -> Vec<Sample> {
    let (Some(first), Some(last)) = (samples.first(), samples.last()) else { return Vec::new() };
    let mut sampler = SpanDownsampler::new(first.t_s, last.t_s, max_points);
    samples.iter().for_each(|s| sampler.push(*s));
    sampler.finish()
}

/// Downsampling on the fly for samples that arrive in time order over a known span: equal time
/// buckets, each keeping its extremes of θ, plus the first and last sample. Holds at most
/// `max_points` samples however many pass through, so a span of a long run is downsampled while
/// it streams from the archive.
#[derive(Debug)]
pub struct SpanDownsampler {
    from_s: f64,
    bucket_s: f64,
    buckets: usize,
    /// Every sample, while no more than `max_points` have come.
    all: Option<Vec<Sample>>,
    /// Each closed bucket's extremes.
    kept: Vec<Sample>,
    max_points: usize,
    /// The bucket being filled: its index, and its samples of least and greatest θ.
    current: Option<(usize, Sample, Sample)>,
    first: Option<Sample>,
    last: Option<Sample>,
    seen: usize,
}

impl SpanDownsampler {
    /// For samples between `from_s` and `to_s` (seconds), at most `max_points` (≥ 4) out.
    pub fn new(from_s: f64, to_s: f64, max_points: usize) -> SpanDownsampler {
        let max_points = max_points.max(4);
        let buckets = (max_points - 2) / 2;
        let bucket_s = ((to_s - from_s) / buckets as f64).max(f64::MIN_POSITIVE);
        SpanDownsampler {
            from_s,
            bucket_s,
            buckets,
            all: Some(Vec::new()),
            kept: Vec::new(),
            max_points,
            current: None,
            first: None,
            last: None,
            seen: 0,
        }
    }

    /// How many samples have passed through.
    pub fn seen(&self) -> usize {
        self.seen
    }

    pub fn push(&mut self, s: Sample) {
        self.seen += 1;
        if self.seen > self.max_points {
            self.all = None;
        } else if let Some(all) = &mut self.all {
            all.push(s);
        }
        self.first.get_or_insert(s);
        self.last = Some(s);
        let bucket = (((s.t_s - self.from_s) / self.bucket_s).floor().max(0.0) as usize).min(self.buckets - 1);
        match &mut self.current {
            Some((index, lo, hi)) if *index == bucket => {
                if s.theta_rad < lo.theta_rad {
                    *lo = s;
                }
                if s.theta_rad > hi.theta_rad {
                    *hi = s;
                }
            }
            _ => {
                self.close_bucket();
                self.current = Some((bucket, s, s));
            }
        }
    }

    fn close_bucket(&mut self) {
        if let Some((_, lo, hi)) = self.current.take() {
            let (a, b) = if lo.seq <= hi.seq { (lo, hi) } else { (hi, lo) };
            self.kept.push(a);
            if b.seq != a.seq {
                self.kept.push(b);
            }
        }
    }

    /// The kept samples in time order: every sample when no more than `max_points` came.
    pub fn finish(mut self) -> Vec<Sample> {
        if let Some(all) = self.all.take() {
            return all;
        }
        self.close_bucket();
        let (Some(first), Some(last)) = (self.first, self.last) else { return Vec::new() };
        let mut out = Vec::with_capacity(self.kept.len() + 2);
        out.push(first);
        out.extend(self.kept.into_iter().filter(|s| s.seq != first.seq && s.seq != last.seq));
        if last.seq != first.seq {
            out.push(last);
        }
        out
    }
}

/// The signals a comparison resamples, in its output order.
pub const COMPARED: [&str; 7] =
    ["theta_deg", "theta_ref_deg", "error_deg", "p1_psi", "p2_psi", "p1_cmd_psi", "p2_cmd_psi"];

/// The common time base of runs given as (duration_s, sample period_s): the coarsest period over
/// the shortest run, thinned to at most `max_points` points.
pub fn time_base(runs: &[(f64, f64)], max_points: usize) -> Vec<f64> {
    let duration = runs.iter().map(|r| r.0).fold(f64::INFINITY, f64::min);
    let dt = runs.iter().map(|r| r.1).fold(0.0, f64::max);
    if !(duration.is_finite() && dt > 0.0) {
        return Vec::new();
    }
    let n = ((duration / dt).floor() as usize + 1).max(2);
    let step = n.div_ceil(max_points.max(2));
    (0..n).step_by(step).map(|k| k as f64 * dt).collect()
}

/// Linear interpolation of the [`COMPARED`] signals onto a time base, from samples that arrive in
/// time order (so a run streams through it chunk by chunk). Before the first sample a signal holds
/// its first value; after the last, its last.
pub struct Resampler<'a> {
    t: &'a [f64],
    next: usize,
    previous: Option<Sample>,
    columns: Vec<Vec<f64>>,
    signals: Vec<fn(&Sample) -> f64>,
}

impl<'a> Resampler<'a> {
    pub fn new(t: &'a [f64]) -> Resampler<'a> {
        let signals =
            COMPARED.iter().map(|name| SERIES.iter().find(|(n, _)| n == name).expect("a known series").1).collect();
        Resampler { t, next: 0, previous: None, columns: vec![Vec::with_capacity(t.len()); COMPARED.len()], signals }
    }

    pub fn push(&mut self, s: &Sample) {
        while self.next < self.t.len() && self.t[self.next] <= s.t_s {
            let at = self.t[self.next];
            let (a, w) = match self.previous {
                Some(a) if s.t_s > a.t_s => (a, (at - a.t_s) / (s.t_s - a.t_s)),
                _ => (*s, 0.0),
            };
            for (column, f) in self.columns.iter_mut().zip(&self.signals) {
                column.push(f(&a) + w * (f(s) - f(&a)));
            }
            self.next += 1;
        }
        self.previous = Some(*s);
    }

    /// One column per [`COMPARED`] signal, each as long as the time base.
    pub fn finish(mut self) -> Vec<Vec<f64>> {
        if let Some(last) = self.previous {
            for (column, f) in self.columns.iter_mut().zip(&self.signals) {
                column.resize(self.t.len(), f(&last));
            }
        }
        self.columns
    }
}

/// One run to compare: its signals on the common time base (empty if it has too few samples).
pub struct Compared {
    pub id: i64,
    pub columns: Vec<Vec<f64>>,
    pub metrics: Value,
}

/// Signals by name (`theta_deg`, `error_deg`, ...), one value per point of the time base.
pub type NamedSeries = BTreeMap<String, Vec<f64>>;

/// `GET /compare`: the runs' plotted series resampled on a common time base, their differences from
/// the first run that has samples, and their metrics with deltas against the first run's.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Comparison {
    /// The common time base, seconds from each run's start.
    pub t_s: Vec<f64>,
    /// The runs that have samples, in the order asked.
    pub runs: Vec<ComparedRun>,
    /// Every signal of each later run minus the first's.
    pub differences: Vec<Difference>,
    /// Every run asked for, in order.
    pub metrics: Vec<MetricsDelta>,
}

/// One run's series on the common time base.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ComparedRun {
    pub run: i64,
    pub series: NamedSeries,
}

/// A run's signals minus those of the run `against`.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Difference {
    pub run: i64,
    pub against: i64,
    #[serde(flatten)]
    pub series: NamedSeries,
}

/// A run's metrics, and each numeric metric minus the first run's.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct MetricsDelta {
    pub run: i64,
    /// The run's metrics (null until it has them).
    pub metrics: Value,
    /// Each numeric metric minus the first run's, by name (inline: a map of numbers, not of series).
    #[schema(inline)]
    pub delta: BTreeMap<String, f64>,
}

/// Runs aligned at experiment start on the common time base `t`, with every signal's difference
/// against the first run that has samples, and a metrics table with deltas against the first run.
pub fn compare(runs: &[Compared], t: &[f64]) -> Comparison {
    let usable: Vec<&Compared> = runs.iter().filter(|r| !r.columns.is_empty()).collect();
    let named = |values: &[Vec<f64>]| -> NamedSeries {
        COMPARED.iter().zip(values).map(|(name, v)| (name.to_string(), v.clone())).collect()
    };
    // Every signal minus the first usable run's.
    let differences: Vec<Difference> = match usable.split_first() {
        None => Vec::new(),
        Some((first, rest)) => rest
            .iter()
            .map(|run| {
                let diff: Vec<Vec<f64>> = run
                    .columns
                    .iter()
                    .zip(&first.columns)
                    .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x - y).collect())
                    .collect();
                Difference { run: run.id, against: first.id, series: named(&diff) }
            })
            .collect(),
    };
    let base = runs.first().map(|r| r.metrics.clone()).unwrap_or(Value::Null);
    let metrics: Vec<MetricsDelta> = runs
        .iter()
        .map(|r| {
            let delta: BTreeMap<String, f64> = r
                .metrics
                .as_object()
                .map(|m| {
                    m.iter().filter_map(|(k, v)| Some((k.clone(), v.as_f64()? - base.get(k)?.as_f64()?))).collect()
                })
                .unwrap_or_default();
            MetricsDelta { run: r.id, metrics: r.metrics.clone(), delta }
        })
        .collect();
    Comparison {
        t_s: t.to_vec(),
        runs: usable.iter().map(|r| ComparedRun { run: r.id, series: named(&r.columns) }).collect(),
        differences,
        metrics,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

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
        assert_eq!((d[0].seq, d[d.len() - 1].seq), (0, 9_999), "the first and last sample");
        assert_eq!(downsample(&s[..100], 100).len(), 100, "no more than asked for: every sample");
    }

    #[test]
    fn downsampling_a_stream_holds_no_more_than_it_returns() {
        // A sine sampled at 1 kHz for 100 s, fed one sample at a time: each bucket's peak survives.
        let mut sampler = SpanDownsampler::new(0.0, 99.999, 2000);
        let mut peak = Sample::default();
        for i in 0..100_000u64 {
            let t = i as f64 * 1e-3;
            let s = Sample {
                seq: i,
                t_s: t,
                theta_rad: (t * 0.37).sin() + if i == 54_321 { 5.0 } else { 0.0 },
                ..Sample::default()
            };
            if s.theta_rad > peak.theta_rad {
                peak = s;
            }
            sampler.push(s);
        }
        assert!(sampler.kept.len() <= 2000 && sampler.all.is_none(), "bounded while streaming");
        let d = sampler.finish();
        assert!(d.len() <= 2000 && d.len() > 1900, "{}", d.len());
        assert!(d.iter().any(|s| s.seq == peak.seq), "the spike survives");
        assert!(d.windows(2).all(|w| w[0].seq < w[1].seq), "in time order");
    }

    #[test]
    fn comparison_aligns_runs_of_different_rates_and_differences_them() {
        let a = ramp(1001, 1e-3, 1.0);
        let b = ramp(201, 5e-3, 2.0);
        let (ma, mb) = (json!({"rms_error_deg": 1.0}), json!({"rms_error_deg": 0.25}));
        let t = time_base(&[(1.0, 1e-3), (1.0, 5e-3)], 10_000);
        let resampled = |samples: &[Sample]| {
            let mut r = Resampler::new(&t);
            samples.iter().for_each(|s| r.push(s));
            r.finish()
        };
        let out = serde_json::to_value(compare(
            &[
                Compared { id: 1, columns: resampled(&a), metrics: ma },
                Compared { id: 2, columns: resampled(&b), metrics: mb },
            ],
            &t,
        ))
        .unwrap();
        let t = out["t_s"].as_array().unwrap();
        assert_eq!(t.len(), 201, "the coarser 5 ms base over 1 s");
        let diff = out["differences"][0]["theta_deg"].as_array().unwrap();
        let last = diff.last().unwrap().as_f64().unwrap();
        assert!((last - 1f64.to_degrees()).abs() < 1e-9, "2 rad/s − 1 rad/s after 1 s: {last}");
        assert_eq!(out["metrics"][1]["delta"]["rms_error_deg"], json!(-0.75));
    }
}
