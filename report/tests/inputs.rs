//! The template's real rig as the model, and bad inputs rejected with clear errors.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use std::path::Path;

use limbrig_geometry::keypoints::KEYPOINT_COUNT;
use limbrig_report::fixture::{self, ScanLike};
use limbrig_report::inputs::{self, InputError};
use limbrig_report::region::Region;
use limbrig_report::{ReportError, ReportOptions, ReportPaths};
use limbrig_template::Side;

/// A model directory holding the template's own rigged glb, and a scan 0.5 mm inside it.
fn template_dirs(
    root: &Path,
    side: Side,
) -> (
    limbrig_geometry::TriangleMesh,
    [Option<glam::Vec3>; KEYPOINT_COUNT],
) {
    let arm = limbrig_template::builtin(side).unwrap();
    let shape = arm.default_shape();
    let glb = limbrig_template::gltf::export_glb(&arm, &shape).unwrap();
    let mesh = arm.mesh(&shape).unwrap();
    let kp: Vec<glam::Vec3> = limbrig_template::asset::keypoint_positions(&arm, &shape);
    let mut k = [None; KEYPOINT_COUNT];
    for (o, p) in k.iter_mut().zip(kp) {
        *o = Some(p);
    }
    let model = root.join("model");
    std::fs::create_dir_all(&model).unwrap();
    std::fs::write(model.join("model.glb"), glb).unwrap();
    std::fs::write(
        model.join("keypoints.json"),
        serde_json::to_vec(&fixture::keypoints_json(&k, "template")).unwrap(),
    )
    .unwrap();
    let inner = fixture::offset_mesh(&mesh, |_| -0.0005);
    let scan = fixture::scan_like(
        &inner,
        &ScanLike {
            noise_m: 0.0,
            holes: 0,
            ..ScanLike::default()
        },
    );
    fixture::write_scan_dir(&root.join("scan"), &scan, &k, side).unwrap();
    (mesh, k)
}

#[test]
fn the_templates_own_rig_gives_every_region_and_the_known_offset() {
    let tmp = tempfile::tempdir().unwrap();
    let (mesh, _) = template_dirs(tmp.path(), Side::Right);
    let model = inputs::read_model_glb(&tmp.path().join("model/model.glb")).unwrap();
    assert_eq!(model.mesh.vertex_count(), mesh.vertex_count());
    assert_eq!(model.side_from_bones, Some(Side::Right));
    for r in Region::ALL {
        let n = model
            .vertex_region
            .iter()
            .filter(|v| **v == Some(r))
            .count();
        assert!(n > 10, "{r:?}: {n} vertices");
    }
    let report = limbrig_report::run(
        &ReportPaths {
            model: tmp.path().join("model"),
            scan: Some(tmp.path().join("scan")),
            ..ReportPaths::default()
        },
        &tmp.path().join("out"),
        &ReportOptions::default(),
    )
    .unwrap();
    let dev = report.json.deviation.as_ref().unwrap();
    eprint!("{}", report.summary_text());
    eprintln!("sign method {:?}", report.json.model.sign_method);
    // The scan lies 0.5 mm inside the model: +0.5 mm (the model is outside), away from the
    // few places where an inward offset folds (finger webs).
    assert!(
        (dev.whole.mean_mm - 0.5).abs() < 0.05,
        "{}",
        dev.whole.mean_mm
    );
    assert!(dev.whole.positive_count > dev.whole.count * 95 / 100);
    for r in &dev.regions {
        assert!(r.stats.count > 0, "{}", r.region);
    }
    assert_eq!(dev.sections.len(), 4);
}

#[test]
fn bad_inputs_are_refused_with_the_file_named() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let paths = |model: &Path| ReportPaths {
        model: model.to_owned(),
        ..ReportPaths::default()
    };
    // No model directory.
    let e = limbrig_report::run(
        &paths(&tmp.path().join("nope")),
        &out,
        &ReportOptions::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("model.glb"), "{e}");
    // A glb but no keypoints.json.
    template_dirs(tmp.path(), Side::Left);
    let model = tmp.path().join("model");
    std::fs::rename(model.join("keypoints.json"), tmp.path().join("kp.json")).unwrap();
    let e = limbrig_report::run(&paths(&model), &out, &ReportOptions::default()).unwrap_err();
    assert!(e.to_string().contains("keypoints.json"), "{e}");
    // A keypoints file of another format.
    std::fs::write(
        model.join("keypoints.json"),
        br#"{"format": "other/1", "keypoints": []}"#,
    )
    .unwrap();
    let e = limbrig_report::run(&paths(&model), &out, &ReportOptions::default()).unwrap_err();
    assert!(
        matches!(e, ReportError::Input(InputError::Format { .. })),
        "{e}"
    );
    assert!(e.to_string().contains("limbrig-keypoints/1"), "{e}");
    std::fs::rename(tmp.path().join("kp.json"), model.join("keypoints.json")).unwrap();
    // No scan given and no fit.json to name one.
    let e = limbrig_report::run(&paths(&model), &out, &ReportOptions::default()).unwrap_err();
    assert!(matches!(e, ReportError::NoScan { .. }), "{e}");
    assert!(e.to_string().contains("--scan"), "{e}");
    // A glb that is not one.
    std::fs::write(model.join("model.glb"), b"not a gltf").unwrap();
    let e = inputs::read_model_glb(&model.join("model.glb")).unwrap_err();
    assert!(matches!(e, InputError::Gltf { .. }), "{e}");
    // Nothing was written for any of them.
    assert!(!out.exists());
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().contains("partial"))
        .collect();
    assert!(leftovers.is_empty());
}
