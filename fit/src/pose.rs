//! Pose: the shaped template's bones turned (and stretched along their axes) so its joints land
//! on the keypoints, and linear blend skinning of the template under that pose.
//!
//! Each bone carries a map `p -> head + R S (p - rest_head)`, `S` a stretch by `scale` along the
//! bone's rest axis (so a finger segment takes the measured length without getting thicker).
//! The chain, proximal to distal:
//! - upper arm: the template's axis from the elbow to the centre of the shoulder cap swings
//!   onto elbow -> arm start and is stretched so that the cap's centre lands on the arm start
//!   (the proximal end of the scan); its twist puts the template's elbow hinge (upper arm x
//!   forearm) on the measured one;
//! - forearm: the rest (axis, hinge) frame onto the measured one, then the pronation from the
//!   hand, a quarter on `lowerarm01` and three quarters on `lowerarm02`;
//! - hand (`wrist`): the rigid fit of the template's wrist and MCPs onto the measured ones;
//! - metacarpals and phalanges: each swings from its parent's frame onto the next keypoint and
//!   stretches to its length; a missing keypoint keeps the parent's rotation (the template's
//!   own angle), or comes from the scan by [`crate::icp`].

use glam::{Mat3, Quat, Vec3};
use limbrig_geometry::hand_proportions::{
    BK_FINGER_MM, BK_PULP_MM, BK_THUMB_MM, BK_THUMB_PULP_MM, palm_mm,
};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT};
use limbrig_template::{Shape, TemplateArm};

/// Where a keypoint used by the fit came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum KeypointUse {
    /// Measured on the scan (registration's landmark or centreline).
    Measured,
    /// The scan's keypoint, overridden by a person.
    Override,
    /// Fitted to the scan points by the per-bone ICP (the keypoint was missing).
    Scan,
    /// The template's own joint under its parent's pose (missing and not found on the scan).
    Template,
    /// Missing on the scan, placed from the measured neighbours: a thumb CMC or finger MCP from
    /// the template's palm fitted (rotation, translation and scale) onto the measured knuckles
    /// and wrist (`derive_palm_joints`).
    Derived,
}

/// One bone's map from the rest (shaped) template to the scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoneMap {
    /// Rotation.
    pub rotation: Quat,
    /// The rest point that is held fixed (moved to `head`).
    pub rest_head: Vec3,
    /// Where `rest_head` goes.
    pub head: Vec3,
    /// The linear map applied before the rotation (a stretch along the bone, or for the upper
    /// arm a stretch that also turns the cap plane square to the axis).
    pub stretch: Mat3,
}

impl BoneMap {
    /// The identity map at `p`.
    #[must_use]
    pub fn identity(p: Vec3) -> Self {
        Self {
            rotation: Quat::IDENTITY,
            rest_head: p,
            head: p,
            stretch: Mat3::IDENTITY,
        }
    }

    /// A stretch by `scale` along unit `axis`.
    #[must_use]
    pub fn axial(axis: Vec3, scale: f32) -> Mat3 {
        let a = axis;
        Mat3::IDENTITY + (scale - 1.0) * Mat3::from_cols(a * a.x, a * a.y, a * a.z)
    }

    /// The linear part `R S`.
    #[must_use]
    pub fn linear(&self) -> Mat3 {
        Mat3::from_quat(self.rotation) * self.stretch
    }

    /// Map a rest point.
    #[must_use]
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.head + self.rotation * (self.stretch * (p - self.rest_head))
    }
}

/// The posed skeleton.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// Per bone (template order).
    pub bones: Vec<BoneMap>,
    /// The 23 keypoints of the posed model, scan frame.
    pub keypoints: [Vec3; KEYPOINT_COUNT],
    /// Where each came from.
    pub sources: [KeypointUse; KEYPOINT_COUNT],
    /// Per bone: posed head and tail (the joints written to `fit.json` and the glTF).
    pub joints: Vec<(Vec3, Vec3)>,
    /// Per bone: its frame for export (+Y along the bone, the template's roll carried).
    pub frames: Vec<Quat>,
}

/// Errors from posing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// A keypoint the fit cannot do without is missing.
    #[error(
        "keypoint {0} ({1}) is missing and the fit needs it; check the scan reaches it, or give it in keypoints.json as an override"
    )]
    Missing(usize, &'static str),
    /// Two keypoints that must be apart coincide.
    #[error("keypoints {0} and {1} are {2:.1} mm apart; the scan's keypoints are wrong")]
    Degenerate(usize, usize, f32),
    /// The template lacks a bone.
    #[error("the template has no bone {0}; rebuild it with `limbrig template build`")]
    NoBone(String),
}

/// The bone of a vertex's largest skin weight (its four influences' joint indices and weights).
#[must_use]
pub fn dominant_bone(joints: &[u8; 4], weights: &[f32; 4]) -> usize {
    let k = (0..4)
        .max_by(|&a, &b| weights[a].total_cmp(&weights[b]))
        .unwrap_or(0);
    usize::from(joints[k])
}

/// Bone indices of the template, by role.
#[derive(Debug, Clone)]
pub struct Rig {
    /// upperarm01, upperarm02.
    pub upper: [usize; 2],
    /// lowerarm01, lowerarm02.
    pub lower: [usize; 2],
    /// wrist.
    pub wrist: usize,
    /// metacarpal1..4 (index..little).
    pub metacarpal: [usize; 4],
    /// finger{1..5}-{1..3}: thumb first.
    pub digit: [[usize; 3]; 5],
    /// Vertices of the shoulder cap (on the cut plane).
    pub cap: Vec<u32>,
    /// Per digit (thumb first): the template triangles with a corner whose largest skin weight
    /// is on the distal phalanx (where [`tip_geometry`] cuts its sections).
    pub tip_triangles: [Vec<u32>; 5],
}

impl Rig {
    /// Look the bones up by name.
    ///
    /// # Errors
    /// [`PoseError::NoBone`].
    pub fn new(arm: &TemplateArm) -> Result<Self, PoseError> {
        let sfx = arm.side().bone_suffix();
        let b = |n: &str| {
            let name = format!("{n}{sfx}");
            arm.bone_index(&name).ok_or(PoseError::NoBone(name))
        };
        let cut = arm.cut();
        let (o, n) = (Vec3::from(cut.origin), Vec3::from(cut.normal));
        let cap = arm
            .positions()
            .iter()
            .enumerate()
            .filter(|(_, p)| (Vec3::from(**p) - o).dot(n).abs() < 2e-4)
            .map(|(i, _)| i as u32)
            .collect();
        let mut digit = [[0; 3]; 5];
        for (f, row) in digit.iter_mut().enumerate() {
            for (j, slot) in row.iter_mut().enumerate() {
                *slot = b(&format!("finger{}-{}", f + 1, j + 1))?;
            }
        }
        let dominant: Vec<usize> = arm
            .joints()
            .iter()
            .zip(arm.weights())
            .map(|(j, w)| dominant_bone(j, w))
            .collect();
        let tip_triangles = std::array::from_fn(|f| {
            let distal = digit[f][2];
            arm.triangles()
                .iter()
                .enumerate()
                .filter(|(_, t)| t.iter().any(|&v| dominant[v as usize] == distal))
                .map(|(i, _)| i as u32)
                .collect()
        });
        Ok(Self {
            upper: [b("upperarm01")?, b("upperarm02")?],
            lower: [b("lowerarm01")?, b("lowerarm02")?],
            wrist: b("wrist")?,
            metacarpal: [
                b("metacarpal1")?,
                b("metacarpal2")?,
                b("metacarpal3")?,
                b("metacarpal4")?,
            ],
            digit,
            cap,
            tip_triangles,
        })
    }
}

/// Where a digit's tip keypoint sits on a template shape.
///
/// The convention (one definition for the simulator, the landmark lifting and the fit; see
/// the crate README): a tip keypoint is the centre of the fingertip's rounding, about one tip
/// radius inside the skin's end, not the end of the finger. On the template that point is
/// found from its own geometry: along the distal phalanx's axis (DIP -> the template's tip
/// point), the skin ends at `end` (the farthest distal-phalanx vertex along the axis); the
/// section square to the axis one local radius short of that end (the radius from the section's
/// own perimeter, `P / 2 pi`, solved as a fixed point) is where a round tip starts; its
/// centroid is `centre`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipGeometry {
    /// The template's own tip point (MakeHuman's `finger-N-4` joint cube).
    pub template_tip: Vec3,
    /// The centre of the tip's rounding: the point the measured tip keypoint maps onto.
    pub centre: Vec3,
    /// The local radius there (section perimeter / 2 pi), metres.
    pub radius: f32,
    /// How far the skin goes on past `template_tip` along the distal axis, metres (negative
    /// if the joint cube lies outside the skin).
    pub template_tip_depth: f32,
    /// How far the skin goes on past `centre` along the distal axis, metres.
    pub centre_depth: f32,
}

/// The section of `triangles` of `positions` by the plane through `o` with unit normal `n`:
/// its perimeter and its centroid (the segments' midpoints weighted by their lengths).
fn section_ring(
    positions: &[Vec3],
    triangles: &[[u32; 3]],
    list: &[u32],
    o: Vec3,
    n: Vec3,
) -> Option<(f32, Vec3)> {
    let mut perimeter = 0.0f32;
    let mut centroid = Vec3::ZERO;
    for &t in list {
        let tri = triangles[t as usize].map(|v| positions[v as usize]);
        let d = tri.map(|p| (p - o).dot(n));
        let mut ends = [Vec3::ZERO; 2];
        let mut found = 0;
        for i in 0..3 {
            let (a, b) = (i, (i + 1) % 3);
            if (d[a] < 0.0) != (d[b] < 0.0) && found < 2 {
                let s = d[a] / (d[a] - d[b]);
                ends[found] = tri[a] + (tri[b] - tri[a]) * s;
                found += 1;
            }
        }
        if found == 2 {
            let l = ends[0].distance(ends[1]);
            perimeter += l;
            centroid += (ends[0] + ends[1]) * 0.5 * l;
        }
    }
    (perimeter > 1e-5).then(|| (perimeter, centroid / perimeter))
}

/// The tip geometry of each digit (thumb first) of `shape` (see [`TipGeometry`]); `None` for
/// a digit whose distal phalanx has no section (a broken template).
#[must_use]
pub fn tip_geometry(arm: &TemplateArm, rig: &Rig, shape: &Shape) -> [Option<TipGeometry>; 5] {
    let rest = Rest { arm, shape };
    std::array::from_fn(|f| {
        let b = rig.digit[f][2];
        let (h, t) = (rest.head(b), rest.tail(b));
        let len = h.distance(t);
        if len < 1e-4 {
            return None;
        }
        let a = (t - h) / len;
        let list = &rig.tip_triangles[f];
        let tris = arm.triangles();
        let end = list
            .iter()
            .flat_map(|&i| tris[i as usize])
            .map(|v| (shape.positions[v as usize] - h).dot(a))
            .fold(f32::MIN, f32::max);
        if !end.is_finite() || end <= 0.0 {
            return None;
        }
        let ring = |s: f32| section_ring(&shape.positions, tris, list, h + a * s, a);
        let (mut p, mut c) = ring(0.5 * len.min(end))?;
        for _ in 0..6 {
            let r = p / std::f32::consts::TAU;
            match ring((end - r).max(0.05 * end)) {
                Some((p1, c1)) => (p, c) = (p1, c1),
                None => break,
            }
        }
        let radius = p / std::f32::consts::TAU;
        Some(TipGeometry {
            template_tip: t,
            centre: c,
            radius,
            template_tip_depth: end - len,
            centre_depth: end - (c - h).dot(a),
        })
    })
}

/// The rotation about unit `axis` that best turns `from` onto `to` (both projected
/// perpendicular to the axis), as a quaternion.
fn twist_onto(axis: Vec3, from: Vec3, to: Vec3) -> Quat {
    let a = (from - axis * axis.dot(from)).normalize_or_zero();
    let b = (to - axis * axis.dot(to)).normalize_or_zero();
    if a == Vec3::ZERO || b == Vec3::ZERO {
        return Quat::IDENTITY;
    }
    let angle = a.cross(b).dot(axis).atan2(a.dot(b));
    Quat::from_axis_angle(axis, angle)
}

/// The twist angle of `q` about unit `axis` (swing-twist decomposition), radians.
fn twist_angle(q: Quat, axis: Vec3) -> f32 {
    let v = Vec3::new(q.x, q.y, q.z);
    let p = axis * v.dot(axis);
    let t = Quat::from_xyzw(p.x, p.y, p.z, q.w);
    let t = if t.length_squared() < 1e-12 {
        Quat::IDENTITY
    } else {
        t.normalize()
    };
    let a = 2.0 * t.w.clamp(-1.0, 1.0).acos();
    let a = if Vec3::new(t.x, t.y, t.z).dot(axis) < 0.0 {
        -a
    } else {
        a
    };
    // Wrap to (-pi, pi].
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}

/// A rotation taking the orthonormal frame of (`a0`, `b0`) onto that of (`a1`, `b1`)
/// (first vectors exactly, second as nearly as possible).
pub(crate) fn frame_onto(a0: Vec3, b0: Vec3, a1: Vec3, b1: Vec3) -> Quat {
    let f = |a: Vec3, b: Vec3| {
        let a = a.normalize();
        let c = a.cross(b).normalize();
        Mat3::from_cols(a, c.cross(a), c)
    };
    Quat::from_mat3(&(f(a1, b1) * f(a0, b0).transpose())).normalize()
}

/// Best rotation (Kabsch, about centroids) taking `src` onto `dst`; `None` if degenerate.
fn fit_rotation(src: &[Vec3], dst: &[Vec3]) -> Option<Quat> {
    let s: Vec<_> = src.iter().map(|p| p.as_dvec3()).collect();
    let d: Vec<_> = dst.iter().map(|p| p.as_dvec3()).collect();
    let fit = limbrig_geometry::kabsch(&s, &d, None).ok()?;
    Some(fit.target_from_source.rotation().as_quat().normalize())
}

/// The rest-pose figures posing needs from a shape.
struct Rest<'a> {
    arm: &'a TemplateArm,
    shape: &'a Shape,
}

impl Rest<'_> {
    fn kp(&self, k: usize) -> Vec3 {
        self.shape.points[usize::from(self.arm.keypoints()[k])]
    }
    fn head(&self, b: usize) -> Vec3 {
        self.shape.points[usize::from(self.arm.bones()[b].head)]
    }
    fn tail(&self, b: usize) -> Vec3 {
        self.shape.points[usize::from(self.arm.bones()[b].tail)]
    }
}

/// Keypoint index of finger `f`'s (0 = thumb) joint `j` (0 = CMC/MCP ... 3 = tip).
#[must_use]
pub fn digit_keypoint(f: usize, j: usize) -> usize {
    1 + 4 * f + j
}

/// Pose `shape` onto `keypoints` (`None` = missing; at least elbow, arm start and wrist, or
/// elbow, arm start and `fallback_wrist` when the wrist is missing).
///
/// `hand_rotation`, when given, replaces the rigid fit of the palm (the ICP's answer when the
/// hand's landmarks are missing); `digit_rotations[f][j]`, when given, the swing of phalanx `j`
/// of digit `f` relative to its parent.
///
/// # Errors
/// [`PoseError`] for missing or coincident arm keypoints.
pub fn pose(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    overrides: &PoseOverrides,
) -> Result<Pose, PoseError> {
    pose_with_tips(
        arm,
        rig,
        shape,
        &tip_geometry(arm, rig, shape),
        keypoints,
        overrides,
    )
}

/// [`pose`] with `shape`'s [`tip_geometry`] computed once by the caller (the searches pose
/// one shape thousands of times).
///
/// # Errors
/// As [`pose`].
pub fn pose_with_tips(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    tips: &[Option<TipGeometry>; 5],
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    overrides: &PoseOverrides,
) -> Result<Pose, PoseError> {
    let rest = Rest { arm, shape };
    let names = limbrig_geometry::keypoints::KEYPOINT_NAMES;
    let need = |k: usize| keypoints[k].ok_or(PoseError::Missing(k, names[k]));
    let e_m = need(ELBOW)?;
    let a_m = need(ARM_START)?;
    let mut sources = [KeypointUse::Measured; KEYPOINT_COUNT];
    let (w_m, wrist_source) = match (keypoints[0], overrides.wrist) {
        (Some(w), _) => (w, KeypointUse::Measured),
        (None, Some(w)) => (slide_wrist(&rest, keypoints, e_m, w), KeypointUse::Scan),
        (None, None) => return Err(PoseError::Missing(0, names[0])),
    };
    sources[0] = wrist_source;
    for (a, b) in [(ELBOW, ARM_START), (ELBOW, 0)] {
        let (pa, pb) = (
            if a == 0 {
                w_m
            } else {
                keypoints[a].unwrap_or(e_m)
            },
            if b == 0 {
                w_m
            } else {
                keypoints[b].unwrap_or(e_m)
            },
        );
        let d = pa.distance(pb);
        if d < 0.02 {
            return Err(PoseError::Degenerate(a, b, d * 1e3));
        }
    }
    let nb = arm.bones().len();
    let mut bones: Vec<BoneMap> = (0..nb).map(|b| BoneMap::identity(rest.head(b))).collect();

    // Upper arm: the cut plane's normal points into the arm, from the cap towards the elbow.
    let e = rest.kp(ELBOW);
    let w = rest.kp(0);
    let cut_n = Vec3::from(arm.cut().normal).normalize();
    let cap_c = if rig.cap.is_empty() {
        Vec3::from(arm.cut().origin)
    } else {
        rig.cap
            .iter()
            .map(|&v| shape.positions[v as usize])
            .sum::<Vec3>()
            / rig.cap.len() as f32
    };
    // The template's upper-arm axis runs from its elbow to the centre of its cap (the cap is
    // tilted ~15 degrees to it; a stretch along the axis keeps it a plane).
    let u_len_rest = (cap_c - e).length().max(1e-3);
    let u_rest = (cap_c - e) / u_len_rest;
    let u_meas = a_m - e_m;
    let u_dir = u_meas.normalize();
    let f_rest = (w - e).normalize();
    let f_meas = w_m - e_m;
    let f_dir = f_meas.normalize();
    let h_rest = u_rest.cross(f_rest).normalize_or_zero();
    let hinge = u_dir.cross(f_dir);
    let hinge = (hinge.length() > 0.26).then(|| hinge.normalize());
    let swing_u = Quat::from_rotation_arc(u_rest, u_dir);
    let r_u = match hinge {
        Some(h) => twist_onto(u_dir, swing_u * h_rest, h) * swing_u,
        None => swing_u,
    };
    // Along the axis by s, and the cap plane (normal n) onto the plane square to the axis:
    // v -> (v - u (u.v)) + s (n.v) / (n.u) u.
    let s_u = u_meas.length() / u_len_rest;
    let n_out = -cut_n;
    let nu = n_out.dot(u_rest).max(0.5);
    let outer = |a: Vec3, b: Vec3| Mat3::from_cols(a * b.x, a * b.y, a * b.z);
    let upper_stretch = Mat3::IDENTITY - outer(u_rest, u_rest) + outer(u_rest, n_out) * (s_u / nu);
    for &b in &rig.upper {
        bones[b] = BoneMap {
            rotation: r_u,
            rest_head: e,
            head: e_m,
            stretch: upper_stretch,
        };
    }
    let r_f0 = match hinge {
        Some(h) => frame_onto(f_rest, h_rest, f_dir, h),
        None => Quat::from_rotation_arc(r_u * f_rest, f_dir) * r_u,
    };

    // Hand: the palm's rigid fit (wrist + the four MCPs + the thumb CMC, where measured).
    let palm_k = palm_keypoints(keypoints);
    let (src, dst): (Vec<Vec3>, Vec<Vec3>) = palm_k
        .iter()
        .filter_map(|&k| {
            let m = if k == 0 { Some(w_m) } else { keypoints[k] };
            m.map(|m| (rest.kp(k), m))
        })
        .unzip();
    let fitted = (src.len() >= 3).then(|| fit_rotation(&src, &dst)).flatten();
    // Measured hand keypoints win over the scan's search for the hand's rotation (which
    // matches the palm's surface only): with the wrist missing, the search's rotation put
    // measured MCPs and PIPs 20-36 mm off the template's on sports-injury left medium seed 74.
    let hand_measured = src.len() >= 3 + usize::from(keypoints[0].is_none());
    let r_hand = if hand_measured {
        fitted.or(overrides.hand_rotation)
    } else {
        overrides.hand_rotation.or(fitted)
    }
    .unwrap_or(r_f0);
    // Pronation: the hand's twist about the forearm, relative to the forearm's swing.
    let theta = twist_angle(r_f0.inverse() * r_hand, f_rest);
    let f_scale = f_meas.length() / (w - e).length().max(1e-3);
    for (&b, frac) in rig.lower.iter().zip([0.25f32, 0.75]) {
        bones[b] = BoneMap {
            rotation: r_f0 * Quat::from_axis_angle(f_rest, frac * theta),
            rest_head: e,
            head: e_m,
            stretch: BoneMap::axial(f_rest, f_scale),
        };
    }
    let rest_palm = rest.kp(9) - w;
    let palm_scale = overrides
        .palm_length
        .map_or(1.0, |l| (l / rest_palm.length().max(1e-3)).clamp(0.7, 1.3));
    bones[rig.wrist] = BoneMap {
        rotation: r_hand,
        rest_head: w,
        head: w_m,
        stretch: BoneMap::axial(rest_palm.normalize_or(Vec3::X), palm_scale),
    };

    // Metacarpals and digits. A joint the hand's map places is from the scan when the hand's
    // rotation is.
    let hand_guess = if fitted.is_none() && overrides.hand_rotation.is_some() {
        KeypointUse::Scan
    } else {
        KeypointUse::Template
    };
    let derived = derive_palm_joints(&rest, keypoints, w_m);
    let mut kp_out = [Vec3::ZERO; KEYPOINT_COUNT];
    kp_out[0] = w_m;
    kp_out[ELBOW] = e_m;
    kp_out[ARM_START] = a_m;
    for (f, tip) in tips.iter().enumerate() {
        let parent = if f == 0 {
            rig.wrist
        } else {
            rig.metacarpal[f - 1]
        };
        if f > 0 {
            let mc = rig.metacarpal[f - 1];
            let k = digit_keypoint(f, 0);
            let (hm, tm) = (rest.head(mc), rest.tail(mc));
            let head = bones[rig.wrist].apply(hm);
            let (tail, src) = match (keypoints[k], derived[k]) {
                (Some(t), _) => (t, KeypointUse::Measured),
                (None, Some(d)) => (d, KeypointUse::Derived),
                (None, None) => (bones[rig.wrist].apply(tm), hand_guess),
            };
            sources[k] = src;
            bones[mc] = stretch_onto(r_hand, hm, tm, head, tail);
            kp_out[k] = tail;
        }
        let mut parent = parent;
        for j in 0..3 {
            let b = rig.digit[f][j];
            let (kh, kt) = (digit_keypoint(f, j), digit_keypoint(f, j + 1));
            // The distal phalanx ends, for the keypoint, at the centre of the tip's rounding
            // (the convention of `TipGeometry`), so the model's finger goes on past a measured
            // tip by its tip radius, as a finger does.
            let (rh, rt) = match (j, tip) {
                (2, Some(g)) => (rest.head(b), g.centre),
                _ => (rest.head(b), rest.tail(b)),
            };
            let head = if j == 0 && f == 0 {
                match (keypoints[kh], derived[kh]) {
                    (Some(p), _) => p,
                    (None, Some(d)) => {
                        sources[kh] = KeypointUse::Derived;
                        d
                    }
                    (None, None) => {
                        sources[kh] = hand_guess;
                        // The hand searched from the scan alone (the fist: no palm keypoint,
                        // `digit_scales` set) places the thumb's base by the rule on the posed
                        // knuckles: the template's own CMC lies 10-15 mm distal of a hand's.
                        let knuckle =
                            |f: usize| bones[rig.wrist].apply(rest.tail(rig.metacarpal[f - 1]));
                        overrides
                            .digit_scales
                            .and_then(|_| {
                                thumb_cmc_from_palm(
                                    w_m,
                                    knuckle(1),
                                    knuckle(2),
                                    knuckle(4),
                                    rest.arm.side(),
                                )
                            })
                            .unwrap_or_else(|| bones[parent].apply(rh))
                    }
                }
            } else {
                kp_out[kh]
            };
            if j == 0 && f == 0 {
                kp_out[kh] = head;
            }
            let r_parent = bones[parent].rotation;
            // The thumb's metacarpal keeps its head's place on the hand (the template's MCP
            // under the hand's map) when its base moved off the template's (a derived or
            // measured CMC): the derived CMC corrects the base, not the MCP. The template's
            // own CMC sits 10-15 mm distal of a hand's, so its metacarpal vector from the
            // derived CMC left the metacarpal 28 mm long against the simulator's 44-48 and a
            // missing thumb MCP (placed by the scan's swing of that vector) 18-25 mm short
            // (healthy left medium s511, healthy right large s508; 9-11 mm with this).
            // A phalanx's length factor where the hand was searched from the scan alone
            // (`PoseOverrides::digit_scales`).
            let scale = overrides.digit_scales.map_or(1.0, |s| s[f][j]);
            let mut v = if f == 0 && j == 0 {
                let v = bones[parent].apply(rt) - head;
                // The thumb's metacarpal with a length factor is the factor times the
                // template's metacarpal, whatever its base (a CMC moved by the rule).
                if overrides.digit_scales.is_some() {
                    v.normalize_or_zero() * rh.distance(rt)
                } else {
                    v
                }
            } else {
                r_parent * (rt - rh)
            } * scale;
            // A missing thumb tip after a measured MCP and IP: the distal phalanx takes its
            // length from the measured proximal one ([`THUMB_DISTAL_OVER_PROXIMAL`]) instead
            // of the template's (19 mm on the large hands against the simulator's 28).
            if f == 0
                && j == 2
                && keypoints[kt].is_none()
                && let (Some(m), Some(i)) = (keypoints[2], keypoints[3])
                && let Some(dir) = v.try_normalize()
            {
                v = dir * (THUMB_DISTAL_OVER_PROXIMAL * m.distance(i));
            }
            // A finger's missing DIP or tip after its measured MCP and PIP (the hand's own
            // keypoints, no `digit_scales`): the phalanx takes the table's proportion to the
            // measured proximal phalanx instead of the template's, whose phalanges are
            // 0.63-0.71 of a hand's (healthy right large s720: the network missed the middle
            // DIP and tip, the finger came out 10.9 mm short, the hand length -11.2 mm).
            if f > 0
                && j > 0
                && overrides.digit_scales.is_none()
                && keypoints[kt].is_none()
                && let (Some(m), Some(p)) = (
                    keypoints[digit_keypoint(f, 0)],
                    keypoints[digit_keypoint(f, 1)],
                )
                && let Some(dir) = v.try_normalize()
            {
                v = dir * (m.distance(p) * finger_phalanx_over_proximal(f, j));
            }
            let mut tail = match (keypoints[kt], overrides.digit_rotations[f][j]) {
                (Some(t), _) => t,
                (None, Some(q)) => {
                    sources[kt] = KeypointUse::Scan;
                    head + q * v
                }
                (None, None) => {
                    sources[kt] = KeypointUse::Template;
                    head + v
                }
            };
            if f == 0
                && j == 0
                && keypoints[kt].is_none()
                && !overrides.thumb_mcp_off_plane
                && let (Some(ip), Some(tip)) = (keypoints[3], keypoints[4])
            {
                tail = thumb_mcp_in_bend_plane(head, tail, ip, tip);
            }
            bones[b] = stretch_onto(r_parent, rh, rt, head, tail);
            kp_out[kt] = tail;
            parent = b;
        }
    }
    for (k, src) in sources.iter_mut().enumerate() {
        if *src == KeypointUse::Measured && keypoints[k].is_none() && k != 0 {
            *src = KeypointUse::Template;
        }
    }

    // Joints and frames for export.
    let mut joints: Vec<(Vec3, Vec3)> = (0..nb)
        .map(|b| (bones[b].apply(rest.head(b)), bones[b].apply(rest.tail(b))))
        .collect();
    // The upper arm's bones run from the arm start (the model's cap) to the elbow, split as the
    // template splits them.
    let [u1, u2] = rig.upper;
    let l1 = rest.head(u1).distance(rest.tail(u1));
    let l2 = rest.head(u2).distance(rest.tail(u2));
    let mid = a_m + (e_m - a_m) * (l1 / (l1 + l2).max(1e-6));
    joints[u1] = (a_m, mid);
    joints[u2] = (mid, e_m);
    // A distal phalanx ends, as a joint, on its tip keypoint (the tip's centre), not at the
    // template's joint cube that the tip's map carries past it.
    for f in 0..5 {
        joints[rig.digit[f][2]].1 = kp_out[digit_keypoint(f, 3)];
    }
    let frames = (0..nb)
        .map(|b| {
            let rest_dir = (rest.tail(b) - rest.head(b)).normalize_or(Vec3::Y);
            let q_rest = Quat::from_rotation_arc(Vec3::Y, rest_dir);
            let q = bones[b].rotation * q_rest;
            let (h, t) = joints[b];
            let dir = (t - h).normalize_or(q * Vec3::Y);
            (Quat::from_rotation_arc(q * Vec3::Y, dir) * q).normalize()
        })
        .collect();
    Ok(Pose {
        bones,
        keypoints: kp_out,
        sources,
        joints,
        frames,
    })
}

/// The wrist found on the scan (`scan_wrist`, on the forearm's centre line), slid along the
/// forearm (elbow -> that wrist) to where the measured hand puts it: the template's wrist under
/// the rigid fit (rotation and translation) of its MCPs/CMC (or PIPs, as [`palm_keypoints`])
/// onto the measured ones. Needs three of those; otherwise `scan_wrist` unchanged. The scan's
/// search picks the wrist by the surface's residual along a smooth forearm, which barely
/// changes over a few centimetres: on healthy left small seed 72 it put the wrist 27 mm off
/// with all four MCPs measured within 6 mm.
fn slide_wrist(
    rest: &Rest<'_>,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    elbow: Vec3,
    scan_wrist: Vec3,
) -> Vec3 {
    let (src, dst): (Vec<_>, Vec<_>) = [1usize, 5, 9, 13, 17]
        .into_iter()
        .filter_map(|k| keypoints[k].map(|m| (rest.kp(k).as_dvec3(), m.as_dvec3())))
        .unzip();
    if src.len() < 3 {
        return scan_wrist;
    }
    let Ok(fit) = limbrig_geometry::kabsch(&src, &dst, None) else {
        return scan_wrist;
    };
    let from_hand = fit
        .target_from_source
        .transform_point(rest.kp(0).as_dvec3())
        .as_vec3();
    let Some(axis) = (scan_wrist - elbow).try_normalize() else {
        return scan_wrist;
    };
    let moved = scan_wrist + axis * (from_hand - scan_wrist).dot(axis);
    if moved.is_finite() && (moved - elbow).dot(axis) > 0.02 {
        moved
    } else {
        scan_wrist
    }
}

/// The palm joints a fit derives when they are missing: the thumb CMC and the four finger MCPs.
pub const DERIVED_PALM_JOINTS: [usize; 5] = [1, 5, 9, 13, 17];

/// Weight of the wrist against a measured knuckle in [`derive_palm_joints`]'s fit: the merged
/// wrist lies 2-6 mm off along the forearm when right (a knuckle 1-3 mm), and it is the one point
/// far from the knuckle line that fixes the palm's plane and scale.
const DERIVE_WRIST_WEIGHT: f64 = 0.5;

/// The missing thumb CMC and finger MCPs placed from the measured neighbours: the template's
/// palm (wrist, the four MCPs, the CMC at rest on the shaped template) fitted by a similarity
/// (rotation, translation, uniform scale; weighted least squares, the wrist at
/// [`DERIVE_WRIST_WEIGHT`]) onto the measured wrist and the measured MCPs / CMC, then each
/// missing joint is the template's under that map. Needs the wrist and two measured MCPs (the
/// knuckle line; with the wrist, the palm's plane); `None` elsewhere. Unlike the hand's rigid
/// fit (which carries the template's own palm size and is tilted by the wrist's error), the
/// scale follows the measured knuckles' spacing. The thumb MCP is left out of the fit (its
/// place depends on the thumb's pose, not on the palm). A missing thumb CMC is then placed by
/// [`thumb_cmc_from_palm`] from the wrist and the (measured or derived) index, middle and little
/// finger MCPs, the template's CMC only when that fails.
#[must_use]
fn derive_palm_joints(
    rest: &Rest<'_>,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    wrist: Vec3,
) -> [Option<Vec3>; KEYPOINT_COUNT] {
    let mut out = [None; KEYPOINT_COUNT];
    let measured: Vec<usize> = DERIVED_PALM_JOINTS
        .into_iter()
        .filter(|&k| keypoints[k].is_some_and(|p| p.is_finite()))
        .collect();
    let mcps = measured.iter().filter(|&&k| k != 1).count();
    if mcps < 2 || measured.len() == DERIVED_PALM_JOINTS.len() || !wrist.is_finite() {
        return out;
    }
    let mut src = vec![rest.kp(0).as_dvec3()];
    let mut dst = vec![wrist.as_dvec3()];
    let mut weights = vec![DERIVE_WRIST_WEIGHT];
    for &k in &measured {
        if let Some(p) = keypoints[k] {
            src.push(rest.kp(k).as_dvec3());
            dst.push(p.as_dvec3());
            weights.push(1.0);
        }
    }
    let Ok(fit) = limbrig_geometry::kabsch::umeyama(&src, &dst, Some(&weights)) else {
        return out;
    };
    // A fit that has to shrink or grow the palm by more than a third is not a palm.
    if !(0.67..=1.5).contains(&fit.similarity.scale) {
        return out;
    }
    for k in DERIVED_PALM_JOINTS {
        if keypoints[k].is_none() {
            let p = fit
                .similarity
                .transform_point(rest.kp(k).as_dvec3())
                .as_vec3();
            out[k] = p.is_finite().then_some(p);
        }
    }
    if keypoints[1].is_none() {
        let mcp = |k: usize| keypoints[k].or(out[k]);
        if let (Some(i), Some(m), Some(p)) = (mcp(5), mcp(9), mcp(17))
            && let Some(c) = thumb_cmc_from_palm(wrist, i, m, p, rest.arm.side())
        {
            out[1] = Some(c);
        }
    }
    out
}

/// Where the thumb's trapeziometacarpal joint lies in the palm's frame (x from the wrist to the
/// middle MCP, y radial, z palmar): x as a fraction of the wrist-to-middle-MCP span, y and z of
/// the knuckles' width (the index MCP to little finger MCP distance). The trapezium's saddle sits
/// on the radial-palmar edge of the carpus's distal row, a quarter of the way to the knuckles.
/// The figures are the simulator's stated hand (hw-sim's patient.rs: the CMC at 0.24 of the
/// palm length, 0.52 of the half breadth radial and 0.12 of the thickness palmar, the MCPs at
/// their stated places) expressed in this rule's own frame: the middle MCP lies 0.085 breadths
/// radial of the hand's axis and the index MCP 0.11 palm lengths distal of the little finger's,
/// so the axis to the middle MCP leans radially and the knuckles' width is longer than its
/// radial run; the same hand in the hand's frame reads 0.24 / 0.39 / 0.06, the figures this
/// rule first used, which put the CMC 2.5-3.0 mm too far radial on every simulated hand (and
/// the thumb MCP flexion 3-5 deg low). Now within 0.1 mm on every size and side with the true
/// wrist and knuckles (`the_thumb_cmc_from_the_palm_lands_on_the_simulated_hands`). The
/// template's own thumb base (MakeHuman's) sits at 0.44 of the span, about 10 mm distal, which
/// left the template-placed CMC 11-26 mm off. Real hands: Buchholz, Armstrong and Goldstein
/// (Ergonomics 35(3), 1992) model the thumb CMC's place the same way (along the hand from the
/// wrist in hand lengths, across from the third metacarpal's axis in hand breadths) from
/// radiographs; their coefficients are to be checked against these before they are trusted.
pub const THUMB_CMC_IN_PALM: [f32; 3] = [0.256, 0.351, 0.064];

/// The thumb CMC from the wrist and the index, middle and little finger MCPs
/// ([`THUMB_CMC_IN_PALM`]); `None` for a degenerate palm.
#[must_use]
pub fn thumb_cmc_from_palm(
    wrist: Vec3,
    index: Vec3,
    middle: Vec3,
    little: Vec3,
    side: limbrig_template::Side,
) -> Option<Vec3> {
    let span = wrist.distance(middle);
    let x = (middle - wrist).try_normalize()?;
    let across = index - little;
    let width = across.length();
    let y = (across - x * across.dot(x)).try_normalize()?;
    if span < 0.02 || width < 0.01 {
        return None;
    }
    // x cross radial points out of the back of a right hand; a left hand is its mirror image.
    let palmar = match side {
        limbrig_template::Side::Right => -x.cross(y),
        limbrig_template::Side::Left => x.cross(y),
    };
    let [a, b, c] = THUMB_CMC_IN_PALM;
    let p = wrist + x * (a * span) + y * (b * width) + palmar * (c * width);
    p.is_finite().then_some(p)
}

/// The thumb's rays bend in one plane: its MCP and IP are hinges with near-parallel flexion
/// axes (the thumb's turn happens at the CMC), so the CMC, MCP, IP and tip lie in one plane
/// (the simulator's thumb exactly so: one flexion axis down the chain). A missing thumb MCP
/// (`mcp`, placed by the scan's swing of the metacarpal about `cmc`) is turned about the CMC
/// into the plane through the CMC and the measured IP and tip, its metacarpal length kept. The
/// scan's swing fits the thenar's surface, which fixes the bone's direction poorly across the
/// thumb: on healthy left medium s511 the swung MCP was 8.9 mm out of that plane and 9.3 mm off
/// the truth (thumb MCP flexion +17 deg). The scan's search poses through this, so it swings
/// the metacarpal within the plane: 4.1 mm (-9.7 deg; the thenar still picks the angle in the
/// plane). Turning the search's free answer into the plane afterwards gave 1.6 mm (+1.5 deg),
/// but the search and the final pose share this function. Unchanged when the
/// thumb is nearly straight (the CMC, IP and tip within [`THUMB_PLANE_MIN_SIN`] of a line: no
/// plane) or the MCP lies on the plane's normal through the CMC.
#[must_use]
pub fn thumb_mcp_in_bend_plane(cmc: Vec3, mcp: Vec3, ip: Vec3, tip: Vec3) -> Vec3 {
    let (a, b) = (ip - cmc, tip - ip);
    let n = a.cross(b);
    if n.length() < THUMB_PLANE_MIN_SIN * a.length() * b.length() {
        return mcp;
    }
    let n = n.normalize();
    let d = mcp - cmc;
    let Some(in_plane) = (d - n * d.dot(n)).try_normalize() else {
        return mcp;
    };
    let p = cmc + in_plane * d.length();
    if p.is_finite() { p } else { mcp }
}

/// See [`thumb_mcp_in_bend_plane`]: the sine of the smallest CMC -> IP -> tip bend that makes a
/// plane (5 degrees; the simulator's healthy thumbs bend 15-20, a stroke thumb more; the
/// landmarks' 1-2 mm across a 25 mm distal phalanx tilt the plane less than the bend then).
pub const THUMB_PLANE_MIN_SIN: f32 = 0.087;

/// A missing thumb tip's distal phalanx (IP to the tip keypoint, the tip's centre) over the
/// measured proximal one (MCP to IP): hands 0.7-1.0 (register's provisional tip,
/// `fingers::DISTAL_OVER_MIDDLE`, takes the same 0.8), the simulator's thumb 0.84. The template's
/// own thumb is 0.5 (19 mm against 38): a tip placed by it left sports-injury right large s303's
/// thumb 10.7 mm short.
pub const THUMB_DISTAL_OVER_PROXIMAL: f32 = 0.8;

/// The table's length of digit `f`'s (0 thumb .. 4 little) phalanx `j`, mm, in Buryanov &
/// Kotiuk's table ([`BK_FINGER_MM`], [`BK_THUMB_MM`]): the distal one with its pulp
/// ([`BK_PULP_MM`], [`BK_THUMB_PULP_MM`]), to the tip's centre.
fn table_phalanx_mm(f: usize, j: usize) -> f32 {
    match (f, j) {
        (0, 2) => BK_THUMB_MM[2] + BK_THUMB_PULP_MM,
        (0, _) => BK_THUMB_MM[j],
        (_, 2) => BK_FINGER_MM[f - 1][3] + BK_PULP_MM[f - 1],
        _ => BK_FINGER_MM[f - 1][j + 1],
    }
}

/// Finger `f`'s (1 index .. 4 little) phalanx `j` (1 middle, 2 distal with its pulp, to the
/// tip's centre) over its proximal phalanx, in the table ([`table_phalanx_mm`]): a missing
/// DIP's or tip's phalanx from the measured proximal one. The simulator's fingers follow the
/// table's phalanges within 1 mm.
#[must_use]
pub fn finger_phalanx_over_proximal(f: usize, j: usize) -> f32 {
    table_phalanx_mm(f, j) / table_phalanx_mm(f, 0)
}

/// The keypoints the hand's rigid fit uses: the wrist (always: measured or found on the scan)
/// and the measured thumb CMC and MCPs; when those are fewer than three, the measured PIPs and
/// the thumb's MCP too (registration can miss every MCP and still see the PIPs: sports-injury
/// left large seed 6 has the wrist and all four PIPs but no MCP, and the palm's search on the
/// scan then put the little finger's MCP 94 mm off and folded the hand).
#[must_use]
pub fn palm_keypoints(keypoints: &[Option<Vec3>; KEYPOINT_COUNT]) -> Vec<usize> {
    let mut k: Vec<usize> = std::iter::once(0)
        .chain(
            [1usize, 5, 9, 13, 17]
                .into_iter()
                .filter(|&k| keypoints[k].is_some()),
        )
        .collect();
    if k.len() < 3 {
        k.extend(
            [2usize, 6, 10, 14, 18]
                .into_iter()
                .filter(|&k| keypoints[k].is_some()),
        );
    }
    k
}

/// The factors that give the shaped template's fingers a hand's proportions where no finger
/// keypoint is measured (the stroke fist): each finger's phalanges take the lengths of
/// [`BK_FINGER_MM`] (the distal one to the tip's centre: the distal phalanx plus its pulp,
/// [`BK_PULP_MM`]; the DIP's centre lies about a head's radius proximal of the phalanx's base
/// and the tip's centre about a tip radius inside the pulp's end, which nearly cancel), scaled
/// by the template's palm (the sum of its four metacarpals against the table's). MakeHuman's
/// fingers are short for their palm: its metacarpals are 1.00-1.07 of the table's, its
/// proximal phalanges 0.63-0.71 (index 25.2 mm against 39.8), so a fist kept at the template's
/// lengths lay 15-18 mm short of the scan's and under-curled to fill it. The thumb takes
/// [`BK_THUMB_MM`] the same way (round 8): its metacarpal from the CMC that [`pose`] then
/// places by [`thumb_cmc_from_palm`] on the posed knuckles (the template's own CMC is 10-15 mm
/// distal of a hand's; MakeHuman's metacarpal is 26 mm, the table's 46, the simulator's 44),
/// the metacarpal's factor applying to the template's metacarpal length whatever its base. On
/// the stroke fists the thumb was 16-28 mm short with the template's lengths. (Round 7 tried
/// the lengths without moving the CMC: the fit sim test's stroke right seed 5 went 1.73 ->
/// 1.90 mm where the scan has no point; both together, with the thumb search's new
/// parametrisation, 1.50 -> 1.38.)
/// With the palm's length `palm_length` (wrist -> middle MCP, metres; see
/// `PoseOverrides::palm_length`) the table is scaled by it against the table's own palm (its
/// middle metacarpal plus the capitate, [`palm_mm`]) instead.
#[must_use]
pub fn anatomical_digit_scales(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    palm_length: Option<f32>,
) -> [[f32; 3]; 5] {
    let rest = Rest { arm, shape };
    let len = |b: usize| rest.head(b).distance(rest.tail(b));
    let palm: f32 = rig.metacarpal.iter().map(|&b| len(b)).sum();
    let table: f32 = BK_FINGER_MM.iter().map(|r| r[0]).sum();
    let k = palm_length.map_or(palm / (table * 1e-3), |l| l / (palm_mm() * 1e-3));
    let tips = tip_geometry(arm, rig, shape);
    let mut scales = [[1.0f32; 3]; 5];
    for (f, row) in scales.iter_mut().enumerate() {
        for (j, s) in row.iter_mut().enumerate() {
            let b = rig.digit[f][j];
            let l = match (j, tips[f]) {
                (2, Some(g)) => rest.head(b).distance(g.centre),
                (2, None) => continue,
                _ => len(b),
            };
            if l > 1e-4 {
                *s = (k * table_phalanx_mm(f, j) * 1e-3 / l).clamp(0.5, 2.0);
            }
        }
    }
    scales
}

/// What the scan decided where keypoints are missing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseOverrides {
    /// Wrist joint centre found on the scan.
    pub wrist: Option<Vec3>,
    /// The hand's rotation found on the scan.
    pub hand_rotation: Option<Quat>,
    /// Per digit and phalanx: rotation relative to the parent found on the scan.
    pub digit_rotations: [[Option<Quat>; 3]; 5],
    /// Leave a missing thumb MCP where the scan's swing puts it, out of the thumb's bend plane
    /// ([`thumb_mcp_in_bend_plane`]): set only while the swing itself is searched, so the search
    /// scores the metacarpal against the thenar's surface alone and the plane is applied to its
    /// answer (searched inside the plane, the swing's angle in the plane came from the thenar and
    /// left healthy left medium s511's thumb MCP flexion -9.7 deg off; swung freely, then turned
    /// into the plane, +0.9 deg).
    pub thumb_mcp_off_plane: bool,
    /// Per digit and phalanx: the factor on the template's length where the phalanx's distal
    /// keypoint is missing (`None`: the template's lengths); see [`anatomical_digit_scales`].
    pub digit_scales: Option<[[f32; 3]; 5]>,
    /// The palm's length (wrist -> middle MCP, metres) where the hand was searched from the scan
    /// alone (`None`: the shaped template's): the hand bone stretched along the palm by its
    /// factor on the shaped template's (the fingers' lengths are [`Self::digit_scales`]'); set
    /// from the fist's breadth on the scan (`icp`'s blob search).
    pub palm_length: Option<f32>,
}

/// The map of a bone whose rest segment `rh -> rt` goes onto `head -> tail`: its parent's
/// rotation `r_parent`, swung onto the new direction, stretched to the new length.
fn stretch_onto(r_parent: Quat, rh: Vec3, rt: Vec3, head: Vec3, tail: Vec3) -> BoneMap {
    let rest = rt - rh;
    let len = rest.length().max(1e-6);
    let axis = rest / len;
    let to = tail - head;
    let rotation = if to.length() > 1e-6 {
        (Quat::from_rotation_arc(r_parent * axis, to.normalize()) * r_parent).normalize()
    } else {
        r_parent
    };
    BoneMap {
        rotation,
        rest_head: rh,
        head,
        stretch: BoneMap::axial(axis, (to.length() / len).clamp(0.3, 3.0)),
    }
}

/// Linear blend skinning: each rest vertex mapped by its bones' maps, weighted.
#[must_use]
pub fn skin(arm: &TemplateArm, pose: &Pose, rest: &[Vec3]) -> Vec<Vec3> {
    rest.iter()
        .zip(arm.joints().iter().zip(arm.weights()))
        .map(|(&p, (j, w))| skin_one(pose, p, j, w))
        .collect()
}

/// [`skin`] of the vertices `only` (indices into `rest`), the same arithmetic; every other
/// entry of the result is zero. For the searches, which score a region of the mesh.
#[must_use]
pub fn skin_some(arm: &TemplateArm, pose: &Pose, rest: &[Vec3], only: &[u32]) -> Vec<Vec3> {
    let mut out = vec![Vec3::ZERO; rest.len()];
    let (joints, weights) = (arm.joints(), arm.weights());
    for &v in only {
        let v = v as usize;
        out[v] = skin_one(pose, rest[v], &joints[v], &weights[v]);
    }
    out
}

/// One vertex's linear blend.
fn skin_one(pose: &Pose, p: Vec3, j: &[u8; 4], w: &[f32; 4]) -> Vec3 {
    let mut out = Vec3::ZERO;
    for k in 0..4 {
        if w[k] > 0.0 {
            out += w[k] * pose.bones[usize::from(j[k])].apply(p);
        }
    }
    out
}

/// The blended linear part `sum_k w_k R_k S_k` per vertex (the derivative of [`skin`] in the rest
/// positions).
#[must_use]
pub fn skin_linear(arm: &TemplateArm, pose: &Pose) -> Vec<Mat3> {
    let lin: Vec<Mat3> = pose.bones.iter().map(BoneMap::linear).collect();
    arm.joints()
        .iter()
        .zip(arm.weights())
        .map(|(j, w)| {
            let mut m = Mat3::ZERO;
            for k in 0..4 {
                if w[k] > 0.0 {
                    m += w[k] * lin[usize::from(j[k])];
                }
            }
            m
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn template() -> (TemplateArm, Rig, Shape) {
        let arm = limbrig_template::builtin(limbrig_template::Side::Right).unwrap();
        let rig = Rig::new(&arm).unwrap();
        let shape = arm.default_shape();
        (arm, rig, shape)
    }

    #[test]
    fn the_template_tip_centre_is_a_tip_radius_inside_the_skin() {
        let (arm, rig, shape) = template();
        for (f, g) in tip_geometry(&arm, &rig, &shape).iter().enumerate() {
            let g = g.unwrap();
            // MakeHuman's tip cube sits at the skin's end (measured -0.6..1.8 mm): a keypoint
            // of the simulator's (and the lifting's) convention is not there.
            assert!(g.template_tip_depth.abs() < 2.5e-3, "digit {f}: {g:?}");
            // A fingertip's radius, and the centre that far inside the end.
            assert!((4e-3..8e-3).contains(&g.radius), "digit {f}: {g:?}");
            assert!(
                (g.centre_depth - g.radius).abs() < 0.5e-3,
                "digit {f}: {g:?}"
            );
        }
    }

    /// Tips measured at the centres of the tips' rounding (the simulator's convention): the
    /// posed fingers go on past them by about a tip radius. (With the tips mapped onto
    /// MakeHuman's joint cubes, as before, the thumb ended 1.6 mm past its keypoint.)
    #[test]
    fn a_posed_finger_goes_on_past_its_tip_keypoint_by_the_tip_radius() {
        let (arm, rig, shape) = template();
        let tips = tip_geometry(&arm, &rig, &shape);
        let rest = Rest {
            arm: &arm,
            shape: &shape,
        };
        // The template's own joints, the fingers 10 % longer (each phalanx stretches).
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] = std::array::from_fn(|k| Some(rest.kp(k)));
        for f in 0..5 {
            let base = rest.kp(digit_keypoint(f, 0));
            for j in 1..4 {
                let p = if j == 3 {
                    tips[f].unwrap().centre
                } else {
                    rest.kp(digit_keypoint(f, j))
                };
                kp[digit_keypoint(f, j)] = Some(base + (p - base) * 1.1);
            }
        }
        let p = pose(&arm, &rig, &shape, &kp, &PoseOverrides::default()).unwrap();
        let posed = skin(&arm, &p, &shape.positions);
        for f in 0..5 {
            let (dip, tip) = (
                kp[digit_keypoint(f, 2)].unwrap(),
                kp[digit_keypoint(f, 3)].unwrap(),
            );
            let a = (tip - dip).normalize();
            let past = rig.tip_triangles[f]
                .iter()
                .flat_map(|&t| arm.triangles()[t as usize])
                .map(|v| (posed[v as usize] - tip).dot(a))
                .fold(f32::MIN, f32::max);
            let r = tips[f].unwrap().radius;
            assert!(
                (0.8 * r..1.5 * r).contains(&past),
                "digit {f}: the skin ends {:.1} mm past the tip keypoint, radius {:.1} mm",
                past * 1e3,
                r * 1e3
            );
            assert!(p.joints[rig.digit[f][2]].1.distance(tip) < 1e-6);
        }
    }

    /// The template's palm against the table's (the sum of the four metacarpals): the factor
    /// [`anatomical_digit_scales`] scales the table by when no palm length is given.
    fn template_palm_factor(rest: &Rest, rig: &Rig) -> f32 {
        let palm: f32 = rig
            .metacarpal
            .iter()
            .map(|&b| rest.head(b).distance(rest.tail(b)))
            .sum();
        palm * 1e3 / BK_FINGER_MM.iter().map(|r| r[0]).sum::<f32>()
    }

    /// With no finger keypoint, the anatomical factors give each posed finger the table's
    /// phalanx lengths scaled by the palm (the template's metacarpals against the table's); a
    /// measured keypoint still wins, and without the factors the template's lengths stay.
    #[test]
    fn a_fist_without_finger_keypoints_gets_a_hands_finger_lengths() {
        let (arm, rig, shape) = template();
        let rest = Rest {
            arm: &arm,
            shape: &shape,
        };
        let scales = anatomical_digit_scales(&arm, &rig, &shape, None);
        let k = template_palm_factor(&rest, &rig);
        // The hand's joints measured, the fingers' PIP, DIP and tip missing; the middle
        // finger's DIP measured where the template has it.
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] = std::array::from_fn(|k| Some(rest.kp(k)));
        for f in 1..5 {
            for j in 1..4 {
                kp[digit_keypoint(f, j)] = None;
            }
        }
        kp[digit_keypoint(2, 2)] = Some(rest.kp(digit_keypoint(2, 2)));
        let o = PoseOverrides {
            digit_scales: Some(scales),
            ..PoseOverrides::default()
        };
        let p = pose(&arm, &rig, &shape, &kp, &o).unwrap();
        let plain = pose(&arm, &rig, &shape, &kp, &PoseOverrides::default()).unwrap();
        let seg = |p: &Pose, f: usize, j: usize| {
            p.keypoints[digit_keypoint(f, j)].distance(p.keypoints[digit_keypoint(f, j + 1)]) * 1e3
        };
        for f in [1, 3, 4] {
            for j in 0..3 {
                let want = k * if j == 2 {
                    BK_FINGER_MM[f - 1][3] + BK_PULP_MM[f - 1]
                } else {
                    BK_FINGER_MM[f - 1][j + 1]
                };
                assert!(
                    (seg(&p, f, j) - want).abs() < 0.05,
                    "finger {f} phalanx {j}: {:.2} mm, the table's {want:.2}",
                    seg(&p, f, j)
                );
            }
        }
        // The index's proximal phalanx: the template's 25 mm, a hand's 40 or so.
        assert!(seg(&plain, 1, 0) < 27.0 && seg(&p, 1, 0) > 39.0);
        // The measured DIP stays where it is measured.
        assert!(p.keypoints[digit_keypoint(2, 2)].distance(rest.kp(digit_keypoint(2, 2))) < 1e-6);
        // The thumb, measured, keeps its measured joints.
        for j in 0..3 {
            assert!((seg(&p, 0, j) - seg(&plain, 0, j)).abs() < 1e-3);
        }
    }

    /// With nothing of the hand measured (the fist), the factors give the thumb the table's
    /// lengths scaled by the palm and its CMC comes from the rule on the posed knuckles; without
    /// them the template's CMC and lengths stay.
    #[test]
    fn a_fist_without_thumb_keypoints_gets_a_hands_thumb() {
        let (arm, rig, shape) = template();
        let rest = Rest {
            arm: &arm,
            shape: &shape,
        };
        let scales = anatomical_digit_scales(&arm, &rig, &shape, None);
        let k = template_palm_factor(&rest, &rig);
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] = [None; KEYPOINT_COUNT];
        for i in [0, ELBOW, ARM_START] {
            kp[i] = Some(rest.kp(i));
        }
        let o = PoseOverrides {
            digit_scales: Some(scales),
            ..PoseOverrides::default()
        };
        let p = pose(&arm, &rig, &shape, &kp, &o).unwrap();
        let plain = pose(&arm, &rig, &shape, &kp, &PoseOverrides::default()).unwrap();
        let q = &p.keypoints;
        let rule = thumb_cmc_from_palm(q[0], q[5], q[9], q[17], arm.side()).unwrap();
        assert!(
            q[1].distance(rule) < 1e-5,
            "CMC {:?} vs the rule's {rule:?}",
            q[1]
        );
        // The template's own CMC lies well distal of the rule's.
        assert!(plain.keypoints[1].distance(rule) > 0.005);
        let seg = |p: &Pose, j: usize| p.keypoints[1 + j].distance(p.keypoints[2 + j]) * 1e3;
        for (j, &bone) in BK_THUMB_MM.iter().enumerate() {
            let want = k * if j == 2 {
                bone + BK_THUMB_PULP_MM
            } else {
                bone
            };
            assert!(
                (seg(&p, j) - want).abs() < 0.05,
                "thumb phalanx {j}: {:.2} mm, the table's {want:.2}",
                seg(&p, j)
            );
        }
        // MakeHuman's thumb metacarpal: 26 mm; a hand's 44-48.
        assert!(seg(&plain, 0) < 30.0 && seg(&p, 0) > 44.0);
    }

    /// A hand that is the template's palm turned, moved and 8 % larger, with its thumb CMC and
    /// ring MCP missing: both are derived exactly where that map puts the template's, and the
    /// pose marks them derived; with one MCP measured nothing is derived.
    #[test]
    fn missing_palm_joints_come_from_the_measured_knuckles_and_wrist() {
        let (arm, rig, shape) = template();
        let rest = Rest {
            arm: &arm,
            shape: &shape,
        };
        let q = Quat::from_axis_angle(Vec3::new(0.3, -0.5, 0.8).normalize(), 0.6);
        let map = |p: Vec3| q * (p * 1.08) + Vec3::new(0.02, -0.01, 0.05);
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] = std::array::from_fn(|k| Some(map(rest.kp(k))));
        kp[1] = None;
        kp[13] = None;
        let d = derive_palm_joints(&rest, &kp, map(rest.kp(0)));
        let got = d[13].unwrap();
        assert!(
            got.distance(map(rest.kp(13))) < 1e-4,
            "{got} vs {}",
            map(rest.kp(13))
        );
        let cmc = thumb_cmc_from_palm(
            map(rest.kp(0)),
            map(rest.kp(5)),
            map(rest.kp(9)),
            map(rest.kp(17)),
            limbrig_template::Side::Right,
        )
        .unwrap();
        assert!(d[1].unwrap().distance(cmc) < 1e-6);
        assert!(
            d.iter()
                .enumerate()
                .all(|(k, p)| p.is_none() || [1, 13].contains(&k))
        );
        let posed = pose(&arm, &rig, &shape, &kp, &PoseOverrides::default()).unwrap();
        assert_eq!(posed.sources[1], KeypointUse::Derived);
        assert_eq!(posed.sources[13], KeypointUse::Derived);
        assert!(posed.keypoints[13].distance(map(rest.kp(13))) < 1e-4);
        assert!(posed.keypoints[1].distance(cmc) < 1e-4);
        // One knuckle (and the wrist) cannot place a palm.
        for k in [9, 17] {
            kp[k] = None;
        }
        assert!(
            derive_palm_joints(&rest, &kp, map(rest.kp(0)))
                .iter()
                .all(Option::is_none)
        );
    }

    /// The simulator's own hands (hw-sim's skeleton of every preset and size, right and
    /// mirrored left, as the truth writes them): the CMC from the true wrist and knuckles lies
    /// within 0.5 mm of the true CMC (0.03-0.07 mm: the sizes' palm-to-breadth ratios differ a
    /// little); the old figures (0.25, 0.40, 0.06) were 2.5-3.0 mm off radially on every one;
    /// the mirror image as a left hand gives the mirror image; a degenerate palm gives nothing.
    #[test]
    fn the_thumb_cmc_from_the_palm_lands_on_the_simulated_hands() {
        use limbrig_sim::patient::{BodySize, PatientParams, Preset, Side as SimSide, Skeleton};
        use limbrig_template::Side;
        let mirror = |p: Vec3| Vec3::new(p.x, -p.y, p.z);
        for preset in [Preset::Healthy, Preset::SportsInjury, Preset::Stroke] {
            for size in [BodySize::Small, BodySize::Medium, BodySize::Large] {
                let params = PatientParams::preset(preset, size, SimSide::Right);
                let k = Skeleton::new(&params).keypoints;
                let right = thumb_cmc_from_palm(k[0], k[5], k[9], k[17], Side::Right).unwrap();
                let off = right.distance(k[1]);
                assert!(off < 0.0005, "{preset:?} {size:?}: {:.2} mm", off * 1e3);
                let left = thumb_cmc_from_palm(
                    mirror(k[0]),
                    mirror(k[5]),
                    mirror(k[9]),
                    mirror(k[17]),
                    Side::Left,
                )
                .unwrap();
                assert!(left.distance(mirror(right)) < 1e-6, "{left} vs {right}");
                assert!(left.distance(mirror(k[1])) < 0.0005);
            }
        }
        let k = Skeleton::new(&PatientParams::preset(
            Preset::Healthy,
            BodySize::Medium,
            SimSide::Right,
        ))
        .keypoints;
        assert!(thumb_cmc_from_palm(k[0], k[5], k[0], k[17], Side::Right).is_none());
        assert!(thumb_cmc_from_palm(k[0], k[5], k[9], k[5], Side::Right).is_none());
    }

    /// A measured finger whose DIP and tip the network missed (the middle finger, its MCP
    /// and PIP measured 10 % longer than the template's): its middle and distal phalanges take
    /// the table's proportion to the measured proximal one, not the template's lengths; a
    /// finger with its DIP measured keeps it.
    #[test]
    fn a_missing_dip_and_tip_take_the_tables_proportion_to_the_proximal_phalanx() {
        let (arm, rig, shape) = template();
        let rest = Rest {
            arm: &arm,
            shape: &shape,
        };
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] = std::array::from_fn(|k| Some(rest.kp(k)));
        let (mcp, pip) = (rest.kp(digit_keypoint(2, 0)), rest.kp(digit_keypoint(2, 1)));
        let pip = mcp + (pip - mcp) * 1.1;
        kp[digit_keypoint(2, 1)] = Some(pip);
        kp[digit_keypoint(2, 2)] = None;
        kp[digit_keypoint(2, 3)] = None;
        let p = pose(&arm, &rig, &shape, &kp, &PoseOverrides::default()).unwrap();
        let k = &p.keypoints;
        let prox = mcp.distance(pip);
        let middle = k[digit_keypoint(2, 1)].distance(k[digit_keypoint(2, 2)]);
        let distal = k[digit_keypoint(2, 2)].distance(k[digit_keypoint(2, 3)]);
        // The table's middle finger: 44.6 / 26.3 / 17.4 + 4.0 mm.
        assert!(
            (middle / prox - 26.3 / 44.6).abs() < 1e-3,
            "{}",
            middle / prox
        );
        assert!(
            (distal / prox - 21.4 / 44.6).abs() < 1e-3,
            "{}",
            distal / prox
        );
        // The template's own proportion is not the table's (so the figures above are the
        // rule's, not the template's lengths).
        let own = rest
            .kp(digit_keypoint(2, 1))
            .distance(rest.kp(digit_keypoint(2, 2)));
        assert!((own / (prox / 1.1) - 26.3 / 44.6).abs() > 0.05, "{own}");
        // The index, all measured, is where its keypoints are.
        for j in 1..4 {
            let i = digit_keypoint(1, j);
            assert!(k[i].distance(kp[i].unwrap()) < 1e-6);
        }
    }

    /// A thumb bent in one plane (the simulator's way): an MCP swung 12 degrees out of the
    /// plane comes back onto the truth, its metacarpal's length kept; a straight thumb (no
    /// plane) and an MCP on the plane's normal are left alone.
    #[test]
    fn a_missing_thumb_mcp_turns_into_the_thumbs_bend_plane() {
        let v = |x: f32, y: f32, z: f32| Vec3::new(x, y, z);
        let cmc = v(0.0, 0.0, 0.0);
        let bend = |deg: f32| Quat::from_rotation_z(deg.to_radians());
        let mcp = v(0.044, 0.0, 0.0);
        let ip = mcp + bend(12.0) * v(0.031, 0.0, 0.0);
        let tip = ip + bend(24.0) * v(0.026, 0.0, 0.0);
        let off = Quat::from_axis_angle(v(0.0, 1.0, 0.0), 12f32.to_radians()) * mcp;
        assert!(off.distance(mcp) > 0.009);
        let back = thumb_mcp_in_bend_plane(cmc, off, ip, tip);
        assert!(back.distance(mcp) < 1e-5, "{back} vs {mcp}");
        assert!((back.length() - off.length()).abs() < 1e-6);
        let straight_tip = ip + (ip - cmc).normalize() * 0.026;
        assert_eq!(thumb_mcp_in_bend_plane(cmc, off, ip, straight_tip), off);
        let normal = v(0.0, 0.0, 0.044);
        assert_eq!(thumb_mcp_in_bend_plane(cmc, normal, ip, tip), normal);
    }
}
