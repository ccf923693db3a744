//! Surface normal estimation: PCA over each point's k nearest neighbours, then orientation.
//!
//! The normal is the eigenvector of the neighbourhood covariance with the smallest eigenvalue,
//! found in closed form (trigonometric eigenvalues, then the null vector of `C - lambda I` as the
//! best-conditioned cross product of its rows), in f64. Orientation is either toward a viewpoint
//! (a camera centre) or consistent over the surface: a minimum spanning tree over the k-NN graph
//! weighted by `1 - |n_i . n_j|`, walked from a seed facing away from the centroid, flipping each
//! normal to agree with its parent (Hoppe et al. 1992).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::kdtree::{KdTree, KdTreeError, LEAF, Neighbour, SelfKnnScratch};

/// Errors from normal estimation.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NormalError {
    /// `k` below 3 cannot define a plane.
    #[error("k = {0} neighbours cannot define a plane; use k >= 3 (typically 10 to 30)")]
    KTooSmall(usize),
    /// The cloud has fewer points than a neighbourhood needs.
    #[error("the cloud has {points} points; normal estimation needs at least 3")]
    TooFewPoints {
        /// Points in the cloud.
        points: usize,
    },
    /// The spatial index could not be built (non-finite points, too many points).
    #[error("cannot index the points: {0}")]
    Index(#[from] KdTreeError),
    /// The tree given does not index this cloud.
    #[error(
        "the k-d tree indexes {tree} points but the cloud has {points}; build it over the cloud"
    )]
    TreeMismatch {
        /// Points in the tree.
        tree: usize,
        /// Points in the cloud.
        points: usize,
    },
    /// A viewpoint is NaN or infinite.
    #[error("the viewpoint is not finite; give the camera centre in the cloud's frame")]
    BadViewpoint,
}

/// How to choose the sign of each normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Orientation {
    /// Whatever sign PCA gives (unoriented).
    Unoriented,
    /// Each normal points toward this point (e.g. the camera centre that saw it), metres.
    TowardViewpoint(Vec3),
    /// Consistent over the surface (MST propagation), the seed facing away from the centroid:
    /// outward for closed or tube-like scans such as an arm.
    Consistent,
}

/// Options for [`estimate_normals`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalOptions {
    /// Neighbours per point, including the point itself.
    pub k: usize,
    /// Sign choice.
    pub orientation: Orientation,
}

impl Default for NormalOptions {
    fn default() -> Self {
        Self {
            k: 20,
            orientation: Orientation::Unoriented,
        }
    }
}

/// Estimate unit normals (building a k-d tree over the points).
///
/// # Errors
/// See [`NormalError`].
pub fn estimate_normals(
    points: &[Vec3],
    options: &NormalOptions,
) -> Result<Vec<Vec3>, NormalError> {
    if points.len() < 3 {
        return Err(NormalError::TooFewPoints {
            points: points.len(),
        });
    }
    let tree = KdTree::build(points)?;
    estimate_normals_with_tree(points, &tree, options)
}

/// Estimate unit normals using an existing tree over the same points.
///
/// # Errors
/// See [`NormalError`].
pub fn estimate_normals_with_tree(
    points: &[Vec3],
    tree: &KdTree,
    options: &NormalOptions,
) -> Result<Vec<Vec3>, NormalError> {
    let k = options.k;
    if k < 3 {
        return Err(NormalError::KTooSmall(k));
    }
    if points.len() < 3 {
        return Err(NormalError::TooFewPoints {
            points: points.len(),
        });
    }
    if tree.len() != points.len() {
        return Err(NormalError::TreeMismatch {
            tree: tree.len(),
            points: points.len(),
        });
    }
    let k = k.min(points.len());
    let keep_graph = matches!(options.orientation, Orientation::Consistent);
    // Leaf by leaf (the batched self k-NN), in parallel on the current rayon pool.
    let results: Vec<Vec<(u32, Vec3)>> = (0..tree.leaf_count())
        .into_par_iter()
        .with_min_len(32)
        .map_init(SelfKnnScratch::default, |scratch, leaf| {
            let mut out = Vec::with_capacity(LEAF);
            tree.self_knn_in_leaf_unordered(leaf, k, scratch, |i, nb| {
                out.push((i, pca_normal(points, nb)))
            });
            out
        })
        .collect();
    let mut normals = vec![Vec3::ZERO; points.len()];
    for (i, n) in results.into_iter().flatten() {
        normals[i as usize] = n;
    }
    let graph: Vec<u32> = if keep_graph {
        let rows: Vec<Vec<(u32, Vec<u32>)>> = (0..tree.leaf_count())
            .into_par_iter()
            .with_min_len(32)
            .map_init(SelfKnnScratch::default, |scratch, leaf| {
                let mut out = Vec::with_capacity(LEAF);
                tree.self_knn_in_leaf_unordered(leaf, k, scratch, |i, nb| {
                    out.push((i, nb.iter().map(|n| n.index).collect()));
                });
                out
            })
            .collect();
        let mut g = vec![0u32; points.len() * k];
        for (i, row) in rows.into_iter().flatten() {
            let i = i as usize;
            // Rows hold exactly k entries (k was clamped to the cloud size).
            for (slot, v) in g[i * k..(i + 1) * k].iter_mut().zip(row) {
                *slot = v;
            }
        }
        g
    } else {
        Vec::new()
    };
    match options.orientation {
        Orientation::Unoriented => {}
        Orientation::TowardViewpoint(v) => {
            if !v.is_finite() {
                return Err(NormalError::BadViewpoint);
            }
            for (n, p) in normals.iter_mut().zip(points) {
                if n.dot(v - *p) < 0.0 {
                    *n = -*n;
                }
            }
        }
        Orientation::Consistent => orient_consistently(points, &mut normals, &graph, k),
    }
    Ok(normals)
}

/// The PCA normal of the neighbourhood (unit; `Vec3::Z` for a degenerate neighbourhood).
fn pca_normal(points: &[Vec3], nbrs: &[Neighbour]) -> Vec3 {
    let n = nbrs.len() as f64;
    let mut mean = DVec3::ZERO;
    for nb in nbrs {
        mean += points[nb.index as usize].as_dvec3();
    }
    mean /= n;
    let c = scatter(
        nbrs.iter().map(|nb| points[nb.index as usize].as_dvec3()),
        mean,
    );
    smallest_eigenvector(c).as_vec3()
}

/// The scatter matrix of `points` about `centre`, as `[xx, xy, xz, yy, yz, zz]` (the input of
/// [`smallest_eigenvector`]).
#[must_use]
pub fn scatter(points: impl IntoIterator<Item = DVec3>, centre: DVec3) -> [f64; 6] {
    let mut c = [0.0f64; 6];
    for p in points {
        let d = p - centre;
        c[0] += d.x * d.x;
        c[1] += d.x * d.y;
        c[2] += d.x * d.z;
        c[3] += d.y * d.y;
        c[4] += d.y * d.z;
        c[5] += d.z * d.z;
    }
    c
}

/// Unit eigenvector of the smallest eigenvalue of the symmetric matrix
/// `[[a, b, c], [b, d, e], [c, e, f]]` given as `[a, b, c, d, e, f]`.
#[must_use]
pub fn smallest_eigenvector(m: [f64; 6]) -> DVec3 {
    // Scale to unit magnitude so the thresholds below are relative.
    let scale = m.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    if scale <= 0.0 || !scale.is_finite() {
        return DVec3::Z;
    }
    let [a, b, c, d, e, f] = m.map(|v| v / scale);
    let q = (a + d + f) / 3.0;
    let p1 = b * b + c * c + e * e;
    let p2 = (a - q).powi(2) + (d - q).powi(2) + (f - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p < 1e-12 {
        return DVec3::Z; // isotropic: every direction is an eigenvector
    }
    let (ba, bd, bf) = ((a - q) / p, (d - q) / p, (f - q) / p);
    let (bb, bc, be) = (b / p, c / p, e / p);
    let det = ba * (bd * bf - be * be) - bb * (bb * bf - be * bc) + bc * (bb * be - bd * bc);
    let r = (det / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let largest = q + 2.0 * p * phi.cos();
    if let Some(v) = null_vector([a, b, c, d, e, f], smallest) {
        return v;
    }
    // The two smallest eigenvalues coincide (a line-like neighbourhood): any vector
    // perpendicular to the largest eigenvector is a smallest one.
    match null_vector([a, b, c, d, e, f], largest) {
        Some(l) => l.any_orthonormal_vector(),
        None => DVec3::Z,
    }
}

/// The unit null vector of `M - lambda I`, if its rank is 2.
fn null_vector([a, b, c, d, e, f]: [f64; 6], lambda: f64) -> Option<DVec3> {
    let r0 = DVec3::new(a - lambda, b, c);
    let r1 = DVec3::new(b, d - lambda, e);
    let r2 = DVec3::new(c, e, f - lambda);
    let candidates = [r0.cross(r1), r0.cross(r2), r1.cross(r2)];
    let best = candidates
        .into_iter()
        .max_by(|x, y| x.length_squared().total_cmp(&y.length_squared()))?;
    let len2 = best.length_squared();
    (len2 > 1e-20).then(|| best / len2.sqrt())
}

/// Flip normals to agree along a minimum spanning tree of the k-NN graph (Prim's algorithm,
/// one tree per connected component).
fn orient_consistently(points: &[Vec3], normals: &mut [Vec3], graph: &[u32], k: usize) {
    let n = points.len();
    let centroid = points.iter().fold(DVec3::ZERO, |s, p| s + p.as_dvec3()) / n as f64;
    let centroid = centroid.as_vec3();
    let mut done = vec![false; n];
    // Order candidate seeds by distance from the centroid, farthest first: the farthest
    // point's outward direction is unambiguous.
    let mut seeds: Vec<u32> = (0..n as u32).collect();
    seeds.sort_unstable_by(|&x, &y| {
        let dx = (points[x as usize] - centroid).length_squared();
        let dy = (points[y as usize] - centroid).length_squared();
        dy.total_cmp(&dx)
    });
    // Heap of (weight, node, parent); weights in [0, 1] as ordered integers.
    let mut heap: BinaryHeap<Reverse<(u32, u32, u32)>> = BinaryHeap::new();
    let weight = |a: Vec3, b: Vec3| ((1.0 - a.dot(b).abs()).max(0.0) * 1e9) as u32;
    for &seed in &seeds {
        if done[seed as usize] {
            continue;
        }
        let s = seed as usize;
        if normals[s].dot(points[s] - centroid) < 0.0 {
            normals[s] = -normals[s];
        }
        done[s] = true;
        let push = |heap: &mut BinaryHeap<_>, normals: &[Vec3], done: &[bool], i: usize| {
            for &j in &graph[i * k..(i + 1) * k] {
                if !done[j as usize] {
                    heap.push(Reverse((
                        weight(normals[i], normals[j as usize]),
                        j,
                        i as u32,
                    )));
                }
            }
        };
        push(&mut heap, normals, &done, s);
        while let Some(Reverse((_, j, parent))) = heap.pop() {
            let j = j as usize;
            if done[j] {
                continue;
            }
            done[j] = true;
            if normals[j].dot(normals[parent as usize]) < 0.0 {
                normals[j] = -normals[j];
            }
            push(&mut heap, normals, &done, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;

    /// Mean and max angle (degrees) between estimates and truth; `signed` compares directions,
    /// otherwise lines (sign ignored).
    fn angle_error(est: &[Vec3], truth: &[Vec3], signed: bool) -> (f64, f64) {
        let mut sum = 0.0;
        let mut max = 0.0f64;
        for (e, t) in est.iter().zip(truth) {
            let mut c = f64::from(e.dot(*t));
            if !signed {
                c = c.abs();
            }
            let a = c.clamp(-1.0, 1.0).acos().to_degrees();
            sum += a;
            max = max.max(a);
        }
        (sum / est.len() as f64, max)
    }

    #[test]
    fn plane_normals_are_exact() {
        let (p, truth) = synthetic::plane(5000, 0.1, 1);
        let opts = NormalOptions {
            k: 12,
            orientation: Orientation::TowardViewpoint(Vec3::new(0.0, 0.0, 1.0)),
        };
        let n = estimate_normals(&p, &opts).unwrap();
        let (mean, max) = angle_error(&n, &truth, true);
        assert!(max < 0.01, "mean {mean} max {max} deg");
    }

    #[test]
    fn sphere_normals_are_radial_and_outward_when_consistent() {
        let (p, truth) = synthetic::sphere(20_000, Vec3::new(0.1, 0.2, 0.3), 0.05, 2);
        let opts = NormalOptions {
            k: 20,
            orientation: Orientation::Consistent,
        };
        let n = estimate_normals(&p, &opts).unwrap();
        let (mean, max) = angle_error(&n, &truth, true);
        // Curvature bias of a 20-point patch on a 50 mm sphere is well under a degree.
        assert!(mean < 0.5 && max < 3.0, "mean {mean} max {max} deg");
        // Toward the centre: all inward.
        let opts = NormalOptions {
            k: 20,
            orientation: Orientation::TowardViewpoint(Vec3::new(0.1, 0.2, 0.3)),
        };
        let n = estimate_normals(&p, &opts).unwrap();
        let flipped: Vec<Vec3> = truth.iter().map(|t| -*t).collect();
        let (mean, _) = angle_error(&n, &flipped, true);
        assert!(mean < 0.5);
    }

    #[test]
    fn cylinder_and_arm_normals_consistent_outward() {
        let (p, truth) = synthetic::cylinder(30_000, 0.04, 0.3, 3);
        let opts = NormalOptions {
            k: 20,
            orientation: Orientation::Consistent,
        };
        let n = estimate_normals(&p, &opts).unwrap();
        let (mean, max) = angle_error(&n, &truth, true);
        assert!(
            mean < 0.6 && max < 5.0,
            "cylinder mean {mean} max {max} deg"
        );
        // The arm has sharp hand-block edges: few points there, so judge the median.
        let (p, truth) = synthetic::arm_surface(60_000, 4);
        let n = estimate_normals(&p, &opts).unwrap();
        let flipped = n
            .iter()
            .zip(&truth)
            .filter(|(e, t)| e.dot(**t) < 0.0)
            .count();
        assert!(flipped < p.len() / 1000, "{flipped} normals point inward");
        let mut errs: Vec<f32> = n
            .iter()
            .zip(&truth)
            .map(|(e, t)| e.dot(*t).clamp(-1.0, 1.0).acos().to_degrees())
            .collect();
        errs.sort_by(f32::total_cmp);
        assert!(
            errs[errs.len() / 2] < 0.5,
            "median {}",
            errs[errs.len() / 2]
        );
    }

    #[test]
    fn eigenvector_of_known_matrices() {
        // diag(3, 2, 1) -> z.
        let v = smallest_eigenvector([3.0, 0.0, 0.0, 2.0, 0.0, 1.0]);
        assert!((v.z.abs() - 1.0).abs() < 1e-12);
        // A line along x (two zero eigenvalues): any vector perpendicular to x.
        let v = smallest_eigenvector([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(v.x.abs() < 1e-9 && (v.length() - 1.0).abs() < 1e-9);
        // Rotated plane: covariance of a plane with normal (1, 1, 0)/sqrt 2.
        let nrm = DVec3::new(1.0, 1.0, 0.0).normalize();
        let u = DVec3::new(-1.0, 1.0, 0.0).normalize();
        let w = DVec3::Z;
        let m = |i: usize, j: usize| 2.0 * u[i] * u[j] + 1.0 * w[i] * w[j];
        let v = smallest_eigenvector([m(0, 0), m(0, 1), m(0, 2), m(1, 1), m(1, 2), m(2, 2)]);
        assert!((v.dot(nrm).abs() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_input_is_rejected() {
        let p = vec![Vec3::ZERO, Vec3::X];
        assert_eq!(
            estimate_normals(&p, &NormalOptions::default()),
            Err(NormalError::TooFewPoints { points: 2 })
        );
        let p = vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::NAN];
        assert!(matches!(
            estimate_normals(&p, &NormalOptions::default()),
            Err(NormalError::Index(KdTreeError::NonFinite(3)))
        ));
        let p = vec![Vec3::ZERO, Vec3::X, Vec3::Y];
        let o = NormalOptions {
            k: 2,
            ..NormalOptions::default()
        };
        assert_eq!(estimate_normals(&p, &o), Err(NormalError::KTooSmall(2)));
    }
}
