//! The fit's speed on a simulated scan (issue 15: `fit` after registration <= 2 s wall on the
//! 2-core machine). The scan is rendered once (healthy, right, seed 1, six acquisitions).
//!
//! `cargo bench -p limbrig-fit --bench fit`

#![allow(clippy::unwrap_used, missing_docs)]

#[path = "../tests/common/simscan.rs"]
mod simscan;

use criterion::{Criterion, criterion_group, criterion_main};
use limbrig_fit::{FitInput, FitSettings, KeypointSource};
use limbrig_sim::patient::{Preset, Side};

fn input() -> FitInput {
    let scan = simscan::sim_scan(
        Preset::Healthy,
        Side::Right,
        1,
        simscan::keypoint_model(Preset::Healthy),
    );
    FitInput {
        points: scan.cloud.positions().to_vec(),
        normals: scan.cloud.normals().unwrap().to_vec(),
        keypoints: scan.keypoints,
        sources: [KeypointSource::Measured; 23],
        side: limbrig_template::Side::Right,
    }
}

fn bench(c: &mut Criterion) {
    let input = input();
    let settings = FitSettings::default();
    let mut g = c.benchmark_group("fit");
    g.sample_size(10);
    g.bench_function("healthy-right-seed1", |b| {
        b.iter(|| limbrig_fit::fit(&input, &settings).unwrap());
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
