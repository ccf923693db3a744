//! The arm's own shape: its axis (slices, a circle per slice, a robust line through the centres)
//! and a cylindrical range map about that axis, matched between acquisitions to seed their
//! relative pose when hand landmarks are too few.
//!
//! The forearm is close to an elliptical cylinder; the hand at one end and the elbow's bend at the
//! other make the map of radius against (position along the axis, angle round it) distinctive, so
//! the best shift along and roll about the axis between two acquisitions is a 2-D search over two
//! small images (FITTING.md, "Elbow and arm axis": Sensors 2023 fitted the forearm axis the same
//! way, with a RANSAC line through per-slice centres).

use glam::{DVec3, Vec3};
use limbrig_geometry::RigidTransform;

/// A line: a point on it and a unit direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axis {
    /// A point on the axis, metres.
    pub origin: DVec3,
    /// Unit direction.
    pub direction: DVec3,
}

impl Axis {
    /// Coordinate along the axis, metres from `origin`.
    #[must_use]
    pub fn along(&self, p: DVec3) -> f64 {
        (p - self.origin).dot(self.direction)
    }

    /// The point of the axis at coordinate `u`.
    #[must_use]
    pub fn at(&self, u: f64) -> DVec3 {
        self.origin + self.direction * u
    }

    /// Distance of `p` from the line, metres.
    #[must_use]
    pub fn distance(&self, p: DVec3) -> f64 {
        let d = p - self.origin;
        (d - self.direction * d.dot(self.direction)).length()
    }

    /// A right-handed orthonormal basis `(e1, e2, direction)`.
    #[must_use]
    pub fn basis(&self) -> (DVec3, DVec3) {
        let d = self.direction;
        let helper = if d.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
        let e1 = (helper - d * helper.dot(d)).normalize();
        (e1, d.cross(e1))
    }

    /// `frame_from_axis`: axis coordinates (x = e1, y = e2, z = along) to this axis' frame.
    #[must_use]
    pub fn frame_from_axis(&self) -> RigidTransform {
        let (e1, e2) = self.basis();
        RigidTransform::from_rotation_matrix(
            glam::DMat3::from_cols(e1, e2, self.direction),
            self.origin,
        )
        .unwrap_or(RigidTransform::IDENTITY)
    }

    /// The axis seen from another frame.
    #[must_use]
    pub fn transformed(&self, target_from_source: &RigidTransform) -> Self {
        Self {
            origin: target_from_source.transform_point(self.origin),
            direction: target_from_source.transform_vector(self.direction),
        }
    }

    /// Closest points of two lines (on self, on other) and the angle between them (radians,
    /// 0..pi/2); `None` for parallel lines.
    #[must_use]
    pub fn closest_points(&self, other: &Axis) -> Option<(DVec3, DVec3, f64)> {
        let (d1, d2) = (self.direction, other.direction);
        let w = self.origin - other.origin;
        let b = d1.dot(d2);
        let den = 1.0 - b * b;
        if den < 1e-6 {
            return None;
        }
        let (d, e) = (d1.dot(w), d2.dot(w));
        let s = (b * e - d) / den;
        let t = (e - b * d) / den;
        Some((self.at(s), other.at(t), b.abs().min(1.0).acos()))
    }
}

/// Principal direction of points (largest spread), unit; `None` for fewer than 3 points.
#[must_use]
pub fn principal_direction(points: &[Vec3]) -> Option<(DVec3, DVec3)> {
    let (c, m) = covariance(points.iter().map(|p| p.as_dvec3()))?;
    let eig = nalgebra::SymmetricEigen::new(m);
    let (mut best, mut val) = (0, f64::MIN);
    for (i, &v) in eig.eigenvalues.iter().enumerate() {
        if v > val {
            val = v;
            best = i;
        }
    }
    let v = eig.eigenvectors.column(best);
    Some((c, DVec3::new(v[0], v[1], v[2]).normalize_or(DVec3::Z)))
}

/// Mean and covariance.
fn covariance(
    points: impl Iterator<Item = DVec3> + Clone,
) -> Option<(DVec3, nalgebra::Matrix3<f64>)> {
    let (mut sum, mut n) = (DVec3::ZERO, 0usize);
    for p in points.clone() {
        sum += p;
        n += 1;
    }
    if n < 3 {
        return None;
    }
    let c = sum / n as f64;
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = p - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        m += v * v.transpose();
    }
    Some((c, m / n as f64))
}

/// One slice's circle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceCircle {
    /// Coordinate of the slice along the axis it was cut from, metres.
    pub along: f64,
    /// Centre, metres, in the points' frame.
    pub centre: DVec3,
    /// Radius, metres.
    pub radius: f64,
    /// Points in the slice.
    pub points: usize,
}

/// Cut `points` into slices `slice_m` thick perpendicular to `axis` and fit a circle to each
/// (algebraic fit in the slice's plane; slices with fewer than `min_points` are skipped).
#[must_use]
pub fn slice_circles(
    points: &[Vec3],
    axis: &Axis,
    slice_m: f64,
    min_points: usize,
) -> Vec<SliceCircle> {
    let (e1, e2) = axis.basis();
    let mut bins: std::collections::BTreeMap<i64, Vec<(f64, f64)>> = Default::default();
    for p in points {
        let d = p.as_dvec3() - axis.origin;
        let u = d.dot(axis.direction);
        let k = (u / slice_m).floor() as i64;
        bins.entry(k).or_default().push((d.dot(e1), d.dot(e2)));
    }
    bins.into_iter()
        .filter(|(_, v)| v.len() >= min_points)
        .filter_map(|(k, v)| {
            let (x, y, r) = fit_circle(&v)?;
            let along = (k as f64 + 0.5) * slice_m;
            Some(SliceCircle {
                along,
                centre: axis.at(along) + e1 * x + e2 * y,
                radius: r,
                points: v.len(),
            })
        })
        .collect()
}

/// Algebraic (Kasa) circle fit: centre x, y and radius; `None` when degenerate.
#[must_use]
pub fn fit_circle(pts: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
    if pts.len() < 3 {
        return None;
    }
    // Centre the data for conditioning.
    let n = pts.len() as f64;
    let (mx, my) = pts
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut v = nalgebra::Vector3::<f64>::zeros();
    for (x, y) in pts {
        let (x, y) = (x - mx, y - my);
        let row = nalgebra::Vector3::new(x, y, 1.0);
        m += row * row.transpose();
        v += row * -(x * x + y * y);
    }
    let s = m.cholesky()?.solve(&v);
    let (cx, cy) = (-s[0] / 2.0, -s[1] / 2.0);
    let r2 = cx * cx + cy * cy - s[2];
    (r2 > 0.0 && r2.is_finite()).then(|| (cx + mx, cy + my, r2.sqrt()))
}

/// Algebraic fit of an ellipse whose axes lie along the slice's two coordinates:
/// `alpha u^2 + beta v^2 + gamma v + delta u = 1` (the origin must lie inside it). Returns the
/// centre `(u, v)` and the semi-axes `(a along u, b along v)`; `None` when degenerate or not an
/// ellipse. Unlike a circle fit it is not pulled off centre by an arc of an oval section seen from
/// one side (a circle through a flat arc centres too far from it, through a round one too near).
#[must_use]
pub fn fit_aligned_ellipse(pts: &[(f64, f64)]) -> Option<(f64, f64, f64, f64)> {
    if pts.len() < 8 {
        return None;
    }
    let mut m = nalgebra::Matrix4::<f64>::zeros();
    let mut r = nalgebra::Vector4::<f64>::zeros();
    for &(u, v) in pts {
        let row = nalgebra::Vector4::new(u * u, v * v, v, u);
        m += row * row.transpose();
        r += row;
    }
    let s = m.cholesky()?.solve(&r);
    let (alpha, beta, gamma, delta) = (s[0], s[1], s[2], s[3]);
    if !(alpha > 0.0 && beta > 0.0) {
        return None;
    }
    let (uc, vc) = (-delta / (2.0 * alpha), -gamma / (2.0 * beta));
    let g = 1.0 + alpha * uc * uc + beta * vc * vc;
    let (a, b) = ((g / alpha).sqrt(), (g / beta).sqrt());
    (a.is_finite() && b.is_finite()).then_some((uc, vc, a, b))
}

/// The arm's axis found from its slices.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisFit {
    /// The line through the inlier slice centres, oriented like the initial direction.
    pub axis: Axis,
    /// The inlier slices (the straight part of the limb), sorted along the axis.
    pub slices: Vec<SliceCircle>,
    /// RMS distance of the inlier centres from the line, metres.
    pub rms: f64,
}

/// Fit the limb's straight axis: slices perpendicular to `initial`, a circle each, then the line
/// through the most centres within `inlier_m` (every pair of centres tried), refitted to its
/// inliers. The direction keeps the sign of `initial.direction`.
#[must_use]
pub fn fit_axis(points: &[Vec3], initial: &Axis, slice_m: f64, inlier_m: f64) -> Option<AxisFit> {
    fit_axis_tight(points, initial, slice_m, inlier_m, inlier_m)
}

/// [`fit_axis`], then the line refitted (up to six times) to the slices within `tight_m` of it,
/// as long as at least four and half of the first inliers remain: the limb's ends bend away
/// gradually (the hand flexed past the wrist, the elbow's blend into the upper arm), so their
/// first slices lie within `inlier_m` of the line and tilt it. On the demo sessions of seeds
/// 71-82 the forearm's axis fitted with 4 mm alone passed 1.2-2.3 mm from the true wrist and
/// elbow (a 0.6-1 degree tilt from the slices 0-30 mm past the wrist and next to the elbow,
/// whose centres lay 1-4 mm off the true axis while the ones between lay within 0.6 mm); with
/// 1.4 mm it passes 0.1-0.7 mm from both. `tight_m >= inlier_m` is [`fit_axis`].
#[must_use]
pub fn fit_axis_tight(
    points: &[Vec3],
    initial: &Axis,
    slice_m: f64,
    inlier_m: f64,
    tight_m: f64,
) -> Option<AxisFit> {
    fit_axis_loose_and_tight(points, initial, slice_m, inlier_m, tight_m).map(|(_, tight)| tight)
}

/// [`fit_axis`] and [`fit_axis_tight`] from one slicing of `points`: `(loose, tight)`.
#[must_use]
pub fn fit_axis_loose_and_tight(
    points: &[Vec3],
    initial: &Axis,
    slice_m: f64,
    inlier_m: f64,
    tight_m: f64,
) -> Option<(AxisFit, AxisFit)> {
    let slices: Vec<SliceCircle> = slice_circles(points, initial, slice_m, 25)
        .into_iter()
        .filter(|s| s.radius < 0.12)
        .collect();
    if slices.len() < 4 {
        return None;
    }
    let mut best: Option<(usize, f64, Vec<usize>)> = None;
    for a in 0..slices.len() {
        for b in a + 1..slices.len() {
            let dir = slices[b].centre - slices[a].centre;
            let len = dir.length();
            if len < 2.0 * slice_m {
                continue;
            }
            let line = Axis {
                origin: slices[a].centre,
                direction: dir / len,
            };
            // Within 35 degrees of the initial direction: the straight segment sought.
            if line.direction.dot(initial.direction).abs() < 0.82 {
                continue;
            }
            let inl: Vec<usize> = (0..slices.len())
                .filter(|&k| line.distance(slices[k].centre) < inlier_m)
                .collect();
            let cost: f64 = inl.iter().map(|&k| line.distance(slices[k].centre)).sum();
            let better = match &best {
                None => true,
                Some((n, c, _)) => inl.len() > *n || (inl.len() == *n && cost < *c),
            };
            if better {
                best = Some((inl.len(), cost, inl));
            }
        }
    }
    let (_, _, mut inliers) = best?;
    if inliers.len() < 3 {
        return None;
    }
    let line_through = |ks: &[usize]| -> Option<Axis> {
        let centres: Vec<Vec3> = ks.iter().map(|&k| slices[k].centre.as_vec3()).collect();
        let (c, mut d) = principal_direction(&centres)?;
        if d.dot(initial.direction) < 0.0 {
            d = -d;
        }
        Some(Axis {
            origin: c,
            direction: d,
        })
    };
    let finish = |axis: Axis, inliers: &[usize]| -> AxisFit {
        let mut inlier_slices: Vec<SliceCircle> = inliers.iter().map(|&k| slices[k]).collect();
        for s in &mut inlier_slices {
            s.along = axis.along(s.centre);
        }
        inlier_slices.sort_by(|a, b| a.along.total_cmp(&b.along));
        let rms = (inlier_slices
            .iter()
            .map(|s| axis.distance(s.centre).powi(2))
            .sum::<f64>()
            / inlier_slices.len() as f64)
            .sqrt();
        AxisFit {
            axis,
            slices: inlier_slices,
            rms,
        }
    };
    let mut axis = line_through(&inliers)?;
    let loose = finish(axis, &inliers);
    if tight_m < inlier_m {
        let keep_at_least = 4.max(inliers.len() / 2);
        for _ in 0..6 {
            let tight: Vec<usize> = (0..slices.len())
                .filter(|&k| axis.distance(slices[k].centre) < tight_m)
                .collect();
            if tight.len() < keep_at_least || tight == inliers {
                break;
            }
            let Some(refit) = line_through(&tight) else {
                break;
            };
            axis = refit;
            inliers = tight;
        }
    }
    Some((loose, finish(axis, &inliers)))
}

/// Radius against position along and angle round an axis: the mean distance from the axis of
/// the points in each cell (NaN where no point fell).
#[derive(Debug, Clone)]
pub struct CylinderMap {
    /// Cell length along the axis, metres.
    pub du: f64,
    /// Coordinate of the first row, metres.
    pub u0: f64,
    /// Rows (along the axis).
    pub rows: usize,
    /// Columns (round the axis).
    pub cols: usize,
    /// Row-major radii, metres (NaN = empty).
    pub radius: Vec<f32>,
}

impl CylinderMap {
    /// Build the map of `points` about `axis`.
    #[must_use]
    pub fn new(points: &[Vec3], axis: &Axis, du: f64, cols: usize) -> Self {
        let (e1, e2) = axis.basis();
        let us: Vec<(f64, f64, f64)> = points
            .iter()
            .map(|p| {
                let d = p.as_dvec3() - axis.origin;
                let u = d.dot(axis.direction);
                let (x, y) = (d.dot(e1), d.dot(e2));
                (u, y.atan2(x), x.hypot(y))
            })
            .collect();
        let (lo, hi) = us.iter().fold((f64::MAX, f64::MIN), |(a, b), (u, _, _)| {
            (a.min(*u), b.max(*u))
        });
        let rows = if us.is_empty() {
            0
        } else {
            (((hi - lo) / du).floor() as usize + 1).min(4096)
        };
        let mut sum = vec![0f64; rows * cols];
        let mut cnt = vec![0u32; rows * cols];
        for (u, t, r) in us {
            let row = (((u - lo) / du) as usize).min(rows.saturating_sub(1));
            let col = (((t + std::f64::consts::PI) / std::f64::consts::TAU * cols as f64) as usize)
                .min(cols - 1);
            sum[row * cols + col] += r;
            cnt[row * cols + col] += 1;
        }
        let radius = sum
            .iter()
            .zip(&cnt)
            .map(|(s, &c)| {
                if c >= 2 {
                    (s / f64::from(c)) as f32
                } else {
                    f32::NAN
                }
            })
            .collect();
        Self {
            du,
            u0: lo,
            rows,
            cols,
            radius,
        }
    }

    fn cell(&self, row: isize, col: usize) -> f32 {
        if row < 0 || row as usize >= self.rows {
            return f32::NAN;
        }
        self.radius[row as usize * self.cols + col]
    }

    fn valid(&self) -> usize {
        self.radius.iter().filter(|r| r.is_finite()).count()
    }
}

/// A candidate alignment of two maps: b(u + shift, theta + roll) ~ a(u, theta).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapMatch {
    /// Mean absolute radius difference over the shared cells (each capped at 10 mm), metres.
    pub score: f64,
    /// Roll about the axis, radians.
    pub roll: f64,
    /// Shift along the axis, metres.
    pub shift: f64,
    /// Fraction of the smaller map's cells shared.
    pub overlap: f64,
}

/// The best alignments of `a` onto `b` (both maps with the same cell size and columns): the best
/// shift for each roll, then the local minima over roll, best first (at most `keep`).
#[must_use]
pub fn match_maps(
    a: &CylinderMap,
    b: &CylinderMap,
    max_shift_m: f64,
    keep: usize,
) -> Vec<MapMatch> {
    let cols = a.cols;
    if cols != b.cols || a.rows == 0 || b.rows == 0 {
        return Vec::new();
    }
    let min_valid = a.valid().min(b.valid()) as f64;
    if min_valid < 1.0 {
        return Vec::new();
    }
    // Row offset so that a's row r meets b's row r + base + s.
    let base = ((a.u0 - b.u0) / a.du).round() as isize;
    let max_s = (max_shift_m / a.du).ceil() as isize;
    let cap = 0.010f32;
    let mut per_roll: Vec<MapMatch> = Vec::with_capacity(cols);
    for roll in 0..cols {
        let mut best: Option<MapMatch> = None;
        for s in -max_s..=max_s {
            let (mut sum, mut n) = (0f64, 0usize);
            for r in 0..a.rows {
                let rb = r as isize + base + s;
                if rb < 0 || rb as usize >= b.rows {
                    continue;
                }
                for c in 0..cols {
                    let va = a.radius[r * cols + c];
                    if !va.is_finite() {
                        continue;
                    }
                    let vb = b.cell(rb, (c + roll) % cols);
                    if vb.is_finite() {
                        sum += f64::from((va - vb).abs().min(cap));
                        n += 1;
                    }
                }
            }
            let overlap = n as f64 / min_valid;
            if overlap < 0.25 {
                continue;
            }
            // Cells the two do not share count as half the cap: a small overlap must not win by
            // matching one smooth patch.
            let score = (sum + f64::from(cap) * 0.5 * (min_valid - n as f64).max(0.0)) / min_valid;
            if best.is_none_or(|b| score < b.score) {
                best = Some(MapMatch {
                    score,
                    roll: roll as f64 / cols as f64 * std::f64::consts::TAU,
                    shift: (b.u0 - a.u0) + (base + s) as f64 * a.du,
                    overlap,
                });
            }
        }
        per_roll.push(best.unwrap_or(MapMatch {
            score: f64::INFINITY,
            roll: roll as f64 / cols as f64 * std::f64::consts::TAU,
            shift: 0.0,
            overlap: 0.0,
        }));
    }
    let mut minima: Vec<MapMatch> = (0..cols)
        .filter(|&k| {
            let s = per_roll[k].score;
            s.is_finite()
                && s <= per_roll[(k + cols - 1) % cols].score
                && s <= per_roll[(k + 1) % cols].score
        })
        .map(|k| per_roll[k])
        .collect();
    minima.sort_by(|x, y| x.score.total_cmp(&y.score));
    minima.truncate(keep);
    minima
}

/// `b_from_a` for a map match: axis coordinates of `a` rolled and shifted onto those of `b`.
#[must_use]
pub fn match_transform(axis_a: &Axis, axis_b: &Axis, m: &MapMatch) -> RigidTransform {
    // The surface point at a's axis coordinates (u, t) has b's coordinates (u + shift, t + roll).
    let roll = RigidTransform::from_axis_angle(DVec3::Z, m.roll, DVec3::new(0.0, 0.0, m.shift))
        .unwrap_or(RigidTransform::IDENTITY);
    axis_b.frame_from_axis() * roll * axis_a.frame_from_axis().inverse()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight tube along z (radius 40 mm, z 0..200 mm) whose two ends bend away gradually
    /// (past z = 200 mm the centre drifts 1.5 mm per 10 mm, as a flexed hand; below z = 0 it
    /// drifts 1.2 mm per 10 mm the other way, as the elbow's blend): the loose fit's first
    /// inliers include the bent ends and tilt the line; the tight fit passes within 0.5 mm of
    /// the true axis at both ends of the straight part.
    #[test]
    fn the_tight_fit_keeps_the_bent_ends_from_tilting_the_axis() {
        let mut points = Vec::new();
        for i in 0..=150 {
            let z = -0.05 + 0.002 * i as f64;
            let drift = if z > 0.2 {
                0.15 * (z - 0.2)
            } else if z < 0.0 {
                0.12 * z
            } else {
                0.0
            };
            for k in 0..90 {
                let t = k as f64 / 90.0 * std::f64::consts::TAU;
                points.push(Vec3::new(
                    (drift + 0.04 * t.cos()) as f32,
                    (0.04 * t.sin()) as f32,
                    z as f32,
                ));
            }
        }
        let initial = Axis {
            origin: DVec3::new(0.0, 0.0, 0.1),
            direction: DVec3::new(0.02, 0.0, 1.0).normalize(),
        };
        let off = |fit: &AxisFit| [0.0, 0.2].map(|z| fit.axis.distance(DVec3::new(0.0, 0.0, z)));
        let loose = fit_axis(&points, &initial, 0.010, 0.004).expect("loose fit");
        let tight = fit_axis_tight(&points, &initial, 0.010, 0.004, 0.0014).expect("tight fit");
        let (lo, ti) = (off(&loose), off(&tight));
        assert!(lo.iter().any(|d| *d > 0.0008), "loose {lo:?}");
        assert!(ti.iter().all(|d| *d < 0.0005), "tight {ti:?}");
        assert!(
            lo[0].max(lo[1]) > 2.0 * ti[0].max(ti[1]),
            "loose {lo:?} tight {ti:?}"
        );
        // The tight fit never keeps fewer than half the loose inliers.
        assert!(2 * tight.slices.len() >= loose.slices.len());
    }
}
