//! What the simulator knows about a scanned session, written beside it (`truth/`, by `limbrig
//! demo`) and used to score a registration (the demo and the end-to-end tests): the true surface, the 23 true keypoints and the true ring poses, in the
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
//! The scorer takes plain data (poses, points, keypoints), so it needs none of the pipeline's
//! crates, and the pipeline never sees the truth.

use std::path::Path;

use glam::{DVec3, Vec3};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT, KEYPOINT_NAMES};
use limbrig_geometry::ply::{PlyFormat, PlyVertices};
use limbrig_geometry::{Bvh, RigidTransform, TriangleMesh};

use crate::patient::{Patient, PatientError};
use crate::session::AcquisitionTruth;

/// Errors from the truth and its scoring.
#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    /// Posing the patient failed.
    #[error(transparent)]
    Patient(#[from] PatientError),
    /// A geometric step failed.
    #[error("{0}")]
    Geometry(String),
    /// Writing failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        message: String,
    },
}

/// Exact distances to a mesh.
struct Surface(Bvh);

impl Surface {
    fn new(mesh: &TriangleMesh) -> Result<Self, TruthError> {
        Bvh::build(mesh)
            .map(Self)
            .map_err(|e| TruthError::Geometry(format!("indexing the true surface: {e}")))
    }

    fn distance(&self, p: Vec3) -> f64 {
        self.0
            .closest_point(p)
            .map_or(f64::INFINITY, |c| f64::from(c.point.distance(p)) * 1e3)
    }

    /// Sorted distances, millimetres.
    fn distances(&self, points: &[Vec3]) -> Vec<f64> {
        let mut d: Vec<f64> = self
            .0
            .closest_points(points)
            .iter()
            .zip(points)
            .map(|(c, p)| c.map_or(f64::INFINITY, |c| f64::from(c.point.distance(*p)) * 1e3))
            .collect();
        d.sort_by(f64::total_cmp);
        d
    }
}

/// The `q` quantile of sorted values (NaN when empty).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)]
}

/// The truth of one acquisition.
#[derive(Debug)]
pub struct AcqTruth {
    /// The ring frame of the session's cloud in the world frame.
    pub world_from_ring: RigidTransform,
    /// The posed patient's surface and keypoints in the world frame.
    pub mesh_world: TriangleMesh,
    /// The 23 true keypoints, world frame.
    pub keypoints_world: [Vec3; KEYPOINT_COUNT],
}

/// The demo's truth.
#[derive(Debug)]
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
    /// the session's calibration (identity for a session merged with the true camera poses).
    ///
    /// `exposure_us`: per plan index, the mean host time of the acquisition's depth exposures
    /// (the cameras' timestamps): the operator keeps moving the ring after the press, so the
    /// clouds were taken at the ring's pose then, not at the press (15 mm/s for ~30 ms is 0.5 mm).
    ///
    /// # Errors
    /// [`TruthError`] when the plan is empty or the patient cannot be posed.
    pub fn new(
        patient: &Patient,
        plan: &[AcquisitionTruth],
        true_ring_from_estimate: &RigidTransform,
        exposure_us: &[Option<f64>],
    ) -> Result<Self, TruthError> {
        let p0 = plan
            .first()
            .ok_or_else(|| TruthError::Geometry("an empty plan".into()))?
            .world_from_patient;
        let mut acquisitions = Vec::new();
        let reposed = plan.iter().any(|a| !a.tremor_deg.is_empty());
        let at_exposure = |k: usize, a: &AcquisitionTruth| {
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
        for (k, acq) in plan.iter().enumerate() {
            let posed = crate::session::posed_patient(patient, acq)?;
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
                for (j, a) in plan.iter().enumerate().skip(1) {
                    let w = at_exposure(j, a);
                    acquisitions.push(AcqTruth {
                        world_from_ring: w,
                        mesh_world: TriangleMesh::new(Vec::new(), Vec::new())
                            .map_err(|e| TruthError::Geometry(e.to_string()))?,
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

/// One registered acquisition, as the scorer needs it.
#[derive(Debug, Clone, Copy)]
pub struct Registered<'a> {
    /// Its sequence number (plan index + 1).
    pub seq: u32,
    /// Its estimated pose in the scan frame.
    pub scan_from_ring: RigidTransform,
    /// Its points, ring frame.
    pub points: &'a [Vec3],
}

/// A registration's results, as plain data.
#[derive(Debug, Clone)]
pub struct Estimate<'a> {
    /// The acquisitions, the reference (scan frame) first.
    pub acquisitions: Vec<Registered<'a>>,
    /// The merged scan, scan frame.
    pub scan: &'a [Vec3],
    /// Each merged point's acquisition (index into `acquisitions`).
    pub scan_acquisition: &'a [u16],
    /// The 23 keypoints, scan frame.
    pub keypoints: [Option<DVec3>; KEYPOINT_COUNT],
    /// The direction along which the arm start is measured (the upper arm's axis, scan frame).
    pub arm_start_axis: Option<DVec3>,
    /// Index (into `acquisitions`) of the acquisition whose hand the merged hand is.
    pub hand_reference: usize,
}

/// One acquisition's figures against the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AcqScore {
    /// Its sequence number.
    pub seq: u32,
    /// Relative pose error against the reference acquisition: rotation, degrees.
    pub rotation_deg: f64,
    /// ... translation of its ring origin, millimetres.
    pub translation_mm: f64,
    /// Its registered points' distance to the true surface: median, mm.
    pub median_mm: f64,
    /// ... 95th percentile, mm.
    pub p95_mm: f64,
    /// ... 95th percentile of its arm points (proximal of the true wrist), mm.
    pub arm_p95_mm: f64,
}

/// The registration scored against the truth.
#[derive(Debug, Clone)]
pub struct Score {
    /// The transform linking the frames: `p_world = world_from_scan * p_scan`.
    pub world_from_scan: RigidTransform,
    /// Per acquisition.
    pub acquisitions: Vec<AcqScore>,
    /// 95th percentile of the merged scan's hand points against the truth of the acquisition
    /// each came from, mm.
    pub merged_hand_p95_mm: Option<f64>,
    /// Per keypoint, the distance to the truth, mm (`None` where not estimated).
    pub keypoint_mm: [Option<f64>; KEYPOINT_COUNT],
    /// The arm start's error along the centreline, mm.
    pub arm_start_along_mm: Option<f64>,
    /// Every figure as JSON.
    pub json: serde_json::Value,
    /// Lines for people.
    pub lines: Vec<String>,
}

impl Score {
    /// The hand landmarks' errors (found ones), sorted, mm.
    #[must_use]
    pub fn hand_errors(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self.keypoint_mm[..21].iter().flatten().copied().collect();
        v.sort_by(f64::total_cmp);
        v
    }
}

/// Plan index of sequence number `seq` (sessions number acquisitions from 1).
fn plan_index(seq: u32) -> usize {
    seq.saturating_sub(1) as usize
}

/// Score a registration against the truth.
///
/// # Errors
/// [`TruthError::Geometry`] when the estimate is empty or degenerate.
pub fn score(truth: &Truth, est: &Estimate<'_>) -> Result<Score, TruthError> {
    let get = |seq: u32| {
        truth
            .acquisitions
            .get(plan_index(seq))
            .ok_or_else(|| TruthError::Geometry(format!("acquisition {seq} is not in the plan")))
    };
    // world_from_scan: least squares over samples of every acquisition.
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for a in &est.acquisitions {
        let w = get(a.seq)?.world_from_ring;
        let step = (a.points.len() / 3000).max(1);
        for p in a.points.iter().step_by(step) {
            let p = p.as_dvec3();
            src.push(a.scan_from_ring.transform_point(p));
            dst.push(w.transform_point(p));
        }
    }
    let world_from_scan = limbrig_geometry::kabsch(&src, &dst, None)
        .map_err(|e| TruthError::Geometry(format!("fitting world_from_scan: {e}")))?
        .target_from_source;
    let scan_from_world = world_from_scan.inverse();
    let surfaces: Vec<Surface> = if truth.reposed {
        truth
            .acquisitions
            .iter()
            .map(|t| Surface::new(&t.mesh_world))
            .collect::<Result<_, _>>()?
    } else {
        vec![Surface::new(truth.mesh(0))?]
    };
    let surface = |k: usize| &surfaces[if truth.reposed { k } else { 0 }];
    let a0 = est
        .acquisitions
        .first()
        .ok_or_else(|| TruthError::Geometry("no acquisitions".into()))?;
    let t0 = get(a0.seq)?.world_from_ring;
    let wrist_w = truth.acquisitions[0].keypoints_world[0].as_dvec3();
    let elbow_w = truth.acquisitions[0].keypoints_world[ELBOW].as_dvec3();
    let axis_w = (wrist_w - elbow_w).normalize_or(DVec3::X);
    let in_hand = |w: DVec3| (w - wrist_w).dot(axis_w) > 0.0;
    let mut acqs = Vec::new();
    let mut lines = Vec::new();
    for a in &est.acquisitions {
        let k = plan_index(a.seq);
        let wt = get(a.seq)?.world_from_ring;
        let world_from_est = world_from_scan * a.scan_from_ring;
        let in_world: Vec<Vec3> = a
            .points
            .iter()
            .map(|p| world_from_est.transform_point(p.as_dvec3()).as_vec3())
            .collect();
        let d = surface(k).distances(&in_world);
        let arm: Vec<Vec3> = in_world
            .iter()
            .copied()
            .filter(|p| !in_hand(p.as_dvec3()))
            .collect();
        let da = surface(k).distances(&arm);
        // Gauge-free relative pose against the reference acquisition.
        let e_true = t0.inverse() * wt;
        let e_est = a0.scan_from_ring.inverse() * a.scan_from_ring;
        let (rot, _) = e_true.difference(&e_est);
        let trans = (e_true.translation() - e_est.translation()).length();
        let s = AcqScore {
            seq: a.seq,
            rotation_deg: rot.to_degrees(),
            translation_mm: trans * 1e3,
            median_mm: quantile(&d, 0.5),
            p95_mm: quantile(&d, 0.95),
            arm_p95_mm: quantile(&da, 0.95),
        };
        lines.push(format!(
            "registration {}: vs truth {:.3} deg / {:.3} mm (relative to {}); points to the true surface median {:.3} / p95 {:.3} mm (arm p95 {:.3})",
            s.seq, s.rotation_deg, s.translation_mm, a0.seq, s.median_mm, s.p95_mm, s.arm_p95_mm
        ));
        acqs.push(s);
    }
    // The merged scan's hand points against the truth of the acquisition they came from.
    let mut hand_d: Vec<f64> = Vec::new();
    for (p, &k) in est.scan.iter().zip(est.scan_acquisition) {
        let w = world_from_scan.transform_point(p.as_dvec3());
        if in_hand(w)
            && let Some(a) = est.acquisitions.get(usize::from(k))
        {
            hand_d.push(surface(plan_index(a.seq)).distance(w.as_vec3()));
        }
    }
    hand_d.sort_by(f64::total_cmp);
    let merged_hand_p95_mm = (!hand_d.is_empty()).then(|| quantile(&hand_d, 0.95));
    // Keypoints against the truth of the hand the merged scan kept.
    let href = est.acquisitions.get(est.hand_reference).unwrap_or(a0);
    let kp_truth = get(href.seq)?.keypoints_world;
    let mut keypoint_mm = [None; KEYPOINT_COUNT];
    let mut arm_start_along_mm = None;
    for (i, k) in est.keypoints.iter().enumerate() {
        let t = scan_from_world.transform_point(kp_truth[i].as_dvec3());
        keypoint_mm[i] = k.map(|p| p.distance(t) * 1e3);
        if i == ARM_START {
            arm_start_along_mm = match (k, est.arm_start_axis) {
                (Some(p), Some(ax)) => Some((*p - t).dot(ax.normalize_or(DVec3::Z)).abs() * 1e3),
                _ => None,
            };
        }
    }
    let worst = |f: fn(&AcqScore) -> f64| acqs.iter().map(f).fold(0.0, f64::max);
    let fmt = |v: Option<f64>, p: usize| v.map_or("-".into(), |v| format!("{v:.p$}"));
    let mut score = Score {
        world_from_scan,
        acquisitions: acqs.clone(),
        merged_hand_p95_mm,
        keypoint_mm,
        arm_start_along_mm,
        json: serde_json::Value::Null,
        lines,
    };
    let hand = score.hand_errors();
    let hand_median = hand.get(hand.len() / 2).copied();
    score.lines.push(format!(
        "registration: worst {:.3} deg / {:.3} mm; per-acquisition distance to truth worst median {:.3} / p95 {:.3} mm (arm p95 {:.3}); merged hand points p95 {} mm",
        worst(|a| a.rotation_deg),
        worst(|a| a.translation_mm),
        worst(|a| a.median_mm),
        worst(|a| a.p95_mm),
        worst(|a| a.arm_p95_mm),
        fmt(merged_hand_p95_mm, 3)
    ));
    score.lines.push(format!(
        "keypoints vs truth: {} hand landmarks, median {} / max {} mm; elbow {} mm; arm start {} mm along the centreline",
        hand.len(),
        fmt(hand_median, 1),
        fmt(hand.last().copied(), 1),
        fmt(keypoint_mm[ELBOW], 1),
        fmt(arm_start_along_mm, 1),
    ));
    score.json = serde_json::json!({
        "world_from_scan": world_from_scan.to_rows(),
        "acquisitions": acqs.iter().map(|a| serde_json::json!({
            "seq": a.seq, "rotation_error_deg": r3(a.rotation_deg), "translation_error_mm": r3(a.translation_mm),
            "distance_to_truth_mm": {"median": r3(a.median_mm), "p95": r3(a.p95_mm), "arm_p95": r3(a.arm_p95_mm)},
        })).collect::<Vec<_>>(),
        "worst_rotation_error_deg": r3(worst(|a| a.rotation_deg)),
        "worst_translation_error_mm": r3(worst(|a| a.translation_mm)),
        "worst_median_distance_mm": r3(worst(|a| a.median_mm)),
        "worst_p95_distance_mm": r3(worst(|a| a.p95_mm)),
        "merged_hand_p95_mm": merged_hand_p95_mm.map(r3),
        "keypoints": KEYPOINT_NAMES.iter().zip(&keypoint_mm).map(|(n, e)| serde_json::json!({"name": n, "error_mm": e.map(r3)})).collect::<Vec<_>>(),
        "hand_landmarks_found": hand.len(),
        "hand_landmarks_median_mm": hand_median.map(r3),
        "hand_landmarks_max_mm": hand.last().copied().map(r3),
        "elbow_error_mm": keypoint_mm[ELBOW].map(r3),
        "arm_start_along_centreline_mm": arm_start_along_mm.map(r3),
    });
    Ok(score)
}

fn write_mesh(path: &Path, mesh: &TriangleMesh, t: &RigidTransform) -> Result<(), TruthError> {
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
    .map_err(|e| TruthError::Write {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// Write `truth/` (see the module docs) into `dir` (created; must not exist). `session` is the
/// session id the truth belongs to (`limbrig fit` uses the truth only for that session).
/// The scan's pose is taken as acquisition 1's; [`write_posed`] names it.
///
/// # Errors
/// [`TruthError::Write`].
pub fn write(
    dir: &Path,
    truth: &Truth,
    patient: &Patient,
    seed: u64,
    session: &str,
    world_from_scan: &RigidTransform,
    seqs: &[u32],
) -> Result<(), TruthError> {
    write_posed(
        dir,
        truth,
        patient,
        seed,
        session,
        world_from_scan,
        seqs,
        None,
    )
}

/// [`write`], with the acquisition whose pose the merged scan shows (`scan_pose_seq`: the one
/// its hand came from, `limbrig_register::Registration::hand_reference`; `None` = the first).
///
/// A tremor re-poses the wrist and fingers per acquisition (the arm stays), and the
/// registration keeps one acquisition's hand when the others moved, so the merged scan's hand
/// is that acquisition's (~2.5 mm from acquisition 1's on the stroke preset). The top-level
/// truth (`surface-scan.ply`, `surface-world.ply`, `keypoints_scan`, `keypoints_world`) is of
/// that acquisition, so whoever scores a model fitted to the scan scores it against the pose it
/// was scanned in; `truth.json`'s `scan_pose_seq` says which one it is, and every acquisition's
/// own surface and keypoints are still written (`acquisitions[]`). Without a re-pose every
/// acquisition's truth is the same and this changes nothing.
///
/// # Errors
/// [`TruthError::Write`].
#[allow(clippy::too_many_arguments)]
pub fn write_posed(
    dir: &Path,
    truth: &Truth,
    patient: &Patient,
    seed: u64,
    session: &str,
    world_from_scan: &RigidTransform,
    seqs: &[u32],
    scan_pose_seq: Option<u32>,
) -> Result<(), TruthError> {
    let werr = |path: &Path| {
        let path = path.to_owned();
        move |e: std::io::Error| TruthError::Write {
            path,
            message: e.to_string(),
        }
    };
    std::fs::create_dir(dir).map_err(werr(dir))?;
    let scan_from_world = world_from_scan.inverse();
    // The acquisition whose pose the scan shows (its plan index; the first when unnamed or
    // not in the plan).
    let posed_seq = scan_pose_seq
        .filter(|&s| truth.acquisitions.get(plan_index(s)).is_some())
        .unwrap_or(1);
    let posed = plan_index(posed_seq);
    write_mesh(
        &dir.join("surface-world.ply"),
        truth.mesh(posed),
        &RigidTransform::IDENTITY,
    )?;
    write_mesh(
        &dir.join("surface-scan.ply"),
        truth.mesh(posed),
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
    let kw = truth.acquisitions[posed].keypoints_world;
    let params = &patient.params;
    let doc = serde_json::json!({
        "format": "limbrig-truth/1",
        "note": "world = the sim's world frame with the patient where it stood at acquisition 1; scan = the registration's scan frame; world_from_scan links them (points: p_world = world_from_scan * p_scan). Ring poses are of the demo's own (estimated-calibration) ring frame, in which the session's clouds are. surface-scan.ply, surface-world.ply, keypoints_scan and keypoints_world are of the pose the merged scan shows: acquisition scan_pose_seq's (the one its hand came from; a tremor re-poses the wrist and fingers per acquisition, each acquisition's own truth is under acquisitions).",
        "scan_pose_seq": posed_seq,
        "session": session,
        "patient_name": params.name,
        "side": match params.side { crate::Side::Left => "left", crate::Side::Right => "right" },
        "seed": seed,
        "reposed_per_acquisition": truth.reposed,
        "world_from_scan": world_from_scan.to_rows(),
        "scan_from_world": scan_from_world.to_rows(),
        "keypoint_names": KEYPOINT_NAMES,
        "keypoints_world": kw.iter().map(|p| p.as_dvec3().to_array()).collect::<Vec<_>>(),
        "keypoints_scan": kw.iter().map(|p| scan_from_world.transform_point(p.as_dvec3()).to_array()).collect::<Vec<_>>(),
        "acquisitions": acqs,
        "patient": serde_json::to_value(params).unwrap_or_default(),
        "measurements": serde_json::to_value(patient.measurements).unwrap_or_default(),
    });
    let text = serde_json::to_string_pretty(&doc).unwrap_or_default() + "\n";
    let path = dir.join("truth.json");
    limbrig_geometry::fsio::write_atomic(&path, text.as_bytes()).map_err(werr(&path))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::{BodySize, Measurements, PatientParams, Preset, Side};

    /// A 10 mm cube with its low corner at `x` on every axis.
    fn cube(x: f32) -> TriangleMesh {
        let (v, t) = limbrig_geometry::synthetic::cuboid(Vec3::splat(x), Vec3::splat(x + 0.01));
        TriangleMesh::new(v, t).unwrap()
    }

    fn patient() -> Patient {
        Patient {
            params: PatientParams::preset(Preset::Stroke, BodySize::Medium, Side::Left),
            mesh: cube(0.0),
            vertex_rgb: Vec::new(),
            render_mesh: cube(0.0),
            render_rgb: Vec::new(),
            keypoints: [Vec3::ZERO; KEYPOINT_COUNT],
            measurements: Measurements {
                forearm_length_mm: 0.0,
                wrist_circumference_mm: 0.0,
                forearm_circumference_mm: 0.0,
                hand_length_mm: 0.0,
                hand_breadth_mm: 0.0,
                area_cm2: 0.0,
                volume_cm3: 0.0,
            },
            defect_edges: 0,
            max_surface_error_m: 0.0,
        }
    }

    /// A re-posed patient (two acquisitions, different surfaces and keypoints): the top-level
    /// truth is the named acquisition's, in the scan frame, and `truth.json` names it; without
    /// a name, acquisition 1's, as before.
    #[test]
    fn the_truth_written_is_of_the_pose_the_scan_shows() {
        let acq = |x: f32| AcqTruth {
            world_from_ring: RigidTransform::IDENTITY,
            mesh_world: cube(x),
            keypoints_world: [Vec3::splat(x); KEYPOINT_COUNT],
        };
        let truth = Truth {
            acquisitions: vec![acq(0.0), acq(0.1)],
            reposed: true,
        };
        let world_from_scan = RigidTransform::from_translation(DVec3::new(0.0, 0.0, 0.5));
        let d = tempfile::tempdir().unwrap();
        for (name, seq, x) in [("posed", Some(2), 0.1f32), ("first", None, 0.0)] {
            let dir = d.path().join(name);
            write_posed(
                &dir,
                &truth,
                &patient(),
                1,
                "s",
                &world_from_scan,
                &[1, 2],
                seq,
            )
            .unwrap();
            let scan = limbrig_geometry::read_ply_mesh(dir.join("surface-scan.ply")).unwrap();
            let want = cube(x);
            assert_eq!(scan.vertices().len(), want.vertices().len());
            for (p, q) in scan.vertices().iter().zip(want.vertices()) {
                // scan = scan_from_world * world: 0.5 m lower in z.
                assert!(
                    p.distance(*q - Vec3::new(0.0, 0.0, 0.5)) < 1e-6,
                    "{name}: {p} {q}"
                );
            }
            let j: serde_json::Value =
                serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
            assert_eq!(j["scan_pose_seq"], seq.unwrap_or(1), "{name}");
            let k = j["keypoints_scan"][0][2].as_f64().unwrap();
            assert!((k - (f64::from(x) - 0.5)).abs() < 1e-6, "{name}: {k}");
            // Each acquisition's own surface is still there.
            assert!(dir.join("surface-acq-0001-scan.ply").is_file());
            assert!(dir.join("surface-acq-0002-scan.ply").is_file());
        }
    }
}
