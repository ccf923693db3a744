//! The calibration routine on the simulated ring (real depth renders with the D415 error model,
//! as-built mounts) when placements go wrong: clutter in the scene, a loose sphere of the
//! target's own diameter next to the tree, the target half out of a camera's view, a camera
//! blocked or seeing only one or two spheres. Each must give a clear message naming the camera
//! and what it saw, the solve must still use the good views, and the recovered poses must stay
//! within 0.05 deg / 0.2 mm of the truth. Also `check` with a knocked calibration.

use glam::DVec3;
use limbrig_calibration::detect::detect_spheres;
use limbrig_calibration::pose::identify;
use limbrig_calibration::routine::{
    self, CalibrateOptions, CalibrationOutcome, CaptureSource, Event, PlacementReport,
};
use limbrig_calibration::{Calibration, TargetGeometry};
use limbrig_geometry::RigidTransform;
use limbrig_sim::calibration::{CalibrationRing, CalibrationScenario, PlacementFault};

fn target() -> TargetGeometry {
    TargetGeometry::default_tree().expect("built-in target")
}

fn ring(seed: u64, scenario: CalibrationScenario) -> CalibrationRing {
    CalibrationRing::new(seed, &target(), scenario).expect("simulated calibration ring")
}

/// Run the routine; return the outcome and every message (summaries and per-camera lines).
fn calibrate(r: &mut CalibrationRing) -> (CalibrationOutcome, Vec<PlacementReport>) {
    let mut reports = Vec::new();
    let out = routine::calibrate(r, &target(), &CalibrateOptions::default(), &mut |e| {
        if let Event::Placement(p) = e {
            reports.push(p.clone());
        }
    })
    .unwrap_or_else(|e| panic!("calibration failed: {e:#}\n{reports:#?}"));
    (out, reports)
}

fn messages(reports: &[PlacementReport]) -> Vec<String> {
    reports
        .iter()
        .flat_map(|p| {
            std::iter::once(p.summary.clone())
                .chain(p.views.iter().flat_map(|v| v.messages.clone()))
        })
        .collect()
}

/// Pose errors against the truth within 0.05 deg / 0.2 mm (ring-frame gauge removed, and
/// relative to camera 0), and each solved target pose where the target truly was.
fn assert_accurate(r: &CalibrationRing, out: &CalibrationOutcome, what: &str) {
    let solved = out.calibration.ring_from_depth();
    let truth = r.true_ring_from_depth();
    let errors = routine::pose_errors(&solved, &truth);
    let worst = |f: fn(&routine::PoseError) -> f64| errors.iter().map(f).fold(0.0, f64::max);
    println!(
        "{what}: worst pose error {:.4} deg, {:.4} mm; seam {:.4} mm RMS; {} captures",
        worst(|e| e.rotation_deg.max(e.relative_rotation_deg)),
        worst(|e| e.translation_mm.max(e.relative_translation_mm)),
        out.seam.as_ref().map_or(f64::NAN, |s| s.rms_mm),
        out.placements.len()
    );
    for e in errors {
        assert!(
            e.rotation_deg.max(e.relative_rotation_deg) <= 0.05
                && e.translation_mm.max(e.relative_translation_mm) <= 0.2,
            "{what}: {e:?}"
        );
    }
    let seam = out.seam.as_ref().expect("seam measured");
    assert!(seam.rms_mm <= 0.2, "{what}: seam {seam:?}");
    // A wrong identification would put the target somewhere else (or turn it round).
    let gauge = routine::best_fit_rig(&solved, &truth);
    for (p, t) in out.ring_from_target.iter().enumerate() {
        let t = t.unwrap_or_else(|| panic!("{what}: placement {p} has no target pose"));
        let (a, d) = (gauge * t).difference(&r.ring_from_target(p));
        assert!(
            a.to_degrees() < 0.1 && d < 0.0005,
            "{what}: placement {p} target pose off by {} deg, {} mm",
            a.to_degrees(),
            d * 1e3
        );
    }
}

fn view_messages(reports: &[PlacementReport], placement: usize, camera: usize) -> String {
    reports[placement].views[camera].messages.join(" | ")
}

#[test]
fn clutter_is_reported_and_ignored() {
    let mut r = ring(
        3,
        CalibrationScenario {
            clutter: true,
            faults: Vec::new(),
        },
    );
    let (out, reports) = calibrate(&mut r);
    let all = messages(&reports);
    println!("{all:#?}");
    assert_accurate(&r, &out, "clutter");
    assert!(
        all.iter()
            .any(|m| m.contains("clutter") && m.starts_with("camera ")),
        "no clutter message: {all:#?}"
    );
    // Clutter alone spoils nothing: every camera is used in every placement.
    for p in &reports {
        assert_eq!(p.cameras_used, 3, "{p:#?}");
    }
}

#[test]
fn a_loose_sphere_of_the_targets_diameter_near_the_tree_is_never_identified() {
    let seed = 6;
    let faults = (0..6).map(|p| (p, PlacementFault::TwinSphere)).collect();
    let mut r = ring(
        seed,
        CalibrationScenario {
            clutter: true,
            faults,
        },
    );
    let t = target();
    let model = t.centres();
    let truth = r.true_ring_from_depth();
    let opts = CalibrateOptions::default();
    let mut twin_seen = 0;
    for placement in 0..3 {
        let frames = r.capture(placement).expect("capture");
        let ring_from_target = r.ring_from_target(placement);
        for (c, img) in frames.depth.iter().enumerate() {
            let k = r.cameras()[c].depth_intrinsics;
            let det = detect_spheres(img, &k, t.sphere_radius(), &opts.detection).expect("detect");
            let centres: Vec<DVec3> = det.spheres.iter().map(|s| s.centre).collect();
            let depth_from_target = truth[c].inverse() * ring_from_target;
            // Where the loose sphere truly is: 3 radii outward of the tree's outermost sphere.
            let twin = twin_truth(&t, &depth_from_target);
            let twin_det = centres.iter().position(|d| d.distance(twin) < 0.002);
            twin_seen += usize::from(twin_det.is_some());
            let id = identify(&centres, &model, opts.match_tolerance_m).expect("identified");
            for &(d, s) in &id.matches {
                let err = centres[d].distance(depth_from_target.transform_point(model[s]));
                assert!(
                    err < 0.001,
                    "placement {placement} camera {c}: detection {d} taken as sphere {s}, {} mm away",
                    err * 1e3
                );
                assert_ne!(
                    Some(d),
                    twin_det,
                    "the loose sphere was taken for sphere {s}"
                );
            }
        }
    }
    // The loose sphere really is in view and found as a sphere (else the test proves nothing).
    assert!(
        twin_seen >= 3,
        "loose sphere detected in only {twin_seen} views"
    );
    let mut r = ring(
        seed,
        CalibrationScenario {
            clutter: true,
            faults: (0..6).map(|p| (p, PlacementFault::TwinSphere)).collect(),
        },
    );
    let (out, reports) = calibrate(&mut r);
    let all = messages(&reports);
    println!("{all:#?}");
    assert_accurate(&r, &out, "loose sphere");
    assert!(
        all.iter().any(|m| m.contains("not part of the target")),
        "{all:#?}"
    );
}

/// Depth-frame centre of the loose sphere (mirrors the scene's placement rule).
fn twin_truth(t: &TargetGeometry, depth_from_target: &RigidTransform) -> DVec3 {
    let far = t
        .centres()
        .into_iter()
        .max_by(|a, b| a.truncate().length().total_cmp(&b.truncate().length()))
        .expect("spheres");
    let radial = far.truncate().extend(0.0).normalize();
    depth_from_target.transform_point(far + radial * t.sphere_radius() * 3.0)
}

#[test]
fn target_half_out_of_one_cameras_view_is_reported_and_the_rest_used() {
    for camera in 0..3 {
        let mut r = ring(
            10 + camera as u64,
            CalibrationScenario {
                clutter: false,
                faults: vec![(1, PlacementFault::HalfOutOfView { camera })],
            },
        );
        let (out, reports) = calibrate(&mut r);
        let what = format!("half out of camera {camera}'s view");
        let m = view_messages(&reports, 1, camera);
        for v in &reports[1].views {
            println!(
                "{what}: camera {} used {} identified {:?}: {}",
                v.camera,
                v.used,
                v.spheres_identified,
                v.messages.join(" | ")
            );
        }
        let v = &reports[1].views[camera];
        assert!(
            v.spheres_identified.len() < 7,
            "{what}: camera still saw all spheres: {v:?}"
        );
        assert!(
            m.contains(&format!("camera {camera}"))
                && (m.contains("partly out of view") || m.contains("out of its view")),
            "{what}: {m}"
        );
        if v.used {
            // Names how many of the spheres it still used.
            assert!(
                m.contains(&format!(
                    "the {} visible spheres are used",
                    v.spheres_identified.len()
                )),
                "{m}"
            );
        } else {
            assert!(m.contains("sees too little") && m.contains("need 3"), "{m}");
        }
        // Moving the target that far off-centre for one camera can cost another camera part
        // of its view too (the ring is small): every camera is either used or says why not,
        // and the placement still counts through at least one other camera.
        for c in (0..3).filter(|&c| c != camera) {
            let v = &reports[1].views[c];
            let m = view_messages(&reports, 1, c);
            assert!(
                v.used || m.contains(&format!("camera {c} sees too little")),
                "{what}: camera {c}: {m}"
            );
        }
        assert!(
            (0..3).any(|c| c != camera && reports[1].views[c].used),
            "{what}: no other camera used placement 2"
        );
        assert_accurate(&r, &out, &what);
    }
}

#[test]
fn a_blocked_camera_and_one_seeing_two_spheres_are_named_and_the_good_views_used() {
    let mut r = ring(
        21,
        CalibrationScenario {
            clutter: true,
            faults: vec![
                (0, PlacementFault::LensBlocked { camera: 1 }),
                (
                    1,
                    PlacementFault::MostlyHidden {
                        camera: 0,
                        visible: 1,
                    },
                ),
                (
                    2,
                    PlacementFault::MostlyHidden {
                        camera: 2,
                        visible: 2,
                    },
                ),
            ],
        },
    );
    let (out, reports) = calibrate(&mut r);
    for p in &reports {
        println!("{}", p.summary);
        for v in &p.views {
            println!(
                "  camera {}: found {}, identified {:?}; {}",
                v.camera,
                v.spheres_found,
                v.spheres_identified,
                v.messages.join(" | ")
            );
        }
    }
    let blocked = view_messages(&reports, 0, 1);
    assert!(!reports[0].views[1].used);
    assert!(
        blocked.contains("camera 1 sees too little: 0 of the target's spheres identified (need 3)")
            && blocked.contains("sees almost nothing in range"),
        "{blocked}"
    );
    for (placement, camera) in [(1, 0), (2, 2)] {
        let v = &reports[placement].views[camera];
        let m = view_messages(&reports, placement, camera);
        assert!(!v.used, "placement {placement} camera {camera}: {v:?}");
        assert!(
            m.contains(&format!(
                "camera {camera} sees too little: {} of the target's spheres identified (need 3)",
                v.spheres_identified.len()
            )),
            "{m}"
        );
        assert!(v.spheres_identified.len() < 3);
    }
    // The faulty placements still count for the cameras that saw the target there.
    for p in [0, 1, 2] {
        assert_eq!(reports[p].cameras_used, 2, "{:#?}", reports[p]);
        assert!(reports[p].summary.contains("partly usable, 2 of 3 cameras"));
    }
    let used: Vec<usize> = out.cameras.iter().map(|c| c.placements_used).collect();
    let n = reports.len();
    assert_eq!(
        used,
        vec![n - 1, n - 1, n - 1],
        "placements used per camera"
    );
    assert_accurate(&r, &out, "blocked / mostly hidden");
}

#[test]
fn check_flags_a_knocked_camera_and_passes_the_truth() {
    let seed = 8;
    let mut r = ring(seed, CalibrationScenario::default());
    let (out, _) = calibrate(&mut r);
    let t = target();
    let truth = r.true_ring_from_depth();
    let mut exact: Calibration = out.calibration.clone();
    for (c, cam) in exact.cameras.iter_mut().enumerate() {
        cam.extrinsics.ring_from_depth = truth[c];
    }
    let mut knocked = exact.clone();
    // Camera 2 knocked by 0.5 deg about a tilted axis and 1 mm sideways.
    let k = &mut knocked.cameras[2].extrinsics.ring_from_depth;
    *k = RigidTransform::from_scaled_axis(
        DVec3::new(1.0, 2.0, 0.5).normalize() * 0.5_f64.to_radians(),
        DVec3::new(0.0006, -0.0008, 0.0),
    ) * *k;
    let check = |cal: &Calibration| {
        let mut r = ring(seed, CalibrationScenario::default());
        routine::check(
            &mut r,
            cal,
            &t,
            1,
            &CalibrateOptions::default(),
            &mut |_| {},
        )
        .expect("check runs")
    };
    let good = check(&exact);
    let bad = check(&knocked);
    println!("truth: {}\nknocked: {}", good.verdict, bad.verdict);
    assert!(!good.recalibrate, "{}", good.verdict);
    assert!(good.verdict.contains("the calibration is good"));
    assert!(bad.recalibrate, "{}", bad.verdict);
    assert!(bad.verdict.contains("recalibrate"));
}
