//! Measurements as a tape and a goniometer give them: circumferences (the perimeter of the
//! section's convex hull, which is what a tape pulled round the limb reads), segment lengths
//! along the keypoint chain, and joint angles from the keypoints.
//!
//! Definitions (the README has the reasoning):
//! - circumferences on the section planes of [`crate::section`]: mid upper arm, wrist, palm at
//!   the MCPs, and the forearm's widest over planes from 10 % to 60 % of elbow -> wrist;
//! - lengths between keypoints (joint centres); a digit's and the hand's length run along the
//!   chain and add the skin beyond the tip keypoint (a ray along the last phalanx to the surface);
//! - angles: elbow flexion between the upper arm's and the forearm's axes (through section
//!   centroids; also between the joint-centre lines arm start -> elbow -> wrist); wrist flexion
//!   (palmar +) and deviation (radial +) of the hand axis (wrist -> middle MCP, the third
//!   metacarpal a goniometer follows) against the forearm axis, in the hand's frame (dorsal
//!   normal from the palm's plane through the wrist and the index and little MCPs); finger MCP
//!   flexion as the proximal phalanx's angle out of the palm's plane, PIP/DIP (and the thumb's
//!   MCP/IP) as the angle between successive phalanges.

use glam::{DVec2, DVec3};
use limbrig_geometry::keypoints::{ARM_START, ELBOW};
use limbrig_geometry::{Bvh, Ray, TriangleMesh};
use limbrig_template::Side;
use serde::Serialize;

use crate::inputs::Keypoints;
use crate::section::{self, Plane, SectionKind};

/// Fractions of elbow -> wrist where the forearm's widest circumference is sought.
pub const FOREARM_SEARCH: [f64; 2] = [0.10, 0.60];
/// Step of that search, as a fraction of the forearm length.
pub const FOREARM_SEARCH_STEP: f64 = 0.025;
/// Where along a segment (fractions from its proximal keypoint) the sections that give its
/// surface axis sit.
pub const AXIS_SECTIONS: [f64; 2] = [0.3, 0.7];
/// Longest skin beyond a tip, as a multiple of the tip keypoint's distance to the surface.
pub const TIP_RAY_LIMIT: f64 = 1.1;
/// Longest skin extension beyond a tip keypoint, metres (a ray that goes further missed the tip).
pub const MAX_TIP_SKIN_M: f32 = 0.025;

/// What a measurement is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MeasureKind {
    /// A tape round the limb, mm.
    Circumference,
    /// A length, mm.
    Length,
    /// A joint angle, degrees.
    Angle,
}

impl MeasureKind {
    /// The unit of its value.
    #[must_use]
    pub fn unit(self) -> &'static str {
        match self {
            MeasureKind::Circumference | MeasureKind::Length => "mm",
            MeasureKind::Angle => "deg",
        }
    }
}

/// One measurement.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Measure {
    /// Name in `report.json` (`wrist_circumference`, `index_pip_flexion`, ...).
    pub name: String,
    /// Name for people.
    pub label: String,
    /// What it is.
    pub kind: MeasureKind,
    /// Its unit (`mm` or `deg`).
    pub unit: &'static str,
    /// The value; `None` when a keypoint it needs is missing or the plane misses the model.
    pub value: Option<f64>,
}

fn m(
    name: impl Into<String>,
    label: impl Into<String>,
    kind: MeasureKind,
    value: Option<f64>,
) -> Measure {
    Measure {
        name: name.into(),
        label: label.into(),
        kind,
        unit: kind.unit(),
        value: value.filter(|v| v.is_finite()),
    }
}

fn kp(k: &Keypoints, i: usize) -> Option<DVec3> {
    k.get(i).map(|p| p.as_dvec3())
}

/// Angle between two directions, degrees.
fn angle_deg(a: DVec3, b: DVec3) -> Option<f64> {
    let (a, b) = (a.try_normalize()?, b.try_normalize()?);
    Some(a.dot(b).clamp(-1.0, 1.0).acos().to_degrees())
}

/// Circumference of a section plane's own loop, metres.
fn circumference(mesh: &TriangleMesh, plane: &Plane) -> Option<f64> {
    let contours = section::cut(mesh, plane);
    let i = section::select(&contours, DVec2::ZERO)?;
    let c = &contours[i];
    c.closed.then(|| section::hull_perimeter(&c.points))
}

/// The forearm's circumference (metres, `None` where the plane gives no closed loop) at each
/// fraction of elbow -> wrist in [`FOREARM_SEARCH`], [`FOREARM_SEARCH_STEP`] apart, planes
/// perpendicular to elbow -> wrist. Empty without the elbow and wrist keypoints.
#[must_use]
pub fn forearm_profile(mesh: &TriangleMesh, k: &Keypoints) -> Vec<(f64, Option<f64>)> {
    let (Some(e), Some(w)) = (kp(k, ELBOW), kp(k, 0)) else {
        return Vec::new();
    };
    let radial = kp(k, 5).zip(kp(k, 17)).map(|(a, b)| a - b);
    let steps = ((FOREARM_SEARCH[1] - FOREARM_SEARCH[0]) / FOREARM_SEARCH_STEP).round() as usize;
    // The cuts in parallel, in order.
    use rayon::prelude::*;
    (0..=steps)
        .into_par_iter()
        .map(|i| {
            let f = FOREARM_SEARCH[0] + i as f64 * FOREARM_SEARCH_STEP;
            let c =
                Plane::new(e + (w - e) * f, w - e, radial).and_then(|p| circumference(mesh, &p));
            (f, c)
        })
        .collect()
}

/// The forearm's widest circumference from its profile: the largest *local* maximum inside the
/// search (the muscle belly, where a therapist puts the tape), not the flare into the elbow at
/// the search's proximal end. On the simulated arms the profile falls from the elbow to ~15 %,
/// rises to the belly at 25-30 % and falls to the wrist; the flare's end value moves by ~4 mm of
/// circumference per mm the elbow keypoint moves (a 9 mm elbow error read +36 mm there, the
/// belly +1.4 mm). A profile without an interior maximum (monotone) gives its largest value.
/// Returns (metres, fraction).
#[must_use]
pub fn widest_of_profile(profile: &[(f64, Option<f64>)]) -> Option<(f64, f64)> {
    let at = |i: usize| profile.get(i).and_then(|p| p.1);
    let interior = (1..profile.len().saturating_sub(1))
        .filter_map(|i| {
            let c = at(i)?;
            (c >= at(i - 1)? && c >= at(i + 1)?).then_some((c, profile[i].0))
        })
        .max_by(|a, b| a.0.total_cmp(&b.0));
    interior.or_else(|| {
        profile
            .iter()
            .filter_map(|&(f, c)| c.map(|c| (c, f)))
            .max_by(|a, b| a.0.total_cmp(&b.0))
    })
}

/// The forearm's widest circumference (metres) and where (fraction of elbow -> wrist).
fn forearm_widest(mesh: &TriangleMesh, k: &Keypoints) -> Option<(f64, f64)> {
    widest_of_profile(&forearm_profile(mesh, k))
}

/// Area centroid of a closed polygon (shoelace), in its coordinates.
fn polygon_centroid(p: &[DVec2]) -> Option<DVec2> {
    let n = p.len();
    let (mut a, mut c) = (0.0, DVec2::ZERO);
    for i in 0..n {
        let (u, v) = (p[i], p[(i + 1) % n]);
        let w = u.perp_dot(v);
        a += w;
        c += (u + v) * w;
    }
    (a.abs() > 1e-12).then(|| c / (3.0 * a))
}

/// The limb's axis between two keypoints from its surface: the line through the centroids of
/// the sections at [`AXIS_SECTIONS`] of the way from `a` to `b` (planes perpendicular to `a -> b`).
/// A section's centroid lies on a cylinder's axis even when the plane cuts it obliquely, so the
/// axis does not depend on where the keypoints sit inside the limb.
fn surface_axis(mesh: &TriangleMesh, a: DVec3, b: DVec3) -> Option<DVec3> {
    let centroid = |f: f64| -> Option<DVec3> {
        let plane = Plane::new(a + (b - a) * f, b - a, None)?;
        let contours = section::cut(mesh, &plane);
        let c = &contours[section::select(&contours, DVec2::ZERO)?];
        if !c.closed {
            return None;
        }
        Some(plane.to_3d(polygon_centroid(&c.points)?))
    };
    Some(centroid(AXIS_SECTIONS[1])? - centroid(AXIS_SECTIONS[0])?)
}

/// Skin beyond a tip keypoint, metres: the ray from `tip` along `dir` to the surface, but no
/// more than [`TIP_RAY_LIMIT`] times the tip's distance to the nearest surface (a curled finger
/// pressed into the palm would let the ray run on through the palm); 0 when the ray misses
/// within [`MAX_TIP_SKIN_M`] (the tip is on or outside the surface).
fn skin_beyond(bvh: &Bvh, tip: DVec3, dir: DVec3) -> f64 {
    let Some(d) = dir.try_normalize() else {
        return 0.0;
    };
    let ray = bvh
        .ray_cast(&Ray::new(tip.as_vec3(), d.as_vec3()), MAX_TIP_SKIN_M)
        .map_or(0.0, |h| f64::from(h.distance));
    let nearest = bvh
        .closest_point(tip.as_vec3())
        .map_or(0.0, |c| f64::from(c.distance()));
    ray.min(TIP_RAY_LIMIT * nearest)
}

/// Length along a keypoint chain, metres, plus the skin beyond its last point.
fn chain_length(bvh: &Bvh, k: &Keypoints, chain: &[usize]) -> Option<f64> {
    let pts: Option<Vec<DVec3>> = chain.iter().map(|&i| kp(k, i)).collect();
    let pts = pts?;
    let along: f64 = pts.windows(2).map(|w| w[0].distance(w[1])).sum();
    let n = pts.len();
    Some(along + skin_beyond(bvh, pts[n - 1], pts[n - 1] - pts[n - 2]))
}

/// The hand's frame from the keypoints: (hand axis wrist -> middle MCP, radial, dorsal), unit
/// and orthogonal.
fn hand_frame(k: &Keypoints, side: Side) -> Option<[DVec3; 3]> {
    let w = kp(k, 0)?;
    let (index, middle, little) = (kp(k, 5)?, kp(k, 9)?, kp(k, 17)?);
    let n = (little - w).cross(index - w).try_normalize()?;
    let dorsal = match side {
        Side::Right => n,
        Side::Left => -n,
    };
    let axis = middle - w;
    let hx = (axis - dorsal * axis.dot(dorsal)).try_normalize()?;
    let radial = match side {
        Side::Right => dorsal.cross(hx),
        Side::Left => hx.cross(dorsal),
    };
    Some([hx, radial, dorsal])
}

/// Wrist flexion (palmar +) and deviation (radial +), degrees.
fn wrist_angles(k: &Keypoints, side: Side) -> Option<(f64, f64)> {
    let [hx, hy, hz] = hand_frame(k, side)?;
    let a = (kp(k, 0)? - kp(k, ELBOW)?).try_normalize()?;
    let flexion = a.dot(hz).clamp(-1.0, 1.0).asin().to_degrees();
    let deviation = (-a.dot(hy)).atan2(a.dot(hx)).to_degrees();
    Some((flexion, deviation))
}

/// Digit names, thumb first.
pub const DIGITS: [&str; 5] = ["thumb", "index", "middle", "ring", "little"];

/// Every measurement of a limb surface with its keypoints.
#[must_use]
pub fn measure(mesh: &TriangleMesh, bvh: &Bvh, k: &Keypoints, side: Side) -> Vec<Measure> {
    use MeasureKind::{Angle, Circumference, Length};
    let mut out = Vec::new();
    let plane = |kind| section::place(kind, k);
    let circ = |kind| {
        plane(kind)
            .and_then(|p| circumference(mesh, &p))
            .map(|c| c * 1e3)
    };
    out.push(m(
        "upper_arm_circumference",
        "upper arm, middle",
        Circumference,
        circ(SectionKind::UpperArm),
    ));
    let widest = forearm_widest(mesh, k);
    out.push(m(
        "forearm_circumference",
        format!(
            "forearm, widest{}",
            widest.map_or(String::new(), |(_, f)| format!(
                " (at {:.0} % elbow to wrist)",
                f * 100.0
            ))
        ),
        Circumference,
        widest.map(|(c, _)| c * 1e3),
    ));
    out.push(m(
        "wrist_circumference",
        "wrist",
        Circumference,
        circ(SectionKind::Wrist),
    ));
    out.push(m(
        "palm_circumference",
        "palm at the MCPs",
        Circumference,
        circ(SectionKind::Palm),
    ));

    let dist = |a: usize, b: usize| Some(kp(k, a)?.distance(kp(k, b)?) * 1e3);
    out.push(m(
        "upper_arm_length",
        "upper arm (arm start to elbow)",
        Length,
        dist(ARM_START, ELBOW),
    ));
    out.push(m(
        "forearm_length",
        "forearm (elbow to wrist)",
        Length,
        dist(ELBOW, 0),
    ));
    out.push(m(
        "palm_length",
        "palm (wrist to middle MCP)",
        Length,
        dist(0, 9),
    ));
    out.push(m(
        "hand_length",
        "hand (wrist to middle fingertip)",
        Length,
        chain_length(bvh, k, &[0, 9, 10, 11, 12]).map(|l| l * 1e3),
    ));
    for (d, name) in DIGITS.iter().enumerate() {
        let base = 1 + 4 * d;
        let from = if d == 0 { "CMC" } else { "MCP" };
        out.push(m(
            format!("{name}_length"),
            format!("{name} ({from} to tip)"),
            Length,
            chain_length(bvh, k, &[base, base + 1, base + 2, base + 3]).map(|l| l * 1e3),
        ));
    }

    out.push(m(
        "elbow_flexion",
        "elbow flexion (limb axes)",
        Angle,
        (|| {
            let (a, e, w) = (kp(k, ARM_START)?, kp(k, ELBOW)?, kp(k, 0)?);
            angle_deg(surface_axis(mesh, a, e)?, surface_axis(mesh, e, w)?)
        })(),
    ));
    out.push(m(
        "elbow_flexion_joints",
        "elbow flexion (joint centres)",
        Angle,
        (|| angle_deg(kp(k, ELBOW)? - kp(k, ARM_START)?, kp(k, 0)? - kp(k, ELBOW)?))(),
    ));
    let wrist = wrist_angles(k, side);
    out.push(m(
        "wrist_flexion",
        "wrist flexion (palmar +, extension -)",
        Angle,
        wrist.map(|w| w.0),
    ));
    out.push(m(
        "wrist_deviation",
        "wrist deviation (radial +, ulnar -)",
        Angle,
        wrist.map(|w| w.1),
    ));
    let frame = hand_frame(k, side);
    let seg = |a: usize, b: usize| Some(kp(k, b)? - kp(k, a)?);
    for (d, name) in DIGITS.iter().enumerate() {
        let b = 1 + 4 * d;
        if d == 0 {
            out.push(m(
                "thumb_mcp_flexion",
                "thumb MCP flexion",
                Angle,
                (|| angle_deg(seg(b, b + 1)?, seg(b + 1, b + 2)?))(),
            ));
            out.push(m(
                "thumb_ip_flexion",
                "thumb IP flexion",
                Angle,
                (|| angle_deg(seg(b + 1, b + 2)?, seg(b + 2, b + 3)?))(),
            ));
            continue;
        }
        let mcp = (|| {
            let [_, _, dorsal] = frame?;
            let p = seg(b, b + 1)?.try_normalize()?;
            Some((-p.dot(dorsal)).clamp(-1.0, 1.0).asin().to_degrees())
        })();
        out.push(m(
            format!("{name}_mcp_flexion"),
            format!("{name} MCP flexion"),
            Angle,
            mcp,
        ));
        out.push(m(
            format!("{name}_pip_flexion"),
            format!("{name} PIP flexion"),
            Angle,
            (|| angle_deg(seg(b, b + 1)?, seg(b + 1, b + 2)?))(),
        ));
        out.push(m(
            format!("{name}_dip_flexion"),
            format!("{name} DIP flexion"),
            Angle,
            (|| angle_deg(seg(b + 1, b + 2)?, seg(b + 2, b + 3)?))(),
        ));
    }
    out
}

/// A measurement of the model beside the same one on the truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MeasureComparison {
    /// Name (as in [`Measure::name`]).
    pub name: String,
    /// Name for people.
    pub label: String,
    /// Unit.
    pub unit: &'static str,
    /// On the model.
    pub model: Option<f64>,
    /// On the true surface with the true keypoints.
    pub truth: Option<f64>,
    /// Model minus truth.
    pub difference: Option<f64>,
    /// On the model's surface with the true keypoints (when known): `model - this` is the
    /// keypoints' share of the difference (where the fit put the joints), `this - truth` the
    /// surface's share (the same for every measurement made from keypoints alone).
    pub model_at_true_keypoints: Option<f64>,
}

/// Pair each model measurement with the truth's of the same name.
#[must_use]
pub fn compare(model: &[Measure], truth: &[Measure]) -> Vec<MeasureComparison> {
    model
        .iter()
        .map(|a| {
            let t = truth
                .iter()
                .find(|t| t.name == a.name)
                .and_then(|t| t.value);
            MeasureComparison {
                name: a.name.clone(),
                label: a.label.clone(),
                unit: a.unit,
                model: a.value,
                truth: t,
                difference: a.value.zip(t).map(|(a, t)| a - t),
                model_at_true_keypoints: None,
            }
        })
        .collect()
}

/// [`compare`], with each measurement also made on the model's surface at the true keypoints
/// (`at_true`), which splits a difference into the keypoints' share and the surface's.
#[must_use]
pub fn compare_split(
    model: &[Measure],
    at_true: &[Measure],
    truth: &[Measure],
) -> Vec<MeasureComparison> {
    let mut out = compare(model, truth);
    for c in &mut out {
        c.model_at_true_keypoints = at_true
            .iter()
            .find(|m| m.name == c.name)
            .and_then(|m| m.value);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile(c: &[Option<f64>]) -> Vec<(f64, Option<f64>)> {
        c.iter()
            .enumerate()
            .map(|(i, &c)| (0.1 + 0.025 * i as f64, c))
            .collect()
    }

    #[test]
    fn the_widest_is_the_belly_not_the_flare_at_the_search_end() {
        // Measured on a simulated forearm (mm): the flare at 10 %, the belly at 30 %.
        let p = profile(&[
            Some(280.4),
            Some(265.2),
            Some(266.0),
            Some(272.9),
            Some(273.6),
            Some(261.6),
            Some(253.1),
        ]);
        let (c, f) = widest_of_profile(&p).unwrap();
        assert_eq!(c, 273.6);
        assert!((f - 0.2).abs() < 1e-12);
    }

    #[test]
    fn a_monotone_profile_gives_its_largest_and_gaps_are_skipped() {
        let p = profile(&[Some(250.0), Some(240.0), None, Some(230.0)]);
        assert_eq!(widest_of_profile(&p).unwrap().0, 250.0);
        // A peak next to a gap is not known to be one: no interior maximum, so the largest.
        let p = profile(&[Some(250.0), None, Some(260.0), Some(255.0), Some(258.0)]);
        assert_eq!(widest_of_profile(&p).unwrap().0, 260.0);
        let p = profile(&[Some(270.0), Some(250.0), Some(260.0), Some(255.0), Some(258.0)]);
        assert_eq!(widest_of_profile(&p).unwrap().0, 260.0);
        assert!(widest_of_profile(&profile(&[None, None])).is_none());
        assert!(widest_of_profile(&[]).is_none());
    }
}
