//! The daemon's hand-landmark hook on the real networks: a capture on the simulated ring carries
//! per-camera and fused landmarks near the true joint centres, and `limbrigd` refuses to start
//! when the runtime library or a model is missing, naming the path.
//!
//! Needs the ONNX Runtime library that `scripts/setup` fetches.

use std::process::Command;

use limbrig_daemon::camera::sim::{SimFactory, SimUsbBus};
use limbrig_daemon::capture::Rig;
use limbrig_daemon::config::CaptureConfig;
use limbrig_daemon::landmark::LandmarkHook as _;
use limbrig_daemon::landmark_net::{LandmarksConfig, NetLandmarks};
use limbrig_daemon::simring::SimSession;
use limbrig_sim::{Preset, Side};

#[test]
fn a_capture_carries_landmarks_near_the_true_joint_centres() {
    let s = SimSession::new(Preset::Healthy, Side::Right, 1, 6).expect("sim session");
    let mut rig = Rig::open(
        Box::new(SimFactory::new(s.world.clone())),
        Some(Box::new(SimUsbBus::new(s.world.clone()))),
        &s.serials(),
        s.stream,
    )
    .expect("rig");
    let hook = NetLandmarks::new(&LandmarksConfig::default())
        .unwrap_or_else(|e| panic!("{e}\nrun scripts/setup (it fetches ONNX Runtime)"));
    // The first acquisition looks at the hand from the forearm side; every camera sees it.
    let k = 0;
    s.pose(k, false).expect("pose");
    let fs = rig.capture(&CaptureConfig::default()).expect("frameset");
    let l = hook.landmarks(&fs.frames, &s.cameras);
    assert_eq!(l.per_camera.len(), fs.frames.len());
    for (cam, frame) in l.per_camera.iter().zip(&fs.frames) {
        assert_eq!(cam.serial, frame.serial);
    }
    // Each camera's colour-image pixels carry the hand it lifted: a lifted landmark projects
    // back onto its pixel (the skin-to-joint step runs along the view ray). The wrist (0), the
    // thumb CMC (1) and the MCPs are moved to their joint centres before the lift, so their
    // pixels are the network's.
    let mut checked = 0;
    for cam in &l.per_camera {
        let model = s
            .cameras
            .iter()
            .find(|c| c.serial == cam.serial)
            .expect("calibrated");
        let colour_from_ring = (model.ring_from_depth * model.depth_from_color).inverse();
        for (k, (p3, px)) in cam.landmarks.iter().zip(&cam.pixels).enumerate() {
            if p3.is_found() {
                assert!(
                    px.is_found(),
                    "camera {} landmark {k}: 3D without pixel",
                    cam.serial
                );
            }
            if !px.is_found() {
                continue;
            }
            // The network may place a landmark it cannot see (a fingertip past the frame)
            // outside the image; it stays near it.
            let (w, h) = (model.color.width as f32, model.color.height as f32);
            assert!(
                px.u > -w && px.v > -h && px.u < 2.0 * w && px.v < 2.0 * h,
                "camera {} landmark {k}: pixel {px:?} far outside the {w}x{h} image",
                cam.serial
            );
            assert!(px.score > 0.0 && px.score <= 1.0, "score {}", px.score);
            if k <= 1 || limbrig_landmarks::MCPS.contains(&k) || !p3.is_found() {
                continue;
            }
            let q = model
                .color
                .project(
                    colour_from_ring
                        .transform_point(glam::Vec3::from_array(p3.position).as_dvec3()),
                )
                .expect("in front of the camera");
            let d = ((q.x - f64::from(px.u)).powi(2) + (q.y - f64::from(px.v)).powi(2)).sqrt();
            assert!(
                d < 1.5,
                "camera {} landmark {k}: 3D projects {d:.2} px from its pixel",
                cam.serial
            );
            checked += 1;
        }
    }
    assert!(
        checked >= 15,
        "only {checked} per-camera landmarks checked against their pixels"
    );
    let truth = s.keypoints_in_ring(k).expect("truth");
    let mut errors_mm: Vec<f32> = l
        .fused
        .iter()
        .zip(&truth)
        .filter(|(p, _)| p.is_found())
        .map(|(p, t)| glam::Vec3::from_array(p.position).distance(*t) * 1e3)
        .collect();
    errors_mm.sort_by(f32::total_cmp);
    eprintln!(
        "fused landmarks: {} found, errors mm {errors_mm:?}",
        l.found()
    );
    // A fused landmark needs two cameras that agree, so fingers only one camera sees are NaN:
    // this view, with all three cameras on the hand, must still fuse twice what the verdict
    // warns below (4), each within the 10 mm.
    assert!(l.found() >= 8, "only {} fused landmarks", l.found());
    let median = errors_mm[errors_mm.len() / 2];
    assert!(median < 4.0, "median {median:.1} mm");
    let max = errors_mm[errors_mm.len() - 1];
    assert!(
        max <= 10.0,
        "a fused landmark {max:.1} mm from its joint centre"
    );
    for cam in &l.per_camera {
        for p in cam.landmarks.iter().filter(|p| p.is_found()) {
            assert!(p.score > 0.0 && p.score <= 1.0, "score {}", p.score);
        }
    }
}

fn limbrigd_with(config: &str) -> (bool, String) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("limbrigd.toml");
    std::fs::write(&path, config).expect("write config");
    let out = Command::new(env!("CARGO_BIN_EXE_limbrigd"))
        .arg("--config")
        .arg(&path)
        .output()
        .expect("limbrigd runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn limbrigd_stops_at_start_when_the_runtime_or_a_model_is_missing() {
    // Nothing else in the config needs to be valid: the landmarks are checked first.
    let (ok, stderr) = limbrigd_with(
        "[landmarks]\nruntime_library = \"/nonexistent/lib/libonnxruntime.so.1.31.1\"\n",
    );
    assert!(!ok, "limbrigd started without its runtime");
    assert!(
        stderr.contains("/nonexistent/lib/libonnxruntime.so.1.31.1"),
        "{stderr}"
    );
    assert!(stderr.contains("scripts/setup"), "{stderr}");
    let empty = tempfile::tempdir().expect("tempdir");
    let (ok, stderr) = limbrigd_with(&format!(
        "[landmarks]\nmodel_dir = \"{}\"\n",
        empty.path().display()
    ));
    assert!(!ok, "limbrigd started without its models");
    assert!(
        stderr.contains(
            &empty
                .path()
                .join("palm_detection_full.onnx")
                .display()
                .to_string()
        ),
        "{stderr}"
    );
}
