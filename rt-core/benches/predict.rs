//! Speed of the pre-flight prediction: a dry run of a 10 s experiment at 1 kHz (the report's Table
//! 4.2 step on RUB-125, which limit-cycles: the classifiers see every swing), with the simulator
//! alone on the same experiment for the ratio. Target: at most 20 ms per prediction.
//!
//! Measured (2 shared cores, `-- --warm-up-time 1 --measurement-time 3`, together with the `simulate`
//! bench): prediction 0.98 ms, its dry run alone 0.70 ms (×1.4); `simulate`'s full-I/O run 1.08 ms
//! with samples, 0.99 ms streamed (the prediction costs ×0.9 of it).
//!
//! `cargo bench -p rt-core --bench predict`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use rt_core::spec::ExperimentSpec;
use rt_core::{predict, runner};

fn bench_predict(c: &mut Criterion) {
    let spec: ExperimentSpec = serde_json::from_str(
        r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"},
            "reference": {"kind": "step", "amplitude_deg": 5},
            "duration_s": 10, "rate_hz": 1000}"#,
    )
    .expect("valid description");
    let config = spec.resolve().expect("valid description");
    let dry = predict::dry_run_config(&config);

    let mut group = c.benchmark_group("predict");
    group.throughput(criterion::Throughput::Elements(config.total_ticks));
    group.bench_function("10s_at_1kHz_table_4_2_step", |b| b.iter(|| black_box(predict::predict(black_box(&config)))));
    group.bench_function("10s_at_1kHz_same_dry_run_simulate_only", |b| {
        b.iter(|| {
            let mut last = 0.0;
            runner::simulate_with(black_box(&dry), |s| last = s.theta_rad);
            black_box(last)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_predict);
criterion_main!(benches);
