//! The calibration routine and the calibration check, over a [`CaptureSource`].
//!
//! The routine asks for the target to be placed, captures a frameset (one depth image per
//! camera), finds and identifies the spheres in each camera's image, reports the placement's
//! quality camera by camera, and keeps asking until it has enough good placements; then it runs
//! the joint solve, expresses the rig in the ring frame, measures the seam and returns a
//! [`Calibration`] ready to save.
//!
//! Ring frame convention: when every camera reports a nominal (design) pose, the ring frame is
//! the design frame ([`RingFrame::Nominal`]): the solved rig is placed by the rigid transform
//! that best maps each camera's solved frame onto its nominal one (least squares over each
//! camera's origin and points 0.1 m along its x, y and z axes). Otherwise it is camera 0's depth
//! frame ([`RingFrame::Camera0`]).
//!
//! A bad view never spoils a placement: a camera that sees too few spheres, a target half out
//! of view, or clutter is reported with a message, and whatever good data the placement holds
//! (the other cameras, the visible spheres) is still used.

use glam::DVec3;
use limbrig_geometry::{DepthImage, RigidTransform};
use rayon::prelude::*;
use serde::Serialize;

use crate::detect::{DetectError, DetectionConfig, SphereDetection, detect_spheres};
use crate::extrinsics::Extrinsics;
use crate::file::{Calibration, CameraCalibration, RingFrame, now_utc_string};
use crate::intrinsics::Intrinsics;
use crate::pose::{Identification, identify, kabsch};
use crate::seam::{SeamReport, SphereView, seam_error};
use crate::solve::{SolveError, SphereObservation, solve_joint};
use crate::target::TargetGeometry;

/// Fewest placements a calibration accepts.
pub const MIN_PLACEMENTS: usize = 3;
/// Most placements a calibration accepts (bounds memory and the solve).
pub const MAX_PLACEMENTS: usize = 50;
/// `limbrig calibrate check`: recalibrate when the seam RMS on the target exceeds this (mm).
///
/// A fresh calibration on a D415 ring gives a seam well under 0.1 mm on the target; 0.3 mm is
/// where seams start to show in merged forearm scans (the sensor's own noise at 0.35 m is
/// ~0.3 mm RMS) and it leaves margin for capture-to-capture variation, so a knocked ring is
/// caught and a sound one is not flagged.
pub const RECALIBRATE_SEAM_MM: f64 = 0.3;
/// Fewest identified spheres for a camera's view to count.
pub const MIN_SPHERES_PER_VIEW: usize = 3;

/// What a capture source knows about one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    /// Serial number.
    pub serial: String,
    /// Depth stream intrinsics.
    pub depth_intrinsics: Intrinsics,
    /// Colour stream intrinsics.
    pub color_intrinsics: Intrinsics,
    /// Depth frame from colour frame, as the camera reports it.
    pub depth_from_color: RigidTransform,
    /// The camera's design pose on the ring, if known (defines the ring frame).
    pub nominal_ring_from_depth: Option<RigidTransform>,
}

/// One synchronised capture: a depth image per camera, in camera order.
#[derive(Debug, Clone, PartialEq)]
pub struct Frameset {
    /// Capture sequence number.
    pub sequence: u64,
    /// Depth images, one per camera (camera order of [`CaptureSource::cameras`]).
    pub depth: Vec<DepthImage>,
}

/// Errors from a capture source.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CaptureError {
    /// The source failed (message from the source).
    #[error("capture failed: {0}")]
    Failed(String),
    /// The technician cancelled.
    #[error("calibration cancelled by the technician")]
    Cancelled,
}

/// Where calibration framesets come from: the simulated ring, the daemon, a recording.
pub trait CaptureSource {
    /// The cameras, in index order.
    fn cameras(&self) -> &[CameraInfo];
    /// Have the target placed (`placement` counts from 0) and capture one frameset. A daemon
    /// source prompts the technician and waits for the capture button; the simulated ring moves
    /// the target itself (a scripted technician).
    ///
    /// # Errors
    /// [`CaptureError`].
    fn capture(&mut self, placement: usize) -> Result<Frameset, CaptureError>;
}

/// Routine errors.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The source has no cameras.
    #[error("the capture source reports no cameras")]
    NoCameras,
    /// Too few or many placements asked for.
    #[error("{0} placements requested; the routine needs {MIN_PLACEMENTS} to {MAX_PLACEMENTS}")]
    Placements(usize),
    /// A frameset did not hold one depth image per camera.
    #[error("frameset {sequence} holds {got} depth images but the ring has {expected} cameras")]
    FramesetSize {
        /// Sequence.
        sequence: u64,
        /// Images.
        got: usize,
        /// Cameras.
        expected: usize,
    },
    /// Capturing failed.
    #[error(transparent)]
    Capture(#[from] CaptureError),
    /// Not enough good data after all the captures allowed.
    #[error(
        "after {captures} captures the target was not seen well enough: {reason}. Place the target \
         at the ring's centre where all three cameras see it, clear other objects, and run again"
    )]
    NotEnoughData {
        /// Captures made.
        captures: usize,
        /// What is missing.
        reason: String,
    },
    /// The joint solve failed.
    #[error(transparent)]
    Solve(#[from] SolveError),
    /// The calibration's cameras do not match the connected ones.
    #[error(
        "the calibration is for cameras [{expected}] but the ring has [{connected}]; \
         calibrate this ring (`limbrig calibrate`) or load its own calibration"
    )]
    SerialMismatch {
        /// Serials in the calibration.
        expected: String,
        /// Serials connected.
        connected: String,
    },
}

/// Settings of the routine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrateOptions {
    /// Good placements wanted (>= 3).
    pub placements: usize,
    /// Extra captures allowed when placements are bad.
    pub extra_captures: usize,
    /// Sphere detection settings.
    pub detection: DetectionConfig,
    /// Correspondence tolerance (centre-distance mismatch), metres.
    pub match_tolerance_m: f64,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            placements: MIN_PLACEMENTS,
            extra_captures: 4,
            detection: DetectionConfig::default(),
            match_tolerance_m: 0.0015,
        }
    }
}

/// How one camera saw one placement.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViewReport {
    /// Camera index.
    pub camera: usize,
    /// Sphere-like objects found.
    pub spheres_found: usize,
    /// Target sphere ids identified.
    pub spheres_identified: Vec<usize>,
    /// Whether the view is used in the solve.
    pub used: bool,
    /// RMS of identified centres against the placed target, millimetres.
    pub fit_rms_mm: Option<f64>,
    /// Mean RMS of the sphere surface fits, millimetres (about the sensor's noise).
    pub surface_rms_mm: Option<f64>,
    /// Measured sphere diameter (median over spheres), millimetres.
    pub measured_diameter_mm: Option<f64>,
    /// What the technician should know.
    pub messages: Vec<String>,
}

/// How one placement went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlacementReport {
    /// Placement index (capture count).
    pub index: usize,
    /// Per camera.
    pub views: Vec<ViewReport>,
    /// Cameras whose view is used.
    pub cameras_used: usize,
    /// One-line verdict.
    pub summary: String,
}

/// Progress events for the caller to show.
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// Ask the technician to place the target (placement `index`, `wanted` good ones in total).
    Place {
        /// Placement index.
        index: usize,
        /// Good placements wanted.
        wanted: usize,
    },
    /// A placement was captured and analysed.
    Placement(&'a PlacementReport),
}

/// Per-camera result of a calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraResult {
    /// Camera index.
    pub camera: usize,
    /// Serial.
    pub serial: String,
    /// Sphere-centre residual RMS in the joint solve, millimetres.
    pub residual_rms_mm: f64,
    /// Sphere observations used.
    pub spheres_used: usize,
    /// Placements in which the camera saw the target.
    pub placements_used: usize,
}

/// The outcome of a calibration.
#[derive(Debug, Clone)]
pub struct CalibrationOutcome {
    /// The calibration to save.
    pub calibration: Calibration,
    /// Per placement.
    pub placements: Vec<PlacementReport>,
    /// Per camera.
    pub cameras: Vec<CameraResult>,
    /// Seam on the target after the solve.
    pub seam: Option<SeamReport>,
    /// Ring frame from target frame per placement (`None` where no camera saw it).
    pub ring_from_target: Vec<Option<RigidTransform>>,
    /// Observations dropped by the solve as outliers.
    pub dropped_observations: usize,
}

/// The outcome of a calibration check.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    /// Per placement captured.
    pub placements: Vec<PlacementReport>,
    /// Seam on the target with the stored calibration.
    pub seam: Option<SeamReport>,
    /// Threshold, millimetres.
    pub threshold_mm: f64,
    /// Whether recalibration is needed.
    pub recalibrate: bool,
    /// One-line verdict.
    pub verdict: String,
}

/// One camera's analysed view.
#[derive(Debug, Clone)]
struct View {
    detections: Vec<SphereDetection>,
    id: Option<Identification>,
    report: ViewReport,
}

fn analyse_view(
    camera: usize,
    depth: &DepthImage,
    info: &CameraInfo,
    target: &TargetGeometry,
    opts: &CalibrateOptions,
) -> View {
    let mut messages = Vec::new();
    let r = target.sphere_radius();
    let model = target.centres();
    let found = match detect_spheres(depth, &info.depth_intrinsics, r, &opts.detection) {
        Ok(d) => d,
        Err(e @ (DetectError::SizeMismatch { .. } | DetectError::BadConfig(_))) => {
            messages.push(format!("camera {camera}: {e}; this view is not used"));
            return View {
                detections: Vec::new(),
                id: None,
                report: ViewReport {
                    camera,
                    spheres_found: 0,
                    spheres_identified: Vec::new(),
                    used: false,
                    fit_rms_mm: None,
                    surface_rms_mm: None,
                    measured_diameter_mm: None,
                    messages,
                },
            };
        }
    };
    let centres: Vec<DVec3> = found.spheres.iter().map(|s| s.centre).collect();
    let id = identify(&centres, &model, opts.match_tolerance_m);
    let k = &info.depth_intrinsics;
    let mut identified = Vec::new();
    let mut used = false;
    let mut fit_rms_mm = None;
    match &id {
        Some(idn) if idn.matches.len() >= MIN_SPHERES_PER_VIEW => {
            used = true;
            identified = idn.matches.iter().map(|&(_, s)| s).collect();
            identified.sort_unstable();
            fit_rms_mm = Some(idn.rms * 1e3);
            // Which spheres should this camera see? Those projecting inside the image.
            let outside: Vec<usize> = model
                .iter()
                .enumerate()
                .filter(|(s, m)| {
                    let c = idn.camera_from_target.transform_point(**m);
                    let rad_px = k.fx * r / c.z.max(0.05);
                    let inside = k.project(c).is_some_and(|p| {
                        p.x > rad_px
                            && p.y > rad_px
                            && p.x < f64::from(k.width) - rad_px
                            && p.y < f64::from(k.height) - rad_px
                    });
                    !inside && !identified.contains(s)
                })
                .map(|(s, _)| s)
                .collect();
            if !outside.is_empty() {
                messages.push(format!(
                    "camera {camera}: target partly out of view (spheres {outside:?} are outside the image); \
                     the {} visible spheres are used; next time move the target toward the ring's centre",
                    identified.len()
                ));
            }
            if identified.len() == MIN_SPHERES_PER_VIEW {
                messages.push(format!(
                    "camera {camera}: only {MIN_SPHERES_PER_VIEW} spheres identified; usable but weak"
                ));
            }
            // Unmatched sphere-like detections away from the target's own surface are clutter
            // (ones on the post or struts are the target's, and are ignored silently).
            let clutter = idn
                .unmatched
                .iter()
                .filter(|&&d| {
                    let q = idn
                        .camera_from_target
                        .inverse()
                        .transform_point(found.spheres[d].centre);
                    target.signed_distance(q) > r * 0.8
                })
                .count();
            if clutter > 0 {
                messages.push(format!(
                    "camera {camera}: {clutter} sphere-like object(s) that are not part of the target were ignored (clutter in the ring?)"
                ));
            }
            // Clutter: points near the target that are not on it.
            let target_from_camera = idn.camera_from_target.inverse();
            let reach = model.iter().map(|m| m.length()).fold(0.0, f64::max) + r + 0.05;
            let (mut near, mut off) = (0usize, 0usize);
            for p in &found.sample {
                let q = target_from_camera.transform_point(*p);
                if q.length() < reach {
                    near += 1;
                    if target.signed_distance(q) > 0.005 {
                        off += 1;
                    }
                }
            }
            if near > 0 && off as f64 > 0.1 * near as f64 {
                messages.push(format!(
                    "camera {camera}: clutter near the target ({:.0}% of the nearby surface is not the target); \
                     the target's spheres were still found and are used; clear the ring for best results",
                    100.0 * off as f64 / near as f64
                ));
            }
        }
        _ => {
            let n = id.as_ref().map_or(0, |i| i.matches.len());
            let border = found.spheres.iter().filter(|s| s.touches_border).count();
            let why = if found.points_in_range < 2000 {
                "it sees almost nothing in range (lens blocked or the target too close/far?)"
                    .to_owned()
            } else if border > 0 {
                format!(
                    "the target is largely out of its view ({border} sphere(s) cut by the image border)"
                )
            } else if found.spheres.is_empty() {
                "no target spheres are visible (blocked, or the target is outside its view)"
                    .to_owned()
            } else if found.spheres.len() < MIN_SPHERES_PER_VIEW {
                format!(
                    "it sees only {} sphere(s) of the target's size (its view of the target is blocked, or the target is outside it)",
                    found.spheres.len()
                )
            } else {
                format!(
                    "it sees {} sphere-like object(s) but no three of them match the target's layout \
                     (its view of the target is blocked, clutter, or the wrong target file)",
                    found.spheres.len()
                )
            };
            messages.push(format!(
                "camera {camera} sees too little: {n} of the target's spheres identified (need {MIN_SPHERES_PER_VIEW}); {why}; \
                 this placement is not used for camera {camera}, the other cameras' views are"
            ));
        }
    }
    let used_dets: Vec<&SphereDetection> = match (&id, used) {
        (Some(idn), true) => idn
            .matches
            .iter()
            .map(|&(d, _)| &found.spheres[d])
            .collect(),
        _ => Vec::new(),
    };
    let surface_rms_mm = (!used_dets.is_empty())
        .then(|| used_dets.iter().map(|d| d.rms).sum::<f64>() / used_dets.len() as f64 * 1e3);
    let mut diam: Vec<f64> = used_dets
        .iter()
        .filter(|d| d.coverage > 0.3 && d.measured_radius.is_finite())
        .map(|d| d.measured_radius * 2e3)
        .collect();
    diam.sort_by(f64::total_cmp);
    let measured_diameter_mm = (!diam.is_empty()).then(|| diam[diam.len() / 2]);
    if let Some(d) = measured_diameter_mm
        && (d - target.sphere_diameter_mm).abs() > 0.6
    {
        messages.push(format!(
            "camera {camera}: the spheres measure {d:.1} mm across but the target file says {:.1} mm; \
             check the target file (sphere_diameter_mm) against the printed target",
            target.sphere_diameter_mm
        ));
    }
    View {
        report: ViewReport {
            camera,
            spheres_found: found.spheres.len(),
            spheres_identified: identified,
            used,
            fit_rms_mm,
            surface_rms_mm,
            measured_diameter_mm,
            messages,
        },
        detections: found.spheres,
        id: if used { id } else { None },
    }
}

fn analyse_placement(
    index: usize,
    frames: &Frameset,
    cams: &[CameraInfo],
    target: &TargetGeometry,
    opts: &CalibrateOptions,
) -> Result<(Vec<View>, PlacementReport), CalibrateError> {
    if frames.depth.len() != cams.len() {
        return Err(CalibrateError::FramesetSize {
            sequence: frames.sequence,
            got: frames.depth.len(),
            expected: cams.len(),
        });
    }
    // The cameras' images are independent: analyse them in parallel.
    let views: Vec<View> = frames
        .depth
        .par_iter()
        .zip(cams)
        .enumerate()
        .map(|(c, (d, info))| analyse_view(c, d, info, target, opts))
        .collect();
    let used = views.iter().filter(|v| v.report.used).count();
    let summary = match used {
        n if n == cams.len() => format!(
            "placement {}: good, all {n} cameras see the target",
            index + 1
        ),
        0 => format!(
            "placement {}: not usable, no camera identified the target",
            index + 1
        ),
        n => format!(
            "placement {}: partly usable, {n} of {} cameras see the target",
            index + 1,
            cams.len()
        ),
    };
    let report = PlacementReport {
        index,
        views: views.iter().map(|v| v.report.clone()).collect(),
        cameras_used: used,
        summary,
    };
    Ok((views, report))
}

/// Run the calibration routine.
///
/// # Errors
/// [`CalibrateError`] when the source fails, the data never suffices, or the solve fails.
pub fn calibrate(
    source: &mut dyn CaptureSource,
    target: &TargetGeometry,
    opts: &CalibrateOptions,
    on_event: &mut dyn FnMut(Event<'_>),
) -> Result<CalibrationOutcome, CalibrateError> {
    let cams = source.cameras().to_vec();
    let nc = cams.len();
    if nc == 0 {
        return Err(CalibrateError::NoCameras);
    }
    if !(MIN_PLACEMENTS..=MAX_PLACEMENTS).contains(&opts.placements) {
        return Err(CalibrateError::Placements(opts.placements));
    }
    let max_captures = (opts.placements + opts.extra_captures).min(MAX_PLACEMENTS);
    let mut all_views: Vec<Vec<View>> = Vec::new();
    let mut reports = Vec::new();
    let enough = |views: &[Vec<View>]| -> Result<(), String> {
        let multi = views
            .iter()
            .filter(|p| p.iter().filter(|v| v.report.used).count() >= 2)
            .count();
        if multi < opts.placements {
            return Err(format!(
                "{multi} of the {} placements needed were seen by two or more cameras",
                opts.placements
            ));
        }
        for c in 0..nc {
            let seen = views.iter().filter(|p| p[c].report.used).count();
            if seen < 2 {
                return Err(format!(
                    "camera {c} identified the target in only {seen} placement(s), needs 2"
                ));
            }
        }
        Ok(())
    };
    let mut status = Err(String::from("no captures yet"));
    for index in 0..max_captures {
        on_event(Event::Place {
            index,
            wanted: opts.placements,
        });
        let frames = source.capture(index)?;
        let (views, report) = analyse_placement(index, &frames, &cams, target, opts)?;
        on_event(Event::Placement(&report));
        all_views.push(views);
        reports.push(report);
        status = enough(&all_views);
        if status.is_ok() {
            break;
        }
    }
    if let Err(reason) = status {
        return Err(CalibrateError::NotEnoughData {
            captures: all_views.len(),
            reason,
        });
    }
    // Observations.
    let model = target.centres();
    let mut obs = Vec::new();
    for (p, views) in all_views.iter().enumerate() {
        for (c, v) in views.iter().enumerate() {
            if let Some(idn) = &v.id {
                for &(d, s) in &idn.matches {
                    obs.push(SphereObservation {
                        camera: c,
                        placement: p,
                        sphere: s,
                        centre: v.detections[d].centre,
                        covariance: Some(v.detections[d].covariance),
                    });
                }
            }
        }
    }
    let sol = solve_joint(nc, all_views.len(), &model, &obs)?;
    // Gauge: nominal design frame if every camera has one, else camera 0.
    let nominal: Option<Vec<RigidTransform>> =
        cams.iter().map(|c| c.nominal_ring_from_depth).collect();
    let (ring_frame, gauge) = match &nominal {
        Some(nom) => (RingFrame::Nominal, best_fit_rig(&sol.ring_from_depth, nom)),
        None => (RingFrame::Camera0, sol.ring_from_depth[0].inverse()),
    };
    let ring_from_depth: Vec<RigidTransform> =
        sol.ring_from_depth.iter().map(|t| gauge * *t).collect();
    let ring_from_target: Vec<Option<RigidTransform>> = sol
        .ring_from_target
        .iter()
        .map(|t| t.map(|t| gauge * t))
        .collect();
    // Seam over the kept observations.
    let dropped: std::collections::BTreeSet<usize> = sol.dropped.iter().copied().collect();
    let mut seam_views = Vec::new();
    let mut k = 0;
    for (p, views) in all_views.iter().enumerate() {
        for (c, v) in views.iter().enumerate() {
            if let Some(idn) = &v.id {
                for &(d, s) in &idn.matches {
                    if !dropped.contains(&k) {
                        seam_views.push(SphereView {
                            camera: c,
                            key: (p, s),
                            centre: v.detections[d].centre,
                            points: &v.detections[d].points,
                        });
                    }
                    k += 1;
                }
            }
        }
    }
    let seam = seam_error(&seam_views, &ring_from_depth, 2000);
    let placements_used: Vec<usize> = (0..nc)
        .map(|c| all_views.iter().filter(|p| p[c].report.used).count())
        .collect();
    let cameras: Vec<CameraResult> = (0..nc)
        .map(|c| CameraResult {
            camera: c,
            serial: cams[c].serial.clone(),
            residual_rms_mm: sol.camera_rms[c] * 1e3,
            spheres_used: sol.camera_observations[c],
            placements_used: placements_used[c],
        })
        .collect();
    let calibration = Calibration {
        created_utc: now_utc_string(),
        target: target.name.clone(),
        ring_frame,
        seam_rms_mm: seam.as_ref().map_or(0.0, |s| s.rms_mm),
        placements: all_views.len() as u32,
        cameras: cams
            .iter()
            .enumerate()
            .map(|(c, info)| CameraCalibration {
                serial: info.serial.clone(),
                depth_intrinsics: info.depth_intrinsics,
                color_intrinsics: info.color_intrinsics,
                extrinsics: Extrinsics {
                    ring_from_depth: ring_from_depth[c],
                    depth_from_color: info.depth_from_color,
                },
                residual_rms_mm: cameras[c].residual_rms_mm,
                spheres_used: cameras[c].spheres_used as u32,
                placements_used: cameras[c].placements_used as u32,
            })
            .collect(),
    };
    Ok(CalibrationOutcome {
        calibration,
        placements: reports,
        cameras,
        seam,
        ring_from_target,
        dropped_observations: sol.dropped.len(),
    })
}

/// The rigid `g` minimising the distance between `g * solved[k]` and `nominal[k]` over each
/// camera's origin and points 0.1 m along its axes.
#[must_use]
pub fn best_fit_rig(solved: &[RigidTransform], nominal: &[RigidTransform]) -> RigidTransform {
    let probes = [DVec3::ZERO, DVec3::X * 0.1, DVec3::Y * 0.1, DVec3::Z * 0.1];
    let mut a = Vec::new();
    let mut b = Vec::new();
    for (s, n) in solved.iter().zip(nominal) {
        for p in probes {
            a.push(n.transform_point(p));
            b.push(s.transform_point(p));
        }
    }
    kabsch(&a, &b, None).unwrap_or_else(|_| match (nominal.first(), solved.first()) {
        (Some(n), Some(s)) => *n * s.inverse(),
        _ => RigidTransform::IDENTITY,
    })
}

/// Check that the connected cameras are the calibrated ones.
///
/// # Errors
/// [`CalibrateError::SerialMismatch`] naming both lists.
pub fn check_serials(calibration: &Calibration, cams: &[CameraInfo]) -> Result<(), CalibrateError> {
    let expected: Vec<&str> = calibration
        .cameras
        .iter()
        .map(|c| c.serial.as_str())
        .collect();
    let connected: Vec<&str> = cams.iter().map(|c| c.serial.as_str()).collect();
    if expected == connected {
        Ok(())
    } else {
        Err(CalibrateError::SerialMismatch {
            expected: expected.join(", "),
            connected: connected.join(", "),
        })
    }
}

/// Check that the cameras connected to a ring (in any order) may be merged with `calibration`:
/// every connected camera must be in it, and at least one of its cameras must be connected. A
/// calibrated camera that is not plugged in is allowed (the ring runs degraded and picks it up
/// when it comes back); a camera the calibration does not know never is (it would be merged
/// with another camera's pose).
///
/// # Errors
/// [`CalibrateError::SerialMismatch`] naming the calibration's and the connected serials.
pub fn check_connected(
    calibration: &Calibration,
    connected: &[String],
) -> Result<(), CalibrateError> {
    let expected: Vec<&str> = calibration
        .cameras
        .iter()
        .map(|c| c.serial.as_str())
        .collect();
    let unknown = connected.iter().any(|s| !expected.contains(&s.as_str()));
    let present = connected.iter().any(|s| expected.contains(&s.as_str()));
    if unknown || !present {
        let mut found: Vec<&str> = connected.iter().map(String::as_str).collect();
        found.sort_unstable();
        return Err(CalibrateError::SerialMismatch {
            expected: expected.join(", "),
            connected: if found.is_empty() {
                "none".to_owned()
            } else {
                found.join(", ")
            },
        });
    }
    Ok(())
}

/// Re-measure the seam on the target with a stored calibration and say whether to recalibrate.
/// Captures `placements` framesets (1 is enough; more average).
///
/// # Errors
/// [`CalibrateError`] when the cameras differ from the calibration's or capturing fails.
pub fn check(
    source: &mut dyn CaptureSource,
    calibration: &Calibration,
    target: &TargetGeometry,
    placements: usize,
    opts: &CalibrateOptions,
    on_event: &mut dyn FnMut(Event<'_>),
) -> Result<CheckReport, CalibrateError> {
    let cams = source.cameras().to_vec();
    check_serials(calibration, &cams)?;
    let ring_from_depth = calibration.ring_from_depth();
    let n = placements.clamp(1, MAX_PLACEMENTS);
    let mut all_views = Vec::new();
    let mut reports = Vec::new();
    for index in 0..n {
        on_event(Event::Place { index, wanted: n });
        let frames = source.capture(index)?;
        let (views, report) = analyse_placement(index, &frames, &cams, target, opts)?;
        on_event(Event::Placement(&report));
        all_views.push(views);
        reports.push(report);
    }
    let mut seam_views = Vec::new();
    for (p, views) in all_views.iter().enumerate() {
        for (c, v) in views.iter().enumerate() {
            if let Some(idn) = &v.id {
                for &(d, s) in &idn.matches {
                    seam_views.push(SphereView {
                        camera: c,
                        key: (p, s),
                        centre: v.detections[d].centre,
                        points: &v.detections[d].points,
                    });
                }
            }
        }
    }
    let seam = seam_error(&seam_views, &ring_from_depth, 2000);
    let (recalibrate, verdict) = match &seam {
        None => (
            true,
            "no target sphere was seen by two cameras, so the seam cannot be measured; place the target at the ring's centre and check again".to_owned(),
        ),
        Some(s) if s.rms_mm > RECALIBRATE_SEAM_MM => (
            true,
            format!(
                "seam {:.3} mm RMS exceeds {RECALIBRATE_SEAM_MM} mm: recalibrate (`limbrig calibrate`)",
                s.rms_mm
            ),
        ),
        Some(s) => (
            false,
            format!("seam {:.3} mm RMS is within {RECALIBRATE_SEAM_MM} mm: the calibration is good", s.rms_mm),
        ),
    };
    Ok(CheckReport {
        placements: reports,
        seam,
        threshold_mm: RECALIBRATE_SEAM_MM,
        recalibrate,
        verdict,
    })
}

/// One camera's pose error against a known truth (simulation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseError {
    /// Camera index.
    pub camera: usize,
    /// Rotation error after removing the ring-frame gauge, degrees.
    pub rotation_deg: f64,
    /// Translation error after removing the ring-frame gauge, millimetres.
    pub translation_mm: f64,
    /// Rotation error of the pose relative to camera 0 (what merging depends on), degrees.
    pub relative_rotation_deg: f64,
    /// Translation error of the pose relative to camera 0, millimetres.
    pub relative_translation_mm: f64,
}

/// Compare solved `ring_from_depth` with the truth. The ring frame is a convention (a gauge), so
/// the solved rig is first placed on the true one by [`best_fit_rig`]; the relative errors
/// (camera k in camera 0's frame) need no gauge at all.
#[must_use]
pub fn pose_errors(solved: &[RigidTransform], truth: &[RigidTransform]) -> Vec<PoseError> {
    let g = best_fit_rig(solved, truth);
    solved
        .iter()
        .zip(truth)
        .enumerate()
        .map(|(camera, (s, t))| {
            let (a, d) = (g * *s).difference(t);
            let rel_s = solved[0].inverse() * *s;
            let rel_t = truth[0].inverse() * *t;
            let (ra, rd) = rel_s.difference(&rel_t);
            PoseError {
                camera,
                rotation_deg: a.to_degrees(),
                translation_mm: d * 1e3,
                relative_rotation_deg: ra.to_degrees(),
                relative_translation_mm: rd * 1e3,
            }
        })
        .collect()
}
