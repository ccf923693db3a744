//! A scan of a simulated patient, as registration would hand it to the fit, with its truth.
//!
//! The simulated ring renders the scripted six-acquisition session; each camera's cloud is
//! placed in the scan frame with the per-camera truth pose corrected for the patient's sway
//! (`world_from_patient_0 * inv(world_from_patient_i) * world_from_depth`, FITTING.md), so the
//! scan has the real holes and noise of the cameras but no registration error. The scan frame is
//! the sim's world frame at acquisition 0's patient pose (as `truth.json` defines it). Points
//! farther than [`SEGMENT_MM`] from the true surface (the room) are dropped, standing in for
//! registration's segmentation; normals come from each camera's own points, oriented towards
//! it; the merged cloud is thinned to 0.5 mm voxels. The keypoints are the true joint centres
//! with noise, with the hand's missing where the landmark network would not find them.

#![allow(dead_code, clippy::unwrap_used)]

use glam::{DVec3, Vec3};
use limbrig_geometry::normals::{NormalOptions, Orientation, estimate_normals};
use limbrig_geometry::{Bvh, PointCloud, RigidTransform, TriangleMesh};
use limbrig_sim::patient::{BodySize, Patient, PatientParams, Preset, Side};
use limbrig_sim::ring::{RingConfig, SimRing};
use limbrig_sim::scene::Scene;
use limbrig_sim::session::{self, SessionConfig};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

/// Points farther than this from the true surface are the room, not the patient.
pub const SEGMENT_MM: f32 = 6.0;

/// What the keypoints look like.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KeypointModel {
    /// Every keypoint, each off by Gaussian noise of this RMS per axis, millimetres.
    All(f32),
    /// Elbow and arm start only (the stroke fist: the landmark network finds no hand).
    ArmOnly(f32),
}

/// A simulated scan with its truth, all in the scan frame (metres).
#[derive(Debug, Clone)]
pub struct SimScan {
    /// Preset name.
    pub preset: Preset,
    /// Side.
    pub side: Side,
    /// Seed.
    pub seed: u64,
    /// The merged cloud, outward normals.
    pub cloud: PointCloud,
    /// Acquisition index per point (of the first point in its voxel).
    pub acquisition: Vec<u16>,
    /// The keypoints given to the fit (`None` = not found).
    pub keypoints: [Option<Vec3>; 23],
    /// The true keypoints.
    pub true_keypoints: [Vec3; 23],
    /// The true surface (acquisition 0's pose).
    pub truth: TriangleMesh,
}

/// The default keypoint model of a preset: the stroke fist has no hand landmarks.
#[must_use]
pub fn keypoint_model(preset: Preset) -> KeypointModel {
    match preset {
        Preset::Stroke => KeypointModel::ArmOnly(1.5),
        _ => KeypointModel::All(1.0),
    }
}

/// Render and merge a scan of `preset` on `side` with `seed` (six acquisitions).
#[must_use]
pub fn sim_scan(preset: Preset, side: Side, seed: u64, model: KeypointModel) -> SimScan {
    let params = PatientParams::preset(preset, BodySize::Medium, side);
    let patient = Patient::build(&params).unwrap();
    let cfg = SessionConfig {
        acquisitions: 6,
        seed,
        ..SessionConfig::default()
    };
    let plan = session::plan(&cfg, &params);
    let mut ring = SimRing::new(
        RingConfig {
            seed,
            ..RingConfig::default()
        },
        &Scene::room(),
    )
    .unwrap();
    let scan_from_world0 = RigidTransform::IDENTITY;
    let world_from_patient0 = plan[0].world_from_patient;
    let mut truth = patient.mesh.clone();
    truth.transform(&(scan_from_world0 * world_from_patient0));
    let bvh = Bvh::build(&truth).unwrap();
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    let mut acq_of = Vec::new();
    for acq in &plan {
        let posed = session::posed_patient(&patient, acq).unwrap();
        let mut scene = Scene::room();
        scene.add_patient(&posed, &acq.world_from_patient).unwrap();
        ring.set_scene(&scene).unwrap();
        ring.set_pose(
            acq.world_from_ring,
            DVec3::from_array(acq.ring_velocity_mps),
            DVec3::ZERO,
        );
        // The sway correction: world at this acquisition -> world at acquisition 0.
        let world0_from_world = world_from_patient0 * acq.world_from_patient.inverse();
        let infos = ring.camera_infos();
        for (i, frame) in ring.frameset(acq.trigger_us).into_iter().enumerate() {
            let frame = frame.unwrap();
            let k = infos[i].depth_intrinsics;
            let scan_from_depth =
                scan_from_world0 * world0_from_world * frame.truth_world_from_depth;
            let pts: Vec<Vec3> = limbrig_sim::render::deproject(&frame.depth, &k)
                .into_iter()
                .map(|q| scan_from_depth.transform_point(q.as_dvec3()).as_vec3())
                .collect();
            let eye = scan_from_depth.transform_point(DVec3::ZERO).as_vec3();
            // Keep the patient (near the truth), then normals from this camera's points.
            let near: Vec<Vec3> = pts
                .into_iter()
                .filter(|&p| bvh.closest_point_within(p, SEGMENT_MM * 1e-3).is_some())
                .collect();
            if near.len() < 30 {
                continue;
            }
            let n = estimate_normals(
                &near,
                &NormalOptions {
                    k: 16,
                    orientation: Orientation::TowardViewpoint(eye),
                },
            )
            .unwrap();
            acq_of.extend(std::iter::repeat_n(acq.index as u16, near.len()));
            positions.extend(near);
            normals.extend(n);
        }
    }
    let (positions, normals, acquisition) = thin(&positions, &normals, &acq_of, 0.0005);
    let cloud = PointCloud::new(positions).with_normals(normals).unwrap();
    let true_keypoints: [Vec3; 23] = std::array::from_fn(|i| {
        (scan_from_world0 * world_from_patient0)
            .transform_point(patient.keypoints[i].as_dvec3())
            .as_vec3()
    });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6b70);
    let keypoints = std::array::from_fn(|i| {
        let (sigma_mm, present) = match model {
            KeypointModel::All(s) => (s, true),
            KeypointModel::ArmOnly(s) => (s, i >= 21),
        };
        let g = Normal::new(0.0f32, sigma_mm * 1e-3).unwrap();
        let noise = Vec3::new(g.sample(&mut rng), g.sample(&mut rng), g.sample(&mut rng));
        present.then_some(true_keypoints[i] + noise)
    });
    SimScan {
        preset,
        side,
        seed,
        cloud,
        acquisition,
        keypoints,
        true_keypoints,
        truth,
    }
}

/// Voxel thinning: the mean position and normal of each `size` cube, the first point's
/// acquisition.
fn thin(
    points: &[Vec3],
    normals: &[Vec3],
    acq: &[u16],
    size: f32,
) -> (Vec<Vec3>, Vec<Vec3>, Vec<u16>) {
    use std::collections::HashMap;
    /// Position sum, normal sum, count, first acquisition.
    type Cell = (DVec3, DVec3, u32, u16);
    let mut cells: HashMap<(i32, i32, i32), Cell> = HashMap::new();
    let mut order = Vec::new();
    for ((p, n), &a) in points.iter().zip(normals).zip(acq) {
        let key = (
            (p.x / size).floor() as i32,
            (p.y / size).floor() as i32,
            (p.z / size).floor() as i32,
        );
        let e = cells.entry(key).or_insert_with(|| {
            order.push(key);
            (DVec3::ZERO, DVec3::ZERO, 0, a)
        });
        e.0 += p.as_dvec3();
        e.1 += n.as_dvec3();
        e.2 += 1;
    }
    let mut out = (Vec::new(), Vec::new(), Vec::new());
    for key in order {
        let (s, n, c, a) = cells[&key];
        out.0.push((s / f64::from(c)).as_vec3());
        out.1.push(n.normalize_or(DVec3::Z).as_vec3());
        out.2.push(a);
    }
    out
}

/// The side's name as the scan directory writes it.
#[must_use]
pub fn side_name(side: Side) -> &'static str {
    match side {
        Side::Left => "left",
        Side::Right => "right",
    }
}

/// `keypoints.json` of the scan directory format.
#[must_use]
pub fn keypoints_json(kp: &[Option<Vec3>; 23], source: &str) -> serde_json::Value {
    let entries: Vec<serde_json::Value> = kp
        .iter()
        .enumerate()
        .map(|(i, p)| {
            serde_json::json!({
                "index": i,
                "name": limbrig_geometry::keypoints::KEYPOINT_NAMES[i],
                "position": p.map(|p| p.to_array()),
                "source": if p.is_some() { source } else { "missing" },
                "spread_mm": serde_json::Value::Null,
                "agreed": 0,
                "seen": 0,
            })
        })
        .collect();
    serde_json::json!({"format": "limbrig-keypoints/1", "frame": "scan", "units": "m",
        "keypoints": entries})
}

/// Write `scan` as a scan directory at `dir` (created; it must not exist), with `truth/`.
pub fn write_scan_dir(scan: &SimScan, dir: &std::path::Path) -> std::io::Result<()> {
    use limbrig_geometry::ply::{PlyFormat, PlyVertices, write_ply};
    std::fs::create_dir_all(dir.join("truth"))?;
    let grey = vec![[190u8, 150, 130]; scan.cloud.len()];
    write_ply(
        dir.join("scan.ply"),
        PlyVertices {
            positions: scan.cloud.positions(),
            normals: scan.cloud.normals(),
            colors: Some(&grey),
            confidence: None,
            scalars: &[],
        },
        &[],
        PlyFormat::BinaryLittleEndian,
    )
    .map_err(std::io::Error::other)?;
    let kp = keypoints_json(&scan.keypoints, "landmarks");
    std::fs::write(dir.join("keypoints.json"), serde_json::to_vec_pretty(&kp)?)?;
    let reg = serde_json::json!({
        "format": "limbrig-registration/1",
        "session": format!("sim-{:?}-{}-{}", scan.preset, side_name(scan.side), scan.seed),
        "side": side_name(scan.side),
        "scan_frame": "the simulator's world frame at acquisition 0's patient pose (fixture)",
        "acquisitions": [],
    });
    std::fs::write(
        dir.join("registration.json"),
        serde_json::to_vec_pretty(&reg)?,
    )?;
    write_ply(
        dir.join("truth/surface-scan.ply"),
        PlyVertices::from_mesh(&scan.truth),
        scan.truth.triangles(),
        PlyFormat::BinaryLittleEndian,
    )
    .map_err(std::io::Error::other)?;
    let tk: [Option<Vec3>; 23] = std::array::from_fn(|i| Some(scan.true_keypoints[i]));
    let tk = keypoints_json(&tk, "truth");
    std::fs::write(
        dir.join("truth/keypoints.json"),
        serde_json::to_vec_pretty(&tk)?,
    )?;
    Ok(())
}
