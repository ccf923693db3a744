//! Bad input gets a named error and nothing is written: an empty or tiny scan, NaN in a file,
//! keypoints of the other side of the body, a template of the other side.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use glam::Vec3;
use limbrig_fit::input::InputError;
use limbrig_fit::{FitError, FitSettings, RunError, fit_scan_dir};
use limbrig_geometry::ply::{PlyFormat, PlyVertices, write_ply};
use limbrig_template::Side;

/// The template's own surface sampled at ~2 mm as a stand-in scan (for rejection tests only:
/// fitting the template to itself proves nothing about accuracy).
fn template_scan(side: Side) -> (Vec<Vec3>, Vec<Vec3>, Vec<Option<Vec3>>) {
    let arm = limbrig_template::builtin(side).unwrap();
    let shape = arm.default_shape();
    let mesh = arm.mesh(&shape).unwrap();
    let mut pts = Vec::new();
    let mut nrm = Vec::new();
    for t in 0..mesh.triangle_count() {
        let [a, b, c] = mesh.triangle(t);
        let n = (b - a).cross(c - a).normalize_or(Vec3::Z);
        let e = a.distance(b).max(b.distance(c)).max(c.distance(a));
        let k = ((e / 0.002).ceil() as usize).max(1);
        for i in 0..=k {
            for j in 0..=(k - i) {
                let (u, v) = (i as f32 / k as f32, j as f32 / k as f32);
                pts.push(a * (1.0 - u - v) + b * u + c * v);
                nrm.push(n);
            }
        }
    }
    let kp = limbrig_template::asset::keypoint_positions(&arm, &shape)
        .into_iter()
        .map(Some)
        .collect();
    (pts, nrm, kp)
}

fn write_dir(dir: &Path, pts: &[Vec3], nrm: &[Vec3], kp: &[Option<Vec3>], side: &str) {
    std::fs::create_dir_all(dir).unwrap();
    write_ply(
        dir.join("scan.ply"),
        PlyVertices {
            positions: pts,
            normals: Some(nrm),
            colors: None,
            confidence: None,
            scalars: &[],
        },
        &[],
        PlyFormat::BinaryLittleEndian,
    )
    .unwrap();
    let kp: [Option<Vec3>; 23] = std::array::from_fn(|i| kp.get(i).copied().flatten());
    let json = common::simscan::keypoints_json(&kp, "landmarks");
    std::fs::write(
        dir.join("keypoints.json"),
        serde_json::to_vec(&json).unwrap(),
    )
    .unwrap();
    std::fs::write(
        dir.join("registration.json"),
        format!(r#"{{"format": "limbrig-registration/1", "side": "{side}", "acquisitions": []}}"#),
    )
    .unwrap();
}

fn run(dir: &Path, template: Option<&Path>) -> (RunError, bool) {
    let out = dir.with_extension("model");
    let e = fit_scan_dir(dir, &out, false, template, &FitSettings::default()).unwrap_err();
    let written = out.exists() || out.with_extension("model.partial").exists();
    (e, written)
}

#[test]
fn an_empty_or_tiny_scan_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let (pts, nrm, kp) = template_scan(Side::Right);
    let d = root.path().join("empty");
    write_dir(&d, &[], &[], &kp, "right");
    let (e, written) = run(&d, None);
    assert!(matches!(e, RunError::Input(InputError::Empty)), "{e}");
    assert!(!written);
    let d = root.path().join("tiny");
    write_dir(&d, &pts[..5000], &nrm[..5000], &kp, "right");
    let (e, written) = run(&d, None);
    assert!(
        matches!(
            e,
            RunError::Input(InputError::TooFewPoints { points: 5000, .. })
        ),
        "{e}"
    );
    assert!(!written);
    // Enough points, but all within a few centimetres: not an arm.
    let small: Vec<Vec3> = (0..30_000)
        .map(|i| {
            Vec3::new(
                (i % 100) as f32,
                ((i / 100) % 100) as f32,
                (i / 10_000) as f32,
            ) * 1e-4
        })
        .collect();
    let d = root.path().join("small");
    write_dir(&d, &small, &vec![Vec3::Z; small.len()], &kp, "right");
    let (e, written) = run(&d, None);
    assert!(
        matches!(e, RunError::Input(InputError::TooSmall { .. })),
        "{e}"
    );
    assert!(!written);
}

#[test]
fn nan_in_a_file_is_a_named_error() {
    let root = tempfile::tempdir().unwrap();
    let (pts, nrm, kp) = template_scan(Side::Right);
    // NaN in the scan: the first vertex's x, patched into the binary PLY.
    let d = root.path().join("nan-ply");
    write_dir(&d, &pts, &nrm, &kp, "right");
    let ply = d.join("scan.ply");
    let mut bytes = std::fs::read(&ply).unwrap();
    let body = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    bytes[body..body + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&ply, bytes).unwrap();
    let (e, written) = run(&d, None);
    let msg = e.to_string();
    assert!(msg.contains("scan.ply"), "{msg}");
    assert!(!written);
    // NaN in keypoints.json (JSON has no NaN: a writer that tried leaves null or a string).
    let d = root.path().join("nan-kp");
    write_dir(&d, &pts, &nrm, &kp, "right");
    let path = d.join("keypoints.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    v["keypoints"][5]["position"][1] = serde_json::Value::Null;
    std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
    let (e, written) = run(&d, None);
    assert!(
        matches!(
            e,
            RunError::Input(InputError::NonFinite {
                what: "keypoint",
                index: 5,
                ..
            })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("keypoints.json"), "{e}");
    assert!(!written);
    std::fs::write(
        &path,
        b"{\"format\": \"limbrig-keypoints/1\", \"keypoints\": [NaN]}",
    )
    .unwrap();
    let (e, _) = run(&d, None);
    assert!(matches!(e, RunError::Input(InputError::Json { .. })), "{e}");
}

#[test]
fn keypoints_of_the_other_side_of_the_body_are_refused() {
    let root = tempfile::tempdir().unwrap();
    let (pts, nrm, kp) = template_scan(Side::Right);
    // The same keypoints mirrored across the body's midline (x -> -x): the left arm's.
    let mirrored: Vec<Option<Vec3>> = kp
        .iter()
        .map(|p| p.map(|p| Vec3::new(-p.x, p.y, p.z)))
        .collect();
    let d = root.path().join("mirrored");
    write_dir(&d, &pts, &nrm, &mirrored, "right");
    let (e, written) = run(&d, None);
    assert!(
        matches!(e, RunError::Input(InputError::KeypointOffScan { .. })),
        "{e}"
    );
    assert!(!written);
}

#[test]
fn a_template_of_the_other_side_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let (pts, nrm, kp) = template_scan(Side::Right);
    let d = root.path().join("scan");
    write_dir(&d, &pts, &nrm, &kp, "right");
    let left = root.path().join("arm-left.lbtpl");
    limbrig_template::builtin(Side::Left)
        .unwrap()
        .save(&left)
        .unwrap();
    let (e, written) = run(&d, Some(&left));
    assert!(
        matches!(
            e,
            RunError::Fit(FitError::Input(InputError::TemplateSide {
                template: "left",
                scan: "right"
            }))
        ),
        "{e}"
    );
    assert!(!written);
}

#[test]
fn a_missing_arm_keypoint_or_side_is_named() {
    let root = tempfile::tempdir().unwrap();
    let (pts, nrm, mut kp) = template_scan(Side::Right);
    let d = root.path().join("noside");
    write_dir(&d, &pts, &nrm, &kp, "both");
    let (e, _) = run(&d, None);
    assert!(e.to_string().contains("registration.json"), "{e}");
    kp[21] = None;
    let d = root.path().join("noelbow");
    write_dir(&d, &pts, &nrm, &kp, "right");
    let (e, written) = run(&d, None);
    assert!(
        matches!(
            e,
            RunError::Input(InputError::MissingKeypoint { index: 21, .. })
        ),
        "{e}"
    );
    assert!(!written);
}

#[test]
fn registrations_forearm_axis_is_read_and_a_malformed_one_is_named() {
    let root = tempfile::tempdir().unwrap();
    let (pts, nrm, kp) = template_scan(Side::Right);
    let d = root.path().join("axis");
    write_dir(&d, &pts, &nrm, &kp, "right");
    // Absent: the fit's own line.
    let input = limbrig_fit::input::read_scan_dir(&d).unwrap();
    assert_eq!(input.forearm_axis, None);
    let reg = |axis: &str| {
        std::fs::write(
            d.join("registration.json"),
            format!(
                r#"{{"format": "limbrig-registration/1", "side": "right", "acquisitions": [],
                    "centreline": {{"forearm_axis": {axis}}}}}"#
            ),
        )
        .unwrap();
    };
    // Given: read back, the direction made a unit vector.
    reg(r#"{"origin": [0.01, 0.02, -0.15], "direction": [0.0, 0.0, 2.0]}"#);
    let (o, dir) = limbrig_fit::input::read_scan_dir(&d)
        .unwrap()
        .forearm_axis
        .unwrap();
    assert!(o.distance(Vec3::new(0.01, 0.02, -0.15)) < 1e-7, "{o}");
    assert!(dir.distance(Vec3::Z) < 1e-7, "{dir}");
    // Malformed: a named error on registration.json, nothing written.
    for bad in [
        r#"{"origin": [0.01, 0.02], "direction": [0.0, 0.0, 1.0]}"#,
        r#"{"origin": [0.01, 0.02, "x"], "direction": [0.0, 0.0, 1.0]}"#,
        r#"{"origin": [0.01, 0.02, 0.0], "direction": [0.0, 0.0, 0.0]}"#,
    ] {
        reg(bad);
        let (e, written) = run(&d, None);
        let text = e.to_string();
        assert!(
            text.contains("registration.json") && text.contains("forearm_axis"),
            "{text}"
        );
        assert!(!written);
    }
}
