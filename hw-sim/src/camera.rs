//! Simulated Intel RealSense D415s: factory-like intrinsics, the depth-to-colour extrinsic,
//! serial and firmware, the depth error model, and where the cameras sit on the ring.
//!
//! Working range: the D415 matches disparities `[shift, shift + 126]` pixels, so
//! `min_z = fx * baseline / (shift + 126)` and, with a shift, `max_z = fx * baseline / shift`.
//! At 1280x720 (fx ~ 896, baseline 55 mm) that is 0.39 m without a shift, too far for a ring of
//! radius 0.3 m whose cameras see the arm at 0.2-0.3 m; the simulated ring's default is the
//! 1280x720 mode with a disparity shift of 100 (0.22-0.49 m), which keeps the arm in range and
//! drops the room behind it, as on a real short-range set-up. 848x480 (fx ~ 594) without a shift
//! reaches down to 0.26 m.

use glam::{DMat3, DVec3};
use limbrig_calibration::{DistortionModel, Intrinsics};
use limbrig_geometry::RigidTransform;
use serde::{Deserialize, Serialize};

/// Errors from configuring a simulated camera or ring.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A value is outside its accepted range.
    #[error("{name} = {value} is outside {min}..{max}")]
    OutOfRange {
        /// Parameter.
        name: &'static str,
        /// Value given.
        value: f64,
        /// Lowest accepted.
        min: f64,
        /// Highest accepted.
        max: f64,
    },
}

fn check(name: &'static str, value: f64, min: f64, max: f64) -> Result<(), CameraError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(CameraError::OutOfRange {
            name,
            value,
            min,
            max,
        })
    }
}

/// D415 depth stream modes the simulation offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum DepthMode {
    /// 1280x720 (fx ~ 896).
    #[default]
    #[serde(rename = "1280x720")]
    Hd,
    /// 848x480 (fx ~ 594).
    #[serde(rename = "848x480")]
    Vga,
}

impl DepthMode {
    /// Image size.
    #[must_use]
    pub fn size(self) -> (u32, u32) {
        match self {
            Self::Hd => (1280, 720),
            Self::Vga => (848, 480),
        }
    }
}

/// The stereo depth error model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthErrorModel {
    /// Stereo baseline, metres (D415: 0.055).
    pub baseline_m: f64,
    /// Subpixel matching error RMS, pixels of disparity (D415: ~0.08).
    pub subpixel: f64,
    /// Disparity search range, pixels (D415: 126).
    pub disparity_range: f64,
    /// Disparity shift, pixels (0 = default; larger brings min-Z closer and sets a max-Z).
    pub disparity_shift: f64,
    /// Angle between the view ray and the surface normal beyond which depth is always missing,
    /// degrees.
    pub grazing_max_deg: f64,
    /// Angle from which depth starts to drop out (probability rising to 1 at `grazing_max_deg`).
    pub grazing_start_deg: f64,
    /// Depth step between neighbours that counts as an edge, metres.
    pub edge_step_m: f64,
    /// Probability that an edge pixel becomes a flying pixel (a mix of the two depths).
    pub flying_probability: f64,
    /// Mean number of small random holes per image.
    pub holes_per_image: f64,
    /// Hole radius range, pixels.
    pub hole_radius_px: [f64; 2],
    /// Whether the stereo occlusion shadow is simulated.
    pub occlusion_shadow: bool,
}

impl Default for DepthErrorModel {
    fn default() -> Self {
        Self {
            baseline_m: 0.055,
            subpixel: 0.08,
            disparity_range: 126.0,
            disparity_shift: 100.0,
            grazing_max_deg: 80.0,
            grazing_start_deg: 70.0,
            edge_step_m: 0.006,
            flying_probability: 0.5,
            holes_per_image: 6.0,
            hole_radius_px: [2.0, 9.0],
            occlusion_shadow: true,
        }
    }
}

impl DepthErrorModel {
    /// Closest measurable depth at focal length `fx`, metres.
    #[must_use]
    pub fn min_z(&self, fx: f64) -> f64 {
        fx * self.baseline_m / (self.disparity_shift + self.disparity_range)
    }

    /// Farthest measurable depth at focal length `fx`, metres (D415 spec 10 m without a shift).
    #[must_use]
    pub fn max_z(&self, fx: f64) -> f64 {
        if self.disparity_shift > 0.0 {
            fx * self.baseline_m / self.disparity_shift
        } else {
            10.0
        }
    }

    /// Depth noise RMS at depth `z` (metres): `z^2 * subpixel / (fx * baseline)`.
    #[must_use]
    pub fn rms_at(&self, z: f64, fx: f64) -> f64 {
        z * z * self.subpixel / (fx * self.baseline_m)
    }

    /// Check the numbers.
    ///
    /// # Errors
    /// [`CameraError::OutOfRange`].
    pub fn validate(&self) -> Result<(), CameraError> {
        check("baseline_m", self.baseline_m, 0.01, 0.2)?;
        check("subpixel", self.subpixel, 0.0, 1.0)?;
        check("disparity_range", self.disparity_range, 16.0, 512.0)?;
        check("disparity_shift", self.disparity_shift, 0.0, 400.0)?;
        check("grazing_start_deg", self.grazing_start_deg, 0.0, 90.0)?;
        check(
            "grazing_max_deg",
            self.grazing_max_deg,
            self.grazing_start_deg,
            90.0,
        )?;
        check("edge_step_m", self.edge_step_m, 0.0005, 1.0)?;
        check("flying_probability", self.flying_probability, 0.0, 1.0)?;
        check("holes_per_image", self.holes_per_image, 0.0, 200.0)?;
        check("hole_radius_px[0]", self.hole_radius_px[0], 0.5, 100.0)?;
        check(
            "hole_radius_px[1]",
            self.hole_radius_px[1],
            self.hole_radius_px[0],
            100.0,
        )?;
        Ok(())
    }
}

/// What one simulated D415 reports about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Serial number (12 digits, as on a D415 label).
    pub serial: String,
    /// Firmware version string.
    pub firmware: String,
    /// Product name.
    pub name: String,
    /// Depth stream intrinsics (rectified, no distortion).
    pub depth_intrinsics: Intrinsics,
    /// Colour stream intrinsics (Brown-Conrady).
    pub color_intrinsics: Intrinsics,
    /// Colour camera frame to depth camera frame.
    pub depth_from_color: RigidTransform,
    /// Depth units, metres per count.
    pub depth_units: f32,
}

impl CameraInfo {
    /// A factory-like D415: unit `index` gets its own small deviations of focal length, principal
    /// point, distortion and colour-module placement, deterministic in `index`.
    #[must_use]
    pub fn d415(index: u32, mode: DepthMode, depth_units: f32) -> Self {
        // Deterministic per-unit variation in [-1, 1].
        let var = |k: u32| {
            let mut h = index.wrapping_mul(0x9E37_79B9) ^ k.wrapping_mul(0x85EB_CA6B);
            h ^= h >> 16;
            h = h.wrapping_mul(0x7FEB_352D);
            h ^= h >> 15;
            f64::from(h & 0xffff) / 32767.5 - 1.0
        };
        let fx = 896.0 + 6.0 * var(1);
        let hd = Intrinsics {
            width: 1280,
            height: 720,
            fx,
            fy: fx + 0.4 * var(2),
            ppx: 639.5 + 4.0 * var(3),
            ppy: 359.5 + 3.0 * var(4),
            model: DistortionModel::None,
            coeffs: [0.0; 5],
        };
        let (w, h) = mode.size();
        let depth_intrinsics = if mode == DepthMode::Hd {
            hd
        } else {
            hd.scaled(w, h)
        };
        let cfx = 1385.0 + 8.0 * var(5);
        let color_intrinsics = Intrinsics {
            width: 1920,
            height: 1080,
            fx: cfx,
            fy: cfx + 0.8 * var(6),
            ppx: 959.5 + 6.0 * var(7),
            ppy: 539.5 + 5.0 * var(8),
            model: DistortionModel::BrownConrady,
            coeffs: [
                0.05 + 0.01 * var(9),
                -0.08 + 0.01 * var(10),
                0.0008 * var(11),
                0.0006 * var(12),
                0.02,
            ],
        };
        // The RGB module sits ~15 mm to the side of the left imager (the depth origin), with a
        // small misalignment.
        let rot = RigidTransform::from_scaled_axis(
            DVec3::new(0.002 * var(13), 0.003 * var(14), 0.001 * var(15)),
            DVec3::new(
                0.0147 + 0.0003 * var(16),
                0.0001 * var(17),
                0.0002 * var(18),
            ),
        );
        Self {
            serial: format!("8{:011}", 21_222_073_000_u64 + u64::from(index) * 7919),
            firmware: "5.15.1.0".to_owned(),
            name: "Intel RealSense D415".to_owned(),
            depth_intrinsics,
            color_intrinsics,
            depth_from_color: rot,
            depth_units,
        }
    }
}

/// Where a camera sits on the ring and where it looks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMount {
    /// Angle round the ring axis, degrees.
    pub angle_deg: f64,
    /// Distance from the ring axis, metres.
    pub radius_m: f64,
    /// Position along the ring axis, metres.
    pub axial_m: f64,
    /// Axial tilt: the view turned towards +z of the ring (the hand), degrees.
    pub axial_tilt_deg: f64,
    /// Radial (tangential) tilt: the view turned round the ring, degrees.
    pub tangential_tilt_deg: f64,
    /// Roll of the camera about its optical axis, degrees.
    pub roll_deg: f64,
}

impl CameraMount {
    /// `ring_from_depth`: the depth camera's pose in the ring frame. The ring frame has its
    /// origin on the ring axis, z along the axis; a camera at angle 0 sits on +x looking inward.
    #[must_use]
    pub fn ring_from_depth(&self) -> RigidTransform {
        let a = self.angle_deg.to_radians();
        let radial = DVec3::new(a.cos(), a.sin(), 0.0);
        let tangent = DVec3::new(-a.sin(), a.cos(), 0.0);
        let position = radial * self.radius_m + DVec3::Z * self.axial_m;
        let tilt = self.axial_tilt_deg.to_radians();
        let mut z = -radial * tilt.cos() + DVec3::Z * tilt.sin();
        let yaw = self.tangential_tilt_deg.to_radians();
        z = (z * yaw.cos() + tangent * yaw.sin()).normalize();
        // Image x runs along the ring axis (the arm lies along the long side of the image).
        let x0 = (DVec3::Z - z * z.dot(DVec3::Z)).normalize();
        let y0 = z.cross(x0);
        let roll = self.roll_deg.to_radians();
        let x = x0 * roll.cos() + y0 * roll.sin();
        let y = z.cross(x);
        let r = DMat3::from_cols(x, y, z);
        // Columns are orthonormal by construction.
        RigidTransform::from_rotation_matrix(r, position)
            .unwrap_or_else(|_| RigidTransform::from_translation(position))
    }

    /// Check the numbers.
    ///
    /// # Errors
    /// [`CameraError::OutOfRange`].
    pub fn validate(&self) -> Result<(), CameraError> {
        check("radius_m", self.radius_m, 0.05, 1.0)?;
        check("axial_m", self.axial_m, -0.5, 0.5)?;
        check("axial_tilt_deg", self.axial_tilt_deg, -60.0, 60.0)?;
        check("tangential_tilt_deg", self.tangential_tilt_deg, -45.0, 45.0)?;
        check("roll_deg", self.roll_deg, -180.0, 180.0)?;
        check("angle_deg", self.angle_deg, -360.0, 360.0)
    }
}

/// The default ring: three cameras 120 degrees apart at radius 0.30 m, alternately tilted
/// axially (+-12 degrees) and turned 8 degrees round the ring, so that together they see the
/// undercuts (the back of the thumb, between the fingers).
#[must_use]
pub fn default_mounts() -> [CameraMount; 3] {
    let m =
        |angle_deg: f64, axial_m: f64, axial_tilt_deg: f64, tangential_tilt_deg: f64| CameraMount {
            angle_deg,
            radius_m: 0.30,
            axial_m,
            axial_tilt_deg,
            tangential_tilt_deg,
            roll_deg: 0.0,
        };
    [
        m(90.0, -0.01, 12.0, 6.0),
        m(210.0, 0.01, -8.0, -6.0),
        m(330.0, 0.0, 10.0, 8.0),
    ]
}

/// The default ring "as built": every mount differs from the design ([`default_mounts`]) by up
/// to 0.5 degrees in each angle and 2 mm in each position, drawn from `seed`. This is the ring
/// a calibration must find; the design mounts are its nominal poses (they define the ring frame).
#[must_use]
pub fn as_built_mounts(seed: u64) -> Vec<CameraMount> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xCA11_B8A7);
    let mut u = |x: f64| rng.gen_range(-x..x);
    default_mounts()
        .iter()
        .map(|m| CameraMount {
            angle_deg: m.angle_deg + u(0.5),
            radius_m: m.radius_m + u(0.002),
            axial_m: m.axial_m + u(0.002),
            axial_tilt_deg: m.axial_tilt_deg + u(0.5),
            tangential_tilt_deg: m.tangential_tilt_deg + u(0.5),
            roll_deg: m.roll_deg + u(0.5),
        })
        .collect()
}
