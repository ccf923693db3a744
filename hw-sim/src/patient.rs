//! Virtual patients: an arm and hand built from named anatomical parameters as an implicit
//! surface (smooth union of round cones, ellipsoids and a palm slab along the bone chain), then
//! polygonised into a closed mesh, with the 23 true keypoints, the skin colour and tape-measure
//! figures.
//!
//! Patient frame (right arm; a left arm is the mirror image in y): origin at the elbow joint
//! centre, the forearm along +x, z up. With `supination_deg = 0` the palm faces down (-z) and the
//! thumb points +y. Finger flexion is positive towards the palm, spread positive towards the thumb.
//! Parameters in files are millimetres and degrees (named `_mm`, `_deg`); metres and radians inside.

use std::path::Path;

use glam::{Quat, Vec3};
use limbrig_geometry::TriangleMesh;
use serde::{Deserialize, Serialize};

use crate::implicit::{Field, Frame, Group, Inflation, Primitive};
use crate::surface::{self, SurfaceError};

pub use limbrig_geometry::keypoints::{KEYPOINT_COUNT, KEYPOINT_NAMES};

/// Errors from building a patient.
#[derive(Debug, thiserror::Error)]
pub enum PatientError {
    /// An unknown preset or size name.
    #[error("unknown {what} {name:?}; choose one of {choices}")]
    UnknownName {
        /// "preset", "size" or "side".
        what: &'static str,
        /// What was given.
        name: String,
        /// The valid names.
        choices: &'static str,
    },
    /// The parameter file could not be read.
    #[error("cannot read patient file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The parameter file is not valid TOML for a patient.
    #[error("patient file {path} is not a valid patient description: {message}")]
    Parse {
        /// The file.
        path: String,
        /// Parser message (names the field).
        message: String,
    },
    /// A parameter is outside its plausible range.
    #[error("patient parameter {name} = {value} is outside the plausible range {min}..{max}")]
    OutOfRange {
        /// Field name.
        name: String,
        /// Value given.
        value: f32,
        /// Lowest accepted.
        min: f32,
        /// Highest accepted.
        max: f32,
    },
    /// Polygonising failed.
    #[error("polygonising the patient surface failed: {0}")]
    Surface(#[from] SurfaceError),
    /// The mesh could not be built.
    #[error("building the patient mesh failed: {0}")]
    Mesh(#[from] limbrig_geometry::MeshError),
}

/// Which arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// Left arm (mirror of the right in the patient frame's y).
    Left,
    /// Right arm.
    #[default]
    Right,
}

impl std::str::FromStr for Side {
    type Err = PatientError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "left" | "l" => Ok(Self::Left),
            "right" | "r" => Ok(Self::Right),
            _ => Err(PatientError::UnknownName {
                what: "side",
                name: s.to_owned(),
                choices: "left, right",
            }),
        }
    }
}

/// Body size class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BodySize {
    /// About a 5th-percentile adult woman.
    Small,
    /// About a 50th-percentile adult (between the male and female medians).
    #[default]
    Medium,
    /// About a 95th-percentile adult man.
    Large,
}

impl BodySize {
    /// All sizes.
    pub const ALL: [Self; 3] = [Self::Small, Self::Medium, Self::Large];

    fn scale(self) -> (f32, f32) {
        // (length scale, girth scale) relative to medium.
        match self {
            Self::Small => (0.91, 0.88),
            Self::Medium => (1.0, 1.0),
            Self::Large => (1.08, 1.10),
        }
    }

    /// Name as used on the command line.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Small => "small",
            Self::Medium => "medium",
            Self::Large => "large",
        }
    }
}

impl std::str::FromStr for BodySize {
    type Err = PatientError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "small" | "s" => Ok(Self::Small),
            "medium" | "m" => Ok(Self::Medium),
            "large" | "l" => Ok(Self::Large),
            _ => Err(PatientError::UnknownName {
                what: "size",
                name: s.to_owned(),
                choices: "small, medium, large",
            }),
        }
    }
}

/// Clinical presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// Relaxed, slightly flexed healthy hand.
    Healthy,
    /// Swollen wrist and a crepe bandage on the forearm.
    SportsInjury,
    /// Flexed wrist and fingers (spastic posture), adducted thumb, small tremor.
    Stroke,
}

impl Preset {
    /// All presets.
    pub const ALL: [Self; 3] = [Self::Healthy, Self::SportsInjury, Self::Stroke];

    /// Name as used on the command line.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Healthy => "healthy",
            Self::SportsInjury => "sports-injury",
            Self::Stroke => "stroke",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = PatientError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "healthy" => Ok(Self::Healthy),
            "sports-injury" | "sports" => Ok(Self::SportsInjury),
            "stroke" => Ok(Self::Stroke),
            _ => Err(PatientError::UnknownName {
                what: "preset",
                name: s.to_owned(),
                choices: "healthy, sports-injury, stroke",
            }),
        }
    }
}

/// One finger's dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FingerDims {
    /// Proximal, middle, distal phalanx lengths between joint centres (distal: to the tip of
    /// the centreline), mm.
    pub phalanx_mm: [f32; 3],
    /// Radius at the MCP joint, mm; the finger tapers to `tip_ratio` of it at the tip.
    pub radius_mm: f32,
    /// Tip radius as a fraction of the base radius.
    pub tip_ratio: f32,
}

/// One finger's pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FingerPose {
    /// MCP, PIP, DIP flexion, degrees (positive towards the palm).
    pub flexion_deg: [f32; 3],
    /// Spread (abduction) at the MCP, degrees, positive towards the thumb.
    pub spread_deg: f32,
}

/// Thumb dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThumbDims {
    /// Metacarpal (CMC to MCP), proximal and distal phalanx lengths, mm.
    pub segment_mm: [f32; 3],
    /// Radius at the MCP, mm.
    pub radius_mm: f32,
}

/// Thumb pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThumbPose {
    /// Radial abduction of the metacarpal in the palm plane, degrees.
    pub abduction_deg: f32,
    /// Palmar abduction (out of the palm plane), degrees.
    pub palmar_deg: f32,
    /// CMC, MCP and IP flexion, degrees.
    pub flexion_deg: [f32; 3],
}

/// Body dimensions (the tape-measure and caliper figures the surface is built to).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dimensions {
    /// Length of the upper arm included in the scan (elbow to the arm start), mm.
    pub scanned_upper_arm_mm: f32,
    /// Upper-arm circumference at the arm start, mm.
    pub upper_arm_circumference_mm: f32,
    /// Elbow circumference, mm.
    pub elbow_circumference_mm: f32,
    /// Forearm length, elbow joint centre to wrist joint centre, mm.
    pub forearm_mm: f32,
    /// Largest forearm circumference (proximal third), mm.
    pub forearm_circumference_mm: f32,
    /// Wrist circumference (at the styloids), mm.
    pub wrist_circumference_mm: f32,
    /// Wrist cross-section thickness / breadth.
    pub wrist_aspect: f32,
    /// Wrist joint centre to middle MCP joint centre, mm.
    pub palm_mm: f32,
    /// Hand breadth across the metacarpal heads, mm.
    pub hand_breadth_mm: f32,
    /// Palm thickness, mm.
    pub palm_thickness_mm: f32,
    /// Index, middle, ring, pinky.
    pub fingers: [FingerDims; 4],
    /// Thumb.
    pub thumb: ThumbDims,
}

/// Joint angles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// Elbow flexion, degrees (0 = straight arm; the upper arm rises behind the elbow).
    pub elbow_flexion_deg: f32,
    /// Direction of the upper arm about the forearm axis, degrees (0 = straight up).
    pub upper_arm_azimuth_deg: f32,
    /// Forearm rotation from palm-down, degrees (90 = thumb up).
    pub supination_deg: f32,
    /// Wrist flexion, degrees (positive = palmar flexion).
    pub wrist_flexion_deg: f32,
    /// Wrist deviation, degrees (positive = radial).
    pub wrist_deviation_deg: f32,
    /// Index, middle, ring, pinky.
    pub fingers: [FingerPose; 4],
    /// Thumb.
    pub thumb: ThumbPose,
}

/// Conditions that change the surface or colour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    /// Extra soft-tissue thickness at the wrist (swelling), mm.
    pub wrist_swelling_mm: f32,
    /// A crepe bandage over the forearm: `[from, to]` mm proximal of the wrist joint centre.
    pub bandage_mm: Option<[f32; 2]>,
    /// Bandage thickness, mm.
    pub bandage_thickness_mm: f32,
    /// Tremor amplitude between acquisitions (joint angle RMS), degrees.
    pub tremor_deg: f32,
}

/// Everything that defines a virtual patient (the TOML parameter file holds this).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatientParams {
    /// A label for reports.
    pub name: String,
    /// Which arm.
    pub side: Side,
    /// Skin albedo, sRGB.
    pub skin_rgb: [u8; 3],
    /// Dimensions.
    pub dims: Dimensions,
    /// Pose.
    pub pose: Pose,
    /// Condition.
    pub condition: Condition,
    /// Polygonisation cell size, mm, of the truth mesh, which is then refined once more (a
    /// `cell_mm / 2` resolution).
    pub cell_mm: f32,
    /// Polygonisation cell size, mm, of the mesh the simulated cameras draw
    /// ([`DEFAULT_RENDER_CELL_MM`]); the truth's own polygonisation when not coarser.
    #[serde(default = "default_render_cell_mm")]
    pub render_cell_mm: f32,
}

/// Default cell of the render mesh, mm. At the ring's 0.25-0.4 m a 1.5 mm cell's triangles
/// span ~20-40 colour pixels and ~8-16 depth pixels, their chords lie within cell^2 / (32 r)
/// = 0.018 mm of the surface on a 4 mm fingertip radius (a tenth of the depth noise at
/// 0.3 m), and interpolated per-vertex shading hides the facets; it has 2.3x fewer triangles
/// than the 1 mm truth polygonisation, and the rasteriser's cost is per triangle drawn.
pub const DEFAULT_RENDER_CELL_MM: f32 = 1.5;

fn default_render_cell_mm() -> f32 {
    DEFAULT_RENDER_CELL_MM
}

/// Default polygonisation cell, mm, of the truth: the truth mesh splits each triangle in
/// four with the new vertices moved onto the surface, so it resolves the surface as a 0.5 mm
/// polygonisation would. Vertices lie on the implicit surface (a few micrometres), chords
/// within cell^2 / (32 r) = 0.008 mm of it on a 4 mm fingertip radius.
pub const DEFAULT_CELL_MM: f32 = 1.0;

fn medium_dims() -> Dimensions {
    let finger = |p: [f32; 3], r: f32| FingerDims {
        phalanx_mm: p,
        radius_mm: r,
        tip_ratio: 0.78,
    };
    Dimensions {
        scanned_upper_arm_mm: 110.0,
        upper_arm_circumference_mm: 290.0,
        elbow_circumference_mm: 265.0,
        forearm_mm: 255.0,
        forearm_circumference_mm: 270.0,
        wrist_circumference_mm: 165.0,
        wrist_aspect: 0.70,
        palm_mm: 92.0,
        hand_breadth_mm: 84.0,
        palm_thickness_mm: 28.0,
        fingers: [
            finger([42.0, 25.0, 20.0], 9.2),
            finger([46.0, 28.5, 21.0], 9.4),
            finger([43.0, 27.0, 20.5], 8.8),
            finger([34.0, 19.5, 18.5], 7.8),
        ],
        thumb: ThumbDims {
            segment_mm: [44.0, 31.0, 26.0],
            radius_mm: 10.5,
        },
    }
}

fn healthy_pose() -> Pose {
    let f = |mcp: f32, pip: f32, dip: f32, spread: f32| FingerPose {
        flexion_deg: [mcp, pip, dip],
        spread_deg: spread,
    };
    Pose {
        elbow_flexion_deg: 70.0,
        upper_arm_azimuth_deg: 0.0,
        supination_deg: 0.0,
        wrist_flexion_deg: 5.0,
        wrist_deviation_deg: 0.0,
        fingers: [
            f(10.0, 12.0, 6.0, 7.0),
            f(10.0, 14.0, 7.0, 0.0),
            f(12.0, 16.0, 8.0, -7.0),
            f(14.0, 18.0, 10.0, -14.0),
        ],
        thumb: ThumbPose {
            abduction_deg: 22.0,
            palmar_deg: 18.0,
            flexion_deg: [5.0, 12.0, 12.0],
        },
    }
}

impl PatientParams {
    /// The parameters of a preset at a size and side.
    #[must_use]
    pub fn preset(preset: Preset, size: BodySize, side: Side) -> Self {
        let (ls, gs) = size.scale();
        let mut dims = medium_dims();
        let d = &mut dims;
        for v in [
            &mut d.scanned_upper_arm_mm,
            &mut d.forearm_mm,
            &mut d.palm_mm,
        ] {
            *v *= ls;
        }
        for v in [
            &mut d.upper_arm_circumference_mm,
            &mut d.elbow_circumference_mm,
            &mut d.forearm_circumference_mm,
            &mut d.wrist_circumference_mm,
        ] {
            *v *= gs;
        }
        // Hands scale more with length than girth.
        let hs = 0.5 * (ls + gs);
        d.hand_breadth_mm *= hs;
        d.palm_thickness_mm *= hs;
        for f in &mut d.fingers {
            for p in &mut f.phalanx_mm {
                *p *= ls;
            }
            f.radius_mm *= hs;
        }
        for p in &mut d.thumb.segment_mm {
            *p *= ls;
        }
        d.thumb.radius_mm *= hs;
        let mut pose = healthy_pose();
        let mut condition = Condition::default();
        let skin_rgb = match size {
            BodySize::Small => [224, 172, 143],
            BodySize::Medium => [200, 146, 112],
            BodySize::Large => [160, 108, 78],
        };
        match preset {
            Preset::Healthy => {}
            Preset::SportsInjury => {
                condition.wrist_swelling_mm = 6.0;
                condition.bandage_mm = Some([45.0, 150.0]);
                condition.bandage_thickness_mm = 2.5;
                pose.wrist_flexion_deg = 0.0;
            }
            Preset::Stroke => {
                pose.wrist_flexion_deg = 42.0;
                pose.wrist_deviation_deg = -8.0;
                pose.supination_deg = 10.0;
                let flex = [
                    [48.0, 62.0, 30.0],
                    [52.0, 68.0, 32.0],
                    [56.0, 70.0, 34.0],
                    [60.0, 72.0, 36.0],
                ];
                for (f, fl) in pose.fingers.iter_mut().zip(flex) {
                    f.flexion_deg = fl;
                    f.spread_deg *= 0.4;
                }
                pose.thumb = ThumbPose {
                    abduction_deg: 4.0,
                    palmar_deg: 42.0,
                    flexion_deg: [22.0, 35.0, 25.0],
                };
                condition.tremor_deg = 1.5;
            }
        }
        Self {
            name: format!(
                "{}-{}-{}",
                preset.name(),
                size.name(),
                match side {
                    Side::Left => "left",
                    Side::Right => "right",
                }
            ),
            side,
            skin_rgb,
            dims,
            pose,
            condition,
            cell_mm: DEFAULT_CELL_MM,
            render_cell_mm: DEFAULT_RENDER_CELL_MM,
        }
    }

    /// Parse a TOML parameter file's text.
    ///
    /// # Errors
    /// [`PatientError::Parse`] naming the bad field, [`PatientError::OutOfRange`].
    pub fn from_toml(text: &str, path: &str) -> Result<Self, PatientError> {
        let p: Self = toml::from_str(text).map_err(|e| PatientError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        p.validate()?;
        Ok(p)
    }

    /// Read a TOML parameter file.
    ///
    /// # Errors
    /// [`PatientError::Read`], [`PatientError::Parse`], [`PatientError::OutOfRange`].
    pub fn from_file(path: &Path) -> Result<Self, PatientError> {
        let text = std::fs::read_to_string(path).map_err(|source| PatientError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// As TOML text.
    #[must_use]
    pub fn to_toml(&self) -> String {
        // Serialising plain data with no maps keyed by non-strings cannot fail.
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Check every parameter against a plausible adult range.
    ///
    /// # Errors
    /// [`PatientError::OutOfRange`] naming the first bad field.
    pub fn validate(&self) -> Result<(), PatientError> {
        let d = &self.dims;
        let p = &self.pose;
        let mut checks: Vec<(String, f32, f32, f32)> = vec![
            (
                "dims.scanned_upper_arm_mm".into(),
                d.scanned_upper_arm_mm,
                30.0,
                300.0,
            ),
            (
                "dims.upper_arm_circumference_mm".into(),
                d.upper_arm_circumference_mm,
                180.0,
                500.0,
            ),
            (
                "dims.elbow_circumference_mm".into(),
                d.elbow_circumference_mm,
                170.0,
                420.0,
            ),
            ("dims.forearm_mm".into(), d.forearm_mm, 180.0, 340.0),
            (
                "dims.forearm_circumference_mm".into(),
                d.forearm_circumference_mm,
                170.0,
                420.0,
            ),
            (
                "dims.wrist_circumference_mm".into(),
                d.wrist_circumference_mm,
                120.0,
                260.0,
            ),
            ("dims.wrist_aspect".into(), d.wrist_aspect, 0.4, 1.0),
            ("dims.palm_mm".into(), d.palm_mm, 65.0, 130.0),
            (
                "dims.hand_breadth_mm".into(),
                d.hand_breadth_mm,
                60.0,
                115.0,
            ),
            (
                "dims.palm_thickness_mm".into(),
                d.palm_thickness_mm,
                15.0,
                45.0,
            ),
            ("dims.thumb.radius_mm".into(), d.thumb.radius_mm, 6.0, 16.0),
            (
                "pose.elbow_flexion_deg".into(),
                p.elbow_flexion_deg,
                0.0,
                150.0,
            ),
            (
                "pose.upper_arm_azimuth_deg".into(),
                p.upper_arm_azimuth_deg,
                -180.0,
                180.0,
            ),
            ("pose.supination_deg".into(), p.supination_deg, -60.0, 180.0),
            (
                "pose.wrist_flexion_deg".into(),
                p.wrist_flexion_deg,
                -70.0,
                80.0,
            ),
            (
                "pose.wrist_deviation_deg".into(),
                p.wrist_deviation_deg,
                -35.0,
                25.0,
            ),
            (
                "pose.thumb.abduction_deg".into(),
                p.thumb.abduction_deg,
                -10.0,
                80.0,
            ),
            (
                "pose.thumb.palmar_deg".into(),
                p.thumb.palmar_deg,
                -10.0,
                80.0,
            ),
            (
                "condition.wrist_swelling_mm".into(),
                self.condition.wrist_swelling_mm,
                0.0,
                25.0,
            ),
            (
                "condition.bandage_thickness_mm".into(),
                self.condition.bandage_thickness_mm,
                0.0,
                10.0,
            ),
            (
                "condition.tremor_deg".into(),
                self.condition.tremor_deg,
                0.0,
                10.0,
            ),
            ("cell_mm".into(), self.cell_mm, 0.2, 3.0),
            ("render_cell_mm".into(), self.render_cell_mm, 0.2, 3.0),
        ];
        for (i, s) in d.thumb.segment_mm.iter().enumerate() {
            checks.push((format!("dims.thumb.segment_mm[{i}]"), *s, 10.0, 70.0));
        }
        for (i, f) in p.thumb.flexion_deg.iter().enumerate() {
            checks.push((format!("pose.thumb.flexion_deg[{i}]"), *f, -30.0, 90.0));
        }
        for (fi, (f, fp)) in d.fingers.iter().zip(&p.fingers).enumerate() {
            for (j, l) in f.phalanx_mm.iter().enumerate() {
                checks.push((
                    format!("dims.fingers[{fi}].phalanx_mm[{j}]"),
                    *l,
                    10.0,
                    70.0,
                ));
            }
            checks.push((
                format!("dims.fingers[{fi}].radius_mm"),
                f.radius_mm,
                5.0,
                14.0,
            ));
            checks.push((
                format!("dims.fingers[{fi}].tip_ratio"),
                f.tip_ratio,
                0.5,
                1.0,
            ));
            for (j, a) in fp.flexion_deg.iter().enumerate() {
                checks.push((
                    format!("pose.fingers[{fi}].flexion_deg[{j}]"),
                    *a,
                    -30.0,
                    110.0,
                ));
            }
            checks.push((
                format!("pose.fingers[{fi}].spread_deg"),
                fp.spread_deg,
                -30.0,
                30.0,
            ));
        }
        if let Some([a, b]) = self.condition.bandage_mm {
            checks.push((
                "condition.bandage_mm[0]".into(),
                a,
                0.0,
                d.forearm_mm - 20.0,
            ));
            checks.push(("condition.bandage_mm[1]".into(), b, a + 10.0, d.forearm_mm));
        }
        for (name, value, min, max) in checks {
            if !(value.is_finite() && value >= min && value <= max) {
                return Err(PatientError::OutOfRange {
                    name,
                    value,
                    min,
                    max,
                });
            }
        }
        Ok(())
    }
}

/// A joint chain's segment (for the skeleton and colouring).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bone {
    /// Proximal joint centre.
    pub a: Vec3,
    /// Distal joint centre.
    pub b: Vec3,
    /// Dorsal direction (nail side for phalanges).
    pub dorsal: Vec3,
}

/// The skeleton: keypoints and bones in the patient frame (right-arm geometry before mirroring).
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    /// The 23 keypoints.
    pub keypoints: [Vec3; KEYPOINT_COUNT],
    /// Hand frame at the wrist: x distal, y radial (thumb side), z dorsal.
    pub hand_frame: [Vec3; 3],
    /// Forearm axis (elbow to wrist, unit).
    pub forearm_axis: Vec3,
    /// The radial direction at the wrist as the forearm's bones set it: the hand frame's y turned
    /// by pro/supination only (the wrist's flexion and deviation happen distal of the radius and
    /// do not turn it about the ulna).
    pub forearm_radial: Vec3,
    /// Phalanges: thumb (metacarpal, proximal, distal) then each finger's three.
    pub digits: [[Bone; 3]; 5],
}

fn mm(v: f32) -> f32 {
    v * 0.001
}

/// Rotate `v` about `axis` (unit) by `deg` degrees.
fn rot(axis: Vec3, deg: f32, v: Vec3) -> Vec3 {
    Quat::from_axis_angle(axis, deg.to_radians()) * v
}

/// Walk a digit chain: each joint rotates the direction and dorsal normal about `dorsal x dir`.
fn chain(
    base: Vec3,
    mut dir: Vec3,
    mut dorsal: Vec3,
    lengths: [f32; 3],
    flexion: [f32; 3],
) -> [Bone; 3] {
    let mut a = base;
    let mut bones = [Bone {
        a: base,
        b: base,
        dorsal,
    }; 3];
    for i in 0..3 {
        let axis = dorsal.cross(dir).normalize_or(Vec3::Y);
        dir = rot(axis, flexion[i], dir);
        dorsal = rot(axis, flexion[i], dorsal);
        let b = a + dir * mm(lengths[i]);
        bones[i] = Bone { a, b, dorsal };
        a = b;
    }
    bones
}

/// Ellipse semi-axes `(a, b)` with `b = aspect * a` and the given perimeter (Ramanujan).
fn ellipse_for_perimeter(perimeter: f32, aspect: f32) -> (f32, f32) {
    let h = ((1.0 - aspect) / (1.0 + aspect)).powi(2);
    let per_unit =
        std::f32::consts::PI * (1.0 + aspect) * (1.0 + 3.0 * h / (10.0 + (4.0 - 3.0 * h).sqrt()));
    let a = perimeter / per_unit;
    (a, a * aspect)
}

impl Skeleton {
    /// The skeleton of a parameter set (right-arm geometry; mirrored later for a left arm).
    #[must_use]
    pub fn new(p: &PatientParams) -> Self {
        let d = &p.dims;
        let pose = &p.pose;
        let elbow = Vec3::ZERO;
        let forearm_axis = Vec3::X;
        let wrist = elbow + forearm_axis * mm(d.forearm_mm);
        // Upper arm: from the elbow back along -x, raised by the elbow flexion, turned about x.
        let up_dir = rot(
            Vec3::X,
            pose.upper_arm_azimuth_deg,
            rot(Vec3::Y, pose.elbow_flexion_deg, -Vec3::X),
        );
        let arm_start = elbow + up_dir * mm(d.scanned_upper_arm_mm);
        // Hand frame: palm down, thumb +y; supination about the forearm axis, then wrist angles.
        let sup = |v: Vec3| rot(Vec3::X, pose.supination_deg, v);
        let (mut hx, mut hy, mut hz) = (sup(Vec3::X), sup(Vec3::Y), sup(Vec3::Z));
        let forearm_radial = hy;
        // Flexion about the radial axis moves the fingers towards the palm (-z).
        let fl = |v: Vec3, hy: Vec3| rot(hy, pose.wrist_flexion_deg, v);
        hx = fl(hx, hy);
        hz = fl(hz, hy);
        let dv = |v: Vec3, hz: Vec3| rot(hz, pose.wrist_deviation_deg, v);
        hx = dv(hx, hz);
        hy = dv(hy, hz);
        let hand = |x: f32, y: f32, z: f32| wrist + hx * mm(x) + hy * mm(y) + hz * mm(z);

        let half_b = d.hand_breadth_mm * 0.5;
        // MCP joint centres across the metacarpal heads (index radial to pinky ulnar).
        let mcp_y = [0.64 * half_b, 0.17 * half_b, -0.29 * half_b, -0.70 * half_b];
        let mcp_x = [0.97, 1.0, 0.95, 0.86].map(|f| f * d.palm_mm);
        let mut digits = [[Bone {
            a: Vec3::ZERO,
            b: Vec3::ZERO,
            dorsal: Vec3::Z,
        }; 3]; 5];
        // Thumb: CMC (the trapezium's saddle) on the radial-palmar edge of the carpus, radial of
        // the index metacarpal's base, so the first web space reaches back towards the wrist.
        let cmc = hand(0.24 * d.palm_mm, 0.52 * half_b, -0.12 * d.palm_thickness_mm);
        let t = &pose.thumb;
        let tdir = rot(hy, t.palmar_deg, rot(hz, t.abduction_deg + 12.0, hx));
        // The thumb's nail faces radially-dorsally: roll the dorsal normal towards +y.
        let tdorsal0 = rot(hx, -65.0, hz);
        let tdorsal = (tdorsal0 - tdir * tdorsal0.dot(tdir)).normalize_or(hz);
        digits[0] = chain(cmc, tdir, tdorsal, d.thumb.segment_mm, t.flexion_deg);
        for f in 0..4 {
            let base = hand(mcp_x[f], mcp_y[f], 0.05 * d.palm_thickness_mm);
            // Metacarpal heads splay slightly; each finger starts along it, plus its spread.
            let splay = [4.0, 0.0, -4.0, -9.0][f];
            let dir = rot(hz, splay + pose.fingers[f].spread_deg, hx);
            digits[f + 1] = chain(
                base,
                dir,
                hz,
                d.fingers[f].phalanx_mm,
                pose.fingers[f].flexion_deg,
            );
        }
        let mut k = [Vec3::ZERO; KEYPOINT_COUNT];
        k[0] = wrist;
        for (di, bones) in digits.iter().enumerate() {
            k[1 + di * 4] = bones[0].a;
            k[2 + di * 4] = bones[1].a;
            k[3 + di * 4] = bones[2].a;
            k[4 + di * 4] = bones[2].b;
        }
        k[21] = elbow;
        k[22] = arm_start;
        Self {
            keypoints: k,
            hand_frame: [hx, hy, hz],
            forearm_axis,
            forearm_radial,
            digits,
        }
    }
}

/// Region labels for colouring, one per field group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Region {
    Arm,
    Forearm,
    Palm,
    Digit(usize),
}

/// Build the implicit surface of a patient.
fn build_field(p: &PatientParams, s: &Skeleton) -> (Field, Vec<Region>) {
    let d = &p.dims;
    let [hx, hy, hz] = s.hand_frame;
    let wrist = s.keypoints[0];
    let elbow = s.keypoints[21];
    let arm_start = s.keypoints[22];
    let mut groups = Vec::new();
    let mut regions = Vec::new();

    // Upper arm: elliptical round cone (slightly wider than deep), from the arm start to the elbow.
    let (ua, ub) = ellipse_for_perimeter(mm(d.upper_arm_circumference_mm), 0.88);
    let (ea, eb) = ellipse_for_perimeter(mm(d.elbow_circumference_mm), 0.85);
    let up_dir = (arm_start - elbow).normalize_or(Vec3::Z);
    let across = up_dir.cross(Vec3::Y).normalize_or(Vec3::X);
    let upper = vec![
        Primitive::round_cone(
            arm_start,
            elbow + up_dir * ea * 0.6,
            ua,
            ea * 1.02,
            Vec3::Y,
            1.0,
            ub / ua,
        ),
        // Olecranon: the bony point behind the elbow.
        Primitive::sphere(elbow - Vec3::X * (eb * 0.55) + up_dir * 0.004, eb * 0.45),
        // Epicondyles.
        Primitive::sphere(elbow + Vec3::Y * (ea * 0.62), ea * 0.32),
        Primitive::sphere(elbow - Vec3::Y * (ea * 0.62), ea * 0.32),
    ];
    let _ = across;
    groups.push(Group {
        name: "upper_arm",
        prims: upper,
        k_inner: 0.008,
        k_outer: 0.0,
        inflations: vec![],
    });
    regions.push(Region::Arm);

    // Forearm: three elliptical round cones whose cross-section twists from the elbow's
    // orientation to the wrist's (pronation turns the radius about the ulna).
    let (fa, fb) = ellipse_for_perimeter(mm(d.forearm_circumference_mm), 0.80);
    // The styloids and the blend with the palm add ~9 mm to what a tape reads at the wrist, so
    // the bony ellipse is built that much smaller and the mesh measures the parameter.
    let (wa, wb) = ellipse_for_perimeter(mm(d.wrist_circumference_mm - 9.0), d.wrist_aspect);
    let fl = mm(d.forearm_mm);
    let ax = s.forearm_axis;
    // The cross-section turns with pro/supination (the radius about the ulna), not with the
    // wrist's deviation: a re-posed (tremor) wrist must not twist the forearm's skin.
    let radial = s.forearm_radial;
    let wrist_v = (radial - ax * radial.dot(ax)).normalize_or(Vec3::Y);
    let mid_v = (Vec3::Y + wrist_v).normalize_or(Vec3::Y);
    let belly = elbow + ax * (0.28 * fl);
    let distal = elbow + ax * (0.70 * fl);
    let (da, db) = ((fa * 0.45 + wa * 0.55), (fb * 0.40 + wb * 0.60));
    let forearm = vec![
        Primitive::round_cone(
            elbow - ax * 0.005,
            belly,
            ea * 0.98,
            fa,
            Vec3::Y,
            1.0,
            (eb / ea).min(fb / fa),
        ),
        Primitive::round_cone(belly, distal, fa, da, mid_v, 1.0, 0.5 * (fb / fa + db / da)),
        Primitive::round_cone(distal, wrist + ax * 0.004, da, wa, wrist_v, 1.0, wb / wa),
        // Ulnar styloid: a small bump on the ulnar-dorsal side of the wrist.
        Primitive::sphere(
            wrist - ax * 0.012 - wrist_v * (wa * 0.72) + hz * (wb * 0.35),
            0.0055,
        ),
        // Radial styloid (less prominent).
        Primitive::sphere(wrist - ax * 0.010 + wrist_v * (wa * 0.78), 0.005),
    ];
    let mut inflations = Vec::new();
    if p.condition.wrist_swelling_mm > 0.0 {
        inflations.push(Inflation {
            a: wrist - ax * 0.035,
            dir: ax,
            len: 0.05,
            amount: mm(p.condition.wrist_swelling_mm),
            edge: 0.03,
        });
    }
    if let Some([from, to]) = p.condition.bandage_mm {
        inflations.push(Inflation {
            a: wrist - ax * mm(to),
            dir: ax,
            len: mm(to - from),
            amount: mm(p.condition.bandage_thickness_mm),
            edge: 0.004,
        });
    }
    groups.push(Group {
        name: "forearm",
        prims: forearm,
        k_inner: 0.004,
        k_outer: 0.03,
        inflations,
    });
    regions.push(Region::Forearm);

    // Palm: a tapered slab with rounded edges, metacarpal ridges and knuckles, thenar and
    // hypothenar eminences.
    let half_b = mm(d.hand_breadth_mm) * 0.5;
    let th = mm(d.palm_thickness_mm);
    let pl = mm(d.palm_mm);
    let palm_c = wrist + hx * (pl * 0.5) - hz * (th * 0.08);
    let mut palm = vec![Primitive::RoundBox {
        c: palm_c,
        half: Vec3::new(pl * 0.5, half_b * 0.97, th * 0.5),
        round: th * 0.45,
        taper: 0.74,
        frame: Frame::new(hx, hy),
    }];
    for f in 0..4 {
        let mcp = s.digits[f + 1][0].a;
        let base = wrist + hx * (pl * 0.18) + hy * (half_b * [0.25, 0.05, -0.15, -0.35][f]);
        let r = mm(p.dims.fingers[f].radius_mm) * 0.95;
        palm.push(Primitive::round_cone(base, mcp, r * 0.7, r, hy, 1.0, 0.8));
        // Knuckle (metacarpal head) bump on the dorsum.
        palm.push(Primitive::sphere(
            mcp + hz * (r * 0.35) - hx * (r * 0.1),
            r * 0.72,
        ));
    }
    palm.push(Primitive::Ellipsoid {
        c: wrist + hx * (pl * 0.38) + hy * (half_b * 0.42) - hz * (th * 0.22),
        r: Vec3::new(pl * 0.30, half_b * 0.42, th * 0.40),
        frame: Frame::new(rot(hz, 25.0, hx), hy),
    });
    palm.push(Primitive::Ellipsoid {
        c: wrist + hx * (pl * 0.45) - hy * (half_b * 0.62) - hz * (th * 0.15),
        r: Vec3::new(pl * 0.34, half_b * 0.30, th * 0.38),
        frame: Frame::new(hx, hy),
    });
    groups.push(Group {
        name: "palm",
        prims: palm,
        k_inner: 0.008,
        k_outer: 0.018,
        inflations: vec![],
    });
    regions.push(Region::Palm);

    // Digits: phalanx round cones tapering to the tip, with slight joint bulges.
    for (di, bones) in s.digits.iter().enumerate() {
        let (r0, tip_ratio) = if di == 0 {
            (mm(d.thumb.radius_mm), 0.78)
        } else {
            (mm(d.fingers[di - 1].radius_mm), d.fingers[di - 1].tip_ratio)
        };
        let mut prims = Vec::new();
        let radii = if di == 0 {
            [r0 * 1.25, r0, r0 * 0.9, r0 * tip_ratio]
        } else {
            [r0, r0 * 0.9, r0 * 0.84, r0 * tip_ratio]
        };
        for (j, bone) in bones.iter().enumerate() {
            let lateral = bone.dorsal.cross(bone.b - bone.a).normalize_or(hy);
            // Phalanges are a little flatter dorsal-palmar than wide.
            prims.push(Primitive::round_cone(
                bone.a,
                bone.b,
                radii[j],
                radii[j + 1],
                lateral,
                1.0,
                0.88,
            ));
            if j > 0 {
                prims.push(Primitive::sphere(
                    bone.a + bone.dorsal * (radii[j] * 0.12),
                    radii[j] * 0.9,
                ));
            }
        }
        // Fingertip pad: the pulp sits palmar of the centreline tip.
        let last = bones[2];
        let dir = (last.b - last.a).normalize_or(hx);
        prims.push(Primitive::sphere(
            last.b - dir * (radii[3] * 0.2) - last.dorsal * (radii[3] * 0.12),
            radii[3] * 1.02,
        ));
        groups.push(Group {
            name: ["thumb", "index", "middle", "ring", "pinky"][di],
            prims,
            k_inner: 0.003,
            k_outer: if di == 0 { 0.012 } else { 0.009 },
            inflations: vec![],
        });
        regions.push(Region::Digit(di));
    }
    // Merge order: fingers first with a small blend (so neighbouring fingers stay apart), then
    // the thumb, the palm (finger webs), the forearm (wrist) and the upper arm (elbow).
    let order = [4, 5, 6, 7, 3, 2, 1, 0];
    let k_outer = [0.0, 0.0018, 0.0018, 0.0018, 0.003, 0.009, 0.014, 0.02];
    let mut ordered = Vec::with_capacity(groups.len());
    let mut ordered_regions = Vec::with_capacity(groups.len());
    for (slot, &i) in order.iter().enumerate() {
        let mut g: Group = groups[i].clone();
        g.k_outer = k_outer[slot];
        ordered.push(g);
        ordered_regions.push(regions[i]);
    }
    (Field { groups: ordered }, ordered_regions)
}

/// Tape-measure figures of a patient, measured on the mesh and skeleton.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurements {
    /// Elbow joint centre to wrist joint centre, mm.
    pub forearm_length_mm: f64,
    /// Wrist circumference (convex hull of the mesh section just proximal of the styloids), mm.
    pub wrist_circumference_mm: f64,
    /// Largest forearm circumference on the mesh, mm.
    pub forearm_circumference_mm: f64,
    /// Hand length: wrist joint centre to the middle fingertip along the finger chain, mm.
    pub hand_length_mm: f64,
    /// Hand breadth across the metacarpal heads on the mesh, mm.
    pub hand_breadth_mm: f64,
    /// Surface area, cm^2.
    pub area_cm2: f64,
    /// Enclosed volume, cm^3.
    pub volume_cm3: f64,
}

/// A virtual patient with its ground truth.
#[derive(Debug, Clone)]
pub struct Patient {
    /// Its parameters.
    pub params: PatientParams,
    /// The true surface in the patient frame (closed, outward-facing): the polygonisation at
    /// `cell_mm` refined once onto the implicit surface, edges half as long (a `cell_mm / 2`
    /// resolution).
    pub mesh: TriangleMesh,
    /// Per-vertex albedo of `mesh`, sRGB.
    pub vertex_rgb: Vec<[u8; 3]>,
    /// The surface the simulated cameras draw: the polygonisation at `render_cell_mm` (see
    /// [`DEFAULT_RENDER_CELL_MM`]; within ~0.02 mm of the truth).
    pub render_mesh: TriangleMesh,
    /// Per-vertex albedo of `render_mesh`, sRGB.
    pub render_rgb: Vec<[u8; 3]>,
    /// The 23 true keypoints (joint centres) in the patient frame.
    pub keypoints: [Vec3; KEYPOINT_COUNT],
    /// Figures measured on the mesh.
    pub measurements: Measurements,
    /// Open or non-manifold edges in the truth and render meshes (0 when both are closed
    /// manifolds).
    pub defect_edges: usize,
    /// Largest |field| at triangle centroids, metres (how far the mesh strays from the surface).
    pub max_surface_error_m: f32,
}

fn srgb_mix(a: [u8; 3], b: [u8; 3], t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    [0, 1, 2].map(|i| {
        (f32::from(a[i]) * (1.0 - t) + f32::from(b[i]) * t)
            .round()
            .clamp(0.0, 255.0) as u8
    })
}

/// Small deterministic value noise in [-1, 1] over space (for skin and bandage texture).
fn value_noise(p: Vec3, scale: f32) -> f32 {
    let q = p / scale;
    let i = q.floor();
    let f = q - i;
    let hash = |x: f32, y: f32, z: f32| {
        let n = (x as i32).wrapping_mul(73_856_093)
            ^ (y as i32).wrapping_mul(19_349_663)
            ^ (z as i32).wrapping_mul(83_492_791);
        let mut h = n as u32;
        h ^= h >> 13;
        h = h.wrapping_mul(0x5bd1_e995);
        h ^= h >> 15;
        (h & 0xffff) as f32 / 32767.5 - 1.0
    };
    let s = f * f * (Vec3::splat(3.0) - 2.0 * f);
    let mut acc = 0.0;
    for c in 0..8 {
        let (dx, dy, dz) = ((c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32);
        let w = (if dx > 0.0 { s.x } else { 1.0 - s.x })
            * (if dy > 0.0 { s.y } else { 1.0 - s.y })
            * (if dz > 0.0 { s.z } else { 1.0 - s.z });
        acc += w * hash(i.x + dx, i.y + dy, i.z + dz);
    }
    acc
}

impl Patient {
    /// Build a patient from parameters: skeleton, implicit surface, mesh, colours, measurements.
    ///
    /// # Errors
    /// [`PatientError`] for invalid parameters or a failed polygonisation.
    pub fn build(params: &PatientParams) -> Result<Self, PatientError> {
        params.validate()?;
        let skeleton = Skeleton::new(params);
        let (field, regions) = build_field(params, &skeleton);
        // The truth is the polygonisation at `cell_mm` refined once onto the surface (half the
        // edge lengths; see `DEFAULT_CELL_MM`); the cameras draw a coarser one.
        let poly = surface::polygonise(&field, mm(params.cell_mm))?;
        let poly_rgb = colour_vertices(
            params,
            &skeleton,
            &field,
            &regions,
            &poly.vertices,
            &poly.normals,
        );
        let render = if params.render_cell_mm > params.cell_mm {
            let r = surface::polygonise(&field, mm(params.render_cell_mm))?;
            let rgb = colour_vertices(params, &skeleton, &field, &regions, &r.vertices, &r.normals);
            Some((r, rgb))
        } else {
            None
        };
        let fine = surface::subdivide(&field, &poly);
        let defect_edges = surface::open_or_nonmanifold_edges(&fine.surface.triangles)
            + poly.missing_quads
            + render.as_ref().map_or(0, |(r, _)| {
                surface::open_or_nonmanifold_edges(&r.triangles) + r.missing_quads
            });
        let max_surface_error_m = fine
            .surface
            .triangles
            .iter()
            .step_by(7)
            .map(|t| {
                let c = t
                    .iter()
                    .map(|&i| fine.surface.vertices[i as usize])
                    .sum::<Vec3>()
                    / 3.0;
                field.eval(c).abs()
            })
            .fold(0.0, f32::max);
        // New vertices take the mean colour of the edge they split.
        let mut vertex_rgb = poly_rgb.clone();
        vertex_rgb.extend(fine.parents.iter().map(|&[a, b]| {
            let (ca, cb) = (poly_rgb[a as usize], poly_rgb[b as usize]);
            std::array::from_fn(|i| (u16::from(ca[i]) + u16::from(cb[i])).div_ceil(2) as u8)
        }));
        let mut keypoints = skeleton.keypoints;
        let (render_poly, render_rgb) = render.unwrap_or((poly, poly_rgb));
        let surface::Polygonised {
            vertices: mut render_vertices,
            normals: mut render_normals,
            triangles: mut render_triangles,
            ..
        } = render_poly;
        let surface::Polygonised {
            mut vertices,
            mut normals,
            mut triangles,
            ..
        } = fine.surface;
        let measurements = measure(params, &skeleton, &vertices, &triangles);
        if params.side == Side::Left {
            let m = |v: &mut Vec3| v.y = -v.y;
            for (vs, ns, ts) in [
                (&mut vertices, &mut normals, &mut triangles),
                (
                    &mut render_vertices,
                    &mut render_normals,
                    &mut render_triangles,
                ),
            ] {
                vs.iter_mut().for_each(m);
                ns.iter_mut().for_each(m);
                for t in ts.iter_mut() {
                    t.swap(1, 2);
                }
            }
            keypoints.iter_mut().for_each(m);
        }
        let mesh = TriangleMesh::new(vertices, triangles)?.with_normals(normals)?;
        let render_mesh =
            TriangleMesh::new(render_vertices, render_triangles)?.with_normals(render_normals)?;
        let mut measurements = measurements;
        measurements.area_cm2 = mesh.area() * 1e4;
        measurements.volume_cm3 = mesh.signed_volume() * 1e6;
        Ok(Self {
            params: params.clone(),
            mesh,
            vertex_rgb,
            render_mesh,
            render_rgb,
            keypoints,
            measurements,
            defect_edges,
            max_surface_error_m,
        })
    }

    /// The skin albedo.
    #[must_use]
    pub fn skin_rgb(&self) -> [u8; 3] {
        self.params.skin_rgb
    }
}

fn colour_vertices(
    p: &PatientParams,
    s: &Skeleton,
    field: &Field,
    regions: &[Region],
    vertices: &[Vec3],
    normals: &[Vec3],
) -> Vec<[u8; 3]> {
    let skin = p.skin_rgb;
    let [hx, _, hz] = s.hand_frame;
    let wrist = s.keypoints[0];
    let palm_skin = srgb_mix(skin, [236, 170, 160], 0.35);
    let nail = srgb_mix(skin, [238, 196, 190], 0.45);
    let knuckle = srgb_mix(skin, [196, 110, 96], 0.18);
    let bandage_rgb = [226, 214, 188];
    vertices
        .iter()
        .zip(normals)
        .map(|(&v, &n)| {
            let region = regions[field.region(v)];
            let mut c = skin;
            match region {
                Region::Palm | Region::Digit(_) => {
                    // Palmar skin is lighter and pinker.
                    let palmar = (-n.dot(hz)).clamp(0.0, 1.0);
                    c = srgb_mix(c, palm_skin, palmar);
                }
                Region::Arm | Region::Forearm => {
                    // The inner forearm is a little lighter.
                    let inner = (-n.dot(hz)).clamp(0.0, 1.0);
                    c = srgb_mix(c, srgb_mix(skin, [240, 205, 185], 0.4), inner * 0.6);
                }
            }
            if let Region::Digit(di) = region {
                let bone = s.digits[di][2];
                let dir = (bone.b - bone.a).normalize_or(hx);
                let t = (v - bone.a).dot(dir) / (bone.b - bone.a).length().max(1e-4);
                let dorsal = n.dot(bone.dorsal);
                if t > 0.45 && dorsal > 0.72 {
                    c = srgb_mix(c, nail, ((dorsal - 0.72) * 8.0).min(1.0));
                }
                // Knuckle creases on the dorsum of the PIP joints.
                let pip = s.digits[di][1].a;
                if (v - pip).length() < 0.008 && n.dot(s.digits[di][1].dorsal) > 0.4 {
                    c = srgb_mix(c, knuckle, 0.6);
                }
            }
            if let Some([from, to]) = p.condition.bandage_mm {
                let t = (wrist - v).dot(s.forearm_axis);
                if t >= mm(from) - 0.0005
                    && t <= mm(to) + 0.0005
                    && matches!(region, Region::Forearm)
                {
                    let weave = value_noise(v, 0.0015) * 0.5 + ((t * 2600.0).sin() * 0.5);
                    c = srgb_mix(bandage_rgb, [196, 182, 150], 0.25 + 0.2 * weave);
                    return c;
                }
            }
            let mottle = value_noise(v, 0.006) * 0.5 + value_noise(v, 0.0018) * 0.25;
            srgb_mix(
                c,
                if mottle > 0.0 {
                    [170, 90, 80]
                } else {
                    [250, 220, 200]
                },
                mottle.abs() * 0.22,
            )
        })
        .collect()
}

/// Section of the mesh by the plane through `o` with unit normal `n`: points on the cut within
/// `max_r` of `o`, as 2D coordinates in the plane.
fn section(
    vertices: &[Vec3],
    triangles: &[[u32; 3]],
    o: Vec3,
    n: Vec3,
    max_r: f32,
) -> Vec<[f64; 2]> {
    let e1 = n.any_orthonormal_vector();
    let e2 = n.cross(e1);
    let mut pts = Vec::new();
    for t in triangles {
        let p = t.map(|i| vertices[i as usize]);
        let s = p.map(|q| (q - o).dot(n));
        for i in 0..3 {
            let j = (i + 1) % 3;
            if (s[i] < 0.0) != (s[j] < 0.0) {
                let q = p[i].lerp(p[j], s[i] / (s[i] - s[j]));
                if (q - o).length() <= max_r {
                    pts.push([f64::from((q - o).dot(e1)), f64::from((q - o).dot(e2))]);
                }
            }
        }
    }
    pts
}

/// Perimeter of the convex hull of 2D points (what a tape measure reads).
#[must_use]
pub fn hull_perimeter(points: &[[f64; 2]]) -> f64 {
    let mut pts = points.to_vec();
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return 0.0;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(pts.len() * 2);
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    (0..hull.len())
        .map(|i| {
            let a = hull[i];
            let b = hull[(i + 1) % hull.len()];
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        })
        .sum()
}

fn measure(
    p: &PatientParams,
    s: &Skeleton,
    vertices: &[Vec3],
    triangles: &[[u32; 3]],
) -> Measurements {
    let wrist = s.keypoints[0];
    let elbow = s.keypoints[21];
    let ax = s.forearm_axis;
    let to_mm = |m: f32| f64::from(m) * 1000.0;
    let wrist_section = section(vertices, triangles, wrist - ax * 0.008, ax, 0.06);
    let forearm_circ = (10..=45)
        .step_by(5)
        .map(|pct| {
            let o = elbow + ax * (mm(p.dims.forearm_mm) * pct as f32 / 100.0);
            hull_perimeter(&section(vertices, triangles, o, ax, 0.08))
        })
        .fold(0.0, f64::max);
    let middle = s.digits[2];
    let tip_r = mm(p.dims.fingers[1].radius_mm * p.dims.fingers[1].tip_ratio);
    let hand_length = (middle[0].a - wrist).length()
        + middle.iter().map(|b| (b.b - b.a).length()).sum::<f32>()
        + tip_r;
    // Breadth: extent of the section through the metacarpal heads along the radial axis.
    let [hx, hy, _] = s.hand_frame;
    let mcp_plane = wrist + hx * (mm(p.dims.palm_mm) * 0.93);
    let sec = section(vertices, triangles, mcp_plane, hx, 0.07);
    let e1 = hx.any_orthonormal_vector();
    let e2 = hx.cross(e1);
    let (a, b) = (f64::from(hy.dot(e1)), f64::from(hy.dot(e2)));
    // Leave out the thumb where it lies beside the palm: a caliper goes over the metacarpals.
    let thumb_r = mm(p.dims.thumb.radius_mm) * 1.6;
    let near_thumb = |q: Vec3| {
        s.digits[0].iter().any(|bone| {
            let d = bone.b - bone.a;
            let t = ((q - bone.a).dot(d) / d.length_squared().max(1e-12)).clamp(0.0, 1.0);
            (bone.a + d * t - q).length() < thumb_r
        })
    };
    let proj: Vec<f64> = sec
        .iter()
        .filter(|q| !near_thumb(mcp_plane + e1 * q[0] as f32 + e2 * q[1] as f32))
        .map(|q| q[0] * a + q[1] * b)
        .collect();
    let breadth = proj.iter().copied().fold(f64::MIN, f64::max)
        - proj.iter().copied().fold(f64::MAX, f64::min);
    Measurements {
        forearm_length_mm: to_mm((wrist - elbow).length()),
        wrist_circumference_mm: hull_perimeter(&wrist_section) * 1000.0,
        forearm_circumference_mm: forearm_circ * 1000.0,
        hand_length_mm: to_mm(hand_length),
        hand_breadth_mm: if breadth.is_finite() {
            breadth * 1000.0
        } else {
            0.0
        },
        area_cm2: 0.0,
        volume_cm3: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coarse(preset: Preset, size: BodySize, side: Side) -> Patient {
        let mut p = PatientParams::preset(preset, size, side);
        p.cell_mm = 1.5;
        Patient::build(&p).unwrap()
    }

    #[test]
    fn default_mesh_is_closed_fine_and_faithful() {
        let p = Patient::build(&PatientParams::preset(
            Preset::Healthy,
            BodySize::Medium,
            Side::Right,
        ))
        .unwrap();
        eprintln!(
            "{} vertices, {} triangles, {} defect edges, max |field| at centroids {:.4} mm, {:?}",
            p.mesh.vertex_count(),
            p.mesh.triangle_count(),
            p.defect_edges,
            p.max_surface_error_m * 1e3,
            p.measurements
        );
        assert_eq!(p.defect_edges, 0, "{} defect edges", p.defect_edges);
        // The geometry crate's topology: one closed, edge- and vertex-manifold piece of genus 0.
        let topo = limbrig_geometry::topology::MeshTopology::new(&p.mesh);
        let (boundary, non_manifold) =
            (topo.boundary_edges().len(), topo.non_manifold_edges().len());
        eprintln!(
            "topology: boundary edges {boundary}, non-manifold edges {non_manifold}, inconsistent {}, non-manifold vertices {}, components {}, Euler {}",
            topo.edges().inconsistent_edges().len(),
            topo.non_manifold_vertices().len(),
            topo.components().count,
            topo.euler_characteristic()
        );
        assert_eq!(boundary + non_manifold, 0);
        assert_eq!(topo.non_manifold_vertices().len(), 0);
        assert_eq!(topo.components().count, 1);
        assert_eq!(topo.euler_characteristic(), 2);
        assert_eq!(topo.components().count, 1);
        assert!(p.max_surface_error_m < 0.05e-3);
        assert!(p.mesh.triangle_count() > 400_000);
        assert!(p.measurements.volume_cm3 > 1500.0 && p.measurements.volume_cm3 < 4000.0);
    }

    #[test]
    fn presets_and_sizes_are_anthropometrically_plausible() {
        // Published adult ranges (ANSUR II 1st percentile women .. 99th percentile men, rounded):
        // wrist circumference 135..195 mm, hand length 160..215 mm; forearm (elbow-wrist joint
        // centres, close to radiale-stylion length) 215..300 mm.
        for preset in Preset::ALL {
            for size in BodySize::ALL {
                let p = coarse(preset, size, Side::Right);
                let m = p.measurements;
                eprintln!(
                    "{:>13} {:>6}: forearm {:.0} mm, wrist circ {:.0} mm, hand length {:.0} mm, breadth {:.0} mm, defects {}",
                    preset.name(),
                    size.name(),
                    m.forearm_length_mm,
                    m.wrist_circumference_mm,
                    m.hand_length_mm,
                    m.hand_breadth_mm,
                    p.defect_edges
                );
                assert!((215.0..=300.0).contains(&m.forearm_length_mm), "{m:?}");
                let wrist_max = if preset == Preset::SportsInjury {
                    235.0
                } else {
                    195.0
                };
                assert!(
                    (135.0..=wrist_max).contains(&m.wrist_circumference_mm),
                    "{preset:?} {size:?} {m:?}"
                );
                assert!((160.0..=215.0).contains(&m.hand_length_mm), "{m:?}");
                assert!((65.0..=105.0).contains(&m.hand_breadth_mm), "{m:?}");
                assert_eq!(p.defect_edges, 0, "{preset:?} {size:?}: mesh not closed");
            }
        }
    }

    #[test]
    fn left_is_the_mirror_of_right() {
        let r = coarse(Preset::Healthy, BodySize::Small, Side::Right);
        let l = coarse(Preset::Healthy, BodySize::Small, Side::Left);
        assert_eq!(r.mesh.vertex_count(), l.mesh.vertex_count());
        for (a, b) in r.keypoints.iter().zip(&l.keypoints) {
            assert_eq!(*a, Vec3::new(b.x, -b.y, b.z));
        }
        // Both outward facing.
        assert!(l.mesh.signed_volume() > 0.0);
        assert!((l.mesh.signed_volume() - r.mesh.signed_volume()).abs() < 1e-9);
        // The right thumb points +y, the left -y.
        assert!(r.keypoints[4].y > r.keypoints[20].y);
        assert!(l.keypoints[4].y < l.keypoints[20].y);
    }

    #[test]
    fn keypoints_follow_mediapipe_order() {
        let p = PatientParams::preset(Preset::Healthy, BodySize::Medium, Side::Right);
        let s = Skeleton::new(&p);
        let k = s.keypoints;
        // Wrist beyond the elbow along the forearm; fingers beyond the wrist.
        assert!(k[0].x > k[21].x + 0.2);
        for f in 0..5 {
            let chain = [0, 1 + f * 4, 2 + f * 4, 3 + f * 4, 4 + f * 4];
            for w in chain.windows(2).skip(1) {
                assert!((k[w[1]] - k[w[0]]).length() > 0.01, "segment {w:?}");
            }
        }
        // Middle finger phalanx lengths are the parameters.
        let d = &p.dims.fingers[1].phalanx_mm;
        assert!(((k[10] - k[9]).length() * 1000.0 - d[0]).abs() < 1e-3);
        assert!(((k[12] - k[11]).length() * 1000.0 - d[2]).abs() < 1e-3);
        // Stroke flexes the fingers: the middle tip comes back towards the wrist.
        let st = Skeleton::new(&PatientParams::preset(
            Preset::Stroke,
            BodySize::Medium,
            Side::Right,
        ));
        assert!((st.keypoints[12] - st.keypoints[0]).length() < (k[12] - k[0]).length() - 0.04);
    }

    #[test]
    fn toml_round_trip_and_clear_errors() {
        let p = PatientParams::preset(Preset::SportsInjury, BodySize::Large, Side::Left);
        let text = p.to_toml();
        assert_eq!(PatientParams::from_toml(&text, "x.toml").unwrap(), p);
        let bad = text.replace("forearm_mm = ", "forearm_length = ");
        let e = PatientParams::from_toml(&bad, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.toml") && e.contains("forearm_length"), "{e}");
        let mut q = p.clone();
        q.dims.wrist_circumference_mm = 500.0;
        let e = Patient::build(&q).unwrap_err().to_string();
        assert!(e.contains("dims.wrist_circumference_mm"), "{e}");
        assert!("banana".parse::<Preset>().is_err());
        assert!(PatientParams::from_file(Path::new("/nonexistent/p.toml")).is_err());
    }

    #[test]
    fn hull_perimeter_of_a_square() {
        let pts = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]];
        assert!((hull_perimeter(&pts) - 4.0).abs() < 1e-12);
    }
}
