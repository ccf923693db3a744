//! The fit's speed (issue 15: `fit` after registration <= 2 s wall on the 2-core machine).
//!
//! - `healthy-right-seed1`: the round-1 sim fixture (rendered once: healthy, right, seed 1, six
//!   acquisitions, truth poses, ~670k points);
//! - `scan-dir`, when `LIMBRIG_FIT_BENCH_DIR` names a scan directory or a `limbrig demo`
//!   directory: that registered scan (e.g. `limbrig demo --patient healthy --side right --seed 1
//!   --out /tmp/d`, ~180k points), the fit's real input.
//!
//! `cargo bench -p limbrig-fit --bench fit` (`-- scan-dir` for the second alone)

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
        forearm_axis: None,
    }
}

fn bench(c: &mut Criterion) {
    let settings = FitSettings::default();
    let mut g = c.benchmark_group("fit");
    g.sample_size(10);
    if let Some(dir) = std::env::var_os("LIMBRIG_FIT_BENCH_DIR") {
        let dir = std::path::PathBuf::from(dir);
        let dir = if dir.join("scan/scan.ply").exists() {
            dir.join("scan")
        } else {
            dir
        };
        let input = limbrig_fit::input::read_scan_dir(&dir).unwrap();
        g.bench_function("scan-dir", |b| {
            b.iter(|| limbrig_fit::fit(&input, &settings).unwrap());
        });
    }
    if std::env::args().all(|a| a != "scan-dir") {
        let input = input();
        g.bench_function("healthy-right-seed1", |b| {
            b.iter(|| limbrig_fit::fit(&input, &settings).unwrap());
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
