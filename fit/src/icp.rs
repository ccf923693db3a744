//! What the scan says where keypoints are missing: the wrist, the hand's rotation and each
//! phalanx's, found by fitting the posed template's bone regions to the scan points.
//!
//! - Wrist (missing, as in the stroke fist whose hand the landmark network does not find): the
//!   forearm's axis is the main axis of the scan points beyond the elbow; the wrist's distance
//!   along it is the one whose posed forearm and palm fit the scan best (a 1-D search, each
//!   candidate with its best hand rotation).
//! - Hand rotation (fewer than four of the wrist, CMC and MCPs measured): a coarse search over
//!   wrist flexion and deviation, then rotation-only ICP of the palm's vertices about the wrist.
//! - A phalanx whose distal keypoint is missing: a coarse search over its flexion about the
//!   hand's radial axis, then rotation-only ICP of its own vertices about its proximal joint,
//!   proximal to distal so each child starts from its parent's answer.
//!
//! Correspondences are the fit's own (nearest scan point within a gate, normal-compatible);
//! an unmatched vertex costs the gate squared, so a region pushed off the scan scores badly.

use glam::{Mat3, Quat, Vec3};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT};
use limbrig_template::{Shape, TemplateArm};

use crate::pose::{self, PoseOverrides, Rig, digit_keypoint};
use crate::scan::ScanIndex;

/// Correspondence gate of the searches, metres.
const GATE: f32 = 0.008;

/// Vertices whose skin weight on `bones` sums to more than a half.
fn region(arm: &TemplateArm, bones: &[usize]) -> Vec<usize> {
    arm.joints()
        .iter()
        .zip(arm.weights())
        .enumerate()
        .filter(|(_, (j, w))| {
            (0..4)
                .filter(|&k| bones.contains(&usize::from(j[k])))
                .map(|k| w[k])
                .sum::<f32>()
                > 0.5
        })
        .map(|(v, _)| v)
        .collect()
}

/// Sum of clamped squared point-to-plane residuals of `verts` (and the matches).
fn residual(
    posed: &[Vec3],
    normals: &[Vec3],
    verts: &[usize],
    scan: &ScanIndex,
) -> (f32, Vec<(usize, Vec3, Vec3)>) {
    let mut sum = 0.0;
    let mut matches = Vec::with_capacity(verts.len());
    for &v in verts {
        match scan.nearest_compatible(posed[v], normals[v], GATE, 0.3) {
            Some(t) => {
                let r = t.normal.dot(posed[v] - t.point);
                sum += r * r;
                matches.push((v, t.point, t.normal));
            }
            None => sum += GATE * GATE,
        }
    }
    (sum / verts.len().max(1) as f32, matches)
}

/// Rotation-only Gauss-Newton step about `pivot` for the matches: the small rotation vector.
fn rotation_step(posed: &[Vec3], pivot: Vec3, matches: &[(usize, Vec3, Vec3)]) -> Vec3 {
    let mut a = Mat3::ZERO;
    let mut b = Vec3::ZERO;
    for &(v, q, n) in matches {
        let j = (posed[v] - pivot).cross(n);
        let r = n.dot(posed[v] - q);
        a += Mat3::from_cols(j * j.x, j * j.y, j * j.z);
        b -= j * r;
    }
    a += Mat3::IDENTITY * 1e-8;
    if a.determinant().abs() < 1e-18 {
        return Vec3::ZERO;
    }
    let w = a.inverse() * b;
    // Small steps only: the linearisation holds for a few degrees.
    let max = 0.2;
    if w.length() > max {
        w * (max / w.length())
    } else {
        w
    }
}

/// Pose, skin, normals.
fn posed(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    o: &PoseOverrides,
) -> Option<(pose::Pose, Vec<Vec3>, Vec<Vec3>)> {
    let p = pose::pose(arm, rig, shape, kp, o).ok()?;
    let x = pose::skin(arm, &p, &shape.positions);
    let n = crate::surface::vertex_normals(&x, arm.triangles());
    Some((p, x, n))
}

/// The forearm's centre line from the scan: a point on it and its direction (away from the
/// elbow). First guess: toward the centroid of the points 80-170 mm from the elbow on the side
/// away from the arm start; then three times the main axis of the points 50-170 mm along the
/// current line and within 60 mm of it (a cut by the arm start's side alone would drop the top
/// of the forearm near a flexed elbow and tilt the axis).
fn forearm_line(scan: &ScanIndex, elbow: Vec3, arm_start: Vec3) -> Option<(Vec3, Vec3)> {
    let up = (arm_start - elbow).normalize_or_zero();
    let first: Vec<Vec3> = scan
        .points()
        .iter()
        .filter(|p| {
            let d = **p - elbow;
            (0.08..0.17).contains(&d.length()) && d.dot(up) < 0.0
        })
        .copied()
        .collect();
    if first.len() < 100 {
        return None;
    }
    let mut c = first.iter().sum::<Vec3>() / first.len() as f32;
    let mut axis = (c - elbow).normalize_or_zero();
    for _ in 0..3 {
        let pts: Vec<Vec3> = scan
            .points()
            .iter()
            .filter(|p| {
                let d = **p - elbow;
                let t = d.dot(axis);
                let r = (d - axis * t).length();
                (0.05..0.17).contains(&t) && r < 0.06
            })
            .copied()
            .collect();
        if pts.len() < 100 {
            return None;
        }
        // A line through the centroids of 20 mm slices (the forearm is nearly as wide as a
        // 120 mm piece of it is long, so the points' own main axis is unreliable).
        let mut cents = Vec::new();
        for k in 0..6 {
            let (lo, hi) = (0.05 + 0.02 * k as f32, 0.07 + 0.02 * k as f32);
            let slice: Vec<Vec3> = pts
                .iter()
                .filter(|p| (lo..hi).contains(&(**p - elbow).dot(axis)))
                .copied()
                .collect();
            if slice.len() > 20 {
                cents.push(slice.iter().sum::<Vec3>() / slice.len() as f32);
            }
        }
        if cents.len() < 3 {
            return None;
        }
        c = cents.iter().sum::<Vec3>() / cents.len() as f32;
        let mut m = Mat3::ZERO;
        for p in &cents {
            let d = *p - c;
            m += Mat3::from_cols(d * d.x, d * d.y, d * d.z);
        }
        let mut v = axis;
        for _ in 0..60 {
            v = (m * v).normalize_or(v);
        }
        axis = if v.dot(axis) < 0.0 { -v } else { v };
    }
    Some((c, axis))
}

/// The hand rotation that fits the palm best, starting from the pose's own and searching
/// wrist flexion/deviation, then ICP. Returns (rotation, residual).
fn fit_hand(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    base: &PoseOverrides,
    palm: &[usize],
    scan: &ScanIndex,
    coarse: bool,
    start: Option<Quat>,
) -> Option<(Quat, f32)> {
    let mut o = base.clone();
    o.hand_rotation = None;
    let (p0, x0, _) = posed(arm, rig, shape, kp, &o)?;
    let r0 = p0.bones[rig.wrist].rotation;
    let w = p0.keypoints[0];
    // The hand's radial axis (index MCP side) and its dorsal normal, posed.
    let radial = (x0[nearest_vertex(&x0, p0.keypoints[5])]
        - x0[nearest_vertex(&x0, p0.keypoints[17])])
    .normalize_or(Vec3::X);
    let distal = (p0.keypoints[9] - w).normalize_or(Vec3::Y);
    let normal = distal.cross(radial).normalize_or(Vec3::Z);
    let mut best: Option<(Quat, f32)> = None;
    let angles: &[f32] = if coarse {
        &[-40.0, -20.0, 0.0, 20.0, 40.0, 60.0, 80.0]
    } else {
        &[0.0]
    };
    let devs: &[f32] = if coarse { &[-20.0, 0.0, 20.0] } else { &[0.0] };
    // Pronation: the template's hand may face another way than the patient's.
    let forearm = (w - p0.keypoints[ELBOW]).normalize_or(Vec3::X);
    let twists: &[f32] = if coarse {
        &[0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    } else {
        &[0.0]
    };
    let r0 = start.unwrap_or(r0);
    for &t in twists {
        let rt = Quat::from_axis_angle(forearm, t.to_radians());
        let (radial, normal) = (rt * radial, rt * normal);
        for &a in angles {
            for &d in devs {
                let q = Quat::from_axis_angle(normal, d.to_radians())
                    * Quat::from_axis_angle(radial, a.to_radians())
                    * rt
                    * r0;
                o.hand_rotation = Some(q);
                let (_, x, n) = posed(arm, rig, shape, kp, &o)?;
                let (r, _) = residual(&x, &n, palm, scan);
                if best.is_none_or(|b| r < b.1) {
                    best = Some((q, r));
                }
            }
        }
    }
    let (mut q, mut r) = best?;
    for _ in 0..8 {
        o.hand_rotation = Some(q);
        let (_, x, n) = posed(arm, rig, shape, kp, &o)?;
        let (res, m) = residual(&x, &n, palm, scan);
        r = res;
        if m.len() < 10 {
            break;
        }
        let step = rotation_step(&x, w, &m);
        if step.length() < 1e-4 {
            break;
        }
        q = (Quat::from_scaled_axis(step) * q).normalize();
    }
    Some((q, r))
}

fn nearest_vertex(x: &[Vec3], p: Vec3) -> usize {
    (0..x.len())
        .min_by(|&a, &b| {
            x[a].distance_squared(p)
                .total_cmp(&x[b].distance_squared(p))
        })
        .unwrap_or(0)
}

/// Poses for the bones whose keypoints are missing, found on the scan (see the module docs).
#[must_use]
pub fn overrides(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
) -> PoseOverrides {
    let mut o = PoseOverrides::default();
    let (Some(elbow), Some(arm_start)) = (keypoints[ELBOW], keypoints[ARM_START]) else {
        return o;
    };
    let palm_bones: Vec<usize> = std::iter::once(rig.wrist).chain(rig.metacarpal).collect();
    let palm = region(arm, &palm_bones);
    let forearm = region(arm, &rig.lower);
    let palm_measured = pose::palm_keypoints(keypoints).len();
    if keypoints[0].is_none() {
        let Some((centre, axis)) = forearm_line(scan, elbow, arm_start) else {
            return o;
        };
        if let Some(w) = wrist_from_knuckles(arm, shape, keypoints, centre, axis) {
            // The measured knuckles fix the wrist (the template's palm, as shaped, measured
            // back along the forearm's line); the palm's rigid fit then places the hand when
            // it has three points, else the scan's search turns it.
            o.wrist = Some(w);
            let mut with_wrist = *keypoints;
            with_wrist[0] = Some(w);
            if pose::palm_keypoints(&with_wrist).len() < 3
                && let Some((q, _)) =
                    fit_hand(arm, rig, shape, keypoints, &o, &palm, scan, true, None)
            {
                o.hand_rotation = Some(q);
            }
            digits(arm, rig, shape, keypoints, scan, &mut o);
            return o;
        }
        let rest_len = shape.points[usize::from(arm.keypoints()[0])]
            .distance(shape.points[usize::from(arm.keypoints()[ELBOW])]);
        let mut best: Option<(f32, Vec3, Quat)> = None;
        let both: Vec<usize> = palm.iter().chain(&forearm).copied().collect();
        let at = |len: f32| centre + axis * (len - (centre - elbow).dot(axis));
        // The hand's way round at the template's forearm length, then the length with that.
        o.wrist = Some(at(rest_len * 1.1));
        let start = fit_hand(arm, rig, shape, keypoints, &o, &palm, scan, true, None).map(|h| h.0);
        for i in 0..=16 {
            let len = rest_len * (0.8 + 0.025 * i as f32);
            let w = at(len);
            o.wrist = Some(w);
            let Some((q, _)) = fit_hand(arm, rig, shape, keypoints, &o, &palm, scan, false, start)
            else {
                continue;
            };
            let mut oq = o.clone();
            oq.hand_rotation = Some(q);
            let Some((_, x, n)) = posed(arm, rig, shape, keypoints, &oq) else {
                continue;
            };
            let (r, _) = residual(&x, &n, &both, scan);
            tracing::debug!(
                "wrist search: len {:.1} mm residual {:.3} mm",
                len * 1e3,
                r.sqrt() * 1e3
            );
            if best.is_none_or(|b| r < b.0) {
                best = Some((r, w, q));
            }
        }
        if let Some((_, w, q)) = best {
            o.wrist = Some(w);
            o.hand_rotation = Some(q);
        }
    } else if palm_measured < 3 {
        if let Some((q, _)) = fit_hand(arm, rig, shape, keypoints, &o, &palm, scan, true, None) {
            o.hand_rotation = Some(q);
        }
    }
    digits(arm, rig, shape, keypoints, scan, &mut o);
    o
}

/// Phalanges with a missing distal keypoint, proximal to distal, posed on the scan.
fn digits(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    o: &mut PoseOverrides,
) {
    for f in 0..5 {
        for j in 0..3 {
            if keypoints[digit_keypoint(f, j + 1)].is_some() {
                continue;
            }
            let b = rig.digit[f][j];
            let own = region(arm, &[b]);
            if own.len() < 8 {
                continue;
            }
            if let Some(q) = fit_phalanx(arm, rig, shape, keypoints, o, f, j, &own, scan) {
                o.digit_rotations[f][j] = Some(q);
            }
        }
    }
}

/// The wrist joint centre from the measured knuckles when the wrist itself was not found
/// (wave 1's fusion misses it in some sessions, e.g. healthy left small seed 72, where the
/// scan's length search put it 25-30 mm distal): the point of the forearm's centre line
/// (`centre`, `axis` pointing away from the elbow) proximal of the measured finger MCPs (and
/// thumb CMC) at the distance the template's palm, as shaped, has from its wrist to the same
/// knuckles. The wrist lies on the forearm's line within ~2 mm (the simulator's truth on the
/// twelve matrix patients), so one sphere-line intersection places it. None without a
/// measured knuckle or when the line misses the sphere.
fn wrist_from_knuckles(
    arm: &TemplateArm,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    centre: Vec3,
    axis: Vec3,
) -> Option<Vec3> {
    let measured = |ks: &[usize]| -> Vec<usize> {
        ks.iter()
            .copied()
            .filter(|&k| keypoints[k].is_some())
            .collect()
    };
    // One knuckle is enough: the scan's length search it replaces can go 30 mm wrong (the
    // little MCP alone on sports-injury left medium seed 74: wrist 8.8 -> 4.0 mm, the other
    // MCPs 25-30 -> 6-7 mm), while one knuckle 8 mm off costs a few (seed 73: 8.2 -> 12.3 mm,
    // hand RMS 0.76 -> 0.91 mm). The PIPs cannot stand in: with them the wrist came out 15-18 mm
    // distal on seeds 73 and 78 (the finger's flexion and the shaped template's finger lengths
    // both enter the span).
    let knuckles = measured(&[1, 5, 9, 13, 17]);
    if knuckles.is_empty() {
        return None;
    }
    let tp = |k: usize| shape.points[usize::from(arm.keypoints()[k])];
    let n = knuckles.len() as f32;
    let c_meas = knuckles.iter().filter_map(|&k| keypoints[k]).sum::<Vec3>() / n;
    let c_tmpl = knuckles.iter().map(|&k| tp(k)).sum::<Vec3>() / n;
    let reach = c_tmpl.distance(tp(0));
    // |centre + axis t - c| = reach, the root on the elbow's side of the knuckles.
    let d = centre - c_meas;
    let b = d.dot(axis);
    let disc = b * b - (d.length_squared() - reach * reach);
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    Some(centre + axis * t)
}

/// The relative rotation of phalanx `j` of digit `f` that fits its own vertices best.
fn fit_phalanx(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    base: &PoseOverrides,
    f: usize,
    j: usize,
    own: &[usize],
    scan: &ScanIndex,
) -> Option<Quat> {
    let mut o = base.clone();
    o.digit_rotations[f][j] = None;
    let (p0, x0, _) = posed(arm, rig, shape, kp, &o)?;
    let b = rig.digit[f][j];
    let head = p0.joints[b].0;
    let dir = (p0.joints[b].1 - head).normalize_or(Vec3::X);
    // Flexion axis: across the hand (index to little MCP), square to the bone.
    let across =
        x0[nearest_vertex(&x0, p0.keypoints[5])] - x0[nearest_vertex(&x0, p0.keypoints[17])];
    let axis = (across - dir * dir.dot(across)).normalize_or(Vec3::Z);
    let mut best: Option<(Quat, f32)> = None;
    for a in [-30.0f32, -15.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0] {
        let q = Quat::from_axis_angle(axis, a.to_radians());
        o.digit_rotations[f][j] = Some(q);
        let (_, x, n) = posed(arm, rig, shape, kp, &o)?;
        let (r, _) = residual(&x, &n, own, scan);
        if best.is_none_or(|bst| r < bst.1) {
            best = Some((q, r));
        }
    }
    let (mut q, _) = best?;
    for _ in 0..6 {
        o.digit_rotations[f][j] = Some(q);
        let (_, x, n) = posed(arm, rig, shape, kp, &o)?;
        let (_, m) = residual(&x, &n, own, scan);
        if m.len() < 6 {
            break;
        }
        let step = rotation_step(&x, head, &m);
        if step.length() < 1e-4 {
            break;
        }
        q = (Quat::from_scaled_axis(step) * q).normalize();
    }
    Some(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The template's own hand moved rigidly: its knuckles put the wrist back where the move put
    /// the template's wrist, on the elbow's side of them (the other root of the sphere-line
    /// intersection lies past the knuckles), and none without a knuckle.
    #[test]
    fn the_knuckles_place_a_missing_wrist_on_the_forearm_line() {
        let arm = limbrig_template::builtin(limbrig_template::Side::Right).expect("template");
        let shape = arm.default_shape();
        let tp = |k: usize| shape.points[usize::from(arm.keypoints()[k])];
        let q = Quat::from_euler(glam::EulerRot::XYZ, 0.4, -0.9, 0.2);
        let shift = Vec3::new(0.1, -0.05, 0.3);
        let moved = |p: Vec3| q * p + shift;
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] = [None; KEYPOINT_COUNT];
        for k in [5, 9, 13] {
            kp[k] = Some(moved(tp(k)));
        }
        let (w, e) = (moved(tp(0)), moved(tp(ELBOW)));
        let axis = (w - e).normalize();
        let centre = e + axis * 0.1;
        let est = wrist_from_knuckles(&arm, &shape, &kp, centre, axis).expect("a wrist");
        // The template's wrist lies on its own elbow-wrist line, so the estimate is exact up to
        // float rounding.
        assert!(
            est.distance(w) < 1e-4,
            "{:.3} mm off",
            est.distance(w) * 1e3
        );
        for k in [5, 9, 13] {
            kp[k] = None;
        }
        assert_eq!(wrist_from_knuckles(&arm, &shape, &kp, centre, axis), None);
    }
}
