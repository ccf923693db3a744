//! Calibration on the wire: get, set, run (prompted placement by placement, with each
//! placement's quality), check; plus the intrinsics and pose types that acquisitions reuse.
//!
//! A calibration travels as the versioned calibration file itself ([`RingCalibration::file_toml`],
//! the TOML of `limbrig_calibration::file`), with a display summary next to it. The file is the one
//! format with one validator (the calibration crate's loader: version, rigid rotations, intrinsics,
//! unique serials, and the content id); mirroring its fields in wire structs would make a second
//! format that can drift from it. A receiver validates the file and merges only with what the
//! file says; the summary is for showing the technician.
//!
//! The routine runs on the ring (the daemon owns the cameras, and a frameset of three depth
//! images is megabytes while a placement's analysis is a few hundred bytes): the host sends
//! [`CalibrationRun`], the ring answers each placement with a [`CalibrationPrompt`] ("place the
//! target, press capture"), the technician presses the ring's button or the host sends a
//! `CaptureTrigger`, and the ring replies with the [`CalibrationPlacement`] quality. A bad
//! placement is followed by another prompt (bounded by the routine's extra captures). The run ends
//! with [`CalibrationResult`] or an `Error`; a host that disconnects cancels the run.
//!
//! `StreamIntrinsics` and `Pose` mirror `limbrig_calibration::Intrinsics` and
//! `limbrig_geometry::RigidTransform` field by field but are separate types: the wire layout is
//! frozen per major version while the domain types may evolve. Convert at the boundary.

use serde::{Deserialize, Serialize};

/// Lens distortion model (librealsense's `rs2_distortion` subset used by the D415).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DistortionModel {
    /// No distortion (rectified streams such as D415 depth).
    None,
    /// Brown-Conrady `(k1, k2, p1, p2, k3)`, applied when projecting.
    BrownConrady,
    /// Inverse Brown-Conrady: coefficients map distorted -> undistorted.
    InverseBrownConrady,
}

/// Intrinsics of one stream (depth or colour). Pixel `(0, 0)` is the centre of the top-left
/// pixel; a camera point projects to `u = fx * x / z + ppx`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamIntrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub ppx: f64,
    /// Principal point y, pixels.
    pub ppy: f64,
    /// Distortion model.
    pub model: DistortionModel,
    /// Distortion coefficients `[k1, k2, p1, p2, k3]`.
    pub coeffs: [f64; 5],
}

/// A rigid transform `target_from_source`: `p_target = R * p_source + t`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Unit quaternion of `R`, `[w, x, y, z]`.
    pub rotation_wxyz: [f64; 4],
    /// `t`, metres.
    pub translation_m: [f64; 3],
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Self = Self {
        rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
        translation_m: [0.0; 3],
    };
}

/// A calibration file on the wire: the file verbatim plus a summary for display.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RingCalibration {
    /// The file's `calibration_id` (acquisitions name the calibration they were merged with).
    pub calibration_id: String,
    /// The calibration file, TOML, exactly as stored (at most 1 MiB; validate before use).
    pub file_toml: String,
    /// What the file says, for display only.
    pub summary: CalibrationSummary,
}

/// A calibration's summary for display.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSummary {
    /// When it was made, ISO-8601 UTC (`YYYY-MM-DDTHH:MM:SSZ`).
    pub created_utc: String,
    /// The calibration target's name.
    pub target: String,
    /// Target placements in the solve.
    pub placements: u16,
    /// Seam between the cameras on the target after the solve, RMS millimetres.
    pub seam_rms_mm: f32,
    /// Per camera, in slot order.
    pub cameras: Vec<CameraResidual>,
}

/// One camera's fit in the joint solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraResidual {
    /// Camera slot.
    pub slot: u8,
    /// Serial number.
    pub serial: String,
    /// RMS of its sphere-centre residuals, millimetres.
    pub residual_rms_mm: f32,
    /// Sphere observations used.
    pub spheres_used: u16,
    /// Placements in which it saw the target.
    pub placements_used: u16,
}

/// The seam between two cameras: how far apart they put the same target surface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairSeam {
    /// First camera slot.
    pub a: u8,
    /// Second camera slot.
    pub b: u8,
    /// Spheres both saw.
    pub spheres: u16,
    /// RMS seam, millimetres.
    pub rms_mm: f32,
    /// Largest per-sphere RMS seam, millimetres.
    pub worst_sphere_mm: f32,
}

/// The seam over the whole ring.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeamResidual {
    /// RMS over all pairs, millimetres.
    pub rms_mm: f32,
    /// Spheres seen by two or more cameras.
    pub shared_spheres: u16,
    /// Per camera pair that shared a sphere.
    pub pairs: Vec<PairSeam>,
}

/// How one camera saw one placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewQuality {
    /// Camera slot.
    pub slot: u8,
    /// Sphere-like objects found.
    pub spheres_found: u16,
    /// Target sphere ids identified.
    pub spheres_identified: Vec<u8>,
    /// Whether the view is used in the solve.
    pub used: bool,
    /// RMS of the identified centres against the placed target, millimetres.
    pub fit_rms_mm: Option<f32>,
    /// Mean RMS of the sphere surface fits, millimetres (about the sensor's noise).
    pub surface_rms_mm: Option<f32>,
    /// What the technician should know (partly out of view, clutter, sees too little, ...).
    pub messages: Vec<String>,
}

/// How one placement went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacementQuality {
    /// Placement index (capture count from 0).
    pub index: u16,
    /// Cameras whose view is used.
    pub cameras_used: u8,
    /// One-line verdict.
    pub summary: String,
    /// Per camera.
    pub views: Vec<ViewQuality>,
}

/// Host -> ring: send the calibration in use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationGet {}

/// Ring -> host: the calibration in use, or why there is none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationData {
    /// The calibration stored on the ring (`None` when it has none).
    pub calibration: Option<RingCalibration>,
    /// Why the ring does not merge with it (no file, unreadable file, cameras that differ from
    /// the file's serials); `None` when it is in use.
    pub problem: Option<String>,
}

/// Host -> ring: validate this calibration, store it (the previous file is kept as `.bak`) and
/// merge with it from now on. Answered by [`CalibrationData`] echoing it, or an `Error` naming
/// what is wrong (for cameras that differ, the expected and connected serials).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSet {
    /// The new calibration.
    pub calibration: RingCalibration,
}

/// Host -> ring: run the calibration routine on the ring's cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRun {
    /// The target geometry file (TOML, millimetres) describing the target the technician holds.
    pub target_toml: String,
    /// Good placements wanted (3 to 50).
    pub placements: u16,
    /// Whether the ring stores and uses the result (as [`CalibrationSet`] would).
    pub apply: bool,
}

/// Ring -> host: place the target and press capture (the ring's button or a `CaptureTrigger`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationPrompt {
    /// Placement index (capture count from 0).
    pub placement: u16,
    /// Good placements wanted in total.
    pub wanted: u16,
}

/// Ring -> host: the quality of the placement just captured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationPlacement {
    /// The analysis.
    pub quality: PlacementQuality,
}

/// Ring -> host: the outcome of a [`CalibrationRun`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationResult {
    /// The calibration found.
    pub calibration: RingCalibration,
    /// Seam on the target after the solve (`None` when no sphere was seen by two cameras).
    pub seam: Option<SeamResidual>,
    /// Every placement captured.
    pub placements: Vec<PlacementQuality>,
    /// Whether the ring now uses it.
    pub applied: bool,
}

/// Host -> ring: re-measure the seam on the target with the stored calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationCheck {
    /// The target geometry file (TOML, millimetres).
    pub target_toml: String,
    /// Placements to capture (1 is enough; more average).
    pub placements: u16,
}

/// Ring -> host: the outcome of a [`CalibrationCheck`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationCheckResult {
    /// The calibration checked.
    pub calibration_id: String,
    /// Seam on the target (`None` when no sphere was seen by two cameras).
    pub seam: Option<SeamResidual>,
    /// Recalibrate above this seam RMS, millimetres.
    pub threshold_mm: f32,
    /// Whether recalibration is needed.
    pub recalibrate: bool,
    /// One-line verdict for the technician.
    pub verdict: String,
    /// Every placement captured.
    pub placements: Vec<PlacementQuality>,
}
