//! What the simulator knows about a demo session, written beside it (`truth/`) and used to score
//! the registration: the true surface, the 23 true keypoints and the true ring poses, in the
//! sim's world frame and in the scan frame, with the transform that links them.
//!
//! Frames: "world" is the sim's world frame with the patient where it stood at the first
//! acquisition (the patient sways between acquisitions; each ring pose is taken relative to the
//! patient: `world_from_patient_1 * inv(world_from_patient_k) * world_from_ring_k`, FITTING.md).
//! The demo's ring frame is its own calibration's, off the sim's by a fixed gauge
//! (`true_ring_from_estimate`), which every true ring pose here already includes, so the poses
//! are of the ring frame the session's clouds are in. `world_from_scan` is the rigid transform
//! that best maps the registered acquisitions' points onto their true places (least squares over
//! every acquisition's points), so nothing of one acquisition decides it.
//!
//! Lives in the binary: it uses the simulator.

use std::path::Path;

use anyhow::Context as _;
use glam::{DVec3, Vec3};
use limbrig_daemon::simring::{SimSession, TruthSurface};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT, KEYPOINT_NAMES};
use limbrig_geometry::ply::{PlyFormat, PlyVertices};
use limbrig_geometry::{RigidTransform, TriangleMesh};
use limbrig_register::Registration;

/// The truth of one acquisition.
pub struct AcqTruth {
    /// The ring frame of the session's cloud in the world frame.
    pub world_from_ring: RigidTransform,
    /// The posed patient's surface and keypoints in the world frame.
    pub mesh_world: TriangleMesh,
    /// The 23 true keypoints, world frame.
    pub keypoints_world: [Vec3; KEYPOINT_COUNT],
}

/// The demo's truth.
pub struct Truth {
    /// Per acquisition, by plan index.
    pub acquisitions: Vec<AcqTruth>,
    /// Whether the patient is re-posed per acquisition (a tremor).
    pub reposed: bool,
}

/// Round to 0.001.
fn r3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

impl Truth {
    /// Gather the truth of every planned acquisition; `true_ring_from_estimate` is the gauge of
    /// the demo's calibration.
    ///
    /// # Errors
    /// The simulator's errors.
    ///
    /// `exposure_us`: per plan index, the mean host time of the acquisition's depth exposures
    /// (the cameras' timestamps): the operator keeps moving the ring after the press, so the
    /// clouds were taken at the ring's pose then, not at the press (15 mm/s for ~30 ms is 0.5 mm).
    pub fn new(
        sim: &SimSession,
        true_ring_from_estimate: &RigidTransform,
        exposure_us: &[Option<f64>],
    ) -> anyhow::Result<Self> {
        let p0 = sim
            .plan
            .first()
            .context("an empty plan")?
            .world_from_patient;
        let mut acquisitions = Vec::new();
        let reposed = sim.plan.iter().any(|a| !a.tremor_deg.is_empty());
        let at_exposure = |k: usize, a: &limbrig_sim::AcquisitionTruth| {
            let dt = exposure_us
                .get(k)
                .copied()
                .flatten()
                .map_or(0.0, |t| (t - a.trigger_us as f64) * 1e-6);
            let v = DVec3::from_array(a.ring_velocity_mps);
            p0 * a.world_from_patient.inverse()
                * RigidTransform::from_translation(v * dt)
                * a.world_from_ring
                * *true_ring_from_estimate
        };
        for (k, acq) in sim.plan.iter().enumerate() {
            let posed = limbrig_sim::session::posed_patient(&sim.patient, acq)
                .context("posing the patient")?;
            let world_from_ring = at_exposure(k, acq);
            let mut mesh = posed.mesh.clone();
            mesh.transform(&p0);
            let t = p0.to_f32();
            acquisitions.push(AcqTruth {
                world_from_ring,
                mesh_world: mesh,
                keypoints_world: posed.keypoints.map(|p| t.transform_point(p)),
            });
            if !reposed {
                // The same surface for all: build it once.
                for (j, a) in sim.plan.iter().enumerate().skip(1) {
                    let w = at_exposure(j, a);
                    acquisitions.push(AcqTruth {
                        world_from_ring: w,
                        mesh_world: TriangleMesh::new(Vec::new(), Vec::new())?,
                        keypoints_world: acquisitions[0].keypoints_world,
                    });
                }
                break;
            }
        }
        Ok(Self {
            acquisitions,
            reposed,
        })
    }

    /// The surface of plan index `k` (world frame).
    #[must_use]
    pub fn mesh(&self, k: usize) -> &TriangleMesh {
        if self.reposed {
            &self.acquisitions[k].mesh_world
        } else {
            &self.acquisitions[0].mesh_world
        }
    }
}

/// The registration scored against the truth.
pub struct Score {
    /// world_from_scan.
    pub world_from_scan: RigidTransform,
    /// The JSON of every figure.
    pub json: serde_json::Value,
    /// One line per acquisition and a summary line, for people.
    pub lines: Vec<String>,
}

/// Plan index of sequence number `seq` (sessions number acquisitions from 1).
fn plan_index(seq: u32) -> usize {
    seq.saturating_sub(1) as usize
}

/// Score a registration of the session's acquisitions (`clouds`: each acquisition's points in
/// its ring frame, by the registration's order).
///
/// # Errors
/// Geometry errors.
pub fn score(truth: &Truth, reg: &Registration, clouds: &[Vec<Vec3>]) -> anyhow::Result<Score> {
    // world_from_scan: least squares over samples of every acquisition.
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for (a, pts) in reg.acquisitions.iter().zip(clouds) {
        let w = truth.acquisitions[plan_index(a.seq)].world_from_ring;
        let step = (pts.len() / 3000).max(1);
        for p in pts.iter().step_by(step) {
            let p = p.as_dvec3();
            src.push(a.scan_from_ring.transform_point(p));
            dst.push(w.transform_point(p));
        }
    }
    let world_from_scan = limbrig_geometry::kabsch(&src, &dst, None)
        .context("fitting world_from_scan")?
        .target_from_source;
    let scan_from_world = world_from_scan.inverse();
    let mut lines = Vec::new();
    let mut per = Vec::new();
    let surfaces: Vec<TruthSurface> = if truth.reposed {
        truth
            .acquisitions
            .iter()
            .map(|t| TruthSurface::new(t.mesh_world.clone()))
            .collect::<Result<_, _>>()?
    } else {
        vec![TruthSurface::new(truth.mesh(0).clone())?]
    };
    let surface = |k: usize| &surfaces[if truth.reposed { k } else { 0 }];
    let a0 = &reg.acquisitions[0];
    let t0 = truth.acquisitions[plan_index(a0.seq)].world_from_ring;
    let (mut worst_rot, mut worst_trans, mut worst_med, mut worst_p95) = (0f64, 0f64, 0f64, 0f64);
    for (a, pts) in reg.acquisitions.iter().zip(clouds) {
        let k = plan_index(a.seq);
        let wt = truth.acquisitions[k].world_from_ring;
        let world_from_est = world_from_scan * a.scan_from_ring;
        let in_world: Vec<Vec3> = pts
            .iter()
            .map(|p| world_from_est.transform_point(p.as_dvec3()).as_vec3())
            .collect();
        let d = surface(k).stats(&in_world);
        // Gauge-free relative pose against the reference acquisition.
        let e_true = t0.inverse() * wt;
        let e_est = a0.scan_from_ring.inverse() * a.scan_from_ring;
        let (rot, _) = e_true.difference(&e_est);
        let trans = (e_true.translation() - e_est.translation()).length();
        worst_rot = worst_rot.max(rot.to_degrees());
        worst_trans = worst_trans.max(trans * 1e3);
        worst_med = worst_med.max(d.median_mm);
        worst_p95 = worst_p95.max(d.p95_mm);
        lines.push(format!(
            "registration {}: vs truth {:.3} deg / {:.3} mm (relative to {}); points to the true surface median {:.3} / p95 {:.3} mm",
            a.seq,
            rot.to_degrees(),
            trans * 1e3,
            a0.seq,
            d.median_mm,
            d.p95_mm
        ));
        per.push(serde_json::json!({
            "seq": a.seq,
            "rotation_error_deg": r3(rot.to_degrees()),
            "translation_error_mm": r3(trans * 1e3),
            "distance_to_truth_mm": {"median": r3(d.median_mm), "p95": r3(d.p95_mm), "mean": r3(d.mean_mm), "max": r3(d.max_mm)},
        }));
    }
    // The merged scan's hand points against the truth of the acquisition they came from.
    let wrist_w = truth.acquisitions[0].keypoints_world[0].as_dvec3();
    let elbow_w = truth.acquisitions[0].keypoints_world[ELBOW].as_dvec3();
    let axis_w = (wrist_w - elbow_w).normalize_or(DVec3::X);
    let mut hand_by: Vec<Vec<Vec3>> = vec![Vec::new(); reg.acquisitions.len()];
    for (p, &k) in reg.scan.positions().iter().zip(&reg.scan_acquisition) {
        let w = world_from_scan.transform_point(p.as_dvec3());
        if (w - wrist_w).dot(axis_w) > 0.0 {
            hand_by[usize::from(k)].push(w.as_vec3());
        }
    }
    let mut hand_d: Vec<f64> = Vec::new();
    for (k, pts) in hand_by.iter().enumerate() {
        if pts.is_empty() {
            continue;
        }
        let s = surface(plan_index(reg.acquisitions[k].seq));
        hand_d.extend(pts.iter().map(|p| f64::from(s.distance(*p)) * 1e3));
    }
    hand_d.sort_by(f64::total_cmp);
    let hand_p95 = hand_d
        .get(((hand_d.len() as f64 * 0.95) as usize).min(hand_d.len().saturating_sub(1)))
        .copied();
    // Keypoints against the truth (the first acquisition's pose of the hand).
    let ref_hand = reg
        .acquisitions
        .iter()
        .position(|a| a.hand == limbrig_register::HandStatus::Registered)
        .unwrap_or(0);
    let kp_truth = truth.acquisitions[plan_index(reg.acquisitions[ref_hand].seq)].keypoints_world;
    let mut kp = Vec::new();
    let mut hand_err = Vec::new();
    for (i, k) in reg.keypoints.0.iter().enumerate() {
        let t = scan_from_world.transform_point(kp_truth[i].as_dvec3());
        let e = k.point().map(|p| p.distance(t) * 1e3);
        let along = if i == ARM_START {
            reg.centreline.as_ref().and_then(|c| {
                let ax = c.upper_arm.as_ref().map_or(c.forearm.axis, |u| u.axis);
                k.point().map(|p| (p - t).dot(ax.direction).abs() * 1e3)
            })
        } else {
            None
        };
        if i < 21
            && let Some(e) = e
        {
            hand_err.push(e);
        }
        kp.push(serde_json::json!({"name": KEYPOINT_NAMES[i], "error_mm": e.map(r3), "along_centreline_mm": along.map(r3), "source": k.source}));
    }
    hand_err.sort_by(f64::total_cmp);
    let hand_median = hand_err.get(hand_err.len() / 2).copied();
    let hand_max = hand_err.last().copied();
    let elbow_err = kp[ELBOW]["error_mm"].as_f64();
    let start_err = kp[ARM_START]["along_centreline_mm"].as_f64();
    lines.push(format!(
        "registration: worst {:.3} deg / {:.3} mm; per-acquisition distance to truth worst median {:.3} / p95 {:.3} mm; merged hand points p95 {} mm",
        worst_rot,
        worst_trans,
        worst_med,
        worst_p95,
        hand_p95.map_or("-".into(), |v| format!("{v:.3}"))
    ));
    lines.push(format!(
        "keypoints vs truth: {} hand landmarks, median {} / max {} mm; elbow {} mm; arm start {} mm along the centreline",
        hand_err.len(),
        hand_median.map_or("-".into(), |v| format!("{v:.1}")),
        hand_max.map_or("-".into(), |v| format!("{v:.1}")),
        elbow_err.map_or("-".into(), |v| format!("{v:.1}")),
        start_err.map_or("-".into(), |v| format!("{v:.1}")),
    ));
    let json = serde_json::json!({
        "world_from_scan": world_from_scan.to_rows(),
        "acquisitions": per,
        "worst_rotation_error_deg": r3(worst_rot),
        "worst_translation_error_mm": r3(worst_trans),
        "worst_median_distance_mm": r3(worst_med),
        "worst_p95_distance_mm": r3(worst_p95),
        "merged_hand_p95_mm": hand_p95.map(r3),
        "keypoints": kp,
        "hand_landmarks_found": hand_err.len(),
        "hand_landmarks_median_mm": hand_median.map(r3),
        "hand_landmarks_max_mm": hand_max.map(r3),
        "elbow_error_mm": elbow_err,
        "arm_start_along_centreline_mm": start_err,
    });
    Ok(Score {
        world_from_scan,
        json,
        lines,
    })
}

fn write_mesh(path: &Path, mesh: &TriangleMesh, t: &RigidTransform) -> anyhow::Result<()> {
    let tf = t.to_f32();
    let v: Vec<Vec3> = mesh
        .vertices()
        .iter()
        .map(|p| tf.transform_point(*p))
        .collect();
    limbrig_geometry::ply::write_ply(
        path,
        PlyVertices {
            positions: &v,
            ..PlyVertices::default()
        },
        mesh.triangles(),
        PlyFormat::BinaryLittleEndian,
    )
    .with_context(|| format!("writing {}", path.display()))
}

/// Write `truth/` (see the module docs) into `dir` (created; must not exist).
///
/// # Errors
/// I/O errors.
pub fn write(
    dir: &Path,
    truth: &Truth,
    sim: &SimSession,
    world_from_scan: &RigidTransform,
    seqs: &[u32],
) -> anyhow::Result<()> {
    std::fs::create_dir(dir).with_context(|| format!("creating {}", dir.display()))?;
    let scan_from_world = world_from_scan.inverse();
    write_mesh(
        &dir.join("surface-world.ply"),
        truth.mesh(0),
        &RigidTransform::IDENTITY,
    )?;
    write_mesh(
        &dir.join("surface-scan.ply"),
        truth.mesh(0),
        &scan_from_world,
    )?;
    let mut acqs = Vec::new();
    for &seq in seqs {
        let k = plan_index(seq);
        let Some(t) = truth.acquisitions.get(k) else {
            continue;
        };
        let surface = if truth.reposed {
            let name = format!("surface-acq-{seq:04}-scan.ply");
            write_mesh(&dir.join(&name), truth.mesh(k), &scan_from_world)?;
            Some(name)
        } else {
            None
        };
        acqs.push(serde_json::json!({
            "seq": seq,
            "world_from_ring": t.world_from_ring.to_rows(),
            "scan_from_ring": (scan_from_world * t.world_from_ring).to_rows(),
            "surface_scan": surface,
            "keypoints_world": t.keypoints_world.iter().map(|p| p.as_dvec3().to_array()).collect::<Vec<_>>(),
        }));
    }
    let kw = truth.acquisitions[0].keypoints_world;
    let params = &sim.patient.params;
    let doc = serde_json::json!({
        "format": "limbrig-truth/1",
        "note": "world = the sim's world frame with the patient where it stood at acquisition 1; scan = the registration's scan frame; world_from_scan links them (points: p_world = world_from_scan * p_scan). Ring poses are of the demo's own (estimated-calibration) ring frame, in which the session's clouds are.",
        "patient_name": params.name,
        "side": match params.side { limbrig_sim::Side::Left => "left", limbrig_sim::Side::Right => "right" },
        "seed": sim.seed,
        "reposed_per_acquisition": truth.reposed,
        "world_from_scan": world_from_scan.to_rows(),
        "scan_from_world": scan_from_world.to_rows(),
        "keypoint_names": KEYPOINT_NAMES,
        "keypoints_world": kw.iter().map(|p| p.as_dvec3().to_array()).collect::<Vec<_>>(),
        "keypoints_scan": kw.iter().map(|p| scan_from_world.transform_point(p.as_dvec3()).to_array()).collect::<Vec<_>>(),
        "acquisitions": acqs,
        "patient": serde_json::to_value(params).unwrap_or_default(),
        "measurements": serde_json::to_value(sim.patient.measurements).unwrap_or_default(),
    });
    let text = serde_json::to_string_pretty(&doc)? + "\n";
    limbrig_geometry::fsio::write_atomic(&dir.join("truth.json"), text.as_bytes())
        .context("writing truth.json")?;
    Ok(())
}
