//! 2D sections (the paper's Figure 8 and Table 2): planes perpendicular to the limb placed from
//! the keypoints, the model's contour in each, and the in-plane deviations of the tester points
//! within +-1 mm of the plane.
//!
//! A plane can cut the model in several loops (a curled finger crossing the palm's plane); the
//! section's contour is the loop around the section's centre (from the keypoints), and a tester
//! point belongs to the section when that loop is the nearest one to it.

use std::collections::HashMap;

use glam::{DVec2, DVec3, Vec3};
use limbrig_geometry::TriangleMesh;
use limbrig_geometry::keypoints::{ARM_START, ELBOW};
use serde::Serialize;

use crate::inputs::Keypoints;
use crate::sign::SIGN_RULE;

/// Half the thickness of the slab of tester points a section takes, metres (the paper's +-1 mm).
pub const SLAB_HALF_THICKNESS_M: f32 = 0.001;

/// Tester points further than this from the section's contour (in the plane) are not part of
/// the section, metres: strays, and other parts of the limb that the slab catches.
pub const MAX_IN_PLANE_DISTANCE_M: f64 = 0.015;

/// Where the wrist section (and tape) sits: this far proximal of the wrist joint centre along
/// the forearm axis, metres, just proximal of the styloids (the simulator measures its wrist
/// circumference there too).
pub const WRIST_SECTION_PROXIMAL_M: f32 = 0.008;

/// Keypoint indices of the four finger MCPs (index, middle, ring, little).
pub const MCPS: [usize; 4] = [5, 9, 13, 17];

/// Which section.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SectionKind {
    /// Mid upper arm: halfway from the arm start to the elbow, perpendicular to that line.
    UpperArm,
    /// Mid forearm: halfway from the elbow to the wrist, perpendicular to the forearm axis.
    Forearm,
    /// Wrist: [`WRIST_SECTION_PROXIMAL_M`] proximal of the wrist, perpendicular to the forearm.
    Wrist,
    /// Palm at the MCPs: through the four MCPs' mean, perpendicular to wrist -> middle MCP.
    Palm,
}

impl SectionKind {
    /// The four sections, proximal to distal (the paper's order).
    pub const ALL: [SectionKind; 4] = [
        SectionKind::UpperArm,
        SectionKind::Forearm,
        SectionKind::Wrist,
        SectionKind::Palm,
    ];

    /// Name in `report.json`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            SectionKind::UpperArm => "upper_arm",
            SectionKind::Forearm => "forearm",
            SectionKind::Wrist => "wrist",
            SectionKind::Palm => "palm",
        }
    }

    /// Name for people.
    #[must_use]
    pub fn label(self) -> &'static str {
        match self {
            SectionKind::UpperArm => "upper arm (middle)",
            SectionKind::Forearm => "forearm (middle)",
            SectionKind::Wrist => "wrist",
            SectionKind::Palm => "palm (at the MCPs)",
        }
    }
}

/// A section plane with an in-plane basis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// A point of the plane (the section's centre), metres.
    pub origin: DVec3,
    /// Unit normal (distal).
    pub normal: DVec3,
    /// First in-plane axis (radial where the keypoints say, else any).
    pub e1: DVec3,
    /// Second in-plane axis, `normal x e1`.
    pub e2: DVec3,
}

impl Plane {
    /// A plane through `origin` with normal `normal` (need not be unit), its first axis along
    /// `hint`'s in-plane part when that is usable. `None` for a zero normal.
    #[must_use]
    pub fn new(origin: DVec3, normal: DVec3, hint: Option<DVec3>) -> Option<Self> {
        let normal = normal.try_normalize()?;
        let e1 = hint
            .and_then(|h| (h - normal * h.dot(normal)).try_normalize())
            .unwrap_or_else(|| normal.any_orthonormal_vector());
        Some(Self {
            origin,
            normal,
            e1,
            e2: normal.cross(e1),
        })
    }

    /// Signed height of `p` above the plane, metres.
    #[must_use]
    pub fn height(&self, p: DVec3) -> f64 {
        (p - self.origin).dot(self.normal)
    }

    /// `p` in plane coordinates (its projection), metres.
    #[must_use]
    pub fn to_2d(&self, p: DVec3) -> DVec2 {
        let d = p - self.origin;
        DVec2::new(d.dot(self.e1), d.dot(self.e2))
    }

    /// A plane point back in 3D.
    #[must_use]
    pub fn to_3d(&self, q: DVec2) -> DVec3 {
        self.origin + self.e1 * q.x + self.e2 * q.y
    }
}

fn kp(k: &Keypoints, i: usize) -> Option<DVec3> {
    k.get(i).map(|p| p.as_dvec3())
}

/// The radial direction of the hand (little MCP -> index MCP), if both are known.
fn radial(k: &Keypoints) -> Option<DVec3> {
    Some(kp(k, 5)? - kp(k, 17)?)
}

/// Place a section from the keypoints (`None` when a keypoint it needs is missing).
#[must_use]
pub fn place(kind: SectionKind, k: &Keypoints) -> Option<Plane> {
    let wrist = kp(k, 0);
    let elbow = kp(k, ELBOW);
    match kind {
        SectionKind::UpperArm => {
            let (a, e) = (kp(k, ARM_START)?, elbow?);
            Plane::new((a + e) * 0.5, e - a, radial(k))
        }
        SectionKind::Forearm => {
            let (e, w) = (elbow?, wrist?);
            Plane::new((e + w) * 0.5, w - e, radial(k))
        }
        SectionKind::Wrist => {
            let (e, w) = (elbow?, wrist?);
            let axis = (w - e).try_normalize()?;
            Plane::new(
                w - axis * f64::from(WRIST_SECTION_PROXIMAL_M),
                axis,
                radial(k),
            )
        }
        SectionKind::Palm => {
            let w = wrist?;
            let mut c = DVec3::ZERO;
            for i in MCPS {
                c += kp(k, i)?;
            }
            Plane::new(c / 4.0, kp(k, 9)? - w, radial(k))
        }
    }
}

/// A contour: one polyline of the mesh's cut by a plane, plane coordinates, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Contour {
    /// Points in order; for a closed loop the last connects back to the first.
    pub points: Vec<DVec2>,
    /// Whether the polyline closes (it does for a closed mesh).
    pub closed: bool,
}

impl Contour {
    /// Length along the polyline (the closing segment included), metres.
    #[must_use]
    pub fn length(&self) -> f64 {
        let n = self.points.len();
        let open = usize::from(!self.closed);
        (0..n.saturating_sub(open))
            .map(|i| self.points[i].distance(self.points[(i + 1) % n]))
            .sum()
    }

    /// Enclosed area by the shoelace formula, square metres (absolute).
    #[must_use]
    pub fn area(&self) -> f64 {
        let n = self.points.len();
        (0..n)
            .map(|i| self.points[i].perp_dot(self.points[(i + 1) % n]))
            .sum::<f64>()
            .abs()
            * 0.5
    }

    /// Whether `q` is inside (crossing number; an open contour is treated as closed).
    #[must_use]
    pub fn contains(&self, q: DVec2) -> bool {
        let n = self.points.len();
        let mut inside = false;
        for i in 0..n {
            let (a, b) = (self.points[i], self.points[(i + 1) % n]);
            if (a.y > q.y) != (b.y > q.y) {
                let x = a.x + (q.y - a.y) / (b.y - a.y) * (b.x - a.x);
                if q.x < x {
                    inside = !inside;
                }
            }
        }
        inside
    }

    /// Distance from `q` to the polyline, metres.
    #[must_use]
    pub fn distance(&self, q: DVec2) -> f64 {
        let n = self.points.len();
        if n == 1 {
            return self.points[0].distance(q);
        }
        let open = usize::from(!self.closed);
        let mut best = f64::INFINITY;
        for i in 0..n.saturating_sub(open) {
            let (a, b) = (self.points[i], self.points[(i + 1) % n]);
            let ab = b - a;
            let t = ((q - a).dot(ab) / ab.length_squared().max(1e-30)).clamp(0.0, 1.0);
            best = best.min((a + ab * t).distance_squared(q));
        }
        best.sqrt()
    }
}

/// The cut of `mesh` by `plane`: polylines chained through shared edges (closed loops for a
/// closed mesh). A vertex exactly on the plane counts as above it, so every crossing edge gives
/// exactly one point.
#[must_use]
pub fn cut(mesh: &TriangleMesh, plane: &Plane) -> Vec<Contour> {
    let verts = mesh.vertices();
    let h: Vec<f64> = verts.iter().map(|v| plane.height(v.as_dvec3())).collect();
    // Each crossing triangle gives a segment between two crossed edges (keyed by vertex pair).
    let mut segments: Vec<[(u32, u32); 2]> = Vec::new();
    for t in mesh.triangles() {
        let above = t.map(|i| h[i as usize] >= 0.0);
        if above[0] == above[1] && above[1] == above[2] {
            continue;
        }
        let mut ends = [(0u32, 0u32); 2];
        let mut k = 0;
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            if above[e] != above[(e + 1) % 3] && k < 2 {
                ends[k] = (a.min(b), a.max(b));
                k += 1;
            }
        }
        if k == 2 && ends[0] != ends[1] {
            segments.push(ends);
        }
    }
    let point = |(a, b): (u32, u32)| {
        let (pa, pb) = (verts[a as usize].as_dvec3(), verts[b as usize].as_dvec3());
        let (ha, hb) = (h[a as usize], h[b as usize]);
        let t = ha / (ha - hb);
        plane.to_2d(pa + (pb - pa) * t)
    };
    let mut at: HashMap<(u32, u32), Vec<usize>> = HashMap::with_capacity(segments.len() * 2);
    for (s, ends) in segments.iter().enumerate() {
        for e in ends {
            at.entry(*e).or_default().push(s);
        }
    }
    let mut used = vec![false; segments.len()];
    let mut out = Vec::new();
    for start in 0..segments.len() {
        if used[start] {
            continue;
        }
        used[start] = true;
        let [first, mut cur] = segments[start];
        let mut keys = vec![first, cur];
        let mut closed = false;
        loop {
            let next = at
                .get(&cur)
                .and_then(|ss| ss.iter().copied().find(|&s| !used[s]));
            let Some(s) = next else { break };
            used[s] = true;
            let [a, b] = segments[s];
            cur = if a == cur { b } else { a };
            if cur == first {
                closed = true;
                break;
            }
            keys.push(cur);
        }
        if !closed {
            // Extend backwards from the first point too (an open cut through a hole).
            let mut back = Vec::new();
            let mut cur = first;
            while let Some(s) = at
                .get(&cur)
                .and_then(|ss| ss.iter().copied().find(|&s| !used[s]))
            {
                used[s] = true;
                let [a, b] = segments[s];
                cur = if a == cur { b } else { a };
                back.push(cur);
            }
            back.reverse();
            back.extend(keys);
            keys = back;
        }
        out.push(Contour {
            points: keys.into_iter().map(point).collect(),
            closed,
        });
    }
    out
}

/// The contour of a section: the closed loop around `centre` (the smallest if several), else
/// the polyline nearest to it. `None` when the plane misses the mesh.
#[must_use]
pub fn select(contours: &[Contour], centre: DVec2) -> Option<usize> {
    let around = contours
        .iter()
        .enumerate()
        .filter(|(_, c)| c.closed && c.points.len() >= 3 && c.contains(centre))
        .min_by(|a, b| a.1.area().total_cmp(&b.1.area()))
        .map(|(i, _)| i);
    around.or_else(|| {
        contours
            .iter()
            .enumerate()
            .filter(|(_, c)| !c.points.is_empty())
            .min_by(|a, b| a.1.distance(centre).total_cmp(&b.1.distance(centre)))
            .map(|(i, _)| i)
    })
}

/// Perimeter of the convex hull of 2D points (what a tape measure reads), in their unit.
#[must_use]
pub fn hull_perimeter(points: &[DVec2]) -> f64 {
    let hull = convex_hull(points);
    let n = hull.len();
    if n < 2 {
        return 0.0;
    }
    (0..n).map(|i| hull[i].distance(hull[(i + 1) % n])).sum()
}

/// Convex hull, counter-clockwise (Andrew's monotone chain; collinear points dropped).
#[must_use]
pub fn convex_hull(points: &[DVec2]) -> Vec<DVec2> {
    let mut p: Vec<DVec2> = points.iter().copied().filter(|q| q.is_finite()).collect();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: DVec2, a: DVec2, b: DVec2| (a - o).perp_dot(b - o);
    let mut hull: Vec<DVec2> = Vec::with_capacity(p.len() * 2);
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &DVec2>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// One tester point in a section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SectionPoint {
    /// Index into the tester points.
    pub index: usize,
    /// In-plane position, metres.
    pub at: DVec2,
    /// In-plane deviation from the contour, metres ([`SIGN_RULE`]).
    pub deviation_m: f64,
}

/// A section of the model with its tester points.
#[derive(Debug, Clone)]
pub struct Section {
    /// Which.
    pub kind: SectionKind,
    /// The plane.
    pub plane: Plane,
    /// Every polyline of the cut.
    pub contours: Vec<Contour>,
    /// The section's own contour (index into `contours`), `None` if the plane misses the model.
    pub selected: Option<usize>,
    /// Tester points within the slab that belong to the section.
    pub points: Vec<SectionPoint>,
}

impl Section {
    /// The selected contour.
    #[must_use]
    pub fn contour(&self) -> Option<&Contour> {
        self.selected.map(|i| &self.contours[i])
    }
}

/// Cut `mesh` by `plane`, pick the section's loop, and take the tester points within the slab
/// whose nearest contour is that loop (and within [`MAX_IN_PLANE_DISTANCE_M`] of it).
#[must_use]
pub fn section(kind: SectionKind, plane: Plane, mesh: &TriangleMesh, tester: &[Vec3]) -> Section {
    let contours = cut(mesh, &plane);
    let selected = select(&contours, DVec2::ZERO);
    let mut points = Vec::new();
    if let Some(sel) = selected {
        for (index, p) in tester.iter().enumerate() {
            let p = p.as_dvec3();
            if plane.height(p).abs() > f64::from(SLAB_HALF_THICKNESS_M) {
                continue;
            }
            let q = plane.to_2d(p);
            let d = contours[sel].distance(q);
            if d.is_nan() || d > MAX_IN_PLANE_DISTANCE_M {
                continue;
            }
            let nearer_elsewhere = contours
                .iter()
                .enumerate()
                .any(|(i, c)| i != sel && c.distance(q) < d);
            if nearer_elsewhere {
                continue;
            }
            let inside = contours[sel].closed && contours[sel].contains(q);
            points.push(SectionPoint {
                index,
                at: q,
                deviation_m: SIGN_RULE.from_contour(d, inside),
            });
        }
    }
    Section {
        kind,
        plane,
        contours,
        selected,
        points,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A closed cylinder along +z (radius r, from z0 to z1), `seg` segments round.
    pub(crate) fn cylinder(r: f32, z0: f32, z1: f32, seg: u32, rings: u32) -> TriangleMesh {
        let mut v = Vec::new();
        for j in 0..=rings {
            let z = z0 + (z1 - z0) * j as f32 / rings as f32;
            for i in 0..seg {
                let a = std::f32::consts::TAU * i as f32 / seg as f32;
                v.push(Vec3::new(r * a.cos(), r * a.sin(), z));
            }
        }
        let mut t = Vec::new();
        for j in 0..rings {
            for i in 0..seg {
                let (a, b) = (j * seg + i, j * seg + (i + 1) % seg);
                let (c, d) = (a + seg, b + seg);
                t.push([a, b, d]);
                t.push([a, d, c]);
            }
        }
        let bottom = v.len() as u32;
        v.push(Vec3::new(0.0, 0.0, z0));
        let top = v.len() as u32;
        v.push(Vec3::new(0.0, 0.0, z1));
        for i in 0..seg {
            t.push([bottom, (i + 1) % seg, i]);
            t.push([top, rings * seg + i, rings * seg + (i + 1) % seg]);
        }
        TriangleMesh::new(v, t).unwrap()
    }

    #[test]
    fn a_cylinder_section_is_one_closed_loop_with_the_polygon_perimeter() {
        let (r, seg) = (0.04f32, 720u32);
        let mesh = cylinder(r, 0.0, 0.2, seg, 10);
        let plane = Plane::new(DVec3::new(0.0, 0.0, 0.073), DVec3::Z, None).unwrap();
        let cs = cut(&mesh, &plane);
        assert_eq!(cs.len(), 1);
        assert!(cs[0].closed);
        // The section of a prism is the regular polygon: its perimeter exactly.
        let exact =
            2.0 * f64::from(seg) * f64::from(r) * (std::f64::consts::PI / f64::from(seg)).sin();
        assert!((cs[0].length() - exact).abs() < 1e-7, "{}", cs[0].length());
        assert!((hull_perimeter(&cs[0].points) - exact).abs() < 1e-7);
        assert_eq!(select(&cs, DVec2::ZERO), Some(0));
    }

    #[test]
    fn hull_of_a_square_with_inner_points() {
        let p = [
            DVec2::new(0.0, 0.0),
            DVec2::new(1.0, 0.0),
            DVec2::new(1.0, 1.0),
            DVec2::new(0.0, 1.0),
            DVec2::new(0.5, 0.5),
            DVec2::new(0.5, 0.0),
        ];
        assert!((hull_perimeter(&p) - 4.0).abs() < 1e-12);
        assert_eq!(convex_hull(&p).len(), 4);
    }

    #[test]
    fn two_cylinders_give_two_loops_and_the_one_around_the_centre_is_picked() {
        let a = cylinder(0.03, -0.1, 0.1, 64, 4);
        let mut b = cylinder(0.01, -0.1, 0.1, 64, 4);
        b.transform(&limbrig_geometry::RigidTransform::from_translation(
            glam::DVec3::new(0.06, 0.0, 0.0),
        ));
        let (mut v, mut t) = a.into_parts();
        let base = v.len() as u32;
        let (vb, tb) = b.into_parts();
        v.extend(vb);
        t.extend(tb.into_iter().map(|x| x.map(|i| i + base)));
        let mesh = TriangleMesh::new(v, t).unwrap();
        let plane = Plane::new(DVec3::ZERO, DVec3::Z, Some(DVec3::X)).unwrap();
        // Points on a circle of 31 mm around the big one and on 11 mm around the small one.
        let mut tester = Vec::new();
        for i in 0..100 {
            let a = std::f32::consts::TAU * i as f32 / 100.0;
            tester.push(Vec3::new(0.031 * a.cos(), 0.031 * a.sin(), 0.0));
            tester.push(Vec3::new(0.06 + 0.011 * a.cos(), 0.011 * a.sin(), 0.0005));
        }
        let s = section(SectionKind::Forearm, plane, &mesh, &tester);
        assert_eq!(s.contours.len(), 2);
        let c = s.contour().unwrap();
        assert!(c.contains(DVec2::ZERO));
        assert_eq!(s.points.len(), 100);
        for p in &s.points {
            assert_eq!(p.index % 2, 0);
            // Outside the model by ~1 mm: negative (the model lies inside the scan there).
            assert!(
                p.deviation_m < -0.0009 && p.deviation_m > -0.0011,
                "{}",
                p.deviation_m
            );
        }
    }
}
