//! The report of one model: a simulated healthy arm (the 1.5 mm render mesh as the model,
//! 90k vertices), a scan sampled at 0.5 mm (the registered scan's thinning, ~570k points: a
//! worst case), one at 1 mm (~141k points, the size of the ring's registered scans), with and
//! without the truth comparison. `cargo bench -p limbrig-report`.

use criterion::{Criterion, criterion_group, criterion_main};
use limbrig_report::fixture::{self, ScanLike};
use limbrig_report::{ReportOptions, ReportPaths};
use limbrig_sim::patient::{BodySize, Patient, PatientParams, Preset, Side as SimSide};
use limbrig_template::Side;

fn bench(c: &mut Criterion) {
    let p = Patient::build(&PatientParams::preset(
        Preset::Healthy,
        BodySize::Medium,
        SimSide::Right,
    ))
    .expect("patient");
    let tmp = tempfile::tempdir().expect("tempdir");
    let kp = p.keypoints.map(Some);
    let model = fixture::offset_mesh(&p.render_mesh, |_| 0.0004);
    let scan = fixture::scan_like(
        &p.mesh,
        &ScanLike {
            spacing_m: 0.0005,
            ..ScanLike::default()
        },
    );
    let root = tmp.path();
    fixture::write_scan_dir(&root.join("scan"), &scan, &kp, Side::Right).expect("scan");
    fixture::write_model_dir(&root.join("model"), &model, &kp, Side::Right, None).expect("model");
    fixture::write_truth_dir(&root.join("truth"), &p.mesh, &kp, &serde_json::json!({}))
        .expect("truth");
    let paths = |truth: bool| ReportPaths {
        model: root.join("model"),
        scan: Some(root.join("scan")),
        truth: truth.then(|| root.join("truth")),
        no_scan: false,
        no_truth: !truth,
    };
    let options = ReportOptions::default();
    let mut g = c.benchmark_group("report");
    g.sample_size(10);
    let inputs = limbrig_report::read_inputs(&paths(false)).expect("inputs");
    eprintln!(
        "model {} vertices, scan {} points",
        inputs.model.model.mesh.vertex_count(),
        scan.len()
    );
    g.bench_function("read inputs", |b| {
        b.iter(|| limbrig_report::read_inputs(&paths(false)).expect("inputs"));
    });
    g.bench_function("make report (scan)", |b| {
        b.iter(|| limbrig_report::build(&inputs, &options).expect("report"));
    });
    // The registered scans of the simulated ring hold 130-210k points (round 2's five patients):
    // the same model against a scan of that density.
    let sparse = fixture::scan_like(&p.mesh, &ScanLike::default());
    fixture::write_scan_dir(&root.join("scan-1mm"), &sparse, &kp, Side::Right).expect("scan");
    let sparse_inputs = limbrig_report::read_inputs(&ReportPaths {
        scan: Some(root.join("scan-1mm")),
        ..paths(false)
    })
    .expect("inputs");
    eprintln!("registered-like scan {} points", sparse.len());
    g.bench_function("make report (scan at 1 mm)", |b| {
        b.iter(|| limbrig_report::build(&sparse_inputs, &options).expect("report"));
    });
    let with_truth = limbrig_report::read_inputs(&paths(true)).expect("inputs");
    g.bench_function("make report (scan and truth)", |b| {
        b.iter(|| limbrig_report::build(&with_truth, &options).expect("report"));
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
