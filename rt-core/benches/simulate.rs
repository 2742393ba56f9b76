//! Speed of the simulator: a 10 s experiment at 1 kHz on the nonlinear plant with the full I/O chain
//! (quantization and seeded noise on). Target: at most 1 ms per run (≥ 10,000× real time).
//!
//! `cargo bench -p rt-core --bench simulate`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use rt_core::runner;
use rt_core::spec::ExperimentSpec;

fn bench_simulate(c: &mut Criterion) {
    let spec: ExperimentSpec = serde_json::from_str(
        r#"{"muscle": "rub-125", "controller": {"kind": "pi_ff"},
            "reference": {"kind": "sine", "amplitude_deg": 5, "period_s": 2},
            "duration_s": 10, "rate_hz": 1000, "seed": 3,
            "plant": {"model": "nonlinear", "quantization": true, "noise": true}}"#,
    )
    .expect("valid description");
    let config = spec.resolve().expect("valid description");

    let mut group = c.benchmark_group("simulate");
    group.throughput(criterion::Throughput::Elements(config.total_ticks));
    group.bench_function("10s_at_1kHz_nonlinear_full_io_with_samples", |b| {
        b.iter(|| black_box(runner::simulate(black_box(&config)).samples.len()))
    });
    group.bench_function("10s_at_1kHz_nonlinear_full_io_streamed", |b| {
        b.iter(|| {
            let mut last = 0.0;
            runner::simulate_with(black_box(&config), |s| last = s.theta_rad);
            black_box(last)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_simulate);
criterion_main!(benches);
