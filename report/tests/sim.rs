//! The report on simulated patients, against the simulator's own truth: a model made from the
//! true surface moved out by a known offset, a scan sampled from the true surface, and the
//! simulator's measurements and pose.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use std::path::Path;
use std::sync::OnceLock;

use limbrig_report::fixture::{self, ScanLike};
use limbrig_report::inputs::Keypoints;
use limbrig_report::measure::{self, Measure};
use limbrig_report::{ReportOptions, ReportPaths};
use limbrig_sim::patient::{BodySize, Patient, PatientParams, Preset, Side as SimSide};
use limbrig_template::Side;

/// The model's offset from the true surface, metres (outwards: the model is outside the scan).
const OFFSET_M: f32 = 0.0004;

fn patient(preset: Preset, side: SimSide) -> &'static Patient {
    type Built = Vec<(Preset, SimSide, &'static Patient)>;
    static CACHE: OnceLock<std::sync::Mutex<Built>> = OnceLock::new();
    let cache = CACHE.get_or_init(|| std::sync::Mutex::new(Vec::new()));
    let mut c = cache.lock().unwrap();
    if let Some((_, _, p)) = c.iter().find(|(a, b, _)| *a == preset && *b == side) {
        return p;
    }
    let p: &'static Patient = Box::leak(Box::new(
        Patient::build(&PatientParams::preset(preset, BodySize::Medium, side)).unwrap(),
    ));
    c.push((preset, side, p));
    p
}

fn tside(s: SimSide) -> Side {
    match s {
        SimSide::Left => Side::Left,
        SimSide::Right => Side::Right,
    }
}

fn value(ms: &[Measure], name: &str) -> f64 {
    ms.iter()
        .find(|m| m.name == name)
        .and_then(|m| m.value)
        .unwrap_or_else(|| panic!("{name} not measured"))
}

fn truth_measures(p: &Patient, side: SimSide) -> Vec<Measure> {
    let s = limbrig_report::deviation::ModelSurface::new(&p.mesh).unwrap();
    measure::measure(
        &p.mesh,
        s.bvh(),
        &Keypoints::from_positions(p.keypoints),
        tside(side),
    )
}

fn write_fixture(dir: &Path, p: &Patient, side: SimSide) {
    let kp = p.keypoints.map(Some);
    let model = fixture::offset_mesh(&p.render_mesh, |_| OFFSET_M);
    let scan = fixture::scan_like(&p.mesh, &ScanLike::default());
    fixture::write_scan_dir(&dir.join("scan"), &scan, &kp, tside(side)).unwrap();
    fixture::write_model_dir(
        &dir.join("model"),
        &model,
        &kp,
        tside(side),
        Some(&dir.join("scan")),
    )
    .unwrap();
    fixture::write_truth_dir(
        &dir.join("truth"),
        &p.mesh,
        &kp,
        &serde_json::json!({"preset": "healthy", "size": "medium", "side": tside(side).name(), "seed": 1}),
    )
    .unwrap();
}

#[test]
fn healthy_right_arm_report_end_to_end() {
    let p = patient(Preset::Healthy, SimSide::Right);
    let tmp = tempfile::tempdir().unwrap();
    write_fixture(tmp.path(), p, SimSide::Right);
    let out = tmp.path().join("report");
    let report = limbrig_report::run(
        &ReportPaths {
            model: tmp.path().join("model"),
            ..ReportPaths::default()
        },
        &out,
        &ReportOptions::default(),
    )
    .unwrap();
    eprint!("{}", report.summary_text());
    let j = &report.json;
    // The scan and the truth directory were found from fit.json and beside the model.
    let dev = j.deviation.as_ref().unwrap();
    let truth = j.truth.as_ref().unwrap();
    let off_mm = f64::from(OFFSET_M) * 1e3;
    // The model lies 0.4 mm outside the true surface: +0.4 mm against the truth (the render
    // mesh is within 0.02 mm of it), and against a scan of it with 0.15 mm noise.
    assert!(
        (truth.deviation.whole.mean_mm - off_mm).abs() < 0.03,
        "{}",
        truth.deviation.whole.mean_mm
    );
    assert!(truth.deviation.whole.std_mm < 0.1);
    // The scan's six 12 mm holes leave discs of ~9 mm radius with no scan point within 3 mm:
    // those true-surface points are the unseen ones (the model is 0.4 mm off everywhere, so
    // both halves give the offset).
    let cov = truth.coverage.as_ref().unwrap();
    assert_eq!(
        cov.seen.count + cov.unseen.count,
        truth.deviation.whole.count
    );
    let hole_share = 6.0 * std::f64::consts::PI * 9.0f64.powi(2)
        / (truth.deviation.whole.count as f64
            * (f64::from(limbrig_report::TRUTH_SAMPLE_SPACING_M) * 1e3).powi(2));
    let share = cov.unseen.count as f64 / truth.deviation.whole.count as f64;
    assert!(
        share > 0.3 * hole_share && share < 3.0 * hole_share,
        "unseen share {share:.4}, holes {hole_share:.4}"
    );
    for s in [&cov.seen, &cov.unseen] {
        assert!((s.mean_mm - off_mm).abs() < 0.05, "{}", s.mean_mm);
    }
    assert_eq!(
        cov.regions
            .iter()
            .map(|r| r.seen.count + r.unseen.count)
            .sum::<usize>()
            - cov
                .regions
                .iter()
                .find(|r| r.region == "hand")
                .map_or(0, |r| r.seen.count + r.unseen.count),
        truth
            .deviation
            .regions
            .iter()
            .map(|r| r.stats.count)
            .sum::<usize>()
            - truth
                .deviation
                .regions
                .iter()
                .find(|r| r.region == "hand")
                .map_or(0, |r| r.stats.count),
    );
    assert!(
        (dev.whole.mean_mm - off_mm).abs() < 0.04,
        "{}",
        dev.whole.mean_mm
    );
    assert!(dev.whole.positive_count > dev.whole.count * 9 / 10);
    assert!(
        (dev.whole.std_mm - 0.15).abs() < 0.06,
        "{}",
        dev.whole.std_mm
    );
    // Every region has points, and the hand row is the palm's and the digits' together.
    for r in &dev.regions {
        assert!(r.stats.count > 50, "{}: {}", r.region, r.stats.count);
    }
    let count = |name: &str| {
        dev.regions
            .iter()
            .find(|r| r.region == name)
            .unwrap()
            .stats
            .count
    };
    assert_eq!(
        count("hand"),
        ["palm", "thumb", "index", "middle", "ring", "little"]
            .iter()
            .map(|r| count(r))
            .sum::<usize>()
    );
    // Four sections, each with points; in a plane the offset shows at least as large.
    assert_eq!(dev.sections.len(), 4);
    for s in dev.sections.iter().chain(&truth.deviation.sections) {
        assert!(s.stats.count > 150, "{}: {}", s.section, s.stats.count);
        assert!(
            s.stats.mean_mm > off_mm - 0.1 && s.stats.mean_mm < off_mm + 0.4,
            "{}: {}",
            s.section,
            s.stats.mean_mm
        );
    }
    // Measurements: the truth column agrees with the simulator's own figures.
    let sim = &p.measurements;
    let tm = |name: &str| {
        truth
            .measurements
            .iter()
            .find(|m| m.name == name)
            .and_then(|m| m.truth)
            .unwrap()
    };
    assert!((tm("wrist_circumference") - sim.wrist_circumference_mm).abs() < 0.5);
    // The forearm: the simulator's figure is the largest section over 10-45 %, which here is
    // the flare into the elbow at 10 %; the report's profile reaches the same largest value,
    // and the report's figure is the profile's largest interior maximum (the muscle belly).
    let profile = measure::forearm_profile(&p.mesh, &Keypoints::from_positions(p.keypoints));
    let largest = profile
        .iter()
        .filter_map(|&(_, c)| c)
        .fold(f64::MIN, f64::max)
        * 1e3;
    assert!(
        (largest - sim.forearm_circumference_mm).abs() < 1.0,
        "{largest}"
    );
    let (belly, at) = measure::widest_of_profile(&profile).unwrap();
    assert!(at > 0.15 && at < 0.5, "{at}");
    assert!((tm("forearm_circumference") - belly * 1e3).abs() < 1e-6);
    assert!((tm("forearm_length") - sim.forearm_length_mm).abs() < 0.01);
    assert!((tm("hand_length") - sim.hand_length_mm).abs() < 1.0);
    // The model 0.4 mm out: tapes 2 pi 0.4 = 2.5 mm longer, lengths and angles the same.
    for m in &truth.measurements {
        let d = m.difference.unwrap();
        if m.name.ends_with("circumference") {
            assert!(
                (d - std::f64::consts::TAU * off_mm).abs() < 0.6,
                "{}: {d}",
                m.name
            );
        } else if m.unit == "deg" {
            assert!(d.abs() < 0.5, "{}: {d}", m.name);
        } else {
            assert!((-0.01..0.6).contains(&d), "{}: {d}", m.name);
        }
    }
    // The files: a page under 5 MB with every picture, the JSON, the coloured PLY.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.len() < 5 << 20, "{} bytes", html.len());
    assert_eq!(html.matches("data:image/png;base64,").count(), 2);
    assert_eq!(html.matches("aria-label=\"section ").count(), 8);
    assert_eq!(
        html.matches("aria-label=\"deviation histogram\"").count(),
        2
    );
    assert!(!html.contains("<script"));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["format"], "limbrig-report/1");
    assert_eq!(json["sign_rule"]["name"], "positive_where_model_outside");
    let ply = limbrig_geometry::read_ply(out.join("deviation.ply")).unwrap();
    assert_eq!(ply.cloud.len(), p.render_mesh.vertex_count());
    assert!(ply.cloud.colors().is_some());
    // A second report into the same directory is refused, and the first is untouched.
    let again = limbrig_report::run(
        &ReportPaths {
            model: tmp.path().join("model"),
            ..ReportPaths::default()
        },
        &out,
        &ReportOptions::default(),
    );
    assert!(matches!(
        again,
        Err(limbrig_report::ReportError::OutExists(_))
    ));
    assert_eq!(
        std::fs::read_to_string(out.join("report.html")).unwrap(),
        html
    );
}

#[test]
fn angles_on_the_truth_match_the_simulators_pose_on_both_arms() {
    for preset in [Preset::Healthy, Preset::Stroke] {
        let pr = patient(preset, SimSide::Right);
        let right = truth_measures(pr, SimSide::Right);
        let left = truth_measures(patient(preset, SimSide::Left), SimSide::Left);
        // The left arm is the right one mirrored: every figure the same.
        for (a, b) in right.iter().zip(&left) {
            let (a_v, b_v) = (a.value.unwrap(), b.value.unwrap());
            assert!(
                (a_v - b_v).abs() < 0.05,
                "{preset:?} {}: right {a_v} left {b_v}",
                a.name
            );
        }
        let pose = &pr.params.pose;
        eprintln!("{preset:?}:");
        for m in &right {
            eprintln!("  {:<26} {:8.2} {}", m.name, m.value.unwrap(), m.unit);
        }
        let near = |name: &str, want: f32, tol: f64| {
            let got = value(&right, name);
            assert!(
                (got - f64::from(want)).abs() < tol,
                "{preset:?} {name}: {got} vs {want}"
            );
        };
        near("elbow_flexion_joints", pose.elbow_flexion_deg, 0.01);
        near("elbow_flexion", pose.elbow_flexion_deg, 2.0);
        near("wrist_flexion", pose.wrist_flexion_deg, 2.0);
        for (f, name) in ["index", "middle", "ring", "little"].iter().enumerate() {
            let fl = pose.fingers[f].flexion_deg;
            near(&format!("{name}_mcp_flexion"), fl[0], 1.5);
            near(&format!("{name}_pip_flexion"), fl[1], 0.01);
            near(&format!("{name}_dip_flexion"), fl[2], 0.01);
        }
        near("thumb_mcp_flexion", pose.thumb.flexion_deg[1], 0.01);
        near("thumb_ip_flexion", pose.thumb.flexion_deg[2], 0.01);
        // Deviation follows the third metacarpal (wrist -> middle MCP), which the simulator
        // places radial of its hand axis: a fixed offset, the same on every preset.
        let offset = value(&right, "wrist_deviation") - f64::from(pose.wrist_deviation_deg);
        assert!(
            (2.0..6.0).contains(&offset),
            "{preset:?}: deviation offset {offset}"
        );
    }
}
