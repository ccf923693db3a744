//! The fingers' joints from the scan: each phalanx's axis from the scan's own finger surface,
//! the merged landmarks moved across onto those axes, and each fingertip from where the scan's
//! finger ends.
//!
//! The landmark network places a joint 1-2 mm off its phalanx's axis (across) and 2-8 mm along
//! it; the ring sees the fingers all round (18 views), so the skin of one phalanx fixes its axis
//! to a fraction of a millimetre. Per phalanx (between two merged landmarks): the scan points
//! nearest that segment of all the hand's known segments (so not a neighbour finger's), whose
//! normals face away from it, in the segment's middle (clear of the joints' bulges and the
//! palm's web). Each such point's normal line passes through the axis of a surface of revolution
//! (a round cone, a cylinder), whatever part of the round the views covered, so the axis is the
//! line through the points where the normal lines pass closest to the current axis (iterated
//! from the landmarks' segment, outliers dropped). A joint then moves to the point nearest the
//! axes of the phalanges it joins, held along them by its landmark (two nearly straight
//! phalanges do not fix where along them the joint lies; a bent one does). An MCP (the thumb's
//! too) goes onto its proximal phalanx's axis under the knuckle's crest (the network's lay 2-8
//! mm distal); a finger MCP the network missed is found the same way on a provisional proximal
//! phalanx when its PIP, DIP and the wrist were measured. A fingertip keypoint (the distal
//! phalanx's end, the centre of the tip's round cap) moves to where the scan's cap puts it: one
//! cap radius inside the skin's end along the distal axis. A PIP the network missed between a
//! measured MCP and DIP is found where the two phalanges' axes meet (fitted from a provisional
//! PIP on the MCP-DIP line); a tip it missed beyond a measured middle phalanx (the thumb's
//! proximal one) at the scan's cap on a provisional distal phalanx run on straight, reclaimed
//! out to the cap until the skin ends inside it; each kept only when its phalanges' proportions
//! are a hand's (else the provisional axes move nothing). A finger the scan does not show, or
//! whose fit does not hold together, keeps its landmarks; so does everything when the scan has
//! no normals or its normals do not match its points (nothing here fails: what cannot be
//! refined is left as merged, and `keypoints.json`'s notes say what moved).

use glam::{DVec3, Vec3};
use limbrig_geometry::keypoints::HAND_LANDMARK_COUNT;
use rayon::prelude::*;

use crate::axis::{Axis, principal_direction};
use crate::scandir::{KeypointSource, Keypoints};

/// `keypoints.json` note: a joint moved onto the scan's phalanx axes.
pub const MOVED_ONTO_PHALANX_AXES: &str = "moved onto the scan's phalanx axes";
/// `keypoints.json` note: a fingertip placed from where the scan's finger ends.
pub const TIP_FROM_SCAN: &str = "fingertip from the scan's finger end";

/// `keypoints.json` note: a PIP the network missed, found where the scan's proximal and middle
/// phalanx axes meet.
pub const PIP_FOUND_ON_AXES: &str =
    "PIP found on the scan's phalanx axes (no landmark): its finger's MCP and DIP were measured";
/// `keypoints.json` note: a fingertip the network missed, found where the scan's finger ends.
pub const TIP_FOUND_AT_END: &str = "fingertip found at the scan's finger end (no landmark): its distal phalanx's axis from the scan";

/// `keypoints.json` note: a DIP the network missed, found where the scan's middle and distal
/// phalanx axes meet.
pub const DIP_FOUND_ON_AXES: &str =
    "DIP found on the scan's phalanx axes (no landmark): its finger's PIP and tip were measured";

/// `keypoints.json` note: a thumb MCP the network missed, found under its knuckle.
pub const THUMB_MCP_FOUND_AT_KNUCKLE: &str = "thumb MCP found on the scan under the knuckle (no landmark): its IP was measured, its proximal phalanx's direction from the skin round the IP";

/// The notes the refinement writes (read back by `keypoints.json`'s reader).
pub const NOTES: [&str; 8] = [
    MOVED_ONTO_PHALANX_AXES,
    TIP_FROM_SCAN,
    MCP_FROM_KNUCKLE,
    MCP_FOUND_AT_KNUCKLE,
    PIP_FOUND_ON_AXES,
    TIP_FOUND_AT_END,
    DIP_FOUND_ON_AXES,
    THUMB_MCP_FOUND_AT_KNUCKLE,
];

/// A missing PIP's provisional place on the MCP-DIP line (proximal phalanx over proximal plus
/// middle, joint centres): hands measure 0.60-0.64 (the simulator's 0.614-0.636 for the four
/// fingers); the scan's axes then move it across, and along where the finger is bent.
const PIP_FRACTION: f64 = 0.62;
/// A found PIP lies at most this far from its provisional place, metres.
const MAX_FOUND_PIP_M: f64 = 0.008;
/// A missing DIP's provisional place on the PIP-tip line (middle phalanx over middle plus
/// distal, joint centres, the tip the pad's centre): hands measure about 0.55-0.60 (the
/// simulator's 0.51 little, 0.56-0.58 the others); the scan's axes then move it across, and
/// along where the finger is bent.
const DIP_FRACTION: f64 = 0.56;
/// A found PIP's fraction of the MCP-DIP path must lie in the first range, a found DIP's of
/// the PIP-tip path in the second.
const FOUND_JOINT_FRACTION: [[f64; 2]; 2] = [[0.54, 0.70], [0.46, 0.66]];
/// A missing tip's provisional distal phalanx over the middle one (the thumb: distal over
/// proximal): hands 0.7-1.0 (the simulator's 0.74-0.95, the thumb's 0.84).
const DISTAL_OVER_MIDDLE: f64 = 0.8;
/// A found tip's distal phalanx over its middle one must lie in this range.
const FOUND_DISTAL_OVER_MIDDLE: [f64; 2] = [0.55, 1.15];
/// A found tip's cap: the scan's skin ends between these many cap radii beyond its centre
/// (a round cap ends one radius beyond; skin running on is not a finger's end).
const FOUND_TIP_END_RADII: [f64; 2] = [0.5, 1.6];
/// Refits of a found PIP's two phalanges.
const PIP_ROUNDS: usize = 3;
/// Reclaims of a found tip's distal phalanx.
const TIP_ROUNDS: usize = 4;
/// A found tip's skin must end this far short of its claimed part's end, metres.
const TIP_CLAIM_MARGIN_M: f64 = 0.003;

/// Scan points farther than this from every finger segment are not a finger's, metres.
const NEAR_SEGMENT_M: f64 = 0.016;
/// Where along a phalanx (fractions of the landmarks' segment) its skin is taken for the axis:
/// past the proximal joint's bulge (and, on the proximal phalanx, the palm's web) and short of
/// the distal one's.
const AXIS_SPAN: [[f64; 2]; 3] = [[0.40, 0.80], [0.20, 0.80], [0.15, 0.75]];
/// A normal line's closest point to the axis is a centre estimate when it lies this deep under
/// its skin point, metres (finger radii are 5-12 mm).
const DEPTH_M: [f64; 2] = [0.003, 0.016];
/// Fewest centre estimates for a phalanx's axis.
const MIN_POINTS: usize = 60;
/// An axis that turned more than this from its landmarks' segment is not trusted, radians.
const MAX_TURN: f64 = 0.44; // 25 deg
/// A joint that would move farther than this is left where the landmarks put it, metres.
const MAX_MOVE_M: f64 = 0.008;
/// The landmark's weight along the axes (against 1 per axis across): with two phalanges bent by
/// theta the intersection weighs sin^2(theta) against it, so a bend of 8 degrees or more decides.
/// On seeds 71-82 (68 PIPs, DIPs, thumb IPs) the median error went 1.90 mm -> 1.22 / 1.01 /
/// 0.84 mm with 0.05 / 0.02 / 0.005, none / two / three of them 0.3 mm or more worse than the
/// landmark.
const LANDMARK_WEIGHT: f64 = 0.02;

/// One phalanx's axis from the scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhalanxAxis {
    /// The axis (origin at the proximal landmark's foot, direction proximal to distal).
    pub axis: Axis,
    /// Median distance of its skin points from the axis, metres.
    pub radius: f64,
    /// Centre estimates the axis was fitted to.
    pub points: usize,
    /// RMS distance of those from the axis, metres.
    pub rms: f64,
}

/// What the refinement did per landmark.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FingerRefinement {
    /// Per digit (thumb, index, middle, ring, little) and phalanx (proximal, middle, distal; the
    /// thumb's metacarpal slot is empty) the fitted axis.
    pub axes: [[Option<PhalanxAxis>; 3]; 5],
    /// Per hand landmark how far it moved, metres (`None`: kept).
    pub moved: [Option<f64>; HAND_LANDMARK_COUNT],
}

impl FingerRefinement {
    /// Landmarks moved.
    #[must_use]
    pub fn count(&self) -> usize {
        self.moved.iter().flatten().count()
    }
}

/// The landmark indices of digit `d`'s phalanges `(proximal joint, distal joint)`, by slot
/// (proximal, middle, distal phalanx); the thumb's first slot (its metacarpal, inside the
/// thenar's soft tissue) is not fitted.
fn phalanx(d: usize, s: usize) -> Option<(usize, usize)> {
    let base = 1 + 4 * d;
    if d == 0 {
        // Thumb: CMC, MCP, IP, TIP; its proximal phalanx MCP -> IP sits in slot 1.
        return match s {
            1 => Some((base + 1, base + 2)),
            2 => Some((base + 2, base + 3)),
            _ => None,
        };
    }
    Some((base + s, base + s + 1))
}

/// A finger segment between two landmarks (its index in digit/slot order).
#[derive(Debug, Clone, Copy)]
struct Segment {
    digit: usize,
    slot: usize,
    a: DVec3,
    b: DVec3,
}

impl Segment {
    fn length(&self) -> f64 {
        self.a.distance(self.b)
    }
    /// Distance of `p` from the segment, the distal phalanx's running on beyond its tip
    /// landmark by `extend` (the skin beyond the tip keypoint).
    fn distance(&self, p: DVec3, extend: f64) -> f64 {
        let d = self.b - self.a;
        let l2 = d.length_squared().max(1e-12);
        let hi = 1.0 + extend / l2.sqrt();
        let t = ((p - self.a).dot(d) / l2).clamp(0.0, hi);
        p.distance(self.a + d * t)
    }
}

/// The knuckle's dorsal crest is sought this far along the proximal phalanx's axis from the
/// MCP landmark, metres (the network's MCPs lie 0-8 mm distal of the joint).
const KNUCKLE_SEARCH_M: [f64; 2] = [-0.024, 0.012];
/// The same for a provisional proximal phalanx (an MCP the network missed), metres.
const PROVISIONAL_SEARCH_M: [f64; 2] = [-0.034, 0.012];
/// Half-width of the dorsal sector whose skin gives the knuckle's profile, radians.
const KNUCKLE_SECTOR: f64 = 0.35;
/// The crest must stand this much above the skin [`KNUCKLE_FLANK_BINS`] mm on either side of
/// it, metres.
const KNUCKLE_PROMINENCE_M: f64 = 0.0005;
/// The crest's flanks lie this many 1 mm bins on either side of it.
const KNUCKLE_FLANK_BINS: usize = 10;
/// The MCP joint centre lies this far distal of the knuckle's crest along the proximal phalanx,
/// metres, per finger (index, middle, ring, little): the crest is the metacarpal head's dorsal
/// top, over the joint centre. On the demo sessions of seeds 71-82 (true axes, 1 mm bins) the
/// crest of the skin's distance from the axis lay 2.0 / 1.3 / 1.6 / 0.0 mm proximal of the true
/// MCP (scatter 0.8 mm); with the scan's axes the little finger's MCPs still came out 0.9-1.6 mm
/// distal with 1.2 mm, so its 0.0 stands.
pub const MCP_DISTAL_OF_KNUCKLE_M: [f64; 5] = [0.0, 0.0020, 0.0013, 0.0016, 0.0];
/// `keypoints.json` note: an MCP placed on its phalanx's axis under the knuckle's crest.
pub const MCP_FROM_KNUCKLE: &str = "MCP on the scan's phalanx axis under the knuckle";
/// `keypoints.json` note: an MCP the network missed, found at the knuckle on the scan.
pub const MCP_FOUND_AT_KNUCKLE: &str =
    "MCP found on the scan under the knuckle (no landmark): its finger's PIP and DIP were measured";
/// A found MCP lies at most this far from its provisional place (the knuckle's search window
/// reaches 24 mm proximal of it), metres.
const MAX_FOUND_MCP_M: f64 = 0.025;
/// A found MCP lies this far from each measured neighbouring MCP, metres: the knuckles' joint
/// centres lie 16-22 mm apart on the simulator's hands (small to large), about 17-24 mm on
/// adults'. Healthy right large s408 (seed 408, after the round's tuning) found an index MCP 11
/// mm too proximal, 31 mm from the middle MCP, that the phalanx ratio let through.
const MCP_SPACING_M: [f64; 2] = [0.012, 0.026];
/// A found MCP's proximal phalanx over its middle one (joint centres): hands measure 1.5-1.9
/// (the simulator's 1.59-1.74).
const PROXIMAL_OVER_MIDDLE: [f64; 2] = [1.3, 2.2];
/// A missing thumb MCP's provisional proximal phalanx over the measured fingers' mean one: the
/// simulator's 0.75 on every size, adults' about 0.7-0.85.
const THUMB_PROXIMAL_OVER_FINGERS: f64 = 0.75;
/// A found thumb MCP's proximal phalanx over the fingers' mean one must lie in this range.
const THUMB_FOUND_OVER_FINGERS: [f64; 2] = [0.55, 1.0];
/// The thumb's direction at its IP: the principal axis of the skin within this of the IP,
/// metres (a 10 mm round digit: 25 mm takes 5-10 deg off its phalanges on the demos, 15 mm
/// is too short to be elongated).
const THUMB_PCA_RADIUS_M: f64 = 0.025;
/// An MCP moves at most this far (the network's are up to 8 mm distal), metres.
const MAX_MCP_MOVE_M: f64 = 0.011;

/// Where along the proximal phalanx's `axis` (coordinate) the knuckle's dorsal crest lies: the
/// skin's distance from the axis in a narrow dorsal sector, 1 mm bins (the 10th percentile:
/// a neighbour finger's skin lies farther out), smoothed over 3 bins; the largest interior
/// value standing [`KNUCKLE_PROMINENCE_M`] above the skin 10 mm either side. The dorsal side
/// is the one whose skin stays low proximally (the palm's pad rises on the palmar side).
fn knuckle(
    axis: &Axis,
    lateral: DVec3,
    l: DVec3,
    search: [f64; 2],
    dorsal: Option<DVec3>,
    in_box: &[usize],
    points: &[Vec3],
) -> Option<(f64, DVec3)> {
    let u = axis.direction;
    let e1 = u.cross(lateral).try_normalize()?;
    let e2 = u.cross(e1);
    // The profile runs KNUCKLE_FLANK_BINS beyond the window on either side: a crest near the
    // window's end still has its flanks (large right hands s508/s308: the network's index and
    // little MCPs 3-5 mm proximal of the joint put the crest 1-3 mm from the window's distal end).
    let pad = KNUCKLE_FLANK_BINS + 1;
    let window = ((search[1] - search[0]) / 0.001).round() as usize;
    let bins = window + 2 * pad;
    let t0 = axis.along(l) + search[0] - pad as f64 * 0.001;
    let mut sides = [vec![Vec::new(); bins], vec![Vec::new(); bins]];
    for &pi in in_box {
        let p = points[pi].as_dvec3();
        let t = axis.along(p);
        let b = ((t - t0) / 0.001).floor();
        if b < 0.0 || b >= bins as f64 {
            continue;
        }
        let w = p - axis.at(t);
        let rho = w.length();
        if !(1e-4..=0.025).contains(&rho) {
            continue;
        }
        let (x, y) = (w.dot(e1), w.dot(e2));
        let ang = y.atan2(x);
        let side = if ang.abs() < KNUCKLE_SECTOR {
            0
        } else if ang.abs() > std::f64::consts::PI - KNUCKLE_SECTOR {
            1
        } else {
            continue;
        };
        sides[side][b as usize].push(rho);
    }
    let profile = |v: &mut Vec<Vec<f64>>| -> Vec<Option<f64>> {
        v.iter_mut()
            .map(|b| {
                if b.len() < 3 {
                    return None;
                }
                b.sort_by(f64::total_cmp);
                Some(b[b.len() / 10])
            })
            .collect()
    };
    let [mut s0, mut s1] = sides;
    let (p0, p1) = (profile(&mut s0), profile(&mut s1));
    // The dorsal side: lower over the first 6 mm (proximal); a side with no skin there within
    // 25 mm of the axis is the palm's.
    let far = |p: &[Option<f64>]| {
        let v = p[pad..pad + 6]
            .iter()
            .flatten()
            .copied()
            .fold(f64::NAN, f64::max);
        if v.is_nan() { f64::INFINITY } else { v }
    };
    let (f0, f1) = (far(&p0), far(&p1));
    let (prof, up) = if let Some(v) = dorsal {
        if v.dot(e1) >= 0.0 {
            (p0, e1)
        } else {
            (p1, -e1)
        }
    } else if f0.is_infinite() && f1.is_infinite() {
        return None;
    } else if f0 <= f1 {
        (p0, e1)
    } else {
        (p1, -e1)
    };
    let smooth: Vec<Option<f64>> = (0..bins)
        .map(|i| {
            if i == 0 || i + 1 >= bins {
                return None;
            }
            Some((prof[i - 1]? + prof[i]? + prof[i + 1]?) / 3.0)
        })
        .collect();
    // The crest: the highest value inside the window, higher than its neighbours (not a slope
    // running on past the window's end), standing above both flanks.
    let (k, peak) = smooth
        .iter()
        .enumerate()
        .skip(pad)
        .take(window)
        .filter_map(|(i, v)| v.map(|v| (i, v)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    let low = |i: Option<usize>| i.and_then(|i| smooth.get(i).copied().flatten());
    let (before, after) = (
        low(k.checked_sub(KNUCKLE_FLANK_BINS)),
        low(Some(k + KNUCKLE_FLANK_BINS)),
    );
    if !(before? < peak - KNUCKLE_PROMINENCE_M && after? < peak - KNUCKLE_PROMINENCE_M) {
        return None;
    }
    if (1..=2).any(|o| {
        low(k.checked_sub(o)).is_some_and(|v| v > peak)
            || low(Some(k + o)).is_some_and(|v| v > peak)
    }) {
        return None;
    }
    // Sub-bin: the parabola through the crest and its neighbours.
    let (a, c) = (low(Some(k - 1))?, low(Some(k + 1))?);
    let den = a - 2.0 * peak + c;
    let frac = if den < -1e-9 {
        (0.5 * (a - c) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some((t0 + (k as f64 + 0.5 + frac) * 0.001, up))
}

/// Skin beyond the tip landmark the distal segment claims, metres.
const TIP_EXTEND_M: f64 = 0.014;
/// A cap centre more than this short of the skin's end rule is not the cap's, metres: on the
/// 32 rigid demos (160 tips) the two agreed within 1.3 mm but for two thumbs 5.0 / 9.7 mm
/// apart (their caps' points the flat side of the thumb or another digit's skin).
const CAP_BEHIND_END_M: f64 = 0.002;

/// Refine the hand landmarks of `k` (indices 1-20; the wrist is the centreline's) from the
/// merged scan `points` with outward `normals`. Only landmarks from the network
/// ([`KeypointSource::Landmarks`]) move; each moved one gets a note and how far it moved.
#[must_use]
pub fn refine(k: &mut Keypoints, points: &[Vec3], normals: &[Vec3]) -> FingerRefinement {
    let mut out = FingerRefinement::default();
    if points.len() != normals.len() || points.is_empty() {
        return out;
    }
    let lm = |i: usize| {
        let kp = &k.0[i];
        if kp.source == KeypointSource::Landmarks {
            kp.point()
        } else {
            None
        }
    };
    let mut segments = Vec::new();
    for d in 0..5 {
        for s in 0..3 {
            if let Some((i, j)) = phalanx(d, s)
                && let (Some(a), Some(b)) = (lm(i), lm(j))
                && a.distance(b) > 0.008
            {
                segments.push(Segment {
                    digit: d,
                    slot: s,
                    a,
                    b,
                });
            }
        }
    }
    // A finger whose MCP the network missed but whose PIP and DIP it found: a provisional
    // proximal phalanx from its PIP back along the measured fingers' proximal phalanges (their
    // direction turned to this finger's spread, their mean length), whose fitted axis then
    // finds the knuckle.
    let measured: Vec<Segment> = segments
        .iter()
        .filter(|s| s.slot == 0 && s.digit > 0)
        .copied()
        .collect();
    // Only with a wrist: without one the fit places the wrist from the measured knuckles and
    // the template's palm, and on seeds 73/74 (wrists missing) found middle/ring MCPs put it
    // 17-21 mm off (6-7 mm from the template's MCPs), the hand's length with it.
    let mut provisional = [None; 5];
    // The thumb's MCP missed with its IP measured: a provisional proximal phalanx back from the
    // IP along the thumb's skin round it, [`THUMB_PROXIMAL_OVER_FINGERS`] of the fingers'.
    let mut thumb_provisional = None;
    let mut finger_proximal = None;
    if !measured.is_empty() && k.0[0].point().is_some() {
        let dir = measured
            .iter()
            .map(|s| (s.b - s.a).normalize())
            .sum::<DVec3>()
            .normalize_or_zero();
        let len = measured.iter().map(|s| s.length()).sum::<f64>() / measured.len() as f64;
        finger_proximal = Some(len);
        if k.0[2].source == KeypointSource::Missing
            && let (Some(ip), Some(wrist)) = (lm(3), k.0[0].point())
            && let Some(dir) = thumb_direction(ip, wrist, points)
        {
            let a = ip - dir * len * THUMB_PROXIMAL_OVER_FINGERS;
            thumb_provisional = Some(a);
            segments.push(Segment {
                digit: 0,
                slot: 1,
                a,
                b: ip,
            });
        }
        for (d, slot) in provisional.iter_mut().enumerate().skip(1) {
            let base = 1 + 4 * d;
            if k.0[base].source == KeypointSource::Missing
                && dir != DVec3::ZERO
                && let (Some(pip), Some(dip)) = (lm(base + 1), lm(base + 2))
            {
                // The direction: each measured finger's proximal phalanx turned as its middle
                // phalanx turns into this finger's (a finger flexes in its own plane), so the
                // finger's spread is carried over; without a measured finger's middle phalanx,
                // their mean. The length stays the measured ones' mean (scaling it by the middle
                // phalanges' lengths, too noisy before the refinement, lost s402's ring MCP).
                let dir = provisional_direction(pip, dip, &measured, |f| lm(1 + 4 * f + 2))
                    .unwrap_or(dir);
                let a = pip - dir * len;
                *slot = Some(a);
                segments.push(Segment {
                    digit: d,
                    slot: 0,
                    a,
                    b: pip,
                });
            }
        }
    }
    // A finger PIP the network missed between a measured MCP and DIP (a DIP between a
    // measured PIP and tip): a provisional one on their line; a tip missed beyond a measured
    // middle phalanx (the thumb's proximal one): a provisional distal phalanx straight on. The
    // scan's axes then place them (below). `provisional_joint[0]` the PIPs, `[1]` the DIPs.
    let mut provisional_joint = [[None; 5]; 2];
    let mut provisional_tip = [None; 5];
    for d in 0..5 {
        let base = 1 + 4 * d;
        for (kind, fraction) in [PIP_FRACTION, DIP_FRACTION].into_iter().enumerate() {
            let j = base + 1 + kind;
            if d > 0
                && k.0[j].source == KeypointSource::Missing
                && let (Some(a), Some(b)) = (lm(j - 1), lm(j + 1))
                && a.distance(b) > 0.02
            {
                let p = a.lerp(b, fraction);
                provisional_joint[kind][d] = Some(p);
                segments.push(Segment {
                    digit: d,
                    slot: kind,
                    a,
                    b: p,
                });
                segments.push(Segment {
                    digit: d,
                    slot: kind + 1,
                    a: p,
                    b,
                });
            }
        }
        // (The thumb's proximal phalanx may be the provisional one: its tip goes on from it.)
        let middle_start = lm(base + 1).or(if d == 0 { thumb_provisional } else { None });
        if k.0[base + 3].source == KeypointSource::Missing
            && let (Some(a), Some(b)) = (middle_start, lm(base + 2))
            && a.distance(b) > 0.008
        {
            let tip = b + (b - a) * DISTAL_OVER_MIDDLE;
            provisional_tip[d] = Some(tip);
            segments.push(Segment {
                digit: d,
                slot: 2,
                a: b,
                b: tip,
            });
        }
    }
    if segments.is_empty() {
        return out;
    }
    // Each scan point to its nearest segment (none beyond NEAR_SEGMENT_M); the box round the
    // segments first (most of the scan is the arm).
    let margin = DVec3::splat(NEAR_SEGMENT_M + TIP_EXTEND_M);
    let (lo, hi) = segments.iter().fold(
        (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
        |(lo, hi), s| (lo.min(s.a).min(s.b), hi.max(s.a).max(s.b)),
    );
    // The knuckles' profiles reach farther back (a provisional phalanx's search window and its
    // flank): their own, wider box (the provisional MCPs' search had found no skin in its first
    // millimetres on healthy right large s308, the box cutting it off).
    let wide = DVec3::splat(-PROVISIONAL_SEARCH_M[0] + (KNUCKLE_FLANK_BINS + 2) as f64 * 0.001);
    let boxed = |margin: DVec3| -> Vec<usize> {
        let (lo, hi) = ((lo - margin).as_vec3(), (hi + margin).as_vec3());
        (0..points.len())
            .into_par_iter()
            .filter(|&pi| !(points[pi].cmplt(lo).any() || points[pi].cmpgt(hi).any()))
            .collect()
    };
    let in_box = boxed(margin);
    let in_wide = boxed(margin.max(wide));
    let owner: Vec<(usize, u8)> = in_box
        .par_iter()
        .filter_map(|&pi| {
            let p = points[pi].as_dvec3();
            let mut best = (NEAR_SEGMENT_M, None);
            for (i, s) in segments.iter().enumerate() {
                let ext = if s.slot == 2 { TIP_EXTEND_M } else { 0.0 };
                let d = s.distance(p, ext);
                if d < best.0 {
                    best = (d, Some(i as u8));
                }
            }
            best.1.map(|o| (pi, o))
        })
        .collect();
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); segments.len()];
    for &(pi, o) in &owner {
        members[usize::from(o)].push(pi);
    }
    let fits: Vec<Option<PhalanxAxis>> = segments
        .par_iter()
        .zip(members.par_iter())
        .map(|(s, m)| fit_phalanx(s, m, points, normals))
        .collect();
    for (s, f) in segments.iter().zip(&fits) {
        out.axes[s.digit][s.slot] = *f;
    }
    // A provisional PIP (DIP): where the two phalanges' axes meet (held along by its
    // provisional place), the two refitted on the skin nearer each, a few rounds.
    let mut found_joint = [[None; 5]; 2];
    for kind in 0..2 {
        let range = FOUND_JOINT_FRACTION[kind];
        for d in 0..5 {
            let Some(p0) = provisional_joint[kind][d] else {
                continue;
            };
            let (Some(i0), Some(i1)) = (
                segments.iter().position(|s| s.digit == d && s.slot == kind),
                segments
                    .iter()
                    .position(|s| s.digit == d && s.slot == kind + 1),
            ) else {
                continue;
            };
            let pool: Vec<usize> = members[i0].iter().chain(&members[i1]).copied().collect();
            let mut joint = None;
            for _ in 0..PIP_ROUNDS {
                let (Some(a0), Some(a1)) = (out.axes[d][kind], out.axes[d][kind + 1]) else {
                    break;
                };
                let p = nearest_to_lines(p0, &[a0.axis, a1.axis]);
                if !p.is_finite() || p.distance(p0) > MAX_FOUND_PIP_M {
                    joint = None;
                    break;
                }
                joint = Some(p);
                segments[i0].b = p;
                segments[i1].a = p;
                let (s0, s1) = (segments[i0], segments[i1]);
                let ext = if s1.slot == 2 { TIP_EXTEND_M } else { 0.0 };
                let (m0, m1): (Vec<usize>, Vec<usize>) = pool.iter().partition(|&&pi| {
                    let q = points[pi].as_dvec3();
                    s0.distance(q, 0.0) <= s1.distance(q, ext)
                });
                out.axes[d][kind] = fit_phalanx(&s0, &m0, points, normals);
                out.axes[d][kind + 1] = fit_phalanx(&s1, &m1, points, normals);
                members[i0] = m0;
                members[i1] = m1;
            }
            let j = 1 + 4 * d + 1 + kind;
            let plausible = |p: DVec3| match (lm(j - 1), lm(j + 1)) {
                (Some(a), Some(b)) => {
                    let (a, b) = (a.distance(p), p.distance(b));
                    (range[0]..=range[1]).contains(&(a / (a + b)))
                }
                _ => false,
            };
            if out.axes[d][kind].is_none()
                || out.axes[d][kind + 1].is_none()
                || !joint.is_some_and(plausible)
            {
                joint = None;
            }
            // Provisional phalanges whose joint was not found move nothing.
            if joint.is_none() {
                out.axes[d][kind] = None;
                out.axes[d][kind + 1] = None;
            }
            found_joint[kind][d] = joint;
        }
    }
    // A provisional tip: the scan's cap on the fitted distal axis, the phalanx reclaimed out to
    // that cap (plus the skin beyond) while the skin still reaches the claimed part's end (the
    // provisional phalanx was too short to hold the whole cap); kept only once the skin ends
    // inside the claim.
    let mut tip_ends = [false; 5];
    for (d, ends) in tip_ends.iter_mut().enumerate() {
        if provisional_tip[d].is_none() {
            continue;
        }
        let Some(i2) = segments.iter().position(|s| s.digit == d && s.slot == 2) else {
            continue;
        };
        for _ in 0..TIP_ROUNDS {
            let Some(dist) = out.axes[d][2] else { break };
            let Some(Cap {
                centre: p,
                beyond,
                from_cap,
            }) = tip_from_cap(&dist, &segments[i2], &members[i2], points)
            else {
                break;
            };
            let claim_end = dist.axis.along(segments[i2].b) + TIP_EXTEND_M;
            if dist.axis.along(p) + beyond < claim_end - TIP_CLAIM_MARGIN_M {
                // The skin's end rule (the cap's own points disagreeing) extends the claim but
                // finds no tip: on s608 / s303 its thumb tips were 2.2 / 7.4 mm off, and the
                // distal axes kept with them pulled s303's IP 7 mm along.
                if !from_cap {
                    break;
                }
                let base = 1 + 4 * d;
                let start = lm(base + 1).or(if d == 0 { thumb_provisional } else { None });
                let ratio = match (start, lm(base + 2)) {
                    (Some(a), Some(b)) => b.distance(p) / a.distance(b).max(1e-6),
                    _ => f64::NAN,
                };
                *ends = (FOUND_DISTAL_OVER_MIDDLE[0]..=FOUND_DISTAL_OVER_MIDDLE[1])
                    .contains(&ratio)
                    && (FOUND_TIP_END_RADII[0] * dist.radius
                        ..=FOUND_TIP_END_RADII[1] * dist.radius)
                        .contains(&beyond);
                break;
            }
            segments[i2].b = p;
            members[i2] = claim(i2, &segments, &in_box, points);
            out.axes[d][2] = fit_phalanx(&segments[i2], &members[i2], points, normals);
        }
        // A provisional phalanx whose tip was not kept moves nothing (its DIP stays as the
        // other phalanx puts it).
        if !*ends {
            out.axes[d][2] = None;
        }
    }
    // Across the hand (index towards little finger): the MCPs' or PIPs' landmarks.
    let lateral = [(5, 17), (6, 18), (5, 13), (9, 17), (6, 14), (10, 18)]
        .into_iter()
        .find_map(|(i, j)| Some(lm(j)? - lm(i)?))
        .and_then(DVec3::try_normalize);
    // Joints: the point nearest the axes of the phalanges they join, held along by the landmark;
    // a finger's MCP along its proximal phalanx under the knuckle's crest.
    let mut new_pos: Vec<(usize, DVec3, &'static str)> = Vec::new();
    // The back of the hand, from the measured fingers' knuckles (the side each found its crest
    // on): a provisional phalanx's knuckle is sought on that side, its own proximal skin not
    // telling (its axis, fitted among neighbouring provisional ones, can run out through the
    // back of the hand).
    let hand_dorsal = (1..5)
        .filter_map(|d| {
            let base = 1 + 4 * d;
            let (l, prox, lat) = (lm(base)?, out.axes[d][0]?, lateral?);
            knuckle(&prox.axis, lat, l, KNUCKLE_SEARCH_M, None, &in_wide, points).map(|(_, v)| v)
        })
        .sum::<DVec3>()
        .try_normalize();
    for (d, &crest_offset) in MCP_DISTAL_OF_KNUCKLE_M.iter().enumerate() {
        let base = 1 + 4 * d;
        let first = if d == 0 { 1 } else { 0 };
        for j in first..3 {
            let idx = base + j;
            let Some(l) = lm(idx).or(match j {
                0 => provisional[d],
                1 if d == 0 => thumb_provisional,
                1 => found_joint[0][d],
                2 => found_joint[1][d],
                _ => None,
            }) else {
                continue;
            };
            let axes: Vec<Axis> = [j.checked_sub(1), Some(j)]
                .into_iter()
                .flatten()
                .filter(|&s| s < 3)
                .filter_map(|s| out.axes[d][s].map(|a| a.axis))
                .collect();
            if axes.is_empty() {
                continue;
            }
            // The MCP: a finger's (j 0) under its dorsal crest; the thumb's (j 1) under the
            // crest on its radial side (away from the fingers).
            let is_mcp = (j == 0 && d > 0) || (j == 1 && d == 0);
            if is_mcp && let (Some(prox), Some(lat)) = (out.axes[d][j], lateral) {
                let u = prox.axis.direction;
                let side = if d == 0 { u.cross(lat) } else { lat };
                // A provisional phalanx's MCP may lie farther back.
                let search = if lm(idx).is_some() {
                    KNUCKLE_SEARCH_M
                } else {
                    PROVISIONAL_SEARCH_M
                };
                let hint = if lm(idx).is_none() && d > 0 {
                    hand_dorsal
                } else {
                    None
                };
                if let Some((t, _)) = knuckle(&prox.axis, side, l, search, hint, &in_wide, points) {
                    let mut at = prox.axis.at(t + crest_offset);
                    // A provisional phalanx: refitted between the MCP found and the PIP, and
                    // its knuckle sought again on that axis.
                    if let (Some(_), Some(pip), Some(si)) = (
                        provisional[d].filter(|_| lm(idx).is_none()),
                        lm(idx + 1),
                        segments.iter().position(|s| s.digit == d && s.slot == 0),
                    ) {
                        let seg = Segment {
                            a: at,
                            ..segments[si]
                        };
                        let seg = Segment { b: pip, ..seg };
                        if let Some(refit) = fit_phalanx(&seg, &members[si], points, normals)
                            && let Some((t, _)) = knuckle(
                                &refit.axis,
                                side,
                                at,
                                KNUCKLE_SEARCH_M,
                                hint,
                                &in_wide,
                                points,
                            )
                        {
                            at = refit.axis.at(t + crest_offset);
                            out.axes[d][0] = Some(refit);
                        }
                    }
                    new_pos.push((idx, at, MCP_FROM_KNUCKLE));
                    continue;
                }
            }
            // A provisional phalanx whose knuckle was not found moves nothing (its PIP stays on
            // the middle phalanx's axis): on s308 its axis, fitted among the neighbours'
            // provisional ones, had pulled the ring PIP 4 mm along.
            if is_mcp && lm(idx).is_none() {
                out.axes[d][j] = None;
                continue;
            }
            let mut p = nearest_to_lines(l, &axes);
            // A finger's DIP (the thumb's IP) along its phalanges at the joint's bulge (the
            // middle phalanx's head, the thumb's proximal one's): the axes of two nearly
            // straight phalanges hardly fix it along, and held by the landmark the DIPs lay 1.1
            // mm (median) off on the 32 rigid demos, the thumb's IPs 1.1 mm (mostly distal) on
            // the 24 rigid tuning demos.
            if j == 2
                && let (Some(a0), Some(a1)) = (out.axes[d][1], out.axes[d][2])
            {
                let pool: Vec<usize> = segments
                    .iter()
                    .zip(&members)
                    .filter(|(s, _)| s.digit == d && (s.slot == 1 || s.slot == 2))
                    .flat_map(|(_, m)| m.iter().copied())
                    .collect();
                if let Some(t) = joint_bulge(p, &a0.axis, &a1.axis, &pool, points) {
                    let q = a0.axis.at(a0.axis.along(p) + t);
                    let r = a1.axis.at(a1.axis.along(p) + t);
                    p = q.lerp(r, 0.5);
                }
            }
            let note = match j {
                1 if d > 0 && lm(idx).is_none() => PIP_FOUND_ON_AXES,
                2 if d > 0 && lm(idx).is_none() => DIP_FOUND_ON_AXES,
                _ => MOVED_ONTO_PHALANX_AXES,
            };
            new_pos.push((idx, p, note));
        }
        // The tip: the distal phalanx's cap centre from the scan.
        if let Some(dist) = out.axes[d][2]
            && let Some(seg) = segments
                .iter()
                .zip(&members)
                .find(|(s, _)| s.digit == d && s.slot == 2)
            && let Some(Cap {
                centre: p, beyond, ..
            }) = tip_from_cap(&dist, seg.0, seg.1, points)
        {
            if lm(base + 3).is_some() {
                new_pos.push((base + 3, p, TIP_FROM_SCAN));
            } else if tip_ends[d]
                && (FOUND_TIP_END_RADII[0] * dist.radius..=FOUND_TIP_END_RADII[1] * dist.radius)
                    .contains(&beyond)
            {
                new_pos.push((base + 3, p, TIP_FOUND_AT_END));
            }
        }
    }
    for (idx, p, note) in new_pos {
        let (pip, dip) = (k.0[idx + 1].point(), k.0[idx + 2].point());
        let spaced = [idx.checked_sub(4), Some(idx + 4)]
            .into_iter()
            .flatten()
            .filter(|&j| (5..=17).contains(&j))
            .filter_map(|j| k.0[j].point())
            .all(|q| (MCP_SPACING_M[0]..=MCP_SPACING_M[1]).contains(&q.distance(p)));
        let d = (idx - 1) / 4;
        let base = 1 + 4 * d;
        // The found PIP's and tip's plausibility (their neighbours as measured).
        let pt = |i: usize| k.0[i].point();
        let joint_ok = |kind: usize| {
            let j = base + 1 + kind;
            match (provisional_joint[kind][d], pt(j - 1), pt(j + 1)) {
                (Some(p0), Some(a), Some(b)) => {
                    let (a, b) = (a.distance(p), p.distance(b));
                    let range = FOUND_JOINT_FRACTION[kind];
                    p.distance(p0) <= MAX_FOUND_PIP_M
                        && (range[0]..=range[1]).contains(&(a / (a + b)))
                }
                _ => false,
            }
        };
        let pip_ok = (note == PIP_FOUND_ON_AXES && joint_ok(0))
            || (note == DIP_FOUND_ON_AXES && joint_ok(1));
        let tip_ok = note == TIP_FOUND_AT_END
            && match (provisional_tip[d], pt(base + 1), pt(base + 2)) {
                (Some(_), Some(a), Some(b)) => (FOUND_DISTAL_OVER_MIDDLE[0]
                    ..=FOUND_DISTAL_OVER_MIDDLE[1])
                    .contains(&(b.distance(p) / a.distance(b).max(1e-6))),
                _ => false,
            };
        let kp = &mut k.0[idx];
        let Some(old) = kp.point() else {
            // A missing MCP found at the knuckle of its provisional phalanx: kept when its
            // proximal phalanx is as long as a finger's is against its middle one.
            let found = if let (Some(a), Some(pip), Some(dip)) = (provisional[d], pip, dip)
                && note == MCP_FROM_KNUCKLE
                && spaced
                && a.distance(p) <= MAX_FOUND_MCP_M
                && (PROXIMAL_OVER_MIDDLE[0]..=PROXIMAL_OVER_MIDDLE[1])
                    .contains(&(p.distance(pip) / pip.distance(dip).max(1e-6)))
            {
                Some(MCP_FOUND_AT_KNUCKLE)
            } else if d == 0
                && note == MCP_FROM_KNUCKLE
                && let (Some(a), Some(ip), Some(len)) = (thumb_provisional, pip, finger_proximal)
                && a.distance(p) <= MAX_FOUND_MCP_M
                && (THUMB_FOUND_OVER_FINGERS[0]..=THUMB_FOUND_OVER_FINGERS[1])
                    .contains(&(p.distance(ip) / len))
            {
                Some(THUMB_MCP_FOUND_AT_KNUCKLE)
            } else if pip_ok || tip_ok {
                Some(note)
            } else {
                None
            };
            if let Some(note) = found
                && p.is_finite()
            {
                *kp = crate::scandir::Keypoint {
                    position: Some(p.to_array()),
                    source: KeypointSource::Landmarks,
                    note: Some(note),
                    note_mm: None,
                    ..*kp
                };
                out.moved[idx] = Some(0.0);
            }
            continue;
        };
        let moved = old.distance(p);
        let limit = if note == MCP_FROM_KNUCKLE {
            MAX_MCP_MOVE_M
        } else {
            MAX_MOVE_M
        };
        if moved > limit || !p.is_finite() {
            continue;
        }
        kp.position = Some(p.to_array());
        kp.note = Some(note);
        kp.note_mm = Some(moved * 1e3);
        out.moved[idx] = Some(moved);
    }
    out
}

/// A provisional proximal phalanx's direction (proximal to distal) for a finger whose MCP is
/// missing, from its measured `pip` and `dip` and the `measured` fingers' proximal phalanges
/// (`dip_of(digit)` their DIPs): each measured proximal phalanx turned by the rotation that
/// takes its finger's middle phalanx onto this finger's; the mean. `None` when no measured
/// finger has a DIP. On healthy right large s308 (index MCP the only one measured) the index's
/// own direction lay 30 deg off the little finger's proximal phalanx, too far for its axis fit.
fn provisional_direction(
    pip: DVec3,
    dip: DVec3,
    measured: &[Segment],
    dip_of: impl Fn(usize) -> Option<DVec3>,
) -> Option<DVec3> {
    let middle = dip - pip;
    if middle.length() < 0.008 {
        return None;
    }
    let mut sum = DVec3::ZERO;
    for s in measured {
        let Some(their_dip) = dip_of(s.digit) else {
            continue;
        };
        let theirs = their_dip - s.b;
        if theirs.length() < 0.008 {
            continue;
        }
        let turn = glam::DQuat::from_rotation_arc(theirs.normalize(), middle.normalize());
        sum += turn * (s.b - s.a).normalize();
    }
    sum.try_normalize()
}

/// The thumb's direction at its `ip` (proximal to distal, away from the `wrist`): the principal
/// axis of the scan `points` within [`THUMB_PCA_RADIUS_M`]; `None` when that skin is not
/// elongated (its largest spread under 1.5 times the next).
fn thumb_direction(ip: DVec3, wrist: DVec3, points: &[Vec3]) -> Option<DVec3> {
    let near: Vec<Vec3> = points
        .par_iter()
        .filter(|p| p.as_dvec3().distance(ip) < THUMB_PCA_RADIUS_M)
        .copied()
        .collect();
    if near.len() < MIN_POINTS {
        return None;
    }
    let c = near.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / near.len() as f64;
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    for p in &near {
        let d = p.as_dvec3() - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        m += v * v.transpose();
    }
    let eig = nalgebra::SymmetricEigen::new(m);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    if eig.eigenvalues[order[0]] < 1.5 * eig.eigenvalues[order[1]] {
        return None;
    }
    let v = eig.eigenvectors.column(order[0]);
    let dir = DVec3::new(v[0], v[1], v[2]).try_normalize()?;
    Some(if dir.dot(ip - wrist) < 0.0 { -dir } else { dir })
}

/// The scan points (of `in_box`) nearer segment `i` than every other of `segments` and within
/// [`NEAR_SEGMENT_M`] of it (the distal phalanges running on by [`TIP_EXTEND_M`]).
fn claim(i: usize, segments: &[Segment], in_box: &[usize], points: &[Vec3]) -> Vec<usize> {
    let ext = |s: &Segment| if s.slot == 2 { TIP_EXTEND_M } else { 0.0 };
    in_box
        .par_iter()
        .copied()
        .filter(|&pi| {
            let p = points[pi].as_dvec3();
            let own = segments[i].distance(p, ext(&segments[i]));
            own < NEAR_SEGMENT_M
                && segments
                    .iter()
                    .enumerate()
                    .all(|(j, s)| j == i || s.distance(p, ext(s)) > own)
        })
        .collect()
}

/// Where along the phalanges (from `p`, along the proximal `a0`) a joint's bulge peaks: the
/// skin's distance from the proximal axis before `p` and from the distal `a1` after it, the
/// 20th percentile (a neighbour's skin lies farther out) per 1 mm bin over
/// +-[`BULGE_HALF_BINS`] mm, smoothed over 3 bins; the peak (a parabola through its bins) must
/// stand [`BULGE_PROMINENCE_M`] above both ends. The simulated DIPs bulge 1-1.5 mm above the
/// shafts 7 mm either side, the peak within 0.5 mm of the joint centre (the PIPs' 0.4-0.8 mm
/// proximal of it, so they are left to their axes and landmark). The thumb's IP too: on the
/// simulator's true surface and bone lines its peak lies 0.6-1.6 mm proximal of the joint, but
/// from the scan's axes (tilted in the bend plane by the pulp and the dorsal bulges) the IPs
/// came out 0.2 mm proximal on average on the 24 rigid tuning demos, so no offset is applied.
fn joint_bulge(p: DVec3, a0: &Axis, a1: &Axis, pool: &[usize], points: &[Vec3]) -> Option<f64> {
    let n = 2 * BULGE_HALF_BINS + 1;
    let mut bins: Vec<Vec<f64>> = vec![Vec::new(); n];
    let t0 = a0.along(p);
    for &pi in pool {
        let q = points[pi].as_dvec3();
        let t = a0.along(q) - t0;
        let rho = if t < 0.0 {
            a0.distance(q)
        } else {
            a1.distance(q)
        };
        let b = (t * 1e3 + BULGE_HALF_BINS as f64 + 0.5).floor();
        if b >= 0.0 && b < n as f64 && rho < NEAR_SEGMENT_M {
            bins[b as usize].push(rho);
        }
    }
    let profile: Vec<Option<f64>> = bins
        .into_iter()
        .map(|mut v| {
            if v.len() < 5 {
                return None;
            }
            v.sort_by(f64::total_cmp);
            Some(v[v.len() / 5])
        })
        .collect();
    let smooth: Vec<Option<f64>> = (0..n)
        .map(|i| {
            if i == 0 || i + 1 == n {
                return profile[i];
            }
            Some((profile[i - 1]? + profile[i]? + profile[i + 1]?) / 3.0)
        })
        .collect();
    let (lo, hi) = (smooth[0]?, smooth[n - 1]?);
    let (mut best, mut at) = (f64::NEG_INFINITY, 0);
    for (i, v) in smooth.iter().enumerate().take(n - 2).skip(2) {
        if let Some(v) = *v
            && v > best
        {
            best = v;
            at = i;
        }
    }
    if best < lo.max(hi) + BULGE_PROMINENCE_M {
        return None;
    }
    let (y0, y2) = (smooth[at - 1]?, smooth[at + 1]?);
    let den = y0 - 2.0 * best + y2;
    let frac = if den < 0.0 {
        (0.5 * (y0 - y2) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some((at as f64 - BULGE_HALF_BINS as f64 + frac) * 1e-3)
}

/// A joint's bulge is sought this many 1 mm bins either side of the axes' meeting point.
const BULGE_HALF_BINS: usize = 7;
/// A joint's bulge stands at least this far above the skin at both ends of its profile, metres.
const BULGE_PROMINENCE_M: f64 = 0.0003;

/// The point minimising the squared distances to `axes` plus [`LANDMARK_WEIGHT`] times its
/// squared distance from the landmark `l`.
fn nearest_to_lines(l: DVec3, axes: &[Axis]) -> DVec3 {
    let mut m = nalgebra::Matrix3::<f64>::identity() * LANDMARK_WEIGHT;
    let mut r = nalgebra::Vector3::new(l.x, l.y, l.z) * LANDMARK_WEIGHT;
    for a in axes {
        let u = nalgebra::Vector3::new(a.direction.x, a.direction.y, a.direction.z);
        let o = nalgebra::Vector3::new(a.origin.x, a.origin.y, a.origin.z);
        let proj = nalgebra::Matrix3::<f64>::identity() - u * u.transpose();
        m += proj;
        r += proj * o;
    }
    match m.try_inverse() {
        Some(inv) => {
            let p = inv * r;
            DVec3::new(p.x, p.y, p.z)
        }
        None => l,
    }
}

/// Fit one phalanx's axis from its member points.
fn fit_phalanx(
    s: &Segment,
    members: &[usize],
    points: &[Vec3],
    normals: &[Vec3],
) -> Option<PhalanxAxis> {
    let len = s.length();
    let u0 = (s.b - s.a).normalize();
    let mut axis = Axis {
        origin: s.a,
        direction: u0,
    };
    let [lo, hi] = AXIS_SPAN[s.slot];
    let mut result = None;
    let mut max_off = 0.004;
    for _ in 0..4 {
        let mut centres = Vec::with_capacity(members.len());
        let mut radii = Vec::with_capacity(members.len());
        for &pi in members {
            let p = points[pi].as_dvec3();
            let n = normals[pi].as_dvec3();
            let t = axis.along(p) / len;
            if !(lo..=hi).contains(&t) {
                continue;
            }
            let foot = axis.at(axis.along(p));
            let radial = p - foot;
            let rho = radial.length();
            if !(DEPTH_M[0]..=DEPTH_M[1]).contains(&rho) {
                continue;
            }
            // The normal faces away from the axis, and mostly across it.
            if n.dot(radial / rho) < 0.6 || n.dot(axis.direction).abs() > 0.6 {
                continue;
            }
            let Some(c) = closest_on_line_to_axis(p, n, &axis) else {
                continue;
            };
            let depth = (p - c).dot(n);
            if !(DEPTH_M[0]..=DEPTH_M[1]).contains(&depth) || axis.distance(c) > max_off {
                continue;
            }
            centres.push(c.as_vec3());
            radii.push(rho);
        }
        if centres.len() < MIN_POINTS {
            return None;
        }
        let (c, mut dir) = principal_direction(&centres)?;
        if dir.dot(u0) < 0.0 {
            dir = -dir;
        }
        if dir.dot(u0).clamp(-1.0, 1.0).acos() > MAX_TURN {
            return None;
        }
        let fitted = Axis {
            origin: c,
            direction: dir,
        };
        // Origin at the proximal landmark's foot.
        let fitted = Axis {
            origin: fitted.at(fitted.along(s.a)),
            direction: dir,
        };
        let d2: Vec<f64> = centres
            .iter()
            .map(|q| fitted.distance(q.as_dvec3()).powi(2))
            .collect();
        let rms = (d2.iter().sum::<f64>() / d2.len() as f64).sqrt();
        radii.sort_by(f64::total_cmp);
        result = Some(PhalanxAxis {
            axis: fitted,
            radius: radii[radii.len() / 2],
            points: centres.len(),
            rms,
        });
        axis = fitted;
        max_off = (3.0 * rms).clamp(0.0015, 0.004);
    }
    result
}

/// The point of the line `p + s n` closest to the axis.
fn closest_on_line_to_axis(p: DVec3, n: DVec3, axis: &Axis) -> Option<DVec3> {
    let u = axis.direction;
    let w = p - axis.origin;
    let b = n.dot(u);
    let denom = 1.0 - b * b;
    if denom < 1e-6 {
        return None;
    }
    let s = (b * w.dot(u) - w.dot(n)) / denom;
    Some(p + n * s)
}

/// A fingertip's cap on the scan.
#[derive(Debug, Clone, Copy)]
struct Cap {
    /// The cap's centre (the tip keypoint).
    centre: DVec3,
    /// How far beyond the centre the cap's farthest skin lies along the axis, metres.
    beyond: f64,
    /// From the cap's own points (else from the skin's end, the cap's points disagreeing).
    from_cap: bool,
}

/// The fingertip keypoint (the distal phalanx's end, the centre of its round cap) from the
/// scan's cap: each skin point of the cap (within 0.75 radius of the axis, beyond the middle of
/// the phalanx) puts the cap's centre `sqrt(r^2 - rho^2)` behind it along the axis. Also how
/// far beyond that centre the cap's farthest skin lies (a round cap: one radius), metres.
///
/// Two checks against the skin's end (the farthest skin within a radius of the axis, one local
/// radius beyond the centre; that radius the skin's median distance 1.2-2.5 radii short of the
/// end): a cap with fewer than 10 such points (its front unscanned: the little fingertip of every
/// sports-injury right large demo, s303/s503/s603, whose skin stops 4.7-5.0 mm beyond the true
/// centre, none within 0.75 radius) is taken from its points in the last local radius within
/// 0.9 of it; and a cap centre more than [`CAP_BEHIND_END_M`] short of the end's is not the cap's
/// (a flattened thumb's flat side, or a neighbour's skin, inside 0.75 of the median radius: the
/// thumb tips of s608 and s303 came out 5.7 / 9.3 mm proximal) and gives way to the end's.
fn tip_from_cap(
    dist: &PhalanxAxis,
    seg: &Segment,
    members: &[usize],
    points: &[Vec3],
) -> Option<Cap> {
    let a = &dist.axis;
    let r = dist.radius;
    let half = a.along(seg.a.lerp(seg.b, 0.5));
    // (along, distance from the axis) of the distal half's skin.
    let skin: Vec<(f64, f64)> = members
        .iter()
        .map(|&pi| {
            let p = points[pi].as_dvec3();
            (a.along(p), a.distance(p))
        })
        .filter(|&(t, _)| t > half)
        .collect();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    let centres = |rmax: f64, from: f64, radius: f64| -> (Vec<f64>, f64) {
        let mut far = f64::NEG_INFINITY;
        let c = skin
            .iter()
            .filter(|&&(t, rho)| t > from && rho < rmax)
            .map(|&(t, rho)| {
                far = far.max(t);
                t - (radius * radius - rho * rho).max(0.0).sqrt()
            })
            .collect();
        (c, far)
    };
    // The skin's end and the local radius short of it.
    let end = skin
        .iter()
        .filter(|&&(_, rho)| rho < r)
        .map(|&(t, _)| t)
        .fold(f64::NEG_INFINITY, f64::max);
    if !end.is_finite() {
        return None;
    }
    let band: Vec<f64> = skin
        .iter()
        .filter(|&&(t, _)| t > end - 2.5 * r && t < end - 1.2 * r)
        .map(|&(_, rho)| rho)
        .collect();
    let r_end = if band.len() >= 20 {
        median(band).unwrap_or(r)
    } else {
        r
    };
    let from_end = end - r_end;
    let (cap, far) = centres(0.75 * r, half, r);
    let (c, far) = if cap.len() >= 10 {
        (median(cap)?, far)
    } else {
        let (zone, _) = centres(0.9 * r_end, end - r_end, r_end);
        if zone.len() < 5 {
            return None;
        }
        (median(zone)?, end)
    };
    if c < from_end - CAP_BEHIND_END_M {
        return Some(Cap {
            centre: a.at(from_end),
            beyond: end - from_end,
            from_cap: false,
        });
    }
    Some(Cap {
        centre: a.at(c),
        beyond: far - c,
        from_cap: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scandir::Keypoint;
    use limbrig_sim::patient::{BodySize, Patient, PatientParams, Preset, Side};

    /// The simulated patient's skin (vertices, outward normals) and true keypoints.
    fn sim_hand() -> (Vec<Vec3>, Vec<Vec3>, Vec<DVec3>) {
        let params = PatientParams::preset(Preset::Healthy, BodySize::Medium, Side::Right);
        let patient = Patient::build(&params).expect("patient");
        let normals = patient.mesh.compute_vertex_normals();
        let truth = patient.keypoints.iter().map(|p| p.as_dvec3()).collect();
        (patient.mesh.vertices().to_vec(), normals, truth)
    }

    /// The network's kind of errors on every hand landmark but the wrist: 1.5 mm across the
    /// phalanx (alternating sides), MCPs 5 mm distal, PIPs/DIPs 1.5 mm along (alternating), tips
    /// 2.5 mm short.
    fn perturbed(truth: &[DVec3]) -> Keypoints {
        let mut k = Keypoints::default();
        let put = |k: &mut Keypoints, i: usize, p: DVec3| k.0[i] = Keypoint::landmark(i, p, 2);
        put(&mut k, 0, truth[0]);
        for i in 1..21 {
            let d = (i - 1) / 4;
            let j = (i - 1) % 4;
            let base = 1 + 4 * d;
            let (a, b) = if j < 3 {
                (base + j, base + j + 1)
            } else {
                (base + 2, base + 3)
            };
            let u = (truth[b] - truth[a]).normalize();
            let across = u.any_orthonormal_vector() * if i % 2 == 0 { 1.5e-3 } else { -1.5e-3 };
            let along = match j {
                0 => 5e-3,
                3 => -2.5e-3,
                _ if i % 2 == 0 => 1.5e-3,
                _ => -1.5e-3,
            };
            put(&mut k, i, truth[i] + across + u * along);
        }
        k
    }

    fn errors(k: &Keypoints, truth: &[DVec3], which: &[usize]) -> Vec<f64> {
        which
            .iter()
            .map(|&i| k.0[i].point().expect("kept").distance(truth[i]))
            .collect()
    }

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    /// On the simulated patient's skin the refinement brings the perturbed landmarks back to
    /// the true joints: the fingers' MCPs under the knuckles, the joints onto the phalanx axes,
    /// the tips from the caps; and a finger the scan does not show keeps its landmarks.
    #[test]
    fn the_scan_brings_a_sim_hands_landmarks_to_the_true_joints() {
        let (points, normals, truth) = sim_hand();
        let start = perturbed(&truth);
        // All but the thumb's CMC (never refined) and MCP (no knuckle: kept along).
        let scored: Vec<usize> = (1..21).filter(|&i| i != 1 && i != 2).collect();
        let mut k = start.clone();
        let r = refine(&mut k, &points, &normals);
        let before = errors(&start, &truth, &scored);
        let after = errors(&k, &truth, &scored);
        let (mb, ma) = (median(before.clone()), median(after.clone()));
        let worst = after.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "refined {}: median {:.2} -> {:.2} mm, max {:.2} -> {:.2} mm",
            r.count(),
            mb * 1e3,
            ma * 1e3,
            before.iter().copied().fold(0.0, f64::max) * 1e3,
            worst * 1e3
        );
        for (&i, e) in scored.iter().zip(&after) {
            eprintln!("  {:12} {:.2} mm", k.0[i].name, e * 1e3);
        }
        assert_eq!(r.count(), 19, "every landmark but the thumb's CMC moved");
        assert!(
            ma < 0.5 * mb,
            "median {:.2} -> {:.2} mm",
            mb * 1e3,
            ma * 1e3
        );
        assert!(ma < 1.0e-3, "median {:.2} mm", ma * 1e3);
        assert!(worst < 2.0e-3, "worst {:.2} mm", worst * 1e3);
        for tip in [8, 12, 16, 20] {
            let e = k.0[tip].point().expect("tip").distance(truth[tip]);
            assert!(e < 1.0e-3, "{} {:.2} mm", k.0[tip].name, e * 1e3);
            assert_eq!(k.0[tip].note, Some(TIP_FROM_SCAN));
        }
        for mcp in [5, 9, 13, 17] {
            assert_eq!(k.0[mcp].note, Some(MCP_FROM_KNUCKLE));
        }

        // The middle finger's MCP missed by the network: found at its knuckle.
        let mut k = start.clone();
        k.0[9] = Keypoint::missing(9);
        let _ = refine(&mut k, &points, &normals);
        let found = k.0[9].point().expect("found");
        assert_eq!(k.0[9].note, Some(MCP_FOUND_AT_KNUCKLE));
        assert!(
            found.distance(truth[9]) < 1.5e-3,
            "found {:.2} mm off",
            found.distance(truth[9]) * 1e3
        );

        // ... but not when it would lie implausibly far from a measured neighbouring knuckle
        // (the index MCP measured 12 mm off, away from the middle finger): left missing.
        let mut k = start.clone();
        k.0[9] = Keypoint::missing(9);
        let toward_little = (truth[17] - truth[5]).normalize();
        k.0[5].position = Some((truth[5] - toward_little * 0.012).to_array());
        let _ = refine(&mut k, &points, &normals);
        assert!(k.0[9].point().is_none(), "{:?}", k.0[9]);

        // The ring finger out of the scan (every point within 20 mm of its joints or its tip's
        // skin): its landmarks stay as they were, the others still move.
        let ring: Vec<DVec3> = (13..17).map(|i| truth[i]).collect();
        let keep: Vec<bool> = points
            .iter()
            .map(|p| {
                let p = p.as_dvec3();
                !ring.windows(2).any(|w| {
                    Segment {
                        digit: 3,
                        slot: 0,
                        a: w[0],
                        b: w[1],
                    }
                    .distance(p, 0.012)
                        < 0.02
                })
            })
            .collect();
        let pts: Vec<Vec3> = points
            .iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(p, _)| *p)
            .collect();
        let nrm: Vec<Vec3> = normals
            .iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(n, _)| *n)
            .collect();
        assert!(pts.len() < points.len());
        let mut k = start.clone();
        let r = refine(&mut k, &pts, &nrm);
        for i in 13..17 {
            assert_eq!(k.0[i], start.0[i], "{} kept", k.0[i].name);
            assert!(r.moved[i].is_none());
        }
        assert!(r.axes[3].iter().all(Option::is_none));
        assert!(
            r.count() >= 14,
            "the other fingers still refined: {}",
            r.count()
        );
    }

    /// A PIP the network missed (its MCP and DIP measured: the ring and little fingers') is
    /// found where the scan's proximal and middle phalanx axes meet, a fingertip it missed (the
    /// thumb's and the middle finger's) where the scan's finger ends; a finger whose distal phalanx the scan does not
    /// show keeps its tip missing.
    #[test]
    fn a_missing_pip_and_missing_tips_are_found_on_the_scan() {
        let (points, normals, truth) = sim_hand();
        let start = perturbed(&truth);
        let mut k = start.clone();
        for i in [4, 12, 14, 18] {
            k.0[i] = Keypoint::missing(i);
        }
        let _ = refine(&mut k, &points, &normals);
        for (i, note, within) in [
            (14, PIP_FOUND_ON_AXES, 1.5e-3),
            (18, PIP_FOUND_ON_AXES, 1.5e-3),
            (4, TIP_FOUND_AT_END, 1.5e-3),
            (12, TIP_FOUND_AT_END, 1.0e-3),
        ] {
            let found = k.0[i].point().expect("found");
            let e = found.distance(truth[i]);
            let u = (truth[i] - truth[i - 1]).normalize();
            eprintln!(
                "{} found {:.2} mm off ({:+.2} along)",
                k.0[i].name,
                e * 1e3,
                (found - truth[i]).dot(u) * 1e3
            );
            assert_eq!(k.0[i].note, Some(note), "{}", k.0[i].name);
            assert_eq!(k.0[i].source, KeypointSource::Landmarks);
            assert!(e < within, "{} found {:.2} mm off", k.0[i].name, e * 1e3);
        }
        // The start's PIP error along (1.5 mm) is not what a found PIP is measured against:
        // the found one must also beat the provisional MCP-DIP line's place.
        let line = truth[13].lerp(truth[15], PIP_FRACTION);
        assert!(k.0[14].point().expect("found").distance(truth[14]) < line.distance(truth[14]));

        // The middle finger's distal phalanx out of the scan (all skin within 12 mm of its DIP
        // and tip): its tip stays missing, the thumb's is still found.
        let cut = Segment {
            digit: 2,
            slot: 2,
            a: truth[11],
            b: truth[12],
        };
        let (pts, nrm): (Vec<Vec3>, Vec<Vec3>) = points
            .iter()
            .zip(&normals)
            .filter(|(p, _)| cut.distance(p.as_dvec3(), 0.012) > 0.012)
            .map(|(p, n)| (*p, *n))
            .unzip();
        assert!(pts.len() < points.len());
        let mut k = start.clone();
        for i in [4, 12] {
            k.0[i] = Keypoint::missing(i);
        }
        let _ = refine(&mut k, &pts, &nrm);
        assert!(k.0[12].point().is_none(), "{:?}", k.0[12]);
        assert_eq!(k.0[4].note, Some(TIP_FOUND_AT_END));
    }

    /// No scan, no normals or no landmarks: nothing moves.
    #[test]
    fn knuckles_are_found_with_mcp_landmarks_proximal_of_the_joint_and_on_a_large_hand() {
        // The network's MCPs 4 mm proximal of the joints (healthy right large s508's index and
        // little fingers): the crest lies near the search window's distal end, its distal flank
        // beyond it. Before the profile ran on past the window, these stayed 4-5 mm off.
        let params = PatientParams::preset(Preset::Healthy, BodySize::Large, Side::Right);
        let patient = Patient::build(&params).expect("patient");
        let normals = patient.mesh.compute_vertex_normals();
        let truth: Vec<DVec3> = patient.keypoints.iter().map(|p| p.as_dvec3()).collect();
        let points = patient.mesh.vertices().to_vec();
        let mut start = perturbed(&truth);
        for mcp in [5, 9, 13, 17] {
            let u = (truth[mcp + 1] - truth[mcp]).normalize();
            start.0[mcp].position = Some((truth[mcp] - u * 4e-3).to_array());
        }
        let mut k = start.clone();
        let _ = refine(&mut k, &points, &normals);
        for mcp in [5, 9, 13, 17] {
            let e = k.0[mcp].point().expect("kept").distance(truth[mcp]);
            eprintln!("  {:12} {:.2} mm", k.0[mcp].name, e * 1e3);
            assert_eq!(k.0[mcp].note, Some(MCP_FROM_KNUCKLE), "{}", k.0[mcp].name);
            assert!(e < 2.0e-3, "{} {:.2} mm", k.0[mcp].name, e * 1e3);
        }
        // The middle, ring and little fingers' MCPs missed, the index's the only proximal
        // phalanx measured (s308's case): their provisional phalanges take their fingers' own
        // spread, their knuckles are sought on the back of the hand the index's was found on.
        let mut k = perturbed(&truth);
        for i in [9, 13, 17] {
            k.0[i] = Keypoint::missing(i);
        }
        let _ = refine(&mut k, &points, &normals);
        for i in [9, 13, 17] {
            let found = k.0[i].point().expect("MCP found");
            let e = found.distance(truth[i]);
            eprintln!("  {} found {:.2} mm", k.0[i].name, e * 1e3);
            assert_eq!(k.0[i].note, Some(MCP_FOUND_AT_KNUCKLE));
            assert!(e < 1.5e-3, "{} found {:.2} mm off", k.0[i].name, e * 1e3);
        }
        // The thumb's CMC, MCP and tip missed, its IP measured (s508's): its MCP found under its
        // knuckle on a provisional phalanx along the thumb's skin round the IP.
        let mut k = perturbed(&truth);
        for i in [1, 2, 4] {
            k.0[i] = Keypoint::missing(i);
        }
        let _ = refine(&mut k, &points, &normals);
        let found = k.0[2].point().expect("thumb MCP found");
        let e = found.distance(truth[2]);
        eprintln!("  thumb MCP found {:.2} mm", e * 1e3);
        assert_eq!(k.0[2].note, Some(THUMB_MCP_FOUND_AT_KNUCKLE));
        assert!(e < 2.0e-3, "thumb MCP found {:.2} mm off", e * 1e3);
        // ... and its tip beyond the IP, the provisional phalanx going on from it.
        let tip = k.0[4].point().expect("thumb tip found");
        eprintln!("  thumb tip found {:.2} mm", tip.distance(truth[4]) * 1e3);
        assert_eq!(k.0[4].note, Some(TIP_FOUND_AT_END));
        assert!(tip.distance(truth[4]) < 1.5e-3);
        // The middle finger's DIP missed (s508's): found where its middle and distal axes
        // meet, and the tip then from the cap on the distal axis.
        let mut k = perturbed(&truth);
        k.0[11] = Keypoint::missing(11);
        let _ = refine(&mut k, &points, &normals);
        let found = k.0[11].point().expect("middle DIP found");
        assert_eq!(k.0[11].note, Some(DIP_FOUND_ON_AXES));
        let (e, tip) = (found.distance(truth[11]), k.0[12].point().expect("tip"));
        eprintln!(
            "  middle DIP found {:.2} mm, tip {:.2} mm",
            e * 1e3,
            tip.distance(truth[12]) * 1e3
        );
        assert!(e < 1.5e-3, "found {:.2} mm off", e * 1e3);
        assert_eq!(k.0[12].note, Some(TIP_FROM_SCAN));
        assert!(tip.distance(truth[12]) < 1.0e-3);
    }

    #[test]
    fn dips_go_to_the_joints_bulge_and_a_tip_without_its_caps_front_is_found() {
        // The network's DIPs 3 mm distal (healthy left small s602's little DIP +3.3 mm): the
        // nearly straight phalanges' axes hardly move them along, the joint's bulge does.
        let (points, normals, truth) = sim_hand();
        let mut start = perturbed(&truth);
        for dip in [7, 11, 15, 19] {
            let u = (truth[dip + 1] - truth[dip]).normalize();
            start.0[dip].position = Some((truth[dip] + u * 3e-3).to_array());
        }
        let mut k = start.clone();
        let _ = refine(&mut k, &points, &normals);
        for dip in [7, 11, 15, 19] {
            let e = k.0[dip].point().expect("kept").distance(truth[dip]);
            eprintln!("  {:12} {:.2} mm", k.0[dip].name, e * 1e3);
            assert!(e < 0.8e-3, "{} {:.2} mm", k.0[dip].name, e * 1e3);
        }
        // The little fingertip missed and its cap's front not scanned (the sports-injury right
        // large demos s303/s503/s603: the skin stops 5 mm beyond the cap's centre, none of it
        // within 0.75 radius of the axis): found from the cap's last radius.
        let u = (truth[20] - truth[19]).normalize();
        let keep: Vec<usize> = (0..points.len())
            .filter(|&i| {
                let q = points[i].as_dvec3() - truth[20];
                let along = q.dot(u);
                along < 4.0e-3 || (q - u * along).length() > 0.012
            })
            .collect();
        let pts: Vec<Vec3> = keep.iter().map(|&i| points[i]).collect();
        let nrm: Vec<Vec3> = keep.iter().map(|&i| normals[i]).collect();
        let mut k = perturbed(&truth);
        k.0[20] = Keypoint::missing(20);
        // (Its PIP and DIP where they are: the perturbation's 3 mm shorter middle phalanx
        // makes the simulated little finger's distal one too long for a found tip's ratio.)
        for i in [18, 19] {
            k.0[i].position = Some(truth[i].to_array());
        }
        let _ = refine(&mut k, &pts, &nrm);
        let tip = k.0[20].point().expect("little tip found");
        eprintln!("  little tip found {:.2} mm", tip.distance(truth[20]) * 1e3);
        assert_eq!(k.0[20].note, Some(TIP_FOUND_AT_END));
        assert!(tip.distance(truth[20]) < 1.5e-3);
    }

    #[test]
    fn the_thumbs_ip_goes_to_its_bulge() {
        // The network's thumb IP 3 mm distal or proximal (s505's +2.1 mm after the axes): the
        // thumb's two phalanges (12 deg apart) hold it along only partly, its bulge does.
        let (points, normals, truth) = sim_hand();
        let u = (truth[4] - truth[3]).normalize();
        for shift in [3e-3, -3e-3] {
            let mut k = perturbed(&truth);
            k.0[3].position = Some((truth[3] + u * shift).to_array());
            let _ = refine(&mut k, &points, &normals);
            let e = k.0[3].point().expect("kept") - truth[3];
            eprintln!(
                "  thumb IP from {:+.0} mm: {:.2} mm ({:+.2} along)",
                shift * 1e3,
                e.length() * 1e3,
                e.dot(u) * 1e3
            );
            assert!(e.length() < 0.8e-3, "{:.2} mm", e.length() * 1e3);
        }
    }

    #[test]
    fn nothing_to_refine_from_leaves_the_keypoints() {
        let truth: Vec<DVec3> = (0..23)
            .map(|i| DVec3::new(0.01 * i as f64, 0.0, 0.0))
            .collect();
        let start = perturbed(&truth);
        let mut k = start.clone();
        assert_eq!(refine(&mut k, &[], &[]).count(), 0);
        assert_eq!(k, start);
        let pts = vec![Vec3::ZERO; 10];
        assert_eq!(refine(&mut k, &pts, &pts[..5]).count(), 0);
        let mut none = Keypoints::default();
        assert_eq!(refine(&mut none, &pts, &pts).count(), 0);
    }
}
