//! Point-to-plane ICP: register a source cloud to a target cloud with normals.
//!
//! Each iteration pairs every transformed source point with its nearest target point, drops
//! pairs farther apart than `max_correspondence_distance` (trimming), weights the point-to-plane
//! residuals `r = n . (T p - q)` with a robust kernel (iteratively reweighted least squares),
//! and takes one Gauss-Newton step on the 6 parameters (rotation vector, translation) solved in
//! f64, applied on the left: `T <- exp(xi) T`.
//!
//! The loop follows Open3D's `registration_icp`, so figures compare: correspondences are
//! evaluated at the start and after every step; fitness is the fraction of source points with a
//! correspondence and `inlier_rmse` the RMS point-to-point distance of those pairs. It stops
//! after `max_iterations` steps, or earlier when the step is smaller than both step thresholds
//! (the correspondences have settled: further steps change nothing measurable), or when fitness
//! and RMSE both change by less than their relative thresholds.
//!
//! [`IcpResult::normal_matrix`] is `J^T W J` at the returned transform. A sliding fit (a plane,
//! a cylinder along its axis) makes it rank deficient; [`IcpResult::degeneracy`] reports its
//! scaled eigenvalues so callers can refuse or constrain such fits.

use glam::{DVec3, Vec3};
use nalgebra::{Matrix6, SymmetricEigen, Vector6};
use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::kdtree::{KdTree, KdTreeError, NO_NODE, morton_order};
use crate::transform::RigidTransform;

/// Errors from ICP.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IcpError {
    /// The target cloud has no normals.
    #[error(
        "the target cloud has no normals; point-to-plane ICP needs them (estimate them with \
         normals::estimate_normals)"
    )]
    MissingNormals,
    /// A source point is NaN or infinite.
    #[error("source point {0} has a non-finite coordinate; filter invalid points first")]
    NonFiniteSource(usize),
    /// A target normal is NaN, infinite or zero.
    #[error("target normal {0} is not a finite unit vector; recompute the normals")]
    BadTargetNormal(usize),
    /// The target could not be indexed (non-finite point or too many points).
    #[error("cannot index the target: {0}")]
    Target(#[from] KdTreeError),
    /// An option is out of range.
    #[error("invalid ICP option: {0}")]
    BadOption(&'static str),
    /// Too few source points found a target point within the correspondence distance.
    #[error(
        "only {found} correspondences within {max_distance_mm:.3} mm at iteration {iteration} \
         (need {needed}); start closer (better initial transform) or raise \
         max_correspondence_distance"
    )]
    TooFewCorrespondences {
        /// Pairs found.
        found: usize,
        /// Pairs needed.
        needed: usize,
        /// Iteration at which it happened (0 = before the first step).
        iteration: usize,
        /// The trimming distance, millimetres.
        max_distance_mm: f64,
    },
    /// The initial transform is not finite.
    #[error("the initial transform is not finite")]
    BadInitial,
}

/// Robust kernel applied to point-to-plane residuals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustKernel {
    /// Plain least squares.
    L2,
    /// Huber: quadratic within `scale` metres, linear beyond.
    Huber {
        /// Transition residual, metres.
        scale: f64,
    },
    /// Tukey's biweight: residuals beyond `scale` metres get zero weight.
    Tukey {
        /// Cut-off residual, metres.
        scale: f64,
    },
}

impl RobustKernel {
    #[inline]
    fn weight(self, r: f64) -> f64 {
        match self {
            Self::L2 => 1.0,
            Self::Huber { scale } => {
                let a = r.abs();
                if a <= scale { 1.0 } else { scale / a }
            }
            Self::Tukey { scale } => {
                let u = r / scale;
                if u.abs() >= 1.0 {
                    0.0
                } else {
                    let v = 1.0 - u * u;
                    v * v
                }
            }
        }
    }
}

/// ICP options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpOptions {
    /// Pairs farther apart than this are dropped, metres.
    pub max_correspondence_distance: f64,
    /// Most Gauss-Newton steps.
    pub max_iterations: usize,
    /// Residual weighting.
    pub kernel: RobustKernel,
    /// Stop when fitness changes by less than this fraction (together with `relative_rmse`).
    pub relative_fitness: f64,
    /// Stop when the inlier RMSE changes by less than this fraction (with `relative_fitness`).
    pub relative_rmse: f64,
    /// Stop when a step rotates less than this (radians) and ...
    pub min_rotation_step: f64,
    /// ... translates less than this (metres).
    pub min_translation_step: f64,
    /// Fewest correspondences accepted (at least 6 are always required).
    pub min_correspondences: usize,
}

impl Default for IcpOptions {
    fn default() -> Self {
        Self {
            max_correspondence_distance: 0.005,
            max_iterations: 30,
            kernel: RobustKernel::L2,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            min_rotation_step: 1e-7,
            min_translation_step: 1e-7,
            min_correspondences: 10,
        }
    }
}

/// Why ICP stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// `max_iterations` steps were taken.
    MaxIterations,
    /// The last step was below both step thresholds.
    SmallStep,
    /// Fitness and RMSE changed by less than their relative thresholds.
    SmallChange,
}

/// The outcome of a registration.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// The estimated transform taking source points into the target frame.
    pub target_from_source: RigidTransform,
    /// Fraction of source points with a correspondence at the final transform.
    pub fitness: f64,
    /// RMS point-to-point distance of the correspondences at the final transform, metres.
    pub inlier_rmse: f64,
    /// Gauss-Newton steps taken.
    pub iterations: usize,
    /// Correspondences at the final transform.
    pub correspondences: usize,
    /// `J^T W J` at the final transform, parameters (rotation vector about the origin,
    /// translation) of a left increment `exp(xi) T`.
    pub normal_matrix: [[f64; 6]; 6],
    /// Centroid of the corresponded source points at the final transform (target frame), the
    /// pivot [`Self::degeneracy`] measures rotations about.
    pub inlier_centroid: DVec3,
    /// Whether a convergence criterion (not the iteration limit) stopped the loop.
    pub converged: bool,
    /// Which criterion stopped the loop.
    pub stop_reason: StopReason,
}

/// Conditioning of the normal matrix, measured with rotations about the correspondences'
/// centroid and scaled so the rotation and translation blocks have equal trace (rotation
/// parameters become displacements at the data's characteristic radius), so both kinds of
/// motion compare in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Degeneracy {
    /// Eigenvalues of the scaled matrix, ascending.
    pub eigenvalues: [f64; 6],
    /// Unit eigenvector of the smallest eigenvalue in the scaled parameters: the motion
    /// (rotation x y z about the centroid, translation x y z) the data constrains least.
    pub weakest_direction: [f64; 6],
    /// Largest over smallest eigenvalue (infinite when the smallest is zero).
    pub condition_number: f64,
}

impl Degeneracy {
    /// Whether the fit is degenerate by the given condition-number limit.
    #[must_use]
    pub fn is_degenerate(&self, max_condition: f64) -> bool {
        self.condition_number.is_nan() || self.condition_number > max_condition
    }
}

impl IcpResult {
    /// Eigen-analysis of [`Self::normal_matrix`] (see [`Degeneracy`]).
    #[must_use]
    pub fn degeneracy(&self) -> Degeneracy {
        let a = Matrix6::from_fn(|r, c| self.normal_matrix[r][c]);
        // (omega, v) about the origin = M (omega, v') about the centroid c: v = v' + c x omega.
        let c = self.inlier_centroid;
        let mut m = Matrix6::<f64>::identity();
        let cx = [[0.0, -c.z, c.y], [c.z, 0.0, -c.x], [-c.y, c.x, 0.0]];
        for (r, row) in cx.iter().enumerate() {
            for (k, v) in row.iter().enumerate() {
                m[(3 + r, k)] = *v;
            }
        }
        let centred = m.transpose() * a * m;
        let tr_rot: f64 = (0..3).map(|i| centred[(i, i)]).sum();
        let tr_trans: f64 = (3..6).map(|i| centred[(i, i)]).sum();
        let s = if tr_rot > 0.0 && tr_trans > 0.0 {
            (tr_trans / tr_rot).sqrt()
        } else {
            1.0
        };
        let scale = [s, s, s, 1.0, 1.0, 1.0];
        let b = Matrix6::from_fn(|r, k| centred[(r, k)] * scale[r] * scale[k]);
        let eig = SymmetricEigen::new(b);
        let mut order: Vec<usize> = (0..6).collect();
        order.sort_by(|&x, &y| eig.eigenvalues[x].total_cmp(&eig.eigenvalues[y]));
        let mut eigenvalues = [0.0; 6];
        for (o, &i) in eigenvalues.iter_mut().zip(&order) {
            *o = eig.eigenvalues[i].max(0.0);
        }
        let v = eig.eigenvectors.column(order[0]);
        let weakest_direction = [v[0], v[1], v[2], v[3], v[4], v[5]];
        let condition_number = if eigenvalues[0] > 0.0 {
            eigenvalues[5] / eigenvalues[0]
        } else {
            f64::INFINITY
        };
        Degeneracy {
            eigenvalues,
            weakest_direction,
            condition_number,
        }
    }
}

/// A target cloud prepared for point-to-plane ICP (its k-d tree built once).
#[derive(Debug)]
pub struct PointToPlane<'a> {
    /// The target's normals in the tree's leaf order (beside the tree's own copy of the
    /// points), so a pass reads both near where the search just was.
    normals: Vec<Vec3>,
    tree: KdTree,
    target: std::marker::PhantomData<&'a PointCloud>,
}

/// Per-pass sums: upper triangle of J^T W J (21), J^T W r (6), sum of d^2, sum of points,
/// count.
#[derive(Clone, Copy)]
struct Acc {
    jtj: [f64; 21],
    jtr: [f64; 6],
    d2: f64,
    sum: DVec3,
    count: usize,
}

impl Acc {
    const ZERO: Self = Self {
        jtj: [0.0; 21],
        jtr: [0.0; 6],
        d2: 0.0,
        sum: DVec3::ZERO,
        count: 0,
    };

    fn merge(mut self, o: &Self) -> Self {
        for (a, b) in self.jtj.iter_mut().zip(&o.jtj) {
            *a += b;
        }
        for (a, b) in self.jtr.iter_mut().zip(&o.jtr) {
            *a += b;
        }
        self.d2 += o.d2;
        self.sum += o.sum;
        self.count += o.count;
        self
    }

    fn matrix(&self) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        let mut k = 0;
        for r in 0..6 {
            for c in r..6 {
                m[(r, c)] = self.jtj[k];
                m[(c, r)] = self.jtj[k];
                k += 1;
            }
        }
        m
    }
}

impl<'a> PointToPlane<'a> {
    /// Prepare a target cloud (it must have normals).
    ///
    /// # Errors
    /// [`IcpError::MissingNormals`], [`IcpError::BadTargetNormal`], [`IcpError::Target`].
    pub fn new(target: &'a PointCloud) -> Result<Self, IcpError> {
        let normals = target.normals().ok_or(IcpError::MissingNormals)?;
        if let Some(i) = normals
            .iter()
            .position(|n| !n.is_finite() || (n.length_squared() - 1.0).abs() > 1e-2)
        {
            return Err(IcpError::BadTargetNormal(i));
        }
        let tree = KdTree::build(target.positions())?;
        let normals = tree
            .leaf_order()
            .iter()
            .map(|&i| normals[i as usize])
            .collect();
        Ok(Self {
            normals,
            tree,
            target: std::marker::PhantomData,
        })
    }

    /// The target's k-d tree.
    #[must_use]
    pub fn tree(&self) -> &KdTree {
        &self.tree
    }

    /// Register `source` starting from `initial` (`target_from_source`).
    ///
    /// # Errors
    /// [`IcpError::NonFiniteSource`], [`IcpError::BadOption`], [`IcpError::BadInitial`],
    /// [`IcpError::TooFewCorrespondences`].
    pub fn register(
        &self,
        source: &[Vec3],
        initial: &RigidTransform,
        options: &IcpOptions,
    ) -> Result<IcpResult, IcpError> {
        let o = options;
        if !(o.max_correspondence_distance > 0.0 && o.max_correspondence_distance.is_finite()) {
            return Err(IcpError::BadOption(
                "max_correspondence_distance must be positive and finite (metres)",
            ));
        }
        match o.kernel {
            RobustKernel::Huber { scale } | RobustKernel::Tukey { scale }
                if !(scale > 0.0 && scale.is_finite()) =>
            {
                return Err(IcpError::BadOption(
                    "the robust kernel scale must be positive and finite (metres)",
                ));
            }
            _ => {}
        }
        if let Some(i) = source.iter().position(|p| !p.is_finite()) {
            return Err(IcpError::NonFiniteSource(i));
        }
        if !initial.translation().is_finite() || !initial.rotation().is_finite() {
            return Err(IcpError::BadInitial);
        }
        let needed = o.min_correspondences.max(6);
        let max_d = o.max_correspondence_distance as f32;
        // Work on a spatially sorted copy: consecutive queries then share tree leaves.
        let sorted: Vec<Vec3> = morton_order(source)
            .into_iter()
            .map(|i| source[i as usize])
            .collect();
        let mut prev = vec![NO_NODE; sorted.len()];
        let check = |acc: &Acc, iteration: usize| {
            if acc.count < needed {
                Err(IcpError::TooFewCorrespondences {
                    found: acc.count,
                    needed,
                    iteration,
                    max_distance_mm: o.max_correspondence_distance * 1e3,
                })
            } else {
                Ok(())
            }
        };
        let stats = |acc: &Acc| {
            let fitness = acc.count as f64 / source.len().max(1) as f64;
            let rmse = if acc.count > 0 {
                (acc.d2 / acc.count as f64).sqrt()
            } else {
                0.0
            };
            (fitness, rmse)
        };
        let mut t = *initial;
        let mut acc = self.pass(&sorted, &mut prev, &t, max_d, o.kernel);
        check(&acc, 0)?;
        let mut iterations = 0;
        let mut stop_reason = StopReason::MaxIterations;
        while iterations < o.max_iterations {
            let a = acc.matrix();
            let b = Vector6::from_column_slice(&acc.jtr);
            let xi = solve(a, b);
            let step = RigidTransform::from_scaled_axis(
                DVec3::new(-xi[0], -xi[1], -xi[2]),
                DVec3::new(-xi[3], -xi[4], -xi[5]),
            );
            t = step * t;
            iterations += 1;
            let before = stats(&acc);
            acc = self.pass(&sorted, &mut prev, &t, max_d, o.kernel);
            check(&acc, iterations)?;
            let after = stats(&acc);
            let rot = (xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]).sqrt();
            let tr = (xi[3] * xi[3] + xi[4] * xi[4] + xi[5] * xi[5]).sqrt();
            if rot < o.min_rotation_step && tr < o.min_translation_step {
                stop_reason = StopReason::SmallStep;
                break;
            }
            let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(y.abs()).max(f64::MIN_POSITIVE);
            if rel(before.0, after.0) < o.relative_fitness
                && rel(before.1, after.1) < o.relative_rmse
            {
                stop_reason = StopReason::SmallChange;
                break;
            }
        }
        let (fitness, inlier_rmse) = stats(&acc);
        let m = acc.matrix();
        let mut normal_matrix = [[0.0; 6]; 6];
        for (r, row) in normal_matrix.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        Ok(IcpResult {
            target_from_source: t,
            fitness,
            inlier_rmse,
            iterations,
            correspondences: acc.count,
            normal_matrix,
            inlier_centroid: acc.sum / acc.count.max(1) as f64,
            converged: stop_reason != StopReason::MaxIterations,
            stop_reason,
        })
    }

    /// One correspondence pass at transform `t`: the normal equations and statistics.
    ///
    /// `prev` holds the leaf of each source point's last search ([`NO_NODE`] before the first):
    /// the new search starts there, or for a first search at the previous source point's leaf
    /// (the source is spatially sorted), and climbs only as far as the ball through the best
    /// point needs ([`KdTree::nearest_from`]). Once the alignment settles that is a leaf and a
    /// few box tests rather than a descent from the root. Exact: the same nearest distance as a
    /// full search.
    fn pass(
        &self,
        source: &[Vec3],
        prev: &mut [u32],
        t: &RigidTransform,
        max_d: f32,
        kernel: RobustKernel,
    ) -> Acc {
        let r = t.rotation_matrix();
        let tr = t.translation();
        let points = self.tree.leaf_points();
        const CHUNK: usize = 4096;
        source
            .par_chunks(CHUNK)
            .zip(prev.par_chunks_mut(CHUNK))
            .map(|(chunk, prev)| {
                let mut acc = Acc::ZERO;
                let mut carry = NO_NODE;
                for (p, last) in chunk.iter().zip(prev.iter_mut()) {
                    let pt = r * p.as_dvec3() + tr;
                    let p32 = pt.as_vec3();
                    let start = if *last == NO_NODE { carry } else { *last };
                    let (found, leaf) = self.tree.nearest_from(p32, start, max_d);
                    (*last, carry) = (leaf, leaf);
                    let Some(nb) = found else {
                        continue;
                    };
                    let q = points[nb.index as usize].as_dvec3();
                    let n = self.normals[nb.index as usize].as_dvec3();
                    let d = pt - q;
                    let res = d.dot(n);
                    let w = kernel.weight(res);
                    acc.d2 += d.length_squared();
                    acc.sum += pt;
                    acc.count += 1;
                    if w == 0.0 {
                        continue;
                    }
                    let c = pt.cross(n);
                    let j = [c.x, c.y, c.z, n.x, n.y, n.z];
                    let mut k = 0;
                    for (a, &ja) in j.iter().enumerate() {
                        let wa = w * ja;
                        for &jb in &j[a..] {
                            acc.jtj[k] += wa * jb;
                            k += 1;
                        }
                        acc.jtr[a] += wa * res;
                    }
                }
                acc
            })
            .reduce(|| Acc::ZERO, |a, b| a.merge(&b))
    }
}

/// Solve `A x = b` for the symmetric positive semi-definite `A`: Cholesky when it is definite,
/// otherwise the minimum-norm solution over the well-determined eigen-directions (so a
/// degenerate sliding fit does not move along the directions the data cannot see).
fn solve(a: Matrix6<f64>, b: Vector6<f64>) -> Vector6<f64> {
    if let Some(ch) = a.cholesky() {
        let x = ch.solve(&b);
        if x.iter().all(|v| v.is_finite()) {
            return x;
        }
    }
    let eig = SymmetricEigen::new(a);
    let max = eig.eigenvalues.iter().fold(0.0f64, |m, v| m.max(*v));
    let mut x = Vector6::zeros();
    for i in 0..6 {
        let l = eig.eigenvalues[i];
        if l > max * 1e-12 && l > 0.0 {
            let v = eig.eigenvectors.column(i);
            x += v * (v.dot(&b) / l);
        }
    }
    x
}

/// Register `source` to `target` (which must have normals) starting from `initial`.
///
/// # Errors
/// As [`PointToPlane::new`] and [`PointToPlane::register`].
pub fn icp_point_to_plane(
    source: &[Vec3],
    target: &PointCloud,
    initial: &RigidTransform,
    options: &IcpOptions,
) -> Result<IcpResult, IcpError> {
    PointToPlane::new(target)?.register(source, initial, options)
}

/// The standard registration problem in synthetic form (mirroring the peer benchmark's inputs):
/// a target of `n_target` arm-surface points with exact normals, and a source of `n_source`
/// points from an independent sampling of the side facing `(1, 0.5, 0)`, with Gaussian noise
/// `noise` metres per axis, moved by 5 degrees about (1, 1, 1) through the target centroid plus
/// 10 mm along (2, -1, 2)/3. Returns (target, source, `source_from_target`).
#[must_use]
pub fn standard_problem(
    n_target: usize,
    n_source: usize,
    noise: f64,
    seed: u64,
) -> (PointCloud, Vec<Vec3>, RigidTransform) {
    use crate::synthetic::{SplitMix64, arm_surface};
    let (tp, tn) = arm_surface(n_target, seed);
    let (sp, sn) = arm_surface(n_source * 10 / 7, seed.wrapping_add(1));
    let view = Vec3::new(1.0, 0.5, 0.0).normalize();
    let mut order: Vec<usize> = (0..sp.len()).collect();
    order.sort_by(|&a, &b| sn[b].dot(view).total_cmp(&sn[a].dot(view)));
    order.truncate(n_source);
    let mut rng = SplitMix64::new(seed.wrapping_add(2));
    let centre = tp.iter().fold(DVec3::ZERO, |s, p| s + p.as_dvec3()) / tp.len().max(1) as f64;
    let rot = glam::DQuat::from_axis_angle(DVec3::ONE.normalize(), 5f64.to_radians());
    let t = centre - rot * centre + DVec3::new(2.0, -1.0, 2.0) / 3.0 * 0.010;
    let source_from_target = RigidTransform::from_scaled_axis(rot.to_scaled_axis(), t);
    let source = order
        .iter()
        .map(|&i| {
            let p = sp[i].as_dvec3() + rng.gaussian_vec(noise);
            source_from_target.transform_point(p).as_vec3()
        })
        .collect();
    // arm_surface normals have one entry per point, so this cannot fail; fall back to a bare
    // cloud (which registration then rejects with MissingNormals) rather than panic.
    let target = PointCloud::new(tp.clone())
        .with_normals(tn)
        .unwrap_or_else(|_| PointCloud::new(tp));
    (target, source, source_from_target)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;

    #[test]
    fn recovers_the_standard_transform_to_a_hundredth() {
        // The standard inputs' sizes: point-to-plane against a sampled target carries a
        // curvature bias that grows with the target spacing, so the density matters.
        let (target, source, source_from_target) =
            standard_problem(150_000, 105_000, 0.0003, 12345);
        let r = icp_point_to_plane(
            &source,
            &target,
            &RigidTransform::IDENTITY,
            &IcpOptions::default(),
        )
        .unwrap();
        // Same error measure as the peer: the residual of estimate * truth.
        let d = r.target_from_source * source_from_target;
        let deg = d.rotation_angle().to_degrees();
        let mm = d.translation().length() * 1e3;
        assert!(deg <= 0.01 && mm <= 0.01, "{deg} deg, {mm} mm, {r:?}");
        assert!(r.fitness > 0.95, "fitness {}", r.fitness);
        // RMSE of noisy points against the 150k sampling: noise plus spacing, ~0.7 mm.
        assert!(r.inlier_rmse < 0.001);
        assert!(r.converged && r.iterations < 30, "{r:?}");
        assert!(!r.degeneracy().is_degenerate(1e4), "{:?}", r.degeneracy());
    }

    #[test]
    fn robust_kernels_resist_outliers() {
        let (target, mut source, source_from_target) = standard_problem(40_000, 20_000, 0.0003, 7);
        // 10% of the source pushed 3 mm off the surface: inside the trimming distance.
        let mut rng = synthetic::SplitMix64::new(3);
        for p in source.iter_mut().step_by(10) {
            *p += (rng.gaussian_vec(1.0).normalize() * 0.003).as_vec3();
        }
        for kernel in [
            RobustKernel::Tukey { scale: 0.001 },
            RobustKernel::Huber { scale: 0.0005 },
        ] {
            let o = IcpOptions {
                kernel,
                ..IcpOptions::default()
            };
            // Robust kernels refine a fit: start 0.3 degrees and 0.5 mm from the truth.
            let nudge = RigidTransform::from_scaled_axis(
                DVec3::new(0.3f64.to_radians(), 0.0, 0.0),
                DVec3::new(0.0, 0.0005, 0.0),
            );
            let start = nudge * source_from_target.inverse();
            let r = icp_point_to_plane(&source, &target, &start, &o).unwrap();
            let d = r.target_from_source * source_from_target;
            let (deg, mm) = (
                d.rotation_angle().to_degrees(),
                d.translation().length() * 1e3,
            );
            // The 40k target's sampling bias (~0.02 mm, see above) dominates what remains.
            assert!(deg < 0.02 && mm < 0.05, "{kernel:?}: {deg} deg {mm} mm");
        }
    }

    #[test]
    fn sliding_plane_and_cylinder_are_flagged_degenerate() {
        let (pp, pn) = synthetic::plane(20_000, 0.1, 1);
        let target = PointCloud::new(pp).with_normals(pn).unwrap();
        let (src, _) = synthetic::plane(10_000, 0.08, 2);
        let src: Vec<Vec3> = src
            .iter()
            .map(|p| *p + Vec3::new(0.01, 0.0, 0.002))
            .collect();
        let r = icp_point_to_plane(
            &src,
            &target,
            &RigidTransform::IDENTITY,
            &IcpOptions::default(),
        )
        .unwrap();
        let dg = r.degeneracy();
        assert!(dg.is_degenerate(1e4), "plane {dg:?}");
        // The plane offset (the observable direction) is still removed.
        assert!(r.target_from_source.translation().z.abs() > 0.0019);

        let (cp, cn) = synthetic::cylinder(30_000, 0.04, 0.3, 3);
        let target = PointCloud::new(cp).with_normals(cn).unwrap();
        let (src, _) = synthetic::cylinder(15_000, 0.04, 0.25, 4);
        let src: Vec<Vec3> = src
            .iter()
            .map(|p| *p + Vec3::new(0.001, 0.0, 0.01))
            .collect();
        let r = icp_point_to_plane(
            &src,
            &target,
            &RigidTransform::IDENTITY,
            &IcpOptions::default(),
        )
        .unwrap();
        let dg = r.degeneracy();
        assert!(dg.is_degenerate(1e4), "cylinder {dg:?}");
        // The weakest direction is rotation about / translation along the axis (z).
        let w = dg.weakest_direction;
        assert!(w[2].hypot(w[5]) > 0.99, "{w:?}");
    }

    #[test]
    fn bad_inputs_are_rejected() {
        let (target, source, _) = standard_problem(2000, 1000, 0.0, 1);
        let bare = PointCloud::new(target.positions().to_vec());
        assert!(matches!(
            icp_point_to_plane(
                &source,
                &bare,
                &RigidTransform::IDENTITY,
                &IcpOptions::default()
            ),
            Err(IcpError::MissingNormals)
        ));
        let mut bad = source.clone();
        bad[5] = Vec3::NAN;
        assert_eq!(
            icp_point_to_plane(
                &bad,
                &target,
                &RigidTransform::IDENTITY,
                &IcpOptions::default()
            ),
            Err(IcpError::NonFiniteSource(5))
        );
        let far = RigidTransform::from_translation(DVec3::new(1.0, 0.0, 0.0));
        assert!(matches!(
            icp_point_to_plane(&source, &target, &far, &IcpOptions::default()),
            Err(IcpError::TooFewCorrespondences { iteration: 0, .. })
        ));
        let o = IcpOptions {
            max_correspondence_distance: -1.0,
            ..IcpOptions::default()
        };
        assert!(matches!(
            icp_point_to_plane(&source, &target, &RigidTransform::IDENTITY, &o),
            Err(IcpError::BadOption(_))
        ));
    }
}
