//! The 23 keypoints in the scan frame: the hand landmarks merged across acquisitions (a robust
//! centre, outlying acquisitions rejected), and the elbow and arm start from the scanned arm's
//! centreline (the forearm's and the upper arm's axes, each a robust line through per-slice circle
//! centres; the elbow where they meet, the arm start where the scan ends along the upper arm).
//! A keypoint that cannot be found is left missing, never invented.

use glam::{DVec3, Vec3};
use limbrig_geometry::hand_proportions::{BK_FINGER_MM, BK_PULP_MM, palm_mm};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, HAND_LANDMARK_COUNT, KEYPOINT_NAMES};

use crate::axis::{
    Axis, AxisFit, SliceCircle, fit_aligned_ellipse, fit_axis, fit_axis_loose_and_tight,
    principal_direction,
};
use crate::scandir::{Keypoint, KeypointSource, Keypoints, Side};

/// An estimate farther than this from the others' median is an outlier, metres (unless the
/// estimates scatter more: then 2.5 times their median distance).
pub const LANDMARK_OUTLIER_M: f64 = 0.006;

/// Merge each landmark's estimates (one per acquisition that found it, scan frame).
#[must_use]
pub fn merge_landmarks(estimates: &[[Option<DVec3>; HAND_LANDMARK_COUNT]]) -> Vec<Keypoint> {
    (0..HAND_LANDMARK_COUNT)
        .map(|i| {
            let c: Vec<DVec3> = estimates.iter().filter_map(|e| e[i]).collect();
            merge_one(i, &c)
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Two acquisitions whose estimates of one landmark are farther apart than this cannot both be
/// right, and nothing tells which is: the landmark is left missing, metres.
pub const LANDMARK_DISAGREE_M: f64 = 0.008;

fn merge_one(i: usize, c: &[DVec3]) -> Keypoint {
    if c.is_empty() {
        return Keypoint::missing(i);
    }
    if c.len() == 2 && c[0].distance(c[1]) > LANDMARK_DISAGREE_M {
        return Keypoint {
            seen: 2,
            ..Keypoint::missing(i)
        };
    }
    let m = DVec3::new(
        median(c.iter().map(|p| p.x).collect()),
        median(c.iter().map(|p| p.y).collect()),
        median(c.iter().map(|p| p.z).collect()),
    );
    let d: Vec<f64> = c.iter().map(|p| p.distance(m)).collect();
    let limit = LANDMARK_OUTLIER_M.max(2.5 * median(d.clone()));
    let inl: Vec<DVec3> = c
        .iter()
        .zip(&d)
        .filter(|(_, d)| **d <= limit)
        .map(|(p, _)| *p)
        .collect();
    let inl = if inl.is_empty() { vec![m] } else { inl };
    let pos = inl.iter().copied().sum::<DVec3>() / inl.len() as f64;
    let spread =
        (inl.iter().map(|p| p.distance_squared(pos)).sum::<f64>() / inl.len() as f64).sqrt();
    Keypoint {
        index: i,
        name: KEYPOINT_NAMES[i],
        position: Some(pos.to_array()),
        source: KeypointSource::Landmarks,
        spread_mm: Some(spread * 1e3),
        agreed: inl.len(),
        seen: c.len(),
        note: None,
        note_mm: None,
    }
}

/// The points the centreline is found from: the scan on a 2 mm grid (dense enough for every
/// 10 mm slice of the upper arm to hold its circle, sparse enough to be quick).
///
/// # Errors
/// The voxel grid's error for a degenerate cloud.
pub fn centreline_points(
    scan: &limbrig_geometry::PointCloud,
) -> Result<Vec<Vec3>, limbrig_geometry::VoxelError> {
    let plain = limbrig_geometry::PointCloud::new(scan.positions().to_vec());
    Ok(limbrig_geometry::voxel::voxel_downsample(&plain, 0.002)?
        .positions()
        .to_vec())
}

/// The scanned arm's centreline.
#[derive(Debug, Clone, PartialEq)]
pub struct Centreline {
    /// The forearm's axis (with its slices).
    pub forearm: AxisFit,
    /// The upper arm's axis, when enough of it was scanned.
    pub upper_arm: Option<AxisFit>,
    /// The elbow: where the two axes pass closest (when they are at least 20 degrees apart).
    pub elbow: Option<DVec3>,
    /// The arm start: the proximal end of the scan on the upper arm's axis (or the forearm's).
    pub arm_start: Option<DVec3>,
    /// Angle between the axes, radians (elbow flexion as scanned).
    pub flexion: Option<f64>,
    /// Closest distance between the two axes, metres (a check on the elbow).
    pub axes_gap: Option<f64>,
}

/// Find the centreline of a merged scan. `hint` is a direction roughly along the forearm towards
/// the hand (the ring's axis); `hand` an optional hand landmark centre that fixes which end is the
/// hand when the hint is not enough.
#[must_use]
pub fn centreline(points: &[Vec3], hint: DVec3) -> Option<Centreline> {
    let (c, mut d) = principal_direction(points)?;
    if d.dot(hint) < 0.0 {
        d = -d;
    }
    // The loose axis (the slices within 4 mm) picks the upper arm's points; the axis itself is
    // the one from the slices that hold to a straight line (the wrist and elbow lie on it: see
    // `FOREARM_TIGHT_M`).
    let (forearm, tight) = fit_axis_loose_and_tight(
        points,
        &Axis {
            origin: c,
            direction: d,
        },
        0.010,
        0.004,
        FOREARM_TIGHT_M,
    )?;
    let loose = forearm.axis;
    let first = forearm.slices.first()?;
    let r_prox = first.radius;
    let near_elbow = loose.at(first.along);
    // Upper-arm points: proximal of the forearm's straight part and well off its axis.
    let upper: Vec<Vec3> = points
        .iter()
        .copied()
        .filter(|p| {
            let q = p.as_dvec3();
            loose.along(q) < first.along + 0.03 && loose.distance(q) > r_prox + 0.012
        })
        .collect();
    let forearm = tight;
    let fa = forearm.axis;
    let mut out = Centreline {
        forearm: forearm.clone(),
        upper_arm: None,
        elbow: None,
        arm_start: None,
        flexion: None,
        axes_gap: None,
    };
    let proximal_end = |axis: &Axis, pts: &[Vec3], sign: f64| {
        let mut u: Vec<f64> = pts
            .iter()
            .map(|p| sign * axis.along(p.as_dvec3()))
            .collect();
        u.sort_by(f64::total_cmp);
        let k = ((u.len() as f64 * 0.995) as usize).min(u.len().saturating_sub(1));
        u.get(k).map(|&v| axis.at(sign * v))
    };
    if upper.len() >= 400
        && let Some(circles) = upper_axis(&upper, &fa, near_elbow)
        && let ua = refine_upper_axis(points, &fa, &circles).unwrap_or_else(|| circles.clone())
        && let Some((on_fa, on_ua, angle)) = fa.closest_points(&ua.axis)
    {
        out.flexion = Some(angle);
        out.axes_gap = Some(on_fa.distance(on_ua));
        if angle > 20f64.to_radians() && on_fa.distance(on_ua) < 0.03 {
            // On the forearm's axis: it is the longer, better determined of the two.
            out.elbow = Some(on_fa);
            // The proximal end of the scan on the upper arm's axis: where its slices stop
            // holding the limb's whole skin. The slice counts are those of the circle fit's
            // slices, which `END_COUNT_FRACTION` was set on (the ellipses' slices, cut from
            // 30 mm past the elbow, ended 8-15 mm short on two unseen sports sessions whose
            // counts fall steadily along the arm); the point goes onto the refitted axis.
            out.arm_start = scan_end(&circles, UPPER_SLICE_M)
                .map(|p| ua.axis.at(ua.axis.along(p)))
                .or_else(|| proximal_end(&ua.axis, &upper, 1.0));
        }
        out.upper_arm = Some(ua);
    }
    if out.arm_start.is_none() {
        // A straight arm (or no upper arm): the scan's proximal end on the forearm's axis.
        out.arm_start = proximal_end(&fa, points, -1.0);
    }
    Some(out)
}

/// The forearm's axis is refitted to the slice centres within this of it, metres
/// ([`crate::axis::fit_axis_tight`]): the centres of the straight part lie within 0.6 mm of the
/// true axis on the demo sessions (seeds 71-82), the first slices past the wrist and next to the elbow 1-4 mm
/// off. With it the axis passes 0.1-0.7 mm from the true wrist and elbow (was 1.2-2.3 mm), and
/// the elbow's error across the forearm fell from 1.2-2.4 mm to 0.1-0.7 mm.
pub const FOREARM_TIGHT_M: f64 = 0.0014;

/// Slice thickness along the upper arm's axis, metres.
const UPPER_SLICE_M: f64 = 0.010;

/// The upper arm's axis from the points proximal of the forearm and off its axis. A short
/// scanned upper arm (100 mm of a limb 80 mm across) has no clear principal direction, so two
/// starts are tried: the points' principal direction and the direction from the forearm's
/// proximal end (near the elbow) to their centroid; each fit is re-sliced along its own axis
/// (slices cut across a tilted start are ellipses whose centres pull the line towards the start)
/// until it settles. The fit that meets the forearm's axis (gap under 30 mm, 20 degrees or more
/// apart) with the most inlier slices wins, the lower RMS breaking ties.
fn upper_axis(upper: &[Vec3], fa: &Axis, near_elbow: DVec3) -> Option<AxisFit> {
    let (uc, pca) = principal_direction(upper)?;
    let towards = (uc - near_elbow).normalize_or(pca);
    let mut best: Option<(bool, usize, f64, AxisFit)> = None;
    for mut d in [pca, towards] {
        // Oriented from the elbow towards the shoulder.
        if d.dot(uc - near_elbow) < 0.0 {
            d = -d;
        }
        let mut axis = Axis {
            origin: uc,
            direction: d,
        };
        let mut fit = None;
        for _ in 0..4 {
            let Some(f) = fit_axis(upper, &axis, UPPER_SLICE_M, 0.005) else {
                break;
            };
            let turned = f.axis.direction.dot(axis.direction).clamp(-1.0, 1.0).acos();
            axis = f.axis;
            fit = Some(f);
            if turned < 1f64.to_radians() {
                break;
            }
        }
        let Some(f) = fit else { continue };
        let meets = fa
            .closest_points(&f.axis)
            .is_some_and(|(a, b, angle)| angle > 20f64.to_radians() && a.distance(b) < 0.03);
        let better = best
            .as_ref()
            .is_none_or(|(m, n, r, _)| (meets, f.slices.len(), -f.rms) > (*m, *n, -*r));
        if better {
            best = Some((meets, f.slices.len(), f.rms, f));
        }
    }
    best.map(|b| b.3)
}

/// The upper arm's slices nearer the elbow than this (along its axis) are left out of
/// [`refine_upper_axis`], metres: there the skin blends into the forearm and the olecranon.
const UPPER_REFINE_FROM_M: f64 = 0.03;

/// Points farther than this from the upper arm's axis are not its skin, metres (the simulated
/// and the template's upper arms are 80-100 mm across).
const UPPER_REFINE_RADIUS_M: f64 = 0.07;

/// A slice of the upper arm needs this many points of the centreline's 2 mm grid (a 10 mm slice
/// of the 140 degrees of skin the ring sees holds ~250).
const UPPER_REFINE_MIN_POINTS: usize = 40;

/// The upper arm's axis refitted to the centres of ellipses whose axes lie along the elbow's
/// flexion axis (the normal of the plane of the two axes) and across it, one per 10 mm slice.
///
/// The ring sees the upper arm over ~140 degrees only (the side towards the forearm and one
/// flank), and its section is oval (in the simulator 0.88 deep for its width, wider along the
/// flexion axis): a circle through such an arc centres 2-6 mm off the true axis (too far from the
/// flat side, too near the round one), the line through those centres was tilted 1-6 degrees, and
/// the elbow where it meets the forearm's axis lay 0.2-7 mm proximal of the truth (seeds 71-82).
/// An oval section is mirror-symmetric about the plane of flexion and about the plane across it,
/// so its axes lie along those two directions; an ellipse with its axes fixed along them fits a
/// one-sided arc without that pull (on seeds 71-82 the elbow along the forearm -1.1..-0.2 mm,
/// the axis within 0.2-2.9 degrees of the truth). Each pass re-cuts the slices square to the
/// last line; it stops when the line turns less than 0.05 degrees. `None` when fewer than four
/// slices fit (the old circle-centre axis is kept).
fn refine_upper_axis(points: &[Vec3], fa: &Axis, ua: &AxisFit) -> Option<AxisFit> {
    let (elbow, _, _) = fa.closest_points(&ua.axis)?;
    let mut axis = Axis {
        origin: elbow,
        direction: ua.axis.direction,
    };
    let cut = |axis: &Axis| -> Option<AxisFit> {
        let n = fa.direction.cross(axis.direction).try_normalize()?;
        let m = axis.direction.cross(n);
        let mut bins: std::collections::BTreeMap<i64, Vec<(f64, f64)>> = Default::default();
        for p in points {
            let d = p.as_dvec3() - axis.origin;
            let x = d.dot(axis.direction);
            let (u, v) = (d.dot(n), d.dot(m));
            if x >= UPPER_REFINE_FROM_M && u * u + v * v <= UPPER_REFINE_RADIUS_M.powi(2) {
                bins.entry((x / UPPER_SLICE_M).floor() as i64)
                    .or_default()
                    .push((u, v));
            }
        }
        let slices: Vec<SliceCircle> = bins
            .into_iter()
            .filter(|(_, v)| v.len() >= UPPER_REFINE_MIN_POINTS)
            .filter_map(|(k, v)| {
                let (uc, vc, a, b) = fit_aligned_ellipse(&v)?;
                let plausible =
                    (0.015..0.1).contains(&a) && (0.015..0.1).contains(&b) && uc.hypot(vc) < 0.03;
                let along = (k as f64 + 0.5) * UPPER_SLICE_M;
                plausible.then(|| SliceCircle {
                    along,
                    centre: axis.at(along) + n * uc + m * vc,
                    radius: (a * b).sqrt(),
                    points: v.len(),
                })
            })
            .collect();
        if slices.len() < 4 {
            return None;
        }
        let centres: Vec<Vec3> = slices.iter().map(|s| s.centre.as_vec3()).collect();
        let (c, mut d) = principal_direction(&centres)?;
        if d.dot(axis.direction) < 0.0 {
            d = -d;
        }
        let line = Axis {
            origin: c,
            direction: d,
        };
        let rms = (slices
            .iter()
            .map(|s| line.distance(s.centre).powi(2))
            .sum::<f64>()
            / slices.len() as f64)
            .sqrt();
        Some(AxisFit {
            axis: line,
            slices,
            rms,
        })
    };
    for _ in 0..8 {
        let fit = cut(&axis)?;
        let turned = fit
            .axis
            .direction
            .dot(axis.direction)
            .clamp(-1.0, 1.0)
            .acos();
        let (on_fa, _, _) = fa.closest_points(&fit.axis)?;
        let next = Axis {
            origin: fit.axis.at(fit.axis.along(on_fa)),
            direction: fit.axis.direction,
        };
        let shift = next.origin.distance(axis.origin);
        axis = next;
        if turned < 0.05f64.to_radians() && shift < 5e-5 {
            break;
        }
    }
    // The slices cut square to the final line, measured from its point nearest the elbow.
    cut(&axis).map(|f| AxisFit {
        axis: Axis {
            origin: f.axis.at(f.axis.along(axis.origin)),
            direction: f.axis.direction,
        },
        ..f
    })
}

/// Below this fraction of the limb's slice point count (the most any inner slice holds) the
/// scan is ending. The centreline's points are on a 2 mm grid, so a slice's count is the skin
/// area seen in it: flat along the limb where the ring sees all of its side, falling where the
/// coverage thins and where the scan stops. It does not mark where the simulated arm's round
/// cap begins (the true arm start): a sphere's zone holds as much skin per millimetre of axis
/// as the cylinder it closes (Archimedes), so the counts fall only where the ring's view of the
/// arm ends, 10-26 mm past the truth on the 48 demos of matrix4-7 (seeds 301-612; the truth at
/// 0.72-0.96 of the inner slices' median count). The reference is the best-covered inner slice,
/// not their median: on a scan whose counts fall steadily along the upper arm (the ring's
/// coverage thinning towards the shoulder, s305: 321, 305, 306, 274, 251, 225, 113) the median
/// is pulled down with them and a fraction of it crossed 8.7 mm early. Set on those 48 demos
/// (round 8): the arm start along the axis -8.7..+5.1 mm, median |2.3| with 0.85 of the median
/// (round 3's rule) -> -5.4..+4.7, median |2.0| with 0.78 of the best; the upper arm's length
/// within 3 mm on 33 -> 39 of the 48, at most 9.5 -> 5.7 mm off (0.765-0.80: 35-39 of 48, at
/// most 8.2 mm; from 0.805 a steady fall crosses early, 20 mm).
const END_COUNT_FRACTION: f64 = 0.78;

/// Where the scan ends along an axis fit's slices (sorted from the elbow outwards): where the
/// slices' point counts fall below [`END_COUNT_FRACTION`] of the best-covered inner slice's
/// (the middle half), searched from the middle on and interpolated between slice centres; the
/// far edge of the last slice when none falls (a scan cut off square).
fn scan_end(fit: &AxisFit, slice_m: f64) -> Option<DVec3> {
    let s = &fit.slices;
    let last = s.last()?;
    if s.len() < 4 {
        return Some(fit.axis.at(last.along));
    }
    let best = s[s.len() / 4..s.len() - s.len() / 4]
        .iter()
        .map(|x| x.points)
        .max()?;
    let threshold = END_COUNT_FRACTION * best as f64;
    for w in s[s.len() / 2 - 1..].windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let (na, nb) = (a.points as f64, b.points as f64);
        if nb < threshold {
            let u = if na >= threshold {
                a.along + (na - threshold) / (na - nb) * (b.along - a.along)
            } else {
                a.along
            };
            return Some(fit.axis.at(u));
        }
    }
    Some(fit.axis.at(last.along + 0.5 * slice_m))
}

/// A merged wrist farther than this from the forearm's centreline is wrong and nulled, metres.
/// The wrist joint centre lies on the forearm's axis (the radiocarpal joint is the forearm's
/// end, whatever the hand's flexion or deviation; so in the simulator too, whose forearm is
/// built on the elbow-wrist line), which the scan gives to 0.1-0.7 mm there
/// ([`FOREARM_TIGHT_M`]); the lifted wrists scatter 2-5 mm across it when right, 10 mm and
/// more when the network misread the hand.
pub const WRIST_OFF_AXIS_M: f64 = 0.008;

/// The plausible span from the wrist joint centre to the middle finger's MCP over the
/// knuckles' width (index MCP to little finger MCP, joint centres). Adult hands measure about
/// 1.5-1.8 (the simulator's 1.60-1.64 on every size); a wrist outside this band lies 15 mm or
/// more along the hand from where its knuckles put it and is nulled.
pub const WRIST_SPAN_OVER_KNUCKLES: [f64; 2] = [1.35, 1.95];

/// `keypoints.json` note: the merged wrist was moved onto the forearm's centreline.
pub const WRIST_MOVED_ONTO_CENTRELINE: &str = "wrist moved onto the forearm's centreline";
/// `keypoints.json` note: the merged wrist lay off the forearm's centreline and was nulled.
pub const WRIST_OFF_CENTRELINE: &str = "wrist nulled: off the forearm's centreline";
/// `keypoints.json` note: the merged wrist's span to the knuckles was implausible; nulled.
pub const WRIST_SPAN_IMPLAUSIBLE: &str =
    "wrist nulled: its span to the middle MCP does not fit the knuckles' width";

/// The host's check of the merged wrist against the scan and the hand: a wrist farther than
/// [`WRIST_OFF_AXIS_M`] from the forearm's centreline, or at a span from the middle MCP outside
/// [`WRIST_SPAN_OVER_KNUCKLES`] times the knuckles' width (when the index, middle and little
/// finger MCPs are measured), is nulled; otherwise it is moved onto the centreline (the
/// landmark's error across the forearm is the lift's depth; the centreline's is a fraction of a
/// millimetre). The keypoint's `note` says which.
pub fn check_wrist(k: &mut Keypoints, forearm: &Axis) {
    let Some(w) = k.0[0].point() else { return };
    if k.0[0].source != KeypointSource::Landmarks {
        return;
    }
    let off = forearm.distance(w);
    let null = |kp: &mut Keypoint, note: &'static str, mm: f64| {
        *kp = Keypoint {
            seen: kp.seen,
            agreed: kp.agreed,
            note: Some(note),
            note_mm: Some(mm),
            ..Keypoint::missing(0)
        };
    };
    if off > WRIST_OFF_AXIS_M {
        null(&mut k.0[0], WRIST_OFF_CENTRELINE, off * 1e3);
        return;
    }
    let on = forearm.at(forearm.along(w));
    if let (Some(i), Some(m), Some(p)) = (k.0[5].point(), k.0[9].point(), k.0[17].point()) {
        let width = i.distance(p);
        let ratio = on.distance(m) / width.max(1e-6);
        if width > 0.02
            && !(WRIST_SPAN_OVER_KNUCKLES[0]..=WRIST_SPAN_OVER_KNUCKLES[1]).contains(&ratio)
        {
            let expected =
                0.5 * (WRIST_SPAN_OVER_KNUCKLES[0] + WRIST_SPAN_OVER_KNUCKLES[1]) * width;
            null(
                &mut k.0[0],
                WRIST_SPAN_IMPLAUSIBLE,
                (on.distance(m) - expected).abs() * 1e3,
            );
            return;
        }
    }
    k.0[0].position = Some(on.to_array());
    k.0[0].note = Some(WRIST_MOVED_ONTO_CENTRELINE);
    k.0[0].note_mm = Some(off * 1e3);
}

/// `keypoints.json` note: the wrist is the median, along the forearm's centreline, of the
/// cameras' own wrists seen from the palm's side (`note_mm`: how far it moved the merged one).
pub const WRIST_FROM_PALM_VIEWS: &str = "wrist from the palm-side camera views";

/// A camera faces the palm when its ray to the wrist runs at least this far along the back of
/// the hand's normal (cosine; the ray enters through the palm).
pub const PALM_FACING_COS: f64 = 0.6;

/// A camera's wrist farther than this from the forearm's centreline is a misread, metres. A
/// palm-side view looks along the back of the hand's normal, so its depth error (the lift's,
/// -15..+8 mm by session in round 4) lies across the forearm: on seeds 71-82 the palm-side
/// wrists lay 4-13 mm off the centreline, within 2-7 mm of the true wrist along it.
pub const WRIST_VIEW_OFF_AXIS_M: f64 = 0.02;

/// The palm-side views needed for [`wrist_from_palm_views`].
pub const PALM_VIEWS_MIN: usize = 2;

/// The wrist from the palm-side views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PalmWrist {
    /// On the forearm's centreline, scan frame, metres.
    pub position: DVec3,
    /// Palm-side views used.
    pub views: usize,
    /// Views with a wrist in all (every facing).
    pub seen: usize,
    /// Median distance of the used views from the median along the axis, mm.
    pub spread_mm: f64,
}

impl PalmWrist {
    /// The keypoint; `moved_mm` is how far it lies from the merged wrist, if there was one.
    #[must_use]
    pub fn keypoint(&self, moved_mm: Option<f64>) -> Keypoint {
        Keypoint {
            index: 0,
            name: KEYPOINT_NAMES[0],
            position: Some(self.position.to_array()),
            source: KeypointSource::Landmarks,
            spread_mm: Some(self.spread_mm),
            agreed: self.views,
            seen: self.seen,
            note: Some(WRIST_FROM_PALM_VIEWS),
            note_mm: moved_mm,
        }
    }
}

/// The wrist from every camera's own wrist (`(eye, wrist)` pairs in the scan frame), using only
/// the views that face the palm: the median of their places along the forearm's centreline, put
/// on it. Round 4 measured each view's error along the forearm against the simulator's truth by
/// its facing (60 acquisitions): from the palm +1.3 mm median, from the back +6.1 (quartiles
/// +1.6..+11.8), edge on +18.6; on seeds 71-82 the palm-side views (cosine beyond 0.6, 3-4 per
/// rigid session) give -4.7..+3.2 mm on all eight rigid sessions, where the merged wrist was
/// found on four (-2.0..+5.7). From the palm the wrist's crease is in sight; from the back the
/// network guesses the joint under the carpus. The back of the hand's normal comes from the
/// forearm's axis (distal) and the line through the two farthest apart joints of one level
/// (MCP, PIP or DIP) on different fingers (radial), mirrored on a left arm; views farther than
/// [`WRIST_VIEW_OFF_AXIS_M`] from the centreline are dropped. `None` without two such joints
/// 15 mm apart or with fewer than
/// [`PALM_VIEWS_MIN`] palm-side views.
#[must_use]
pub fn wrist_from_palm_views(
    views: &[(DVec3, DVec3)],
    forearm: &Axis,
    landmarks: &[Keypoint],
    side: Side,
) -> Option<PalmWrist> {
    // The radial direction from the two farthest apart joints of one level (MCP, PIP or DIP) on
    // different fingers (index, middle, ring, little: radial to ulnar).
    let joints: Vec<(usize, usize, DVec3)> = (0..4)
        .flat_map(|finger| (0..3).map(move |level| (finger, level)))
        .filter_map(|(finger, level)| {
            let i = 5 + 4 * finger + level;
            landmarks
                .get(i)
                .and_then(Keypoint::point)
                .map(|p| (finger, level, p))
        })
        .collect();
    let (radial, ulnar) = joints
        .iter()
        .flat_map(|a| {
            joints
                .iter()
                .filter(move |b| b.1 == a.1 && b.0 > a.0)
                .map(move |b| (a.2, b.2))
        })
        .max_by(|a, b| a.0.distance(a.1).total_cmp(&b.0.distance(b.1)))?;
    if radial.distance(ulnar) < 0.015 {
        return None;
    }
    let mut x = forearm.direction;
    if (radial - forearm.origin).dot(x) < 0.0 {
        x = -x;
    }
    let y = (radial - ulnar) - x * (radial - ulnar).dot(x);
    let y = y.try_normalize()?;
    let back = match side {
        Side::Right => x.cross(y),
        Side::Left => -x.cross(y),
    };
    let along: Vec<f64> = views
        .iter()
        .filter(|(eye, w)| {
            let ray = (*w - *eye).normalize_or_zero();
            ray.dot(back) > PALM_FACING_COS && forearm.distance(*w) <= WRIST_VIEW_OFF_AXIS_M
        })
        .map(|(_, w)| forearm.along(*w))
        .collect();
    if along.len() < PALM_VIEWS_MIN {
        return None;
    }
    let m = median(along.clone());
    let spread = median(along.iter().map(|u| (u - m).abs()).collect());
    Some(PalmWrist {
        position: forearm.at(m),
        views: along.len(),
        seen: views.len(),
        spread_mm: spread * 1e3,
    })
}

/// The population's spread of the palm over the fingers (the palm's length against the
/// phalanges' at the same hand size), as a coefficient of variation. An ASSUMPTION, not a
/// measured figure: the fingers' lengths vary 6-8 % between adults (Chatzioglou, Pinar & Govsa
/// 2024, Anat Cell Biol 57:172, 51 young adults: index 63.9 +- 4.1 mm, middle 70.7 +- 5.2), and
/// the ratio of two segments of one hand, which grow together, varies less than either; 5 % is
/// taken (about 4.5 mm on an adult palm). On the simulator, whose hands are one template scaled, the prior's own miss is
/// a fixed proportion (its middle finger is 0.966 of its palm where the table's is 0.940),
/// so the simulator cannot measure this spread; a person's prior is this good and no better.
pub const PALM_OVER_FINGERS_CV: f64 = 0.05;

/// The network's wrist's spread along the forearm is taken as no better than this, mm, however
/// close its views agree: the palm-side views share one bias per session (round 8 (W): +3.1..+7.2
/// mm on all three of s305's; session 10: s705's 15 views agree within 1.75 mm and sit 8.8 mm
/// distal), so their scatter alone understates the network's error. TUNED on the 23 rigid tuning
/// demos of seeds 301-511 with a middle MCP (the fused wrist's error along the forearm, mean
/// absolute / worst / within 3 mm, for floors of 3, 4, 5, 6, 8 mm: 1.86 / 5.8 / 17, 1.73 / 5.1
/// / 19, 1.66 / 4.6 / 19, 1.70 / 4.3 / 19, 1.96 / 3.8 / 19); there the network alone misses by
/// 3.3 mm RMS about no bias, while the views' spreads are 0.3-1.8 mm. With the prior's ~4.5 mm
/// the prior's weight is about 0.55. Was 3 mm (the length tolerance, set before measuring).
pub const NETWORK_WRIST_FLOOR_MM: f64 = 5.0;

/// The prior and the network disagree when their gap along the forearm is more than this many
/// times their spreads combined (root sum of squares).
pub const WRIST_DISAGREE_SIGMAS: f64 = 2.0;

/// Fingers with MCP, PIP, DIP and tip measured needed for the hand's scale.
pub const PRIOR_FINGERS_MIN: usize = 2;

/// `keypoints.json` note: the wrist is the network's fused with the hand's proportions
/// (`note_mm`: how far the proportions' place lay from the network's, along the forearm).
pub const WRIST_FUSED_WITH_PRIOR: &str =
    "wrist: the network's fused with the hand's proportions along the forearm";
/// `keypoints.json` note: as [`WRIST_FUSED_WITH_PRIOR`], but the two disagreed by more than
/// [`WRIST_DISAGREE_SIGMAS`] times their spreads combined (`note_mm`: the gap).
pub const WRIST_PRIOR_DISAGREES: &str =
    "wrist fused, but the hand's proportions and the network disagree beyond their spreads";

/// The wrist's place along the forearm from the hand's proportions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WristPrior {
    /// Coordinate along the forearm's axis, metres.
    pub along: f64,
    /// Its spread (one standard deviation), metres.
    pub sigma: f64,
    /// The hand's size against the table's (median over the fingers used).
    pub scale: f64,
    /// Fingers used.
    pub fingers: usize,
}

/// The wrist along the forearm from the measured hand: the wrist joint centre lies one palm
/// length (the middle metacarpal plus the capitate, [`palm_mm`]) from the middle MCP, the
/// table scaled by the hand's size. The size is each finger's measured
/// MCP -> PIP -> DIP -> tip against the table's phalanges plus pulp, the median over the fingers
/// with all four joints (at least [`PRIOR_FINGERS_MIN`]): the phalanges are the hand's longest
/// measured chain (80-95 mm, so a joint's millimetre is about 1 %), their proportion to the
/// palm is what the table gives, and the median drops one misread finger; the knuckles' width
/// is shorter and its proportion to the palm varies more between people. The wrist is put on
/// the forearm's axis at that distance from the middle MCP, proximal of it (`distal` is the
/// axis coordinate's sign towards the hand). The spread: [`PALM_OVER_FINGERS_CV`] of the palm
/// and the fingers' own scatter about their median (over the root of their number), added in
/// quadrature. `None` without the middle MCP, with too few fingers, or when the MCP lies
/// farther from the axis than the palm's length.
#[must_use]
pub fn wrist_prior(landmarks: &[Keypoint], forearm: &Axis, distal: f64) -> Option<WristPrior> {
    let lm = |i: usize| landmarks.get(i).and_then(Keypoint::point);
    let mcp = lm(9)?;
    let ratios: Vec<f64> = (0..4)
        .filter_map(|f| {
            let j: Vec<DVec3> = (0..4).map(|k| lm(5 + 4 * f + k)).collect::<Option<_>>()?;
            let measured = j.windows(2).map(|w| w[0].distance(w[1])).sum::<f64>();
            let table = f64::from(BK_FINGER_MM[f][1..].iter().sum::<f32>() + BK_PULP_MM[f]) * 1e-3;
            Some(measured / table)
        })
        .collect();
    if ratios.len() < PRIOR_FINGERS_MIN {
        return None;
    }
    let scale = median(ratios.clone());
    let mad = median(ratios.iter().map(|r| (r - scale).abs()).collect());
    let palm = scale * f64::from(palm_mm()) * 1e-3;
    let off = forearm.distance(mcp);
    if off >= palm {
        return None;
    }
    let along = forearm.along(mcp) - distal.signum() * (palm * palm - off * off).sqrt();
    let scatter = 1.4826 * mad / scale / (ratios.len() as f64).sqrt();
    let sigma = palm * PALM_OVER_FINGERS_CV.hypot(scatter);
    Some(WristPrior {
        along,
        sigma,
        scale,
        fingers: ratios.len(),
    })
}

/// The network's wrist `wrist` (on the forearm's centreline, its spread `spread_mm`) fused
/// along the axis with the hand's proportions (`prior`) by inverse-variance weights, the
/// network's spread floored at [`NETWORK_WRIST_FLOOR_MM`]. Returns the fused point, the
/// prior's weight, and the note: [`WRIST_PRIOR_DISAGREES`] when the two lie more than
/// [`WRIST_DISAGREE_SIGMAS`] times their spreads combined apart, else
/// [`WRIST_FUSED_WITH_PRIOR`]; the note's millimetres are the gap (prior minus network).
#[must_use]
pub fn fuse_wrist(
    wrist: DVec3,
    spread_mm: Option<f64>,
    prior: &WristPrior,
    forearm: &Axis,
) -> (DVec3, f64, &'static str, f64) {
    let net = forearm.along(wrist);
    let sn = spread_mm.unwrap_or(0.0).max(NETWORK_WRIST_FLOOR_MM) * 1e-3;
    let (wn, wp) = (1.0 / (sn * sn), 1.0 / (prior.sigma * prior.sigma));
    let k = wp / (wn + wp);
    let gap = prior.along - net;
    let fused = net + k * gap;
    let note = if gap.abs() > WRIST_DISAGREE_SIGMAS * sn.hypot(prior.sigma) {
        WRIST_PRIOR_DISAGREES
    } else {
        WRIST_FUSED_WITH_PRIOR
    };
    // The wrist keeps its offset from the axis (it lies on it after the checks).
    (
        wrist + forearm.direction * (fused - net),
        k,
        note,
        gap * 1e3,
    )
}

/// Fuse the wrist keypoint of `k` with the hand's proportions ([`wrist_prior`], [`fuse_wrist`]);
/// an override, a missing wrist or a hand without the landmarks for the scale is left alone.
/// Returns the prior's weight when it was applied.
pub fn fuse_wrist_keypoint(k: &mut Keypoints, forearm: &Axis) -> Option<f64> {
    let w = &k.0[0];
    if w.source == KeypointSource::Override {
        return None;
    }
    let p = w.point()?;
    let mcp = k.0[9].point()?;
    let distal = forearm.along(mcp) - forearm.along(p);
    let prior = wrist_prior(&k.0[..HAND_LANDMARK_COUNT], forearm, distal)?;
    let (q, weight, note, gap) = fuse_wrist(p, w.spread_mm, &prior, forearm);
    let w = &mut k.0[0];
    w.position = Some(q.to_array());
    w.note = Some(note);
    w.note_mm = Some(gap);
    Some(weight)
}

/// Fewest hand landmarks a hand needs before a landmark seen by a single acquisition is kept.
/// On a fist the network now and then fires once: stroke right small seed 407 fused one
/// little-finger DIP, in one acquisition, 5.4 mm off, the hand's only landmark. Alone it poses
/// nothing (the palm needs three) and pulls one finger of the fit's fist toward a guess.
pub const MIN_HAND_LANDMARKS: usize = 3;

/// Note on a landmark dropped by [`MIN_HAND_LANDMARKS`].
pub const LONE_NOTE: &str =
    "dropped: seen by one acquisition on a hand with fewer than 3 landmarks";

/// The 23 keypoints from merged landmarks, the centreline and overrides (`(index, position)`,
/// scan frame, metres; an override wins and is marked so). A hand with fewer than
/// [`MIN_HAND_LANDMARKS`] landmarks keeps only those two acquisitions or more agreed on.
#[must_use]
pub fn assemble(
    landmarks: Vec<Keypoint>,
    centreline: Option<&Centreline>,
    overrides: &[(usize, DVec3)],
) -> Keypoints {
    let mut k = Keypoints::default();
    for (i, l) in landmarks.into_iter().enumerate().take(HAND_LANDMARK_COUNT) {
        k.0[i] = l;
    }
    let found = k.0[..HAND_LANDMARK_COUNT]
        .iter()
        .filter(|l| l.position.is_some())
        .count();
    if found < MIN_HAND_LANDMARKS {
        for l in &mut k.0[..HAND_LANDMARK_COUNT] {
            if l.position.is_some() && l.agreed <= 1 {
                *l = Keypoint {
                    note: Some(LONE_NOTE),
                    seen: l.seen,
                    ..Keypoint::missing(l.index)
                };
            }
        }
    }
    if let Some(c) = centreline {
        check_wrist(&mut k, &c.forearm.axis);
        for (idx, p) in [(ELBOW, c.elbow), (ARM_START, c.arm_start)] {
            if let Some(p) = p {
                k.0[idx] = Keypoint {
                    index: idx,
                    name: KEYPOINT_NAMES[idx],
                    position: Some(p.to_array()),
                    source: KeypointSource::Centreline,
                    spread_mm: None,
                    agreed: 1,
                    seen: 1,
                    note: None,
                    note_mm: None,
                };
            }
        }
    }
    for &(idx, p) in overrides {
        if idx < k.0.len() {
            k.0[idx] = Keypoint {
                index: idx,
                name: KEYPOINT_NAMES[idx],
                position: Some(p.to_array()),
                source: KeypointSource::Override,
                spread_mm: None,
                agreed: 1,
                seen: 1,
                note: None,
                note_mm: None,
            };
        }
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Surface points of an elliptical cylinder from `a` along unit `dir` for `len`, semi-axes
    /// `ra` (along `e1`) and `rb`, on a ~2 mm grid.
    fn tube(a: DVec3, dir: DVec3, e1: DVec3, len: f64, ra: f64, rb: f64) -> Vec<DVec3> {
        let e2 = dir.cross(e1);
        let mut out = Vec::new();
        let steps = (len / 0.002) as usize;
        for i in 0..=steps {
            let u = len * i as f64 / steps as f64;
            for k in 0..120 {
                let t = k as f64 / 120.0 * std::f64::consts::TAU;
                out.push(a + dir * u + e1 * (ra * t.cos()) + e2 * (rb * t.sin()));
            }
        }
        out
    }

    fn landmark(index: usize, agreed: usize) -> Keypoint {
        Keypoint::landmark(index, DVec3::new(0.01 * index as f64, 0.0, 0.0), agreed)
    }

    /// A hand's lone landmark from one acquisition is dropped (and says so); one that two
    /// acquisitions agreed on stays; on a hand with three landmarks, single sightings stay.
    #[test]
    fn a_lone_landmark_seen_once_is_dropped() {
        let mut lm: Vec<Keypoint> = (0..HAND_LANDMARK_COUNT).map(Keypoint::missing).collect();
        lm[19] = landmark(19, 1);
        let k = assemble(lm.clone(), None, &[]);
        assert_eq!(k.0[19].position, None);
        assert_eq!(k.0[19].source, KeypointSource::Missing);
        assert_eq!(k.0[19].note, Some(LONE_NOTE));
        lm[19] = landmark(19, 2);
        let k = assemble(lm.clone(), None, &[]);
        assert!(k.0[19].position.is_some());
        lm[19] = landmark(19, 1);
        lm[5] = landmark(5, 1);
        lm[9] = landmark(9, 1);
        let k = assemble(lm, None, &[]);
        for i in [5, 9, 19] {
            assert!(k.0[i].position.is_some(), "landmark {i} dropped");
            assert_eq!(k.0[i].note, None);
        }
    }

    /// A bent arm whose scanned upper arm is short (100 mm of a limb 82 mm across, so its points
    /// spread about as much across as along it: their principal direction says little): the
    /// elbow and the arm start are still found within 10 mm.
    #[test]
    fn a_short_upper_arm_still_gives_the_elbow_and_the_arm_start() {
        let fore_dir = DVec3::Z;
        let flexion = 70f64.to_radians();
        // The upper arm leaves the elbow (the origin) at 180 - 70 = 110 degrees from the forearm.
        let up_dir = DVec3::new(
            (std::f64::consts::PI - flexion).sin(),
            0.0,
            (std::f64::consts::PI - flexion).cos(),
        );
        let fore = tube(DVec3::ZERO, fore_dir, DVec3::X, 0.23, 0.042, 0.034);
        let upper = tube(DVec3::ZERO, up_dir, DVec3::Y, 0.10, 0.041, 0.041);
        // The union's skin: each tube's points outside the other.
        let inside_fore = |p: DVec3| {
            p.z > 0.0 && p.z < 0.23 && (p.x / 0.042).powi(2) + (p.y / 0.034).powi(2) < 1.0
        };
        let inside_upper = |p: DVec3| {
            let u = p.dot(up_dir);
            u > 0.0 && u < 0.10 && (p - up_dir * u).length() < 0.041
        };
        let points: Vec<Vec3> = fore
            .into_iter()
            .filter(|p| !inside_upper(*p))
            .chain(upper.into_iter().filter(|p| !inside_fore(*p)))
            .map(|p| p.as_vec3())
            .collect();
        let c = centreline(&points, DVec3::Z).expect("centreline");
        let elbow = c.elbow.expect("elbow found");
        assert!(
            elbow.length() < 0.010,
            "elbow {:.1} mm off",
            elbow.length() * 1e3
        );
        let start = c.arm_start.expect("arm start");
        let along = (start.dot(up_dir) - 0.10).abs();
        assert!(
            along < 0.010,
            "arm start {:.1} mm off along the upper arm",
            along * 1e3
        );
        let flex = c.flexion.expect("flexion").to_degrees();
        assert!((flex - 70.0).abs() < 5.0, "flexion {flex:.1} deg");
    }

    /// An oval upper arm (0.88 deep for its width, wider along the flexion axis) seen over 140
    /// degrees only, the side towards the forearm and one flank, as the ring sees it: circles
    /// through that arc centre millimetres off its axis (the circle-centre axis passes 2.8 mm
    /// off the arm start here); the axis-aligned ellipses keep the axis within 2 mm there and the
    /// elbow within 1.5 mm of the truth along the forearm.
    #[test]
    fn a_one_sided_oval_upper_arm_keeps_its_axis_and_the_elbow() {
        let flexion = 70f64.to_radians();
        let up_dir = DVec3::new(
            (std::f64::consts::PI - flexion).sin(),
            0.0,
            (std::f64::consts::PI - flexion).cos(),
        );
        let (ra, rb) = (0.043, 0.043 * 0.88);
        let fore = tube(DVec3::ZERO, DVec3::Z, DVec3::X, 0.23, 0.042, 0.034);
        // The upper arm's skin from the elbow to 110 mm, seen between -30 and 110 degrees from
        // the flexion axis (+y) towards the forearm's side.
        let e2 = up_dir.cross(DVec3::Y);
        let mut upper = Vec::new();
        for i in 0..=55 {
            let u = 0.11 * f64::from(i) / 55.0;
            for k in 0..=70 {
                let t = (-30.0 + 2.0 * f64::from(k)).to_radians();
                upper.push(up_dir * u + DVec3::Y * (ra * t.cos()) + e2 * (rb * t.sin()));
            }
        }
        let inside_fore = |p: DVec3| {
            p.z > 0.0 && p.z < 0.23 && (p.x / 0.042).powi(2) + (p.y / 0.034).powi(2) < 1.0
        };
        let inside_upper = |p: DVec3| {
            let u = p.dot(up_dir);
            let (y, w) = (p.y, p.dot(e2));
            u > 0.0 && u < 0.11 && (y / ra).powi(2) + (w / rb).powi(2) < 1.0
        };
        let points: Vec<Vec3> = fore
            .into_iter()
            .filter(|p| !inside_upper(*p))
            .chain(upper.into_iter().filter(|p| !inside_fore(*p)))
            .map(|p| p.as_vec3())
            .collect();
        let c = centreline(&points, DVec3::Z).expect("centreline");
        let elbow = c.elbow.expect("elbow found");
        assert!(
            elbow.z.abs() < 0.0015,
            "elbow {:.1} mm along the forearm",
            elbow.z * 1e3
        );
        let ua = c.upper_arm.expect("upper arm");
        let across = ua.axis.distance(up_dir * 0.11);
        assert!(
            across < 0.002,
            "upper arm's axis {:.1} mm off at the arm start",
            across * 1e3
        );
    }

    /// The arm start is where the upper arm's slices stop holding the limb's whole skin: the
    /// count crossing [`END_COUNT_FRACTION`] of the best-covered inner slice's, between slice
    /// centres, also where the counts fall steadily; a square end gives the last slice's far
    /// edge.
    #[test]
    fn the_arm_start_is_where_the_slice_counts_fall() {
        let axis = Axis {
            origin: DVec3::ZERO,
            direction: DVec3::X,
        };
        let fit = |counts: &[usize]| AxisFit {
            axis,
            slices: counts
                .iter()
                .enumerate()
                .map(|(k, &points)| crate::axis::SliceCircle {
                    along: 0.010 * k as f64,
                    centre: DVec3::X * (0.010 * k as f64),
                    radius: 0.04,
                    points,
                })
                .collect(),
            rms: 0.0,
        };
        // Limb 300 per slice; 300 -> 200 between the slices at 60 and 70 mm crosses 0.78 * 300
        // = 234 at 66.6 mm.
        let at = |a: f64, na: f64, nb: f64, best: f64| {
            let t = END_COUNT_FRACTION * best;
            a + (na - t) / (na - nb) * 0.010
        };
        let p = scan_end(&fit(&[250, 300, 300, 300, 300, 300, 300, 200, 60]), 0.010).unwrap();
        assert!((p.x - 0.0666).abs() < 1e-9, "{}", p.x);
        // Cut off square: the last slice is full, so the scan ends at its far edge.
        let p = scan_end(&fit(&[250, 300, 300, 300, 300, 300]), 0.010).unwrap();
        assert!((p.x - 0.055).abs() < 1e-9, "{}", p.x);
        // A narrow slice near the elbow (the first) does not count.
        let p = scan_end(&fit(&[100, 300, 300, 300, 300, 300, 100]), 0.010).unwrap();
        assert!(
            (p.x - at(0.05, 300.0, 100.0, 300.0)).abs() < 1e-9,
            "{}",
            p.x
        );
        // Counts falling steadily along the arm (s305's shape): the level is the best-covered
        // inner slice (305), not the median the fall pulls down, so the end is where the
        // count leaves it (between 250 at 50 mm and 225 at 60), not at the first step down
        // (a fraction of the median, 0.85 * 305 after sorting [250, 275, 305, 305], crossed
        // between 40 and 50 mm).
        let p = scan_end(&fit(&[250, 320, 305, 305, 275, 250, 225, 110]), 0.010).unwrap();
        assert!(
            (p.x - at(0.05, 250.0, 225.0, 305.0)).abs() < 1e-9,
            "{}",
            p.x
        );
        assert!(p.x > 0.05, "{}", p.x);
    }

    fn hand_keypoints(wrist: DVec3) -> Keypoints {
        let mut k = Keypoints::default();
        let put = |k: &mut Keypoints, i: usize, p: DVec3| k.0[i] = Keypoint::landmark(i, p, 2);
        put(&mut k, 0, wrist);
        // Knuckles 56 mm wide, the middle MCP 92 mm distal of the true wrist (ratio 1.64).
        put(&mut k, 5, DVec3::new(0.028, 0.0, 0.30));
        put(&mut k, 9, DVec3::new(0.005, 0.0, 0.292));
        put(&mut k, 17, DVec3::new(-0.028, 0.0, 0.285));
        k
    }

    /// Six cameras' wrists around a right hand held palm down (the forearm along z, the thumb
    /// towards +x, so the back of the hand faces +y): the three that look from the palm's side
    /// (from -y) give the wrist, their median along the centreline, on it; the same views on a
    /// left arm (the back towards -y) take the other three; one palm-side view is not enough,
    /// and a wrist 25 mm off the centreline is dropped.
    #[test]
    fn the_wrist_comes_from_the_views_facing_the_palm() {
        let axis = Axis {
            origin: DVec3::ZERO,
            direction: DVec3::Z,
        };
        let k = hand_keypoints(DVec3::new(0.0, 0.0, 0.2));
        let palm_eye = DVec3::new(0.02, -0.3, 0.15);
        let back_eye = DVec3::new(-0.02, 0.3, 0.15);
        let mut views = vec![
            (palm_eye, DVec3::new(0.002, 0.010, 0.200)),
            (palm_eye, DVec3::new(-0.003, -0.006, 0.203)),
            (palm_eye, DVec3::new(0.0, 0.012, 0.198)),
            (back_eye, DVec3::new(0.001, 0.004, 0.215)),
            (back_eye, DVec3::new(0.0, -0.003, 0.221)),
            (back_eye, DVec3::new(-0.002, 0.002, 0.217)),
        ];
        let w = wrist_from_palm_views(&views, &axis, &k.0, Side::Right).expect("palm views");
        assert_eq!((w.views, w.seen), (3, 6));
        assert!(
            w.position.distance(DVec3::new(0.0, 0.0, 0.2)) < 1e-12,
            "{}",
            w.position
        );
        let kp = w.keypoint(Some(1.5));
        assert_eq!(kp.note, Some(WRIST_FROM_PALM_VIEWS));
        assert_eq!(kp.source, KeypointSource::Landmarks);
        let w = wrist_from_palm_views(&views, &axis, &k.0, Side::Left).expect("left");
        assert!((w.position.z - 0.217).abs() < 1e-12, "{}", w.position);
        // A palm-side wrist 25 mm off the centreline is a misread; one view is not enough.
        views[0].1 = DVec3::new(0.0, 0.025, 0.200);
        views[1].1 = DVec3::new(0.0, 0.0, 0.26);
        views[2].0 = back_eye;
        assert!(wrist_from_palm_views(&views, &axis, &k.0, Side::Right).is_none());
        // Without two finger joints of one level there is no radial direction.
        let mut lone = k.clone();
        lone.0[17] = Keypoint::missing(17);
        lone.0[9] = Keypoint::missing(9);
        assert!(wrist_from_palm_views(&views, &axis, &lone.0, Side::Right).is_none());
    }

    /// The forearm's centreline along z; the true wrist at z = 0.2 on it.
    #[test]
    fn a_wrist_near_the_centreline_moves_onto_it_and_one_off_it_is_nulled() {
        let axis = Axis {
            origin: DVec3::ZERO,
            direction: DVec3::Z,
        };
        let mut k = hand_keypoints(DVec3::new(0.003, -0.002, 0.2));
        check_wrist(&mut k, &axis);
        let w = k.0[0].point().expect("kept");
        assert!(w.distance(DVec3::new(0.0, 0.0, 0.2)) < 1e-12, "{w}");
        assert_eq!(k.0[0].note, Some(WRIST_MOVED_ONTO_CENTRELINE));
        assert!((k.0[0].note_mm.unwrap() - 13f64.sqrt()).abs() < 1e-9);
        // 11 mm off the centreline: a misread hand.
        let mut k = hand_keypoints(DVec3::new(0.011, 0.0, 0.2));
        check_wrist(&mut k, &axis);
        assert!(k.0[0].position.is_none());
        assert_eq!(k.0[0].source, KeypointSource::Missing);
        assert_eq!(k.0[0].note, Some(WRIST_OFF_CENTRELINE));
        assert_eq!(k.0[0].seen, 2);
        // On the centreline but 40 mm distal: 52 mm from the middle MCP over 56 mm of knuckles.
        let mut k = hand_keypoints(DVec3::new(0.0, 0.0, 0.24));
        check_wrist(&mut k, &axis);
        assert!(k.0[0].position.is_none());
        assert_eq!(k.0[0].note, Some(WRIST_SPAN_IMPLAUSIBLE));
        // An override is left alone, and the JSON round trip keeps the note.
        let mut k = hand_keypoints(DVec3::new(0.011, 0.0, 0.2));
        k.0[0].source = KeypointSource::Override;
        check_wrist(&mut k, &axis);
        assert!(k.0[0].position.is_some());
        let mut k = hand_keypoints(DVec3::new(0.011, 0.0, 0.2));
        check_wrist(&mut k, &axis);
        let text = k.to_json().to_string();
        let back = Keypoints::from_json(&text, std::path::Path::new("k.json")).expect("parses");
        assert_eq!(back.0[0].note, Some(WRIST_OFF_CENTRELINE));
    }

    /// A hand of the table's proportions at 1.1 times its size, fingers straight along +z from
    /// MCPs 5 mm off the forearm's centreline (z): the prior puts the wrist one scaled palm
    /// (86.8 x 1.1 mm) proximal of the middle MCP; the fusion weighs it by the stated spreads
    /// (network at its 5 mm floor, prior at 5 % of the palm: 4.77 mm, weight 0.523); a network
    /// wrist 30 mm off is noted as a disagreement; a fist without finger chains, or one finger
    /// only, and an override change nothing.
    #[test]
    fn the_wrist_from_the_hands_proportions_is_fused_by_the_stated_spreads() {
        let axis = Axis {
            origin: DVec3::ZERO,
            direction: DVec3::Z,
        };
        let s = 1.1;
        let mcp_z = 0.3;
        let mut k = Keypoints::default();
        let put = |k: &mut Keypoints, i: usize, p: DVec3| k.0[i] = Keypoint::landmark(i, p, 2);
        for f in 0..4 {
            let x = 0.025 - 0.0167 * f as f64;
            let x = if f == 1 { 0.005 } else { x };
            let mut z = mcp_z;
            put(&mut k, 5 + 4 * f, DVec3::new(x, 0.0, z));
            for (j, bone) in BK_FINGER_MM[f].iter().enumerate().skip(1) {
                let extra = if j == 3 {
                    f64::from(BK_PULP_MM[f])
                } else {
                    0.0
                };
                z += s * (f64::from(*bone) + extra) * 1e-3;
                put(&mut k, 5 + 4 * f + j, DVec3::new(x, 0.0, z));
            }
        }
        let palm = s * 86.8e-3;
        let want = mcp_z - (palm * palm - 0.005f64.powi(2)).sqrt();
        let prior = wrist_prior(&k.0, &axis, 1.0).expect("four fingers");
        assert_eq!(prior.fingers, 4);
        assert!((prior.scale - s).abs() < 1e-6, "{}", prior.scale);
        assert!((prior.along - want).abs() < 1e-6, "{}", prior.along);
        assert!((prior.sigma - 0.05 * palm).abs() < 1e-6, "{}", prior.sigma);

        // The network's wrist 4 mm distal of the prior's, its views within 1 mm (floored).
        let net = DVec3::new(0.0, 0.0, want + 0.004);
        let (q, weight, note, gap) = fuse_wrist(net, Some(1.0), &prior, &axis);
        let (vn, vp) = ((NETWORK_WRIST_FLOOR_MM * 1e-3).powi(2), prior.sigma.powi(2));
        assert!((weight - vn / (vn + vp)).abs() < 1e-12, "{weight}");
        assert!((0.51..0.53).contains(&weight), "{weight}");
        assert!(
            (q.z - (want + 0.004 * (1.0 - weight))).abs() < 1e-6,
            "{}",
            q.z
        );
        assert_eq!(note, WRIST_FUSED_WITH_PRIOR);
        assert!((gap + 4.0).abs() < 1e-3, "{gap}");
        // A wider network spread gives the prior more weight.
        let (_, wide, _, _) = fuse_wrist(net, Some(8.0), &prior, &axis);
        assert!(wide > 0.7, "{wide}");
        // 30 mm apart is far beyond 2 x sqrt(5^2 + 4.8^2) = 14 mm: fused and noted.
        let far = DVec3::new(0.0, 0.0, want + 0.030);
        let (q, _, note, gap) = fuse_wrist(far, Some(1.0), &prior, &axis);
        assert_eq!(note, WRIST_PRIOR_DISAGREES);
        assert!(
            (gap + 30.0).abs() < 1e-3 && q.z < far.z && q.z > want,
            "{gap} {}",
            q.z
        );

        // The keypoint path: fused, noted, still on the centreline.
        let mut kk = k.clone();
        put(&mut kk, 0, far);
        let w = fuse_wrist_keypoint(&mut kk, &axis).expect("applied");
        assert!((0.51..0.53).contains(&w));
        assert_eq!(kk.0[0].note, Some(WRIST_PRIOR_DISAGREES));
        assert!(axis.distance(kk.0[0].point().expect("wrist")) < 1e-12);
        // The JSON round trip keeps the note.
        let text = kk.to_json().to_string();
        let back = Keypoints::from_json(&text, std::path::Path::new("k.json")).expect("parses");
        assert_eq!(back.0[0].note, Some(WRIST_PRIOR_DISAGREES));

        // One finger's chain is not enough; a fist (no finger joints) neither; an override stays.
        let mut one = kk.clone();
        for f in 1..4 {
            one.0[6 + 4 * f] = Keypoint::missing(6 + 4 * f);
        }
        put(&mut one, 0, far);
        assert!(fuse_wrist_keypoint(&mut one, &axis).is_none());
        assert_eq!(one.0[0].point(), Some(far));
        let mut fist = Keypoints::default();
        put(&mut fist, 0, far);
        assert!(fuse_wrist_keypoint(&mut fist, &axis).is_none());
        let mut over = kk.clone();
        put(&mut over, 0, far);
        over.0[0].source = KeypointSource::Override;
        assert!(fuse_wrist_keypoint(&mut over, &axis).is_none());
        assert_eq!(over.0[0].point(), Some(far));
    }
}
