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
//! - A hand without landmarks (the stroke fist, blob path): the fingers with none of PIP, DIP,
//!   tip by a coupled-curl search, kept apart from the other digits; a finger the scan does not
//!   see beyond its proximal phalanx takes the nearest trusted finger's curl; a thumb with none
//!   of MCP, IP, tip by its own search about the CMC ([`fit_thumb`]), then the fingers again.
//!
//! Correspondences are the fit's own (nearest scan point within a gate, normal-compatible);
//! an unmatched vertex costs the gate squared, so a region pushed off the scan scores badly.

use glam::{Mat3, Quat, Vec3};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT};
use limbrig_template::{Shape, Side, TemplateArm};
use rayon::prelude::*;

use crate::pose::{self, PoseOverrides, Rig, digit_keypoint, frame_onto};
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
    residual_gated(posed, normals, verts, scan, GATE)
}

/// [`residual`] with another gate.
fn residual_gated(
    posed: &[Vec3],
    normals: &[Vec3],
    verts: &[usize],
    scan: &ScanIndex,
    gate: f32,
) -> (f32, Vec<(usize, Vec3, Vec3)>) {
    let mut sum = 0.0;
    let mut matches = Vec::with_capacity(verts.len());
    // Each query starts from the leaf that answered the previous vertex (exact for any start;
    // neighbouring vertices of a region lie near each other, so most answers are a leaf away).
    let mut hint = limbrig_geometry::KdTree::NO_HINT;
    for &v in verts {
        let (t, next) = scan.nearest_compatible_hinted(posed[v], normals[v], gate, 0.3, hint);
        hint = next;
        match t {
            Some(t) => {
                let r = t.normal.dot(posed[v] - t.point);
                sum += r * r;
                matches.push((v, t.point, t.normal));
            }
            None => sum += gate * gate,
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

/// The vertices a score reads and what posing them takes: the vertices to skin (the region
/// and its triangles' other corners) and the triangles around the region, in the mesh's
/// order, so their normals sum the same faces in the same order as the whole mesh's.
/// With the shape's fingertip geometry, which every pose of that shape needs.
struct Posing {
    /// The region, as given.
    verts: Vec<usize>,
    skin: Vec<u32>,
    triangles: Vec<[u32; 3]>,
    tips: [Option<pose::TipGeometry>; 5],
}

impl Posing {
    /// `shape` is the one every [`posed_in`] with this posing poses.
    fn new(arm: &TemplateArm, rig: &Rig, shape: &Shape, verts: &[usize]) -> Self {
        let n = arm.positions().len();
        let mut inside = vec![false; n];
        for &v in verts {
            inside[v] = true;
        }
        let triangles: Vec<[u32; 3]> = arm
            .triangles()
            .iter()
            .filter(|t| t.iter().any(|&i| inside[i as usize]))
            .copied()
            .collect();
        let mut skinned = inside;
        for t in &triangles {
            for &i in t {
                skinned[i as usize] = true;
            }
        }
        let skin = (0..n as u32).filter(|&v| skinned[v as usize]).collect();
        Self {
            verts: verts.to_vec(),
            skin,
            triangles,
            tips: pose::tip_geometry(arm, rig, shape),
        }
    }
}

/// [`posed`] for the region of `posing` only: the pose, the region's positions and normals
/// (the same values as [`posed`]'s); the other vertices' entries are not to be read.
fn posed_in(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    o: &PoseOverrides,
    posing: &Posing,
) -> Option<(pose::Pose, Vec<Vec3>, Vec<Vec3>)> {
    let p = pose::pose_with_tips(arm, rig, shape, &posing.tips, kp, o).ok()?;
    let x = pose::skin_some(arm, &p, &shape.positions, &posing.skin);
    let mut n = vec![Vec3::ZERO; x.len()];
    for t in &posing.triangles {
        let [a, b, c] = t.map(|i| x[i as usize]);
        let face = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += face;
        }
    }
    for &v in &posing.verts {
        n[v] = n[v].try_normalize().unwrap_or(Vec3::Y);
    }
    Some((p, x, n))
}

/// The forearm's centre line from the scan: a point on it and its direction (away from the
/// elbow). Registration's axis when the scan carries it ([`ScanIndex::forearm_axis`]: fitted
/// to the slices that hold to a line, it passes within 0.7-1.2 mm of the true wrist on the 16
/// stroke demos of seeds 306-712 and is 0.16-0.35 deg off the true elbow -> wrist, where the
/// line below is up to 1.8 deg off and misses the wrist by up to 4.6 mm on the large left
/// arms: session 10). Otherwise, first guess: toward the centroid of the points 80-170 mm
/// from the elbow on the side away from the arm start; then three times the main axis of the points 50-170 mm along the
/// current line and within 60 mm of it (a cut by the arm start's side alone would drop the top
/// of the forearm near a flexed elbow and tilt the axis).
fn forearm_line(scan: &ScanIndex, elbow: Vec3, arm_start: Vec3) -> Option<(Vec3, Vec3)> {
    let up = (arm_start - elbow).normalize_or_zero();
    if let Some((origin, direction)) = scan.forearm_axis() {
        let away = if direction.dot(up) > 0.0 {
            -direction
        } else {
            direction
        };
        return Some((origin, away));
    }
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
    overrides_from(arm, rig, shape, keypoints, scan, None)
}

/// [`overrides`], refining `previous` (an earlier answer of the blob's search, e.g. on the
/// template before shaping) instead of searching from scratch.
#[must_use]
pub fn overrides_from(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&PoseOverrides>,
) -> PoseOverrides {
    let prev = previous.map(|p| HandSearch {
        overrides: p.clone(),
        blob: Some(p.clone()),
        source: None,
    });
    search(
        arm,
        rig,
        shape,
        keypoints,
        scan,
        prev.as_ref(),
        HandChoice::Auto,
    )
    .overrides
}

/// Which of [`search`]'s two hand searches to keep where the hand's pose comes from the scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HandChoice {
    /// By their scores ([`GRID_MARGIN`]).
    #[default]
    Auto,
    /// The blob's.
    Blob,
    /// Round 2's grid.
    Grid,
    /// Round 2's grid, even with a finger bent past the fist's limits: `fit_with`'s fallback
    /// when neither model passes its checks (stroke left large seed 510: the blob's fist left
    /// 53 self-intersecting pairs at the index finger after every repair; this one none).
    GridAnyBend,
}

/// What [`search`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct HandSearch {
    /// The poses to use.
    pub overrides: PoseOverrides,
    /// The blob search's own answer (to refine next time), when it ran.
    pub blob: Option<PoseOverrides>,
    /// Which search placed the hand (`"blob"` or `"grid"`), when the hand came from the scan.
    pub source: Option<&'static str>,
}

/// Round 2's search is kept only when its whole-hand score (squared) is below this fraction
/// of the blob search's. Tuned on four cases: the sim fixture's stroke right 5 (truth poses;
/// the grid's hand 2.7 mm vs the truth, the blob's 6-8; ratios 0.79 before shaping, 0.48
/// after), stroke right small 77 (the grid's hand turned over, 16 mm, the blob's 8.5-9.3;
/// ratios 0.76 / 0.76: 0.6 would take the blob's there but lose stroke right 5), stroke left
/// medium 76 (grid turned over; 0.95 / 1.25) and stroke right
/// medium 82 (blob better on both). The score does not tell a turned-over hand well enough
/// for a finer rule (see the closing note).
const GRID_MARGIN: f32 = 0.85;
/// How far a finger joint (MCP, PIP, DIP) of round 2's grid may bend before its answer is
/// dropped ([`search`]), degrees: the finger search's limits of round 6 (90, 95, 80) plus 15.
const GRID_BEND_MAX_DEG: [f32; 3] = [105.0, 110.0, 95.0];

/// [`overrides`] with both hand searches where the hand's pose comes from the scan: the
/// blob's ([`hand_from_blob`], fingers by [`fit_finger`]) and round 2's (the rotation grid,
/// each phalanx on its own); round 2's is kept only when its whole hand fits the scan clearly
/// better both ways ([`GRID_MARGIN`]). `previous`: the last answer, whose blob search is refined.
#[must_use]
pub fn search(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&HandSearch>,
    choice: HandChoice,
) -> HandSearch {
    search_all(arm, rig, shape, keypoints, scan, previous).choose(choice)
}

/// Both of [`search`]'s answers before the choice between them (so a fit with another
/// [`HandChoice`] on the same inputs can reuse them: `fit_with`'s second fit).
#[derive(Debug, Clone, PartialEq)]
pub struct HandSearches {
    blob: PoseOverrides,
    /// Whether the hand's pose came from the scan's search.
    searched: bool,
    /// Round 2's answer, when it ran: its poses, whether a finger of it is bent past the
    /// fist's limits ([`GRID_BEND_MAX_DEG`]), its score and the blob's (squared, m^2).
    grid: Option<(PoseOverrides, bool, f32, f32)>,
}

impl HandSearches {
    /// The answer `choice` keeps.
    #[must_use]
    pub fn choose(&self, choice: HandChoice) -> HandSearch {
        let only_blob = || HandSearch {
            overrides: self.blob.clone(),
            blob: Some(self.blob.clone()),
            source: self.searched.then_some("blob"),
        };
        let Some((legacy, bent, sl, sb)) = &self.grid else {
            return only_blob();
        };
        let grid = match choice {
            HandChoice::GridAnyBend => true,
            HandChoice::Auto => !bent && *sl < GRID_MARGIN * sb,
            HandChoice::Blob => false,
            HandChoice::Grid => !bent,
        };
        if grid {
            HandSearch {
                overrides: legacy.clone(),
                blob: Some(self.blob.clone()),
                source: Some("grid"),
            }
        } else {
            only_blob()
        }
    }
}

/// Whether the hand's pose comes from the scan's search: no wrist, or fewer than three of the
/// palm's keypoints ([`pose::palm_keypoints`]) to pose it rigidly.
fn hand_is_searched(keypoints: &[Option<Vec3>; KEYPOINT_COUNT]) -> bool {
    keypoints[0].is_none() || pose::palm_keypoints(keypoints).len() < 3
}

/// [`search`]'s two searches, not yet chosen between.
#[must_use]
pub fn search_all(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&HandSearch>,
) -> HandSearches {
    let t = std::time::Instant::now();
    let blob = blob_overrides(
        arm,
        rig,
        shape,
        keypoints,
        scan,
        previous.and_then(|p| p.blob.as_ref()),
    );
    tracing::debug!("hand: the blob's search {:.0} ms", crate::ms(t));
    let searched = hand_is_searched(keypoints);
    let only_blob = |blob: PoseOverrides| HandSearches {
        blob,
        searched,
        grid: None,
    };
    let (Some(elbow), true) = (keypoints[ELBOW], searched) else {
        return only_blob(blob);
    };
    let t = std::time::Instant::now();
    let legacy = legacy_overrides(arm, rig, shape, keypoints, scan);
    tracing::debug!("hand: round 2's search {:.0} ms", crate::ms(t));
    let palm_bones: Vec<usize> = std::iter::once(rig.wrist).chain(rig.metacarpal).collect();
    let hand_bones: Vec<usize> = palm_bones
        .iter()
        .copied()
        .chain(rig.digit.iter().flatten().copied())
        .collect();
    let hand = region(arm, &hand_bones);
    let mut model = hand.clone();
    model.extend(region(arm, &rig.lower));
    // One blob for both: from 20 mm before the nearer wrist.
    let wrists: Vec<Vec3> = [keypoints[0], blob.wrist, legacy.wrist]
        .into_iter()
        .flatten()
        .collect();
    let Some(&w0) = wrists.first() else {
        return only_blob(blob);
    };
    let axis = (w0 - elbow).normalize_or(Vec3::X);
    let near = wrists
        .iter()
        .map(|w| (*w - elbow).dot(axis))
        .fold(f32::INFINITY, f32::min);
    let w = elbow + axis * (near - 0.02);
    let pts = sample(&blob_points(scan, w, axis));
    let score = |o: &PoseOverrides| -> f32 {
        let Some((_, x, n)) = posed(arm, rig, shape, keypoints, o) else {
            return f32::INFINITY;
        };
        let (fwd, _) = trimmed_residual(&x, &n, &hand, scan, SCORE_GATE);
        fwd + blob_residual(&x, &model, &pts, SCORE_GATE)
    };
    let (sb, sl) = (score(&blob), score(&legacy));
    tracing::debug!(
        "hand: the blob's search {:.3} mm, round 2's {:.3} mm",
        sb.sqrt() * 1e3,
        sl.sqrt() * 1e3
    );
    // Round 2's phalanges turn freely: a finger joint bent past the fist's limits
    // ([`GRID_BEND_MAX_DEG`]) is no hand's (stroke right medium s412:
    // its index at 126 / 136 / 76 degrees, the model kept for lying closer to the scan, hand
    // 12.8 mm off the truth); such a grid answer is not offered.
    let bent = (1..5).any(|f| {
        (0..3).any(|j| {
            legacy.digit_rotations[f][j].is_some_and(|q| {
                q.angle_between(Quat::IDENTITY).to_degrees() > GRID_BEND_MAX_DEG[j]
            })
        })
    });
    tracing::debug!("hand: round 2's fingers bent past the limits: {bent}");
    HandSearches {
        blob,
        searched: true,
        grid: Some((legacy, bent, sl, sb)),
    }
}

/// The palm's bones (the hand bone and the metacarpals), the palm's vertices and the forearm's.
fn palm_and_forearm(arm: &TemplateArm, rig: &Rig) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let palm_bones: Vec<usize> = std::iter::once(rig.wrist).chain(rig.metacarpal).collect();
    let palm = region(arm, &palm_bones);
    let forearm = region(arm, &rig.lower);
    (palm_bones, palm, forearm)
}

/// The blob's search (see [`overrides_from`]). Where the hand's pose comes from the scan alone
/// its fingers get a hand's proportions ([`pose::anatomical_digit_scales`]); when that hand's
/// posed thumb runs through the palm ([`THUMB_THROUGH_PALM_PAIRS`]) and with the template's
/// own lengths less, the template's are kept.
fn blob_overrides(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&PoseOverrides>,
) -> PoseOverrides {
    let palm = previous.and_then(|p| p.palm_length);
    let o = blob_lengths(arm, rig, shape, keypoints, scan, previous, palm);
    // The fist's size (the wrist missing: the blob's own placement): the palm's length from
    // its breadth on the scan, and the placement refined at that length.
    if keypoints[0].is_some() {
        return o;
    }
    let Some((breadth, len)) = palm_breadth(arm, rig, shape, keypoints, scan, &o) else {
        return o;
    };
    let want = PALM_PER_BREADTH * breadth;
    tracing::debug!(
        "hand: the fist's breadth on the scan {:.1} mm, the palm {:.1} -> {:.1} mm",
        breadth * 1e3,
        len * 1e3,
        want * 1e3
    );
    if (want / len - 1.0).abs() < PALM_TOLERANCE {
        return o;
    }
    let mut prev = o;
    prev.palm_length = Some(want);
    blob_lengths(arm, rig, shape, keypoints, scan, Some(&prev), Some(want))
}

/// The palm's length (wrist -> middle MCP) per the fist's breadth ([`palm_breadth`]): the
/// simulator's hands, 84.0 / 73.6, 92.3 / 81.3, 99.7 / 87.9 mm (small, medium, large; the
/// breadth measured on the scan in the true hand frame: 1.141, 1.135, 1.134). The template's
/// own palm is narrower for its length (96.4 / 74.9 mm, 1.29), so the template's size from the
/// breadth alone left the small hands' palms 10-12 mm long.
const PALM_PER_BREADTH: f32 = 1.137;
/// A palm length within this fraction of the placed one is not searched again.
const PALM_TOLERANCE: f32 = 0.02;
/// The palm's breadth is measured between these fractions of the wrist -> middle MCP length
/// (distal half of the palm: the knuckles and the fist's fingers; the truth's breadth there on
/// the tuning fists, 1st to 99th percentile across, is the simulator's hand breadth within
/// 0.5 mm, the thumb included).
const BREADTH_SLAB: [f32; 2] = [0.6, 1.0];

/// The fist's breadth across the hand (radial to ulnar, 1st to 99th percentile of the scan's
/// points within [`BREADTH_SLAB`]) in the placed hand's frame, and the placed palm's length.
fn palm_breadth(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    o: &PoseOverrides,
) -> Option<(f32, f32)> {
    let p = pose::pose(arm, rig, shape, keypoints, o).ok()?;
    let (w, distal, _) = hand_frame(&p.keypoints, arm.side());
    let r = p.keypoints[5] - p.keypoints[17];
    let radial = (r - distal * distal.dot(r)).try_normalize()?;
    let len = p.keypoints[9].distance(w);
    let mut y: Vec<f32> = scan
        .points()
        .iter()
        .filter(|q| {
            let d = **q - w;
            let a = d.dot(distal);
            a > BREADTH_SLAB[0] * len && a < BREADTH_SLAB[1] * len && d.length() < 0.15
        })
        .map(|q| (*q - w).dot(radial))
        .collect();
    if y.len() < 50 {
        return None;
    }
    y.sort_by(f32::total_cmp);
    let at = |f: f32| y[((y.len() - 1) as f32 * f).round() as usize];
    Some((at(0.99) - at(0.01), len))
}

/// [`blob_overrides`] with the palm's length `palm_length`: a hand's finger lengths, or the
/// template's when with those the thumb runs through the palm.
fn blob_lengths(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&PoseOverrides>,
    palm_length: Option<f32>,
) -> PoseOverrides {
    let searched = hand_is_searched(keypoints);
    let want = searched && previous.is_none_or(|p| p.digit_scales.is_some());
    let scales = want.then(|| pose::anatomical_digit_scales(arm, rig, shape, palm_length));
    let o = blob_overrides_with(
        arm,
        rig,
        shape,
        keypoints,
        scan,
        previous,
        scales,
        palm_length,
    );
    if scales.is_none() {
        return o;
    }
    let pairs = thumb_through_palm(arm, rig, shape, keypoints, &o);
    if pairs <= THUMB_THROUGH_PALM_PAIRS {
        return o;
    }
    let t = blob_overrides_with(
        arm,
        rig,
        shape,
        keypoints,
        scan,
        previous,
        None,
        palm_length,
    );
    let pairs_t = thumb_through_palm(arm, rig, shape, keypoints, &t);
    tracing::debug!(
        "hand: the thumb through the palm, {pairs} pairs with a hand's finger lengths, {pairs_t} with the template's"
    );
    if pairs_t < pairs { t } else { o }
}

/// [`blob_overrides`] with the fingers' length factors `scales` and the palm's length.
#[allow(clippy::too_many_arguments)]
fn blob_overrides_with(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&PoseOverrides>,
    scales: Option<[[f32; 3]; 5]>,
    palm_length: Option<f32>,
) -> PoseOverrides {
    let mut o = PoseOverrides {
        digit_scales: scales,
        palm_length,
        ..PoseOverrides::default()
    };
    let (Some(elbow), Some(arm_start)) = (keypoints[ELBOW], keypoints[ARM_START]) else {
        return o;
    };
    let palm_measured = pose::palm_keypoints(keypoints).len();
    let (palm_bones, palm, forearm) = palm_and_forearm(arm, rig);
    let hand_bones: Vec<usize> = palm_bones
        .iter()
        .copied()
        .chain(rig.digit.iter().flatten().copied())
        .collect();
    let hand = Posing::new(arm, rig, shape, &region(arm, &hand_bones));
    let start = previous.and_then(|p| p.hand_rotation);
    let mut forearm_axis = None;
    let mut placements: Vec<(Option<Vec3>, Option<Quat>, bool)> = Vec::new();
    if keypoints[0].is_none() {
        let Some((centre, axis)) = forearm_line(scan, elbow, arm_start) else {
            return o;
        };
        forearm_axis = Some(axis);
        let rest_len = shape.points[usize::from(arm.keypoints()[0])]
            .distance(shape.points[usize::from(arm.keypoints()[ELBOW])]);
        let at = |len: f32| centre + axis * (len - (centre - elbow).dot(axis));
        // The hand from its blob (rotation and the wrist's place together).
        o.wrist = previous.and_then(|p| p.wrist).or(Some(at(rest_len * 1.1)));
        let t = std::time::Instant::now();
        let found = hand_from_blob(
            arm, rig, shape, keypoints, &o, &palm, &hand, scan, axis, start, true,
        )
        .unwrap_or_default();
        tracing::debug!(
            "hand: {} placements from the blob in {:.0} ms",
            found.len(),
            crate::ms(t)
        );
        if !found.is_empty() {
            placements = turned_alternatives(&found)
                .into_iter()
                .map(|(q, w, t)| (Some(w), Some(q), t))
                .collect();
        } else {
            // No blob: the wrist's length along the forearm line by the palm's fit.
            let both: Vec<usize> = palm.iter().chain(&forearm).copied().collect();
            let search = WristSearch {
                palm: &palm,
                both: &both,
                rest_len,
                coarse: true,
                start: None,
            };
            if let Some((w, q)) = search.run(arm, rig, shape, keypoints, scan, &o, at) {
                placements.push((Some(w), Some(q), false));
            }
        }
    } else if palm_measured < 3 {
        let w = keypoints[0].unwrap_or(elbow);
        let axis = (w - elbow).normalize_or(Vec3::X);
        forearm_axis = Some(axis);
        let found = hand_from_blob(
            arm, rig, shape, keypoints, &o, &palm, &hand, scan, axis, start, false,
        )
        .unwrap_or_default();
        placements = turned_alternatives(&found)
            .into_iter()
            .map(|(q, _, t)| (None, Some(q), t))
            .collect();
    }
    if placements.len() < 2 {
        if let Some(&(w, q, _)) = placements.first() {
            o.wrist = w.or(o.wrist);
            o.hand_rotation = q;
        }
        return blob_digits(
            arm,
            rig,
            shape,
            keypoints,
            scan,
            previous,
            o,
            forearm_axis,
            elbow,
            &hand,
        );
    }
    // The hand placed two ways round (one turned over the other): each with its digits
    // fitted, the one whose whole hand fits the scan better both ways kept.
    let wrists: Vec<Vec3> = placements
        .iter()
        .filter_map(|p| p.0.or(keypoints[0]))
        .collect();
    let axis = forearm_axis.unwrap_or(Vec3::X);
    let near = wrists
        .iter()
        .map(|w| (*w - elbow).dot(axis))
        .fold(f32::INFINITY, f32::min);
    let pts = sample(&blob_points(scan, elbow + axis * (near - 0.02), axis));
    let mut model = hand.verts.clone();
    model.extend(&forearm);
    // Each placement finished with its digits on its own (in parallel), then compared in the
    // placements' order.
    let finished: Vec<Option<(f32, PoseOverrides)>> = placements
        .par_iter()
        .map(|&(w, q, _)| {
            let mut oi = o.clone();
            oi.wrist = w.or(o.wrist);
            oi.hand_rotation = q;
            let oi = blob_digits(
                arm,
                rig,
                shape,
                keypoints,
                scan,
                previous,
                oi,
                forearm_axis,
                elbow,
                &hand,
            );
            let (_, x, n) = posed(arm, rig, shape, keypoints, &oi)?;
            let (fwd, _) = trimmed_residual(&x, &n, &hand.verts, scan, SCORE_GATE);
            Some((fwd + blob_residual(&x, &model, &pts, SCORE_GATE), oi))
        })
        .collect();
    let mut best: Option<(f32, PoseOverrides)> = None;
    for (i, (done, &(_, _, turned))) in finished.into_iter().zip(&placements).enumerate() {
        let Some((sc, oi)) = done else {
            continue;
        };
        tracing::debug!(
            "hand placement {i} with its digits: {:.3} mm",
            sc.sqrt() * 1e3
        );
        let margin = if turned { SWITCH_MARGIN } else { 1.0 };
        if best.as_ref().is_none_or(|b| sc < margin * b.0) {
            best = Some((sc, oi));
        }
    }
    best.map_or(o, |b| b.1)
}

/// Of the placements [`hand_from_blob`] found (the [`LEADERS`] first): the leaders (one of
/// two leaders within 3 degrees and 3 mm of each other dropped), and the best of the others
/// turned more than 90 degrees from the first when it scores within [`TURNED_MARGIN`] of the
/// best leader. With whether it is that turned-over rival.
fn turned_alternatives(found: &[(Quat, Vec3, f32)]) -> Vec<(Quat, Vec3, bool)> {
    let Some(&(q0, _, _)) = found.first() else {
        return Vec::new();
    };
    let turned =
        |q: Quat| (q * q0.inverse()).angle_between(Quat::IDENTITY) > std::f32::consts::FRAC_PI_2;
    let n = found.len().min(LEADERS);
    let mut out: Vec<(Quat, Vec3, bool)> = Vec::new();
    for &(q, w, _) in &found[..n] {
        let near = out.iter().any(|&(p, v, _)| {
            (q * p.inverse()).angle_between(Quat::IDENTITY) < 3f32.to_radians()
                && w.distance(v) < 0.003
        });
        if !near && !turned(q) {
            out.push((q, w, false));
        }
    }
    let s0 = found[..n].iter().map(|c| c.2).fold(f32::INFINITY, f32::min);
    if let Some(&(q, w, _)) = found
        .iter()
        .filter(|c| turned(c.0))
        .find(|c| c.2 < TURNED_MARGIN * s0)
    {
        out.push((q, w, true));
    }
    out
}

/// [`blob_overrides`]' digits with the hand placed (`o`): the fingers, the thumb, the other
/// phalanges with a missing distal keypoint.
#[allow(clippy::too_many_arguments, clippy::too_many_lines)]
fn blob_digits(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    scan: &ScanIndex,
    previous: Option<&PoseOverrides>,
    mut o: PoseOverrides,
    forearm_axis: Option<Vec3>,
    elbow: Vec3,
    hand: &Posing,
) -> PoseOverrides {
    // Fingers with none of PIP, DIP, tip measured: their flexion by a 1-D search.
    let axes = rest_flex_axes(arm, rig, shape);
    let w = keypoints[0].or(o.wrist).unwrap_or(elbow);
    let axis = forearm_axis.unwrap_or_else(|| (w - elbow).normalize_or(Vec3::X));
    let blob = sample(&blob_points(scan, w, axis));
    let mut whole = [false; 5];
    let mut fits: [Option<FingerFit>; 5] = [None; 5];
    for f in 1..5 {
        if (1..4).any(|j| keypoints[digit_keypoint(f, j)].is_some()) {
            continue;
        }
        whole[f] = true;
        let own = region(arm, &rig.digit[f]);
        if own.len() < 8 {
            continue;
        }
        fits[f] = fit_finger(
            arm, rig, shape, keypoints, &o, f, &own, hand, &blob, &axes, scan, None, true,
        );
        if let Some(ff) = fits[f].filter(FingerFit::accepted) {
            o.digit_rotations[f] = ff.rotations.map(Some);
        }
    }
    let unseen = |fits: &[Option<FingerFit>; 5], o: &mut PoseOverrides| {
        let t = trusted(fits);
        for f in (1..5).filter(|&f| whole[f] && !t[f]) {
            let Some(a) = neighbour_curl(fits, f) else {
                continue;
            };
            let own = region(arm, &rig.digit[f]);
            if let Some(ff) = fit_finger(
                arm,
                rig,
                shape,
                keypoints,
                o,
                f,
                &own,
                hand,
                &blob,
                &axes,
                scan,
                Some(a),
                false,
            ) {
                tracing::debug!("finger {f}: not seen, the nearest seen finger's curl {a:?}");
                o.digit_rotations[f] = ff.rotations.map(Some);
            }
        }
    };
    unseen(&fits, &mut o);
    // A thumb with none of MCP, IP, tip measured: the whole thumb by its own search, the
    // fingers already in place (round 3's per-phalanx searches, the fallback below, landed in
    // the fingers or stayed near the template's open thumb: 40-120 mm off at the tip on the
    // stroke demos).
    let thumb_missing = (2..5).all(|k| keypoints[k].is_none());
    let own_thumb = region(arm, &rig.digit[0]);
    let mut thumb: Option<([Quat; 3], f32)> = None;
    if thumb_missing && own_thumb.len() >= 8 {
        let prev = previous.map(|p| p.digit_rotations[0]);
        thumb = fit_thumb(
            arm, rig, shape, keypoints, &o, &own_thumb, hand, &blob, scan, prev,
        );
    }
    // Other phalanges with a missing distal keypoint, proximal to distal.
    for f in 0..5 {
        if whole[f] {
            continue;
        }
        for j in 0..3 {
            if keypoints[digit_keypoint(f, j + 1)].is_some() {
                continue;
            }
            let b = rig.digit[f][j];
            let own = region(arm, &[b]);
            if own.len() < 8 {
                continue;
            }
            if let Some(q) = fit_phalanx(arm, rig, shape, keypoints, &o, f, j, &own, scan) {
                o.digit_rotations[f][j] = Some(q);
            }
        }
    }
    // The thumb's own search against the per-phalanx one, on the same score
    // ([`THUMB_PHALANX_MARGIN`]).
    if let Some((q, s)) = thumb {
        // One score: the whole hand's look-up (the pose is its own still pose).
        let phalanx = posed_in(arm, rig, shape, keypoints, &o, hand).and_then(|(p, x, _)| {
            let whole = DigitBlob::new(arm, rig, 0, &hand.verts, (&p, &x), &blob, FINGER_GATE);
            thumb_score(
                arm, rig, shape, keypoints, &o, &own_thumb, hand, &whole, scan,
            )
        });
        tracing::debug!(
            "thumb: its search {:.2} mm, the phalanx searches {:.2} mm",
            s.sqrt() * 1e3,
            phalanx.map_or(f32::INFINITY, |p| p.0.sqrt() * 1e3)
        );
        if phalanx.is_none_or(|p| p.0 >= THUMB_PHALANX_MARGIN * s) {
            o.digit_rotations[0] = q.map(Some);
            // The fingers again with the thumb in place (it lies over them in a fist), each
            // from its answer.
            let mut again = fits;
            let t = trusted(&fits);
            for f in 1..5 {
                let Some(a) = fits[f].filter(|_| t[f]).map(|ff| ff.angles) else {
                    continue;
                };
                let own = region(arm, &rig.digit[f]);
                again[f] = fit_finger(
                    arm,
                    rig,
                    shape,
                    keypoints,
                    &o,
                    f,
                    &own,
                    hand,
                    &blob,
                    &axes,
                    scan,
                    Some(a),
                    true,
                );
                if let Some(ff) = again[f].filter(FingerFit::seen) {
                    o.digit_rotations[f] = ff.rotations.map(Some);
                } else {
                    again[f] = fits[f];
                }
            }
            unseen(&again, &mut o);
        }
    }
    o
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
    // The thumb's metacarpal swings free of the thumb's bend plane; the pose turns the answer
    // into it (`PoseOverrides::thumb_mcp_off_plane`).
    o.thumb_mcp_off_plane = f == 0 && j == 0;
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

// ---------------------------------------------------------------------------------------------
// The hand without landmarks (the stroke fist): the rotation seeded from the hand blob's
// principal axes, the fingers' flexion by 1-D searches.

/// Trim of the hand's forward residual: the best this fraction of the vertices count (a fist's
/// hidden palm and the fingers' gaps leave some vertices with no honest match).
const HAND_TRIM: f32 = 0.8;
/// Gate of the candidates' score, metres.
const SCORE_GATE: f32 = 0.015;
/// Shifts of the first wrist guess along the forearm's line tried for every hand candidate,
/// mm.
const WRIST_SHIFTS_MM: [f32; 7] = [-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0];
/// Common curls (MCP, degrees; PIP 1.25x, DIP 0.6x) tried for every hand candidate.
const CURL_GRID_DEG: [f32; 3] = [35.0, 45.0, 55.0];
/// A placement of the hand turned more than 90 degrees from the best one gets its own digits'
/// fit when its score (squared) is below this multiple of the best's.
const TURNED_MARGIN: f32 = 1.3;
/// How many of [`hand_from_blob`]'s placements lead (see there): each is finished with its
/// digits and the whole hand's best fit kept.
const LEADERS: usize = 3;
/// The best of the [`LEADERS`] (each finished with its digits) gives way to a turned-over rival
/// only when the rival's whole hand with its digits scores below this fraction of it (squared):
/// the two ways round score within 1-2 % on stroke right small s7 (the rival wrong), 23 % apart
/// on stroke right large 93 (the rival right).
const SWITCH_MARGIN: f32 = 0.9;
/// Gate of the finger search, metres.
const FINGER_GATE: f32 = 0.01;
/// Blob points sampled for the scan-to-model term.
const BLOB_SAMPLES: usize = 1500;
/// Joint limits of the finger search, degrees: (MCP, PIP, DIP) lower and upper. The PIP's
/// bound is a fist's, not the joint's full range: the simulator's stroke fists are 61-74
/// degrees at the PIP; with the palm placed 10-15 degrees off, the search curled the fingers
/// into the palm at PIP 95-120 (whole_job's stroke right small demo, stroke right medium 82).
const FINGER_MIN_DEG: [f32; 3] = [-20.0, 0.0, 0.0];
const FINGER_MAX_DEG: [f32; 3] = [90.0, 95.0, 80.0];
/// A finger joint or tip proximal of its knuckle must lie at least this far palmar of the
/// palm's joint plane (else it lies inside the palm), metres. The simulator's fists put the
/// tips 47-70 mm palmar of the knuckles; fingers curled into the palm had theirs at 17-26.
const PALM_CLEARANCE_M: f32 = 0.03;
/// Upper bound of the common curl (MCP, degrees) in the hand's placement search: the PIP's
/// 1.25x of it within [`FINGER_MAX_DEG`].
const CURL_MAX_DEG: f32 = 60.0;
/// A finger whose vertices match the scan fewer than this fraction keeps the template's pose,
/// unless its score is below [`FINGER_CLEARLY_BETTER`] times the template pose's.
const FINGER_MIN_MATCHED: f32 = 0.3;
/// See [`FINGER_MIN_MATCHED`].
const FINGER_CLEARLY_BETTER: f32 = 0.8;
/// A finger counts as seen when at least this fraction of its middle and distal phalanges'
/// vertices match the scan; else it takes its nearest seen neighbour's curl
/// ([`neighbour_curl`]). Stroke right medium 82: the scan has no point near the index, middle
/// and ring fingers' middle and distal phalanges (hidden in the fist), the little finger's are
/// seen.
const FINGER_SEEN: f32 = 0.5;
/// The thumb's own search is kept unless the per-phalanx searches score below this fraction of
/// it (squared scores): both can fit the thumb's seen side, and the per-phalanx answer has no
/// notion of a thumb (stroke right medium 82 before shaping: 7.23 vs 7.57 mm, its thumb tip
/// 61 mm off the truth, the thumb search's 15 mm).
const THUMB_PHALANX_MARGIN: f32 = 0.85;
/// See [`trusted`], degrees.
const FINGER_CURL_SPREAD_DEG: f32 = 30.0;
/// See [`trusted`], degrees: the MCP's spread (round 7). With a hand's finger lengths the
/// middle finger of stroke right medium s512 curled to the MCP's limit (90, the index 45 and
/// the little finger 52; the sim's fist 47-60) under the thumb's points and the ring finger,
/// unseen, took its curl.
const FINGER_MCP_SPREAD_DEG: f32 = 25.0;
/// A finger's joints and tip (and the midpoints between them) must keep this far from the other
/// digits' centre lines (neighbours in a fist touch at about two finger radii, 16-18 mm),
/// metres.
const FINGER_CLEARANCE_M: f32 = 0.012;

/// The hand's frame of a pose: wrist, distal unit (wrist -> middle MCP), palmar unit normal
/// (the template's convention: on the right hand radial x distal is palmar, on the left
/// distal x radial).
fn hand_frame(kp: &[Vec3; KEYPOINT_COUNT], side: Side) -> (Vec3, Vec3, Vec3) {
    let w = kp[0];
    let distal = (kp[9] - w).normalize_or(Vec3::Y);
    let r = kp[5] - kp[17];
    let radial = (r - distal * distal.dot(r)).normalize_or(Vec3::X);
    let palmar = match side {
        Side::Left => distal.cross(radial),
        Side::Right => radial.cross(distal),
    };
    (w, distal, palmar.normalize_or(Vec3::Z))
}

/// The hand blob: scan points beyond the wrist `w` along the forearm, within a hand's reach.
fn blob_points(scan: &ScanIndex, w: Vec3, forearm_axis: Vec3) -> Vec<Vec3> {
    scan.points()
        .iter()
        .filter(|p| {
            let d = **p - w;
            d.dot(forearm_axis) > 0.005 && d.length() < 0.15
        })
        .copied()
        .collect()
}

/// About [`BLOB_SAMPLES`] of `pts`, evenly by index.
fn sample(pts: &[Vec3]) -> Vec<Vec3> {
    let stride = (pts.len() / BLOB_SAMPLES).max(1);
    pts.iter().step_by(stride).copied().collect()
}

/// Principal axes of `pts` (descending spread) and their centroid.
fn principal_axes(pts: &[Vec3]) -> (Vec3, [Vec3; 3]) {
    let c = pts.iter().sum::<Vec3>() / pts.len().max(1) as f32;
    let m = limbrig_geometry::normals::scatter(
        pts.iter().map(|p| (*p - c).as_dvec3()),
        glam::DVec3::ZERO,
    );
    let thin = limbrig_geometry::normals::smallest_eigenvector(m).as_vec3();
    let long = limbrig_geometry::normals::smallest_eigenvector(m.map(|v| -v)).as_vec3();
    let long = (long - thin * thin.dot(long)).normalize_or(thin.any_orthonormal_vector());
    (c, [long, thin.cross(long), thin])
}

/// Forward residual of `verts` trimmed to the best [`HAND_TRIM`], and the matched fraction.
fn trimmed_residual(
    posed: &[Vec3],
    normals: &[Vec3],
    verts: &[usize],
    scan: &ScanIndex,
    gate: f32,
) -> (f32, f32) {
    let mut hint = limbrig_geometry::KdTree::NO_HINT;
    let mut r: Vec<f32> = verts
        .iter()
        .map(|&v| {
            let (t, next) = scan.nearest_compatible_hinted(posed[v], normals[v], gate, 0.3, hint);
            hint = next;
            t.map_or(gate * gate, |t| {
                let d = t.normal.dot(posed[v] - t.point);
                d * d
            })
        })
        .collect();
    let matched = r.iter().filter(|&&x| x < gate * gate).count() as f32 / r.len().max(1) as f32;
    let keep = ((r.len() as f32 * HAND_TRIM) as usize).max(1).min(r.len());
    if keep == 0 {
        return (gate * gate, 0.0);
    }
    r.select_nth_unstable_by(keep - 1, f32::total_cmp);
    (r[..keep].iter().sum::<f32>() / keep as f32, matched)
}

/// Scan-to-model term: mean clamped squared distance of the blob samples to the nearest of
/// `verts` (posed).
fn blob_residual(posed: &[Vec3], verts: &[usize], blob: &[Vec3], gate: f32) -> f32 {
    blob_distances(posed, verts, blob, gate).iter().sum::<f32>() / blob.len().max(1) as f32
}

/// [`blob_residual`] over a hand of which one digit moves: the other vertices' part of each
/// sample's nearest distance is found once (they stay where the digit's own search found
/// them), so a score looks up only the moving digit's vertices, which most samples lie
/// beyond the gate of. The same value as [`blob_residual`] on the whole hand: each sample's
/// distance is the smaller of its two parts, summed in the samples' order.
struct DigitBlob<'a> {
    blob: &'a [Vec3],
    gate: f32,
    /// The bones the digit's rotations move (its phalanges).
    bones: [usize; 3],
    /// The pose the other vertices were placed by.
    still_pose: Vec<pose::BoneMap>,
    moving: Vec<usize>,
    /// Per sample: its squared distance to the nearest still vertex within the gate, or the
    /// gate squared.
    still: Vec<f32>,
    whole: &'a [usize],
}

impl<'a> DigitBlob<'a> {
    /// Digit `f` of the hand `hand`, posed by `p0` at `x0` (its own rotations any).
    fn new(
        arm: &TemplateArm,
        rig: &Rig,
        f: usize,
        hand: &'a [usize],
        (p0, x0): (&pose::Pose, &[Vec3]),
        blob: &'a [Vec3],
        gate: f32,
    ) -> Self {
        let bones = rig.digit[f];
        let (joints, weights) = (arm.joints(), arm.weights());
        let (moving, still_verts): (Vec<usize>, Vec<usize>) = hand.iter().partition(|&&v| {
            (0..4).any(|k| weights[v][k] > 0.0 && bones.contains(&usize::from(joints[v][k])))
        });
        let still = blob_distances(x0, &still_verts, blob, gate);
        Self {
            blob,
            gate,
            bones,
            still_pose: p0.bones.clone(),
            moving,
            still,
            whole: hand,
        }
    }

    /// The residual of the hand at `x` posed by `p`; the whole hand's look-up when `p` moved
    /// more than the digit's bones.
    fn residual(&self, p: &pose::Pose, x: &[Vec3]) -> f32 {
        let only_digit = p.bones.len() == self.still_pose.len()
            && p.bones
                .iter()
                .zip(&self.still_pose)
                .enumerate()
                .all(|(b, (m, m0))| self.bones.contains(&b) || m == m0);
        if !only_digit {
            return blob_residual(x, self.whole, self.blob, self.gate);
        }
        let moving = blob_distances(x, &self.moving, self.blob, self.gate);
        moving
            .iter()
            .zip(&self.still)
            .map(|(&a, &b)| a.min(b))
            .sum::<f32>()
            / self.blob.len().max(1) as f32
    }
}

/// Per sample of `blob`: its squared distance to the nearest of `verts` (posed at `posed`)
/// within `gate`, or the gate squared.
fn blob_distances(posed: &[Vec3], verts: &[usize], blob: &[Vec3], gate: f32) -> Vec<f32> {
    let pts: Vec<Vec3> = verts.iter().map(|&v| posed[v]).collect();
    let Ok(tree) = limbrig_geometry::KdTree::build(&pts) else {
        return vec![gate * gate; blob.len()];
    };
    // Warm-started from the previous sample's leaf (exact; the samples keep the scan's order,
    // in which neighbours lie near each other).
    let mut hint = limbrig_geometry::KdTree::NO_HINT;
    blob.iter()
        .map(|&q| {
            let (n, next) = tree.nearest_within_hinted(q, gate, hint);
            hint = next;
            n.map_or(gate * gate, |n| n.distance_squared)
        })
        .collect()
}

/// Per finger (index..little): the lateral flexion axis in the rest frame (rotating the
/// finger about it by a positive angle bends it toward the palm).
fn rest_flex_axes(arm: &TemplateArm, rig: &Rig, shape: &Shape) -> [Vec3; 4] {
    let kp: [Vec3; KEYPOINT_COUNT] =
        std::array::from_fn(|k| shape.points[usize::from(arm.keypoints()[k])]);
    let (_, distal, palmar) = hand_frame(&kp, arm.side());
    let fa = distal.cross(palmar);
    std::array::from_fn(|i| {
        let b = &arm.bones()[rig.digit[i + 1][0]];
        let dir = (shape.points[usize::from(b.tail)] - shape.points[usize::from(b.head)])
            .normalize_or(distal);
        (fa - dir * dir.dot(fa)).normalize_or(fa)
    })
}

/// The digit rotations of fingers `fingers` (1..=4) flexed by `angles` (MCP, PIP, DIP,
/// degrees) about their lateral axes under the metacarpal rotations `mc` (world).
fn set_curl(o: &mut PoseOverrides, axes: &[Vec3; 4], mc: &[Quat; 4], f: usize, angles: [f32; 3]) {
    let axis = (mc[f - 1] * axes[f - 1]).normalize_or(Vec3::X);
    for (j, a) in angles.iter().enumerate() {
        o.digit_rotations[f][j] = Some(Quat::from_axis_angle(axis, a.to_radians()));
    }
}

/// The hand's rotation for a scan without hand landmarks (see the module docs): candidates
/// from the blob's principal axes (each direction of the long and middle axes as wrist ->
/// knuckles, both sides of the thinnest as the palm), plus the pronation x flexion x
/// deviation grid's best, each refined by rotation-only ICP of the palm and scored on the whole
/// hand (fingers at their best common curl) both ways. Returns (rotation, wrist, score), the
/// leaders first; `None` when posing fails.
#[allow(clippy::too_many_arguments)]
fn hand_from_blob(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    base: &PoseOverrides,
    palm: &[usize],
    hand: &Posing,
    scan: &ScanIndex,
    forearm_axis: Vec3,
    start: Option<Quat>,
    move_wrist: bool,
) -> Option<Vec<(Quat, Vec3, f32)>> {
    let mut o = base.clone();
    o.hand_rotation = None;
    let (p0, _, _) = posed_in(arm, rig, shape, kp, &o, hand)?;
    let r0 = p0.bones[rig.wrist].rotation;
    let (w, distal0, palmar0) = hand_frame(&p0.keypoints, arm.side());
    let blob_all = blob_points(scan, w, forearm_axis);
    if blob_all.len() < 200 {
        return Some(
            fit_hand(arm, rig, shape, kp, base, palm, scan, true, start)
                .map(|h| (h.0, w, h.1))
                .into_iter()
                .collect(),
        );
    }
    let blob = sample(&blob_all);
    let (c, [long, mid, thin]) = principal_axes(&blob_all);
    let out = (c - w).normalize_or(forearm_axis);
    let mut targets: Vec<Vec3> = Vec::new();
    for a in [long, mid] {
        for s in [1.0f32, -1.0] {
            if (a * s).dot(out) > -0.2 {
                targets.push(a * s);
            }
        }
    }
    let mut cands: Vec<Quat> = Vec::new();
    if let Some(q) = start {
        cands.push(q);
    } else {
        for d in targets {
            for s in [1.0f32, -1.0] {
                cands.push(frame_onto(distal0, palmar0, d, thin * s) * r0);
            }
        }
        if let Some((q, _)) = fit_hand(arm, rig, shape, kp, base, palm, scan, true, None) {
            cands.push(q);
        }
    }
    let axes = rest_flex_axes(arm, rig, shape);
    let missing_fingers: Vec<usize> = (1..5)
        .filter(|&f| (1..4).all(|j| kp[digit_keypoint(f, j)].is_none()))
        .collect();
    let mut refined: Vec<(Quat, Vec3, f32)> = Vec::new();
    let curl = |o: &mut PoseOverrides, q: Quat, c: f32| {
        for &f in &missing_fingers {
            set_curl(o, &axes, &[q; 4], f, [c, c * 1.25, c * 0.6]);
        }
    };
    let score = |o: &mut PoseOverrides, q: Quat, c: f32| -> Option<f32> {
        o.hand_rotation = Some(q);
        curl(o, q, c);
        let (_, x, n) = posed_in(arm, rig, shape, kp, o, hand)?;
        let (fwd, _) = trimmed_residual(&x, &n, &hand.verts, scan, SCORE_GATE);
        Some(fwd + blob_residual(&x, &hand.verts, &blob, SCORE_GATE))
    };
    let w_est = o.wrist.unwrap_or(w);
    let score_at = |o: &mut PoseOverrides, q: Quat, wr: Vec3, c: f32| -> Option<f32> {
        o.wrist = Some(wr);
        let s = score(o, q, c);
        o.wrist = base.wrist;
        s
    };
    // Every candidate at every wrist place along the forearm's line and every common curl
    // (the first wrist guess lies 25-30 mm off on large hands, and a candidate scored there
    // at one curl loses to a turned-over one that fits the wrong place better).
    let shifts: &[f32] = if move_wrist && start.is_none() {
        &WRIST_SHIFTS_MM
    } else {
        &[0.0]
    };
    let curls: &[f32] = if start.is_none() {
        &CURL_GRID_DEG
    } else {
        &[45.0]
    };
    let mut ranked: Vec<(Quat, Vec3, f32, f32)> = Vec::new();
    // The same candidates from the first guess alone (the wrist unshifted, curl 45): the grid's
    // best start can refine to a worse optimum than this one (stroke right small s7: the right
    // way round 13.15 mm from the grid's start, 11.89 from this one, and lost to a turned-over
    // placement at 12.00).
    let mut plain: Vec<(Quat, Vec3, f32, f32)> = Vec::new();
    // Each candidate on its own (the two cores share them; the order of the answers is the
    // candidates', so the result does not depend on the threads).
    type Scored = (Quat, Vec3, f32, f32);
    let per_candidate: Vec<(Option<Scored>, Option<Scored>)> = cands
        .par_iter()
        .map(|&q0| -> Option<(Option<Scored>, Option<Scored>)> {
            let mut o = o.clone();
            let first = if start.is_none() {
                Some((q0, w_est, 45.0, score_at(&mut o, q0, w_est, 45.0)?))
            } else {
                None
            };
            let mut cb: Option<(Vec3, f32, f32)> = None;
            for &t in shifts {
                let wr = w_est + forearm_axis * (t * 1e-3);
                for &c in curls {
                    let s = score_at(&mut o, q0, wr, c)?;
                    if cb.is_none_or(|b| s < b.2) {
                        cb = Some((wr, c, s));
                    }
                }
            }
            Some((first, cb.map(|(wr, c, s)| (q0, wr, c, s))))
        })
        .collect::<Option<Vec<_>>>()?;
    for (first, best) in per_candidate {
        plain.extend(first);
        ranked.extend(best);
    }
    ranked.sort_by(|a, b| a.3.total_cmp(&b.3));
    ranked.truncate(3);
    let grid_len = ranked.len();
    plain.sort_by(|a, b| a.3.total_cmp(&b.3));
    plain.truncate(3);
    let plain_len = plain.len();
    // The first guess's starts twice: the curl refined with the rotation, and the curl held
    // at 45 degrees while the rotation and the wrist move (round 4's search; stroke right seed
    // 5: the curl refined to 37 with the palm 10 degrees less flexed, the fingers then under-
    // curled, hand 2.81 mm; held, 1.82).
    ranked.extend(plain.iter().copied());
    ranked.extend(plain);
    // Pattern search over the hand's rotation (about the wrist), a shift of the wrist along
    // the forearm's line and the common curl, scored both ways; from the best three
    // candidates.
    let dirs: Vec<(Vec3, Vec3, f32)> = [Vec3::X, Vec3::Y, Vec3::Z, -Vec3::X, -Vec3::Y, -Vec3::Z]
        .into_iter()
        .map(|r| (r, Vec3::ZERO, 0.0))
        .chain(
            // Along the forearm's centre line only (off it the forearm would bend).
            [forearm_axis, -forearm_axis]
                .into_iter()
                .filter(|_| move_wrist)
                .map(|t| (Vec3::ZERO, t, 0.0)),
        )
        .chain([1.0f32, -1.0].map(|c| (Vec3::ZERO, Vec3::ZERO, c)))
        .collect();
    // Each start refined on its own, in parallel (their answers in the starts' order).
    let finished: Vec<(Quat, Vec3, f32, f32)> = ranked
        .par_iter()
        .enumerate()
        .map(|(i, &(q0, w0, c0, s0))| -> Option<(Quat, Vec3, f32, f32)> {
            let mut o = o.clone();
            let (mut q, mut wr, mut c, mut s) = (q0, w0, c0, s0);
            let hold_curl = i >= grid_len + plain_len;
            let steps: &[(f32, f32)] = if start.is_some() {
                &[(4.0, 2.0), (2.0, 1.0)]
            } else {
                &[(16.0, 8.0), (8.0, 4.0), (4.0, 2.0), (2.0, 1.0)]
            };
            for &(deg, mm) in steps {
                let mut improved = true;
                let mut guard = 0;
                while improved && guard < 6 {
                    improved = false;
                    guard += 1;
                    for &(r, t, dc) in &dirs {
                        let qn = (Quat::from_scaled_axis(r * deg.to_radians()) * q).normalize();
                        let wn = wr + t * (mm * 1e-3);
                        let cn = (c + dc * deg).clamp(CURL_GRID_DEG[0], CURL_MAX_DEG);
                        if dc != 0.0 && (cn == c || hold_curl) {
                            continue;
                        }
                        let sn = score_at(&mut o, qn, wn, cn)?;
                        if sn < s {
                            (q, wr, c, s) = (qn, wn, cn, sn);
                            improved = true;
                        }
                    }
                }
            }
            Some((q, wr, c, s))
        })
        .collect::<Option<Vec<_>>>()?;
    for (i, (&(_, _, _, s0), &(q, wr, c, s))) in ranked.iter().zip(&finished).enumerate() {
        tracing::debug!(
            "hand candidate {i}: curl {:.0} deg, score {:.3} -> {:.3} mm, distal {:.2} palmar {:.2}, wrist moved {:.1} mm",
            c,
            s0.sqrt() * 1e3,
            s.sqrt() * 1e3,
            q * r0.inverse() * distal0,
            q * r0.inverse() * palmar0,
            (wr - w_est).length() * 1e3,
        );
        refined.push((q, wr, s));
    }
    // The leaders first: the best from the first guess's starts with the curl refined, with
    // it held, and the grid's best ([`LEADERS`], each finished with its digits by
    // [`blob_overrides`]); then the rest by score.
    if start.is_some() {
        refined.sort_by(|a, b| a.2.total_cmp(&b.2));
        return Some(refined);
    }
    let mut held = refined.split_off((grid_len + plain_len).min(refined.len()));
    let mut freed = refined.split_off(grid_len.min(refined.len()));
    let mut grid = refined;
    for v in [&mut held, &mut freed, &mut grid] {
        v.sort_by(|a, b| a.2.total_cmp(&b.2));
    }
    let mut out: Vec<(Quat, Vec3, f32)> = Vec::new();
    let mut rest: Vec<(Quat, Vec3, f32)> = Vec::new();
    for v in [freed, held, grid] {
        let mut it = v.into_iter();
        out.extend(it.next());
        rest.extend(it);
    }
    rest.sort_by(|a, b| a.2.total_cmp(&b.2));
    out.extend(rest);
    Some(out)
}

/// Fit finger `f` (1..=4, all of PIP, DIP and tip missing): a common curl (MCP, 1.25x at the
/// PIP, 0.6x at the DIP), then each joint on its own, within the joint limits and never
/// through the palm. `None` when the finger does not match the scan (it keeps the template's
/// pose).
#[allow(clippy::too_many_arguments)]
fn fit_finger(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    base: &PoseOverrides,
    f: usize,
    own: &[usize],
    hand: &Posing,
    blob: &[Vec3],
    axes: &[Vec3; 4],
    scan: &ScanIndex,
    start: Option<[f32; 3]>,
    descend: bool,
) -> Option<FingerFit> {
    let mut o = base.clone();
    o.digit_rotations[f] = [None; 3];
    let (p0, x0, _) = posed_in(arm, rig, shape, kp, &o, hand)?;
    let digit_blob = DigitBlob::new(arm, rig, f, &hand.verts, (&p0, &x0), blob, FINGER_GATE);
    let mc: [Quat; 4] = std::array::from_fn(|i| p0.bones[rig.metacarpal[i]].rotation);
    let (w, distal, palmar) = hand_frame(&p0.keypoints, arm.side());
    let knuckle = p0.keypoints[digit_keypoint(f, 0)];
    tracing::debug!(
        "finger {f}: axis . distal {:.2}, axis . palmar {:.2}",
        (mc[f - 1] * axes[f - 1]).dot(distal),
        (mc[f - 1] * axes[f - 1]).dot(palmar)
    );
    let eval = |o: &mut PoseOverrides, a: [f32; 3]| -> Option<(f32, f32)> {
        if (0..3).any(|j| a[j] < FINGER_MIN_DEG[j] || a[j] > FINGER_MAX_DEG[j]) {
            return Some((f32::INFINITY, 0.0));
        }
        set_curl(o, axes, &mc, f, a);
        let (p, x, n) = posed_in(arm, rig, shape, kp, o, hand)?;
        for j in 1..4 {
            let k = p.keypoints[digit_keypoint(f, j)];
            let back = (k - knuckle).dot(distal) < 0.0;
            let plane = (k - w).dot(palmar) - (knuckle - w).dot(palmar);
            if back && plane < PALM_CLEARANCE_M {
                return Some((f32::INFINITY, 0.0));
            }
        }
        // Clear of the other digits' centre lines (the fist's fingers lie side by side).
        let probes = [
            p.keypoints[digit_keypoint(f, 1)],
            (p.keypoints[digit_keypoint(f, 1)] + p.keypoints[digit_keypoint(f, 2)]) * 0.5,
            p.keypoints[digit_keypoint(f, 2)],
            (p.keypoints[digit_keypoint(f, 2)] + p.keypoints[digit_keypoint(f, 3)]) * 0.5,
            p.keypoints[digit_keypoint(f, 3)],
        ];
        let clash: f32 = probes
            .iter()
            .map(|&q| {
                let d = (0..5)
                    .filter(|&g| g != f)
                    .flat_map(|g| (usize::from(g == 0)..3).map(move |j| (g, j)))
                    .map(|(g, j)| {
                        segment_distance(
                            q,
                            p.keypoints[digit_keypoint(g, j)],
                            p.keypoints[digit_keypoint(g, j + 1)],
                        )
                    })
                    .fold(f32::INFINITY, f32::min);
                (FINGER_CLEARANCE_M - d).max(0.0).powi(2)
            })
            .sum();
        let (r, m) = trimmed_residual(&x, &n, own, scan, FINGER_GATE);
        Some((r + digit_blob.residual(&p, &x) + clash, m))
    };
    let (rest_score, _) = eval(&mut o, [0.0; 3])?;
    let mut best = ([0.0f32; 3], f32::INFINITY, 0.0f32);
    let mut starts: Vec<[f32; 3]> = (0..=18)
        .map(|i| {
            let c = -10.0 + 5.0 * i as f32;
            [c, (c * 1.25).max(0.0), (c * 0.6).max(0.0)]
        })
        .collect();
    if let Some(a) = start {
        starts = vec![a];
    }
    let mut profile = Vec::new();
    for a in starts {
        let (r, m) = eval(&mut o, a)?;
        profile.push(format!("{:.0}:{:.1}/{:.0}", a[0], r.sqrt() * 1e3, m * 1e2));
        if r < best.1 {
            best = (a, r, m);
        }
    }
    tracing::trace!("finger {f} curl profile {}", profile.join(" "));
    if descend {
        coordinate_descent(&mut best, |a| eval(&mut o, a))?;
    }
    tracing::debug!(
        "finger {f}: flexion {:?} deg, residual {:.2} mm, matched {:.0} %",
        best.0,
        best.1.sqrt() * 1e3,
        best.2 * 1e2
    );
    if !best.1.is_finite() {
        return None;
    }
    set_curl(&mut o, axes, &mc, f, best.0);
    // How much of the finger beyond its proximal phalanx the scan sees (a fist's middle
    // fingers often not at all: then the search's curl is a guess).
    let distal_matched = {
        let (_, x, n) = posed_in(arm, rig, shape, kp, &o, hand)?;
        let far = region(arm, &rig.digit[f][1..]);
        trimmed_residual(&x, &n, &far, scan, FINGER_GATE).1
    };
    Some(FingerFit {
        rotations: std::array::from_fn(|j| o.digit_rotations[f][j].unwrap_or(Quat::IDENTITY)),
        angles: best.0,
        score: best.1,
        matched: best.2,
        distal_matched,
        rest_score,
    })
}

/// What [`fit_finger`] found.
#[derive(Debug, Clone, Copy)]
struct FingerFit {
    rotations: [Quat; 3],
    /// MCP, PIP, DIP flexion, degrees.
    angles: [f32; 3],
    score: f32,
    /// Fraction of the finger's vertices matched.
    matched: f32,
    /// ... of its middle and distal phalanges' vertices.
    distal_matched: f32,
    /// The score in the template's own pose.
    rest_score: f32,
}

impl FingerFit {
    /// Whether the search's answer is used: enough of the finger matched, or it scores clearly
    /// below the template's pose (a fist's finger half hidden by its neighbours and the thumb:
    /// stroke right medium 82's middle finger matched 26 % and went back to the template's
    /// straight finger, 100 mm off at the tip).
    fn accepted(&self) -> bool {
        self.matched >= FINGER_MIN_MATCHED || self.score < FINGER_CLEARLY_BETTER * self.rest_score
    }

    /// Whether the scan sees enough of the finger to set its curl.
    fn seen(&self) -> bool {
        self.accepted() && self.distal_matched >= FINGER_SEEN
    }
}

/// The fingers whose curl the scan sets: seen ([`FingerFit::seen`]) and, but for the best
/// seen one (most of its middle and distal phalanges matched), within
/// [`FINGER_CURL_SPREAD_DEG`] of its PIP flexion and [`FINGER_MCP_SPREAD_DEG`] of its MCP
/// flexion (a fist's fingers curl together: the
/// simulator's stroke fists 48-62 / 61-74 / 29-38 degrees at MCP / PIP / DIP across the four;
/// on stroke right medium 82 the index, its middle and distal phalanges unseen but 50 %
/// matched on other points, came out at PIP 95 degrees, the seen little finger at 46).
fn trusted(fits: &[Option<FingerFit>; 5]) -> [bool; 5] {
    let best = (1..5)
        .filter_map(|g| fits[g].filter(FingerFit::seen))
        .max_by(|a, b| a.distal_matched.total_cmp(&b.distal_matched));
    std::array::from_fn(|f| {
        fits[f].filter(FingerFit::seen).is_some_and(|ff| {
            best.is_some_and(|b| {
                (ff.angles[1] - b.angles[1]).abs() <= FINGER_CURL_SPREAD_DEG
                    && (ff.angles[0] - b.angles[0]).abs() <= FINGER_MCP_SPREAD_DEG
            })
        })
    })
}

/// The curl a finger whose curl the scan does not set ([`trusted`]) takes: the nearest trusted
/// finger's. `None` when none is.
fn neighbour_curl(fits: &[Option<FingerFit>; 5], f: usize) -> Option<[f32; 3]> {
    let t = trusted(fits);
    (1..5)
        .filter(|&g| t[g])
        .filter_map(|g| fits[g].map(|ff| (g, ff)))
        .min_by_key(|(g, _)| g.abs_diff(f))
        .map(|(_, ff)| ff.angles)
}

/// The distance of `q` from the segment `a`-`b`.
fn segment_distance(q: Vec3, a: Vec3, b: Vec3) -> f32 {
    let ab = b - a;
    let t = ((q - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    q.distance(a + ab * t)
}

/// Thumb search limits, degrees ([`fit_thumb`], round 8): the metacarpal's direction from the
/// CMC in the hand's frame (from the distal axis toward the palmar, then toward the radial),
/// the MCP and IP flexion, and the thumb's roll about its metacarpal (which turns the bend
/// plane of the MCP and IP). Round 7 turned the template's rest thumb (which points radially)
/// about the hand's distal and palmar axes and bent it toward the palm's centre, with no roll:
/// the bend plane then curled the thumb into the fist's hole instead of across the fingers (the
/// simulator's fist bends the thumb ulnar, over the fingers), and with a hand's thumb lengths
/// and the rule's CMC the search put the tip 16-53 mm off. The simulator's fist: the metacarpal
/// 50 deg palmar and 8 ulnar, MCP 36, IP 23.
const THUMB_MIN_DEG: [f32; 5] = [-10.0, -35.0, -10.0, -10.0, -120.0];
const THUMB_MAX_DEG: [f32; 5] = [70.0, 40.0, 80.0, 90.0, 120.0];
/// A thumb joint (or a midpoint between two) behind the nearest scan point's surface by more
/// than this, metres, is penalised ([`thumb_score`]): a joint inside the thumb lies at most a
/// thumb's radius (8-11 mm) behind its own seen skin; deeper, it is in the fist's hole, where
/// the scan sees nothing and the trimmed residual does not notice the thumb missing.
const THUMB_MAX_DEPTH_M: f32 = 0.012;
/// How far [`THUMB_MAX_DEPTH_M`] looks for the nearest scan point, metres.
const THUMB_DEPTH_REACH_M: f32 = 0.04;
/// The thumb's joints and tip (and the midpoints between them) must keep this far from every
/// finger's centre line, metres: as the fingers' [`FINGER_CLEARANCE_M`] (round 7; was 15 mm,
/// a thumb's and a finger's radii, 8-11 mm each, less the skin's give). In a fist the thumb
/// lies over the fingers' middle phalanges; with the fingers a hand's length they fill the
/// fist and 15 mm held the thumb straight beside them (the fit sim test's stroke right seed 5:
/// thumb tip 29 mm off, hand 2.18 mm, where the scan has no point 1.73; with 12 mm 1.67 /
/// 1.50; 18 mm 2.28 / 1.86).
const THUMB_FINGER_CLEARANCE_M: f32 = 0.012;
/// The same for the palm's metacarpals (the palm's half thickness, 13-15 mm, and a thumb's
/// radius, less the skin's give), metres: with the fingers a hand's length the thumb search
/// put the thumb's phalanges through the palm (stroke right small s407: 35 self-intersecting
/// pairs, thumb against the index to ring metacarpals, its tip 80 mm off). The simulator's
/// fists hold the thumb 37 mm or more palmar of the palm's plane.
const THUMB_PALM_CLEARANCE_M: f32 = 0.02;
/// More self-intersecting pairs than this between the posed thumb's phalanges and the palm or
/// the fingers' proximal phalanges ([`thumb_through_palm`]) and [`blob_overrides`] tries the
/// template's finger lengths: with a hand's lengths stroke right medium s312 and stroke left
/// medium s506 had 141 and 147 (the repair's safe pose then 25 and 17 mm off the truth), the
/// other tuning fists 0-3 (whole_job's s7: 1).
const THUMB_THROUGH_PALM_PAIRS: usize = 30;

/// The thumb's score under a pose (the fingers as in it): the thumb's trimmed residual, the
/// blob's distance to the hand, and a penalty for thumb joints (and the midpoints between them)
/// closer than [`THUMB_FINGER_CLEARANCE_M`] to a finger's centre line. With the matched
/// fraction of the thumb's vertices.
#[allow(clippy::too_many_arguments)]
fn thumb_score(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    o: &PoseOverrides,
    own: &[usize],
    hand: &Posing,
    blob: &DigitBlob<'_>,
    scan: &ScanIndex,
) -> Option<(f32, f32)> {
    let (p, x, n) = posed_in(arm, rig, shape, kp, o, hand)?;
    let seg_dist = |q: Vec3| -> f32 {
        (1..5)
            .flat_map(|f| (0..3).map(move |j| (f, j)))
            .map(|(f, j)| {
                segment_distance(
                    q,
                    p.keypoints[digit_keypoint(f, j)],
                    p.keypoints[digit_keypoint(f, j + 1)],
                )
            })
            .fold(f32::INFINITY, f32::min)
    };
    // The palm's centre lines: each metacarpal's bone.
    let palm_dist = |q: Vec3| -> f32 {
        rig.metacarpal
            .iter()
            .map(|&b| segment_distance(q, p.joints[b].0, p.joints[b].1))
            .fold(f32::INFINITY, f32::min)
    };
    let k = [p.keypoints[2], p.keypoints[3], p.keypoints[4]];
    let probes = [k[0], (k[0] + k[1]) * 0.5, k[1], (k[1] + k[2]) * 0.5, k[2]];
    let clash: f32 = probes
        .iter()
        .map(|&q| {
            (THUMB_FINGER_CLEARANCE_M - seg_dist(q)).max(0.0).powi(2)
                + (THUMB_PALM_CLEARANCE_M - palm_dist(q)).max(0.0).powi(2)
        })
        .sum();
    // A joint deeper behind the nearest scanned surface than a thumb's radius lies in the
    // fist's hole, not on its surface ([`THUMB_MAX_DEPTH_M`]).
    let deep: f32 = probes
        .iter()
        .filter_map(|&q| {
            let i = scan.nearest(q, THUMB_DEPTH_REACH_M)?.index as usize;
            let d = scan.normals()[i].dot(q - scan.points()[i]);
            Some((-d - THUMB_MAX_DEPTH_M).max(0.0).powi(2))
        })
        .sum();
    let (r, m) = trimmed_residual(&x, &n, own, scan, FINGER_GATE);
    Some((r + blob.residual(&p, &x) + clash + deep, m))
}

/// The posed template's thumb through the palm: its self-intersecting pairs of triangles
/// between the thumb's phalanges and the metacarpals or the fingers' proximal phalanges (each
/// triangle by its first corner's largest skin weight).
fn thumb_through_palm(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    o: &PoseOverrides,
) -> usize {
    let dominant: Vec<usize> = arm
        .joints()
        .iter()
        .zip(arm.weights())
        .map(|(j, w)| pose::dominant_bone(j, w))
        .collect();
    let thumb = [rig.digit[0][1], rig.digit[0][2]];
    let palm: Vec<usize> = rig
        .metacarpal
        .iter()
        .copied()
        .chain((1..5).map(|f| rig.digit[f][0]))
        .collect();
    let role = |t: &[u32; 3]| {
        let b = dominant[t[0] as usize];
        (thumb.contains(&b), palm.contains(&b))
    };
    let tris: Vec<[u32; 3]> = arm
        .triangles()
        .iter()
        .filter(|t| {
            let (a, b) = role(t);
            a || b
        })
        .copied()
        .collect();
    let Some((_, x, _)) = posed(arm, rig, shape, kp, o) else {
        return 0;
    };
    crate::check::self_intersecting_pairs(&x, &tris)
        .iter()
        .filter(|&&(a, b)| {
            let (ra, rb) = (role(&tris[a as usize]), role(&tris[b as usize]));
            (ra.0 && rb.1) || (ra.1 && rb.0)
        })
        .count()
}

/// Fit the thumb (MCP, IP and tip all missing) with the fingers already posed: the whole thumb
/// turned about its CMC (toward the palm and across it) and its MCP and IP flexed toward the
/// palm's centre, by a coarse grid then coordinate descent on [`thumb_score`]; `previous` (the
/// last answer) is a candidate too. `None` when nothing matches the scan; else the rotations
/// and their score.
#[allow(clippy::too_many_arguments)]
fn fit_thumb(
    arm: &TemplateArm,
    rig: &Rig,
    shape: &Shape,
    kp: &[Option<Vec3>; KEYPOINT_COUNT],
    base: &PoseOverrides,
    own: &[usize],
    hand: &Posing,
    blob: &[Vec3],
    scan: &ScanIndex,
    previous: Option<[Option<Quat>; 3]>,
) -> Option<([Quat; 3], f32)> {
    let mut o = base.clone();
    o.digit_rotations[0] = [None; 3];
    let (p0, x0, _) = posed_in(arm, rig, shape, kp, &o, hand)?;
    let blob = &DigitBlob::new(arm, rig, 0, &hand.verts, (&p0, &x0), blob, FINGER_GATE);
    let k = &p0.keypoints;
    let (w, distal, palmar) = hand_frame(k, arm.side());
    let (cmc, mcp) = (k[1], k[2]);
    let across = k[5] - k[17];
    let radial = (across - distal * across.dot(distal) - palmar * across.dot(palmar))
        .normalize_or(distal.cross(palmar));
    // The palm's centre, a little palmar of the joints' plane: the rest thumb's bend (roll 0)
    // curls toward it.
    let centre = (w + k[9]) * 0.5 + palmar * 0.01;
    let t_dir = (k[4] - mcp).normalize_or(distal);
    let flex0 = t_dir.cross(centre - mcp).normalize_or(distal);
    let m_dir = (mcp - cmc).normalize_or(distal);
    let set = |o: &mut PoseOverrides, a: [f32; 5]| {
        // The metacarpal's direction in the hand's frame (a[0] from the distal axis toward the
        // palmar, a[1] toward the radial), the thumb rolled about it by a[4]; the MCP and IP
        // then flex in the rolled thumb's bend plane.
        let (e, z) = (a[0].to_radians(), a[1].to_radians());
        let t = (distal * e.cos() + palmar * e.sin()) * z.cos() + radial * z.sin();
        let q0 = (Quat::from_rotation_arc(m_dir, t.normalize_or(distal))
            * Quat::from_axis_angle(m_dir, a[4].to_radians()))
        .normalize();
        let flex = (q0 * flex0).normalize_or(flex0);
        o.digit_rotations[0] = [
            Some(q0),
            Some(Quat::from_axis_angle(flex, a[2].to_radians())),
            Some(Quat::from_axis_angle(flex, a[3].to_radians())),
        ];
    };
    let mut eval = |a: [f32; 5]| -> Option<(f32, f32)> {
        if (0..5).any(|j| a[j] < THUMB_MIN_DEG[j] || a[j] > THUMB_MAX_DEG[j]) {
            return Some((f32::INFINITY, 0.0));
        }
        set(&mut o, a);
        thumb_score(arm, rig, shape, kp, &o, own, hand, blob, scan)
    };
    let mut best = ([0.0f32; 5], f32::INFINITY, 0.0f32);
    for a0 in [10.0f32, 35.0, 60.0] {
        for a1 in [-30.0f32, -10.0, 10.0] {
            for c in [0.0f32, 30.0, 60.0] {
                for roll in [-90.0f32, -45.0, 0.0, 45.0, 90.0] {
                    let a = [a0, a1, c, c, roll];
                    let (r, m) = eval(a)?;
                    if r < best.1 {
                        best = (a, r, m);
                    }
                }
            }
        }
    }
    coordinate_descent(&mut best, &mut eval)?;
    tracing::debug!(
        "thumb: metacarpal {:.0} palmar, {:.0} radial, roll {:.0}, MCP {:.0}, IP {:.0} deg, score {:.2} mm, matched {:.0} %",
        best.0[0],
        best.0[1],
        best.0[4],
        best.0[2],
        best.0[3],
        best.1.sqrt() * 1e3,
        best.2 * 1e2
    );
    set(&mut o, best.0);
    let mut out: [Quat; 3] =
        std::array::from_fn(|j| o.digit_rotations[0][j].unwrap_or(Quat::IDENTITY));
    let mut score = best.1;
    let mut matched = best.2;
    if let Some(prev) = previous.filter(|p| p.iter().all(Option::is_some)) {
        o.digit_rotations[0] = prev;
        if let Some((r, m)) = thumb_score(arm, rig, shape, kp, &o, own, hand, blob, scan)
            && r < score
        {
            tracing::debug!("thumb: the last answer kept, {:.2} mm", r.sqrt() * 1e3);
            out = prev.map(|q| q.unwrap_or(Quat::IDENTITY));
            (score, matched) = (r, m);
        }
    }
    (score.is_finite() && matched >= FINGER_MIN_MATCHED).then_some((out, score))
}

/// Round 2's search (kept as a second opinion; see [`overrides_from`]): the hand's rotation
/// by the pronation x flexion x deviation grid and the wrist's length along the forearm line
/// by the palm and forearm's fit, then each missing phalanx by its own flexion search.
#[allow(clippy::too_many_lines)]
fn legacy_overrides(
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
    let (_, palm, forearm) = palm_and_forearm(arm, rig);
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
        let both: Vec<usize> = palm.iter().chain(&forearm).copied().collect();
        let at = |len: f32| centre + axis * (len - (centre - elbow).dot(axis));
        // The hand's way round at the template's forearm length, then the length with that.
        o.wrist = Some(at(rest_len * 1.1));
        let start = fit_hand(arm, rig, shape, keypoints, &o, &palm, scan, true, None).map(|h| h.0);
        let search = WristSearch {
            palm: &palm,
            both: &both,
            rest_len,
            coarse: false,
            start,
        };
        if let Some((w, q)) = search.run(arm, rig, shape, keypoints, scan, &o, at) {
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

/// The wrist's length along the forearm's line when the wrist is missing: 0.8-1.2 times the
/// template's forearm length in 2.5 % steps, the hand turned to the palm at each
/// ([`fit_hand`], `coarse` and from `start`), the length whose palm and forearm fit the scan
/// best kept.
struct WristSearch<'a> {
    palm: &'a [usize],
    both: &'a [usize],
    rest_len: f32,
    coarse: bool,
    start: Option<Quat>,
}

impl WristSearch<'_> {
    /// The wrist and the hand's rotation, `at(length)` placing the wrist on the line.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        arm: &TemplateArm,
        rig: &Rig,
        shape: &Shape,
        keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
        scan: &ScanIndex,
        base: &PoseOverrides,
        at: impl Fn(f32) -> Vec3,
    ) -> Option<(Vec3, Quat)> {
        let mut o = base.clone();
        let mut best: Option<(f32, Vec3, Quat)> = None;
        for i in 0..=16 {
            let len = self.rest_len * (0.8 + 0.025 * i as f32);
            let w = at(len);
            o.wrist = Some(w);
            let Some((q, _)) = fit_hand(
                arm,
                rig,
                shape,
                keypoints,
                &o,
                self.palm,
                scan,
                self.coarse,
                self.start,
            ) else {
                continue;
            };
            let mut oq = o.clone();
            oq.hand_rotation = Some(q);
            let Some((_, x, n)) = posed(arm, rig, shape, keypoints, &oq) else {
                continue;
            };
            let (r, _) = residual(&x, &n, self.both, scan);
            tracing::debug!(
                "wrist search: len {:.1} mm residual {:.3} mm",
                len * 1e3,
                r.sqrt() * 1e3
            );
            if best.is_none_or(|b| r < b.0) {
                best = Some((r, w, q));
            }
        }
        best.map(|(_, w, q)| (w, q))
    }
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

/// Coordinate descent over joint angles (degrees) in steps of 8, 4 and 2 degrees from `best`
/// (angles, score, matched fraction), each angle walked both ways while the score `eval` gives
/// falls; `None` when `eval` fails.
fn coordinate_descent<const N: usize>(
    best: &mut ([f32; N], f32, f32),
    mut eval: impl FnMut([f32; N]) -> Option<(f32, f32)>,
) -> Option<()> {
    for step in [8.0f32, 4.0, 2.0] {
        for j in 0..N {
            for s in [-1.0f32, 1.0] {
                loop {
                    let mut a = best.0;
                    a[j] += s * step;
                    let (r, m) = eval(a)?;
                    if r < best.1 {
                        *best = (a, r, m);
                    } else {
                        break;
                    }
                }
            }
        }
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The palm-normal convention of [`hand_frame`] on the built-in templates: the rest
    /// fingertips lie on the palmar side of their MCPs, and flexing a finger by a positive
    /// angle about [`rest_flex_axes`] moves its tip further palmar.
    #[test]
    fn template_palmar_convention() {
        for side in [Side::Left, Side::Right] {
            let arm = limbrig_template::builtin(side).unwrap();
            let rig = Rig::new(&arm).unwrap();
            let shape = arm.default_shape();
            let kp: [Vec3; KEYPOINT_COUNT] =
                std::array::from_fn(|k| shape.points[usize::from(arm.keypoints()[k])]);
            let (_, distal, palmar) = hand_frame(&kp, side);
            let axes = rest_flex_axes(&arm, &rig, &shape);
            for f in 1..5 {
                let mcp = kp[digit_keypoint(f, 0)];
                let tip = kp[digit_keypoint(f, 3)];
                let flexed = mcp + Quat::from_axis_angle(axes[f - 1], 0.5) * (tip - mcp);
                eprintln!(
                    "{side:?} finger {f}: tip palmar {:.1} mm, flexed 0.5 rad {:.1} mm, distal {:.1}",
                    (tip - mcp).dot(palmar) * 1e3,
                    (flexed - mcp).dot(palmar) * 1e3,
                    (tip - mcp).dot(distal) * 1e3
                );
                assert!((flexed - mcp).dot(palmar) > (tip - mcp).dot(palmar));
            }
        }
    }

    /// Posing a region only gives the region exactly what posing the whole mesh does (the
    /// searches score with [`posed_in`]; their answers must not depend on it), for a hand
    /// turned and a finger curled, on both templates.
    #[test]
    fn posing_a_region_matches_posing_the_whole_mesh_on_it() {
        for side in [Side::Left, Side::Right] {
            let arm = limbrig_template::builtin(side).unwrap();
            let rig = Rig::new(&arm).unwrap();
            let shape = arm.default_shape();
            let kp: [Option<Vec3>; KEYPOINT_COUNT] =
                std::array::from_fn(|k| Some(shape.points[usize::from(arm.keypoints()[k])]));
            let mut o = PoseOverrides {
                hand_rotation: Some(Quat::from_euler(glam::EulerRot::XYZ, 0.3, -0.2, 0.5)),
                ..PoseOverrides::default()
            };
            o.digit_rotations[2][1] = Some(Quat::from_rotation_x(0.7));
            let bones: Vec<usize> = std::iter::once(rig.wrist)
                .chain(rig.metacarpal)
                .chain(rig.digit.iter().flatten().copied())
                .collect();
            let hand = region(&arm, &bones);
            assert!(hand.len() > 100 && hand.len() < arm.positions().len());
            let posing = Posing::new(&arm, &rig, &shape, &hand);
            let (p, x, n) = posed(&arm, &rig, &shape, &kp, &o).unwrap();
            let (pr, xr, nr) = posed_in(&arm, &rig, &shape, &kp, &o, &posing).unwrap();
            assert_eq!(p, pr);
            for &v in &hand {
                assert_eq!(x[v], xr[v], "vertex {v}");
                assert_eq!(n[v], nr[v], "normal {v}");
            }
            // It does skip the rest: the upper arm is not skinned.
            let upper = region(&arm, &rig.upper);
            assert!(
                upper
                    .iter()
                    .any(|&v| xr[v] == Vec3::ZERO && x[v] != Vec3::ZERO)
            );
        }
    }

    /// The one-digit blob term is the whole hand's, exactly: for a finger curled and the
    /// thumb turned from where the still part was found, and when more than the digit moved
    /// (the hand turned: the whole hand's look-up).
    #[test]
    fn a_digits_blob_term_is_the_whole_hands() {
        let side = Side::Right;
        let arm = limbrig_template::builtin(side).unwrap();
        let rig = Rig::new(&arm).unwrap();
        let shape = arm.default_shape();
        let mut kp: [Option<Vec3>; KEYPOINT_COUNT] =
            std::array::from_fn(|k| Some(shape.points[usize::from(arm.keypoints()[k])]));
        // The digits' joints beyond the knuckles missing, as on a fist: their rotations pose them.
        for f in 0..5 {
            for j in 1..4 {
                kp[digit_keypoint(f, j)] = None;
            }
        }
        let bones: Vec<usize> = std::iter::once(rig.wrist)
            .chain(rig.metacarpal)
            .chain(rig.digit.iter().flatten().copied())
            .collect();
        let hand = region(&arm, &bones);
        let posing = Posing::new(&arm, &rig, &shape, &hand);
        let o0 = PoseOverrides::default();
        let (p0, x0, _) = posed_in(&arm, &rig, &shape, &kp, &o0, &posing).unwrap();
        // Samples: the rest hand's vertices pushed off by up to 12 mm, some beyond the gate.
        let blob: Vec<Vec3> = hand
            .iter()
            .step_by(3)
            .enumerate()
            .map(|(i, &v)| {
                let t = i as f32;
                x0[v] + Vec3::new(t.sin(), (1.7 * t).cos(), (0.3 * t).sin()) * 0.007
            })
            .collect();
        for (f, j, angle) in [(2, 0, 0.6f32), (2, 1, 1.1), (0, 0, 0.5), (4, 2, 0.4)] {
            let term = DigitBlob::new(&arm, &rig, f, &hand, (&p0, &x0), &blob, FINGER_GATE);
            assert!(!term.moving.is_empty() && term.moving.len() < hand.len() / 2);
            let mut o = o0.clone();
            o.digit_rotations[f][j] = Some(Quat::from_rotation_z(angle));
            let (p, x, _) = posed_in(&arm, &rig, &shape, &kp, &o, &posing).unwrap();
            let whole = blob_residual(&x, &hand, &blob, FINGER_GATE);
            assert_eq!(term.residual(&p, &x), whole, "digit {f} phalanx {j}");
            let rest = blob_residual(&x0, &hand, &blob, FINGER_GATE);
            assert!(whole > rest, "digit {f} phalanx {j}: {whole} vs {rest}");
            // The hand turned too: not the digit's move alone.
            o.hand_rotation = Some(Quat::from_rotation_x(0.2));
            let (p, x, _) = posed_in(&arm, &rig, &shape, &kp, &o, &posing).unwrap();
            assert_eq!(
                term.residual(&p, &x),
                blob_residual(&x, &hand, &blob, FINGER_GATE)
            );
        }
    }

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
