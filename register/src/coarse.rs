//! Coarse alignment of one acquisition onto another: the hand landmarks both found (a robust
//! Kabsch fit: every triple tried, then all inliers) or, when those are too few or too close to a
//! line, the arm's own shape ([`crate::axis`]); then point-to-plane ICP from the best start.

use glam::{DVec3, Vec3};
use limbrig_geometry::icp::{IcpOptions, PointToPlane, RobustKernel};
use limbrig_geometry::{RigidTransform, kabsch};

use crate::axis::{Axis, CylinderMap, match_maps, match_transform};

/// Landmarks closer than this to the fit count as inliers, metres (fused landmarks lie within
/// about 8 mm of the joint, so two acquisitions' estimates of one joint differ by up to ~10 mm).
pub const LANDMARK_INLIER_M: f64 = 0.010;
/// A landmark seed needs its points to spread at least this far off their main line, metres
/// (FITTING.md: four nearly collinear MCPs gave a 41 degree start in the peer).
pub const LANDMARK_MIN_SPREAD_M: f64 = 0.010;

/// How a pair's start was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SeedKind {
    /// A Kabsch fit of shared hand landmarks.
    Landmarks {
        /// Landmarks both acquisitions found.
        shared: usize,
        /// Of which agreed with the fit.
        inliers: usize,
        /// RMS of the inliers, metres.
        rms: f64,
    },
    /// The arm's shape: the cylinder maps' best roll and shift.
    Geometry {
        /// The map match's score (mean radius difference), metres.
        score: f64,
        /// Which of the candidate rolls won (0 = the map's best).
        candidate: usize,
    },
}

/// A pair's registration: `target_from_source` after ICP, and how good it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairFit {
    /// The pose of the source acquisition in the target's ring frame.
    pub target_from_source: RigidTransform,
    /// How ICP was started.
    pub seed: SeedKind,
    /// Fraction of source samples with a target point within the last correspondence distance.
    pub fitness: f64,
    /// RMS point distance of those pairs, metres.
    pub rmse: f64,
}

/// Second largest principal spread (standard deviation) of points, metres.
#[must_use]
pub fn off_line_spread(points: &[DVec3]) -> f64 {
    if points.len() < 3 {
        return 0.0;
    }
    let n = points.len() as f64;
    let c = points.iter().copied().sum::<DVec3>() / n;
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = *p - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        m += v * v.transpose();
    }
    let mut e: Vec<f64> = nalgebra::SymmetricEigen::new(m / n)
        .eigenvalues
        .iter()
        .copied()
        .collect();
    e.sort_by(f64::total_cmp);
    e[1].max(0.0).sqrt()
}

/// Robust Kabsch fit of `source` landmarks onto `target` landmarks (pairs where both are found):
/// every triple spreading at least [`LANDMARK_MIN_SPREAD_M`] off its line proposes a fit, the one
/// with the most inliers within [`LANDMARK_INLIER_M`] wins and is refitted to its inliers.
/// `None` when fewer than 3 are shared, they lie on a line, or fewer than 3 agree.
#[must_use]
pub fn landmark_seed(
    source: &[Option<Vec3>],
    target: &[Option<Vec3>],
) -> Option<(RigidTransform, SeedKind)> {
    let pairs: Vec<(DVec3, DVec3)> = source
        .iter()
        .zip(target)
        .filter_map(|(s, t)| Some((s.as_ref()?.as_dvec3(), t.as_ref()?.as_dvec3())))
        .collect();
    if pairs.len() < 3 {
        return None;
    }
    let src: Vec<DVec3> = pairs.iter().map(|p| p.0).collect();
    if off_line_spread(&src) < LANDMARK_MIN_SPREAD_M {
        return None;
    }
    let n = pairs.len();
    let mut best: Option<(usize, f64, RigidTransform)> = None;
    for a in 0..n {
        for b in a + 1..n {
            for c in b + 1..n {
                let s = [pairs[a].0, pairs[b].0, pairs[c].0];
                if off_line_spread(&s) < 0.5 * LANDMARK_MIN_SPREAD_M {
                    continue;
                }
                let t = [pairs[a].1, pairs[b].1, pairs[c].1];
                let Ok(fit) = kabsch(&s, &t, None) else {
                    continue;
                };
                let (count, cost) = inliers(&pairs, &fit.target_from_source);
                if best.is_none_or(|(bc, bcost, _)| count > bc || (count == bc && cost < bcost)) {
                    best = Some((count, cost, fit.target_from_source));
                }
            }
        }
    }
    let (count, _, t) = best?;
    if count < 3 {
        return None;
    }
    let inl: Vec<&(DVec3, DVec3)> = pairs
        .iter()
        .filter(|(s, d)| t.transform_point(*s).distance(*d) < LANDMARK_INLIER_M)
        .collect();
    let s: Vec<DVec3> = inl.iter().map(|p| p.0).collect();
    if off_line_spread(&s) < LANDMARK_MIN_SPREAD_M {
        return None;
    }
    let d: Vec<DVec3> = inl.iter().map(|p| p.1).collect();
    let fit = kabsch(&s, &d, None).ok()?;
    Some((
        fit.target_from_source,
        SeedKind::Landmarks {
            shared: n,
            inliers: inl.len(),
            rms: fit.rms,
        },
    ))
}

fn inliers(pairs: &[(DVec3, DVec3)], t: &RigidTransform) -> (usize, f64) {
    let mut count = 0;
    let mut cost = 0.0;
    for (s, d) in pairs {
        let e = t.transform_point(*s).distance(*d);
        if e < LANDMARK_INLIER_M {
            count += 1;
            cost += e;
        } else {
            cost += LANDMARK_INLIER_M;
        }
    }
    (count, cost)
}

/// Point-to-plane ICP from `initial` with a shrinking correspondence distance (10, 5, 2.5 mm),
/// Huber-weighted. Returns the transform, fitness and RMSE at the last stage.
///
/// # Errors
/// ICP's error when the start is too far for any correspondence.
pub fn refine(
    target: &PointToPlane<'_>,
    source: &[Vec3],
    initial: &RigidTransform,
) -> Result<(RigidTransform, f64, f64), limbrig_geometry::IcpError> {
    let mut t = *initial;
    let mut last = (0.0, f64::INFINITY);
    for (d, it) in [(0.010, 10), (0.005, 8), (0.0025, 8)] {
        let (tf, fitness, rmse) = refine_stage(target, source, &t, d, it)?;
        t = tf;
        last = (fitness, rmse);
    }
    Ok((t, last.0, last.1))
}

/// One ICP stage at correspondence distance `distance` (metres), Huber-weighted.
///
/// # Errors
/// ICP's error when the start is too far for any correspondence.
pub fn refine_stage(
    target: &PointToPlane<'_>,
    source: &[Vec3],
    initial: &RigidTransform,
    distance: f64,
    iterations: usize,
) -> Result<(RigidTransform, f64, f64), limbrig_geometry::IcpError> {
    let r = target.register(
        source,
        initial,
        &IcpOptions {
            max_correspondence_distance: distance,
            max_iterations: iterations,
            kernel: RobustKernel::Huber {
                scale: distance * 0.3,
            },
            min_rotation_step: 1e-6,
            min_translation_step: 1e-6,
            ..IcpOptions::default()
        },
    )?;
    Ok((r.target_from_source, r.fitness, r.inlier_rmse))
}

/// Geometric starts for `source` onto `target`: the cylinder maps about each acquisition's own
/// arm axis, matched in roll and shift; the best `keep` candidates.
#[must_use]
pub fn geometry_seeds(
    source_points: &[Vec3],
    source_axis: &Axis,
    target_points: &[Vec3],
    target_axis: &Axis,
    keep: usize,
) -> Vec<(RigidTransform, SeedKind)> {
    // Coarse: 10 mm x 5 degree cells, shifts up to 0.2 m.
    let ms = CylinderMap::new(source_points, source_axis, 0.010, 72);
    let mt = CylinderMap::new(target_points, target_axis, 0.010, 72);
    match_maps(&ms, &mt, 0.20, keep)
        .into_iter()
        .enumerate()
        .map(|(k, m)| {
            (
                match_transform(source_axis, target_axis, &m),
                SeedKind::Geometry {
                    score: m.score,
                    candidate: k,
                },
            )
        })
        .collect()
}
