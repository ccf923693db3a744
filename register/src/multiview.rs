//! Simultaneous multi-view point-to-plane ICP: every overlapping pair's correspondences in one
//! least-squares problem over all the poses at once (the reference acquisition fixed), so errors
//! cannot pile up along a chain of pairwise fits and no single pair decides a pose.
//!
//! For a sample `p` of acquisition `i` and its nearest point `q` (normal `n`) in acquisition `j`,
//! with `P = T_i p`, `Q = T_j q`, `N = R_j n` in the scan frame, the residual is `r = N . (P - Q)`.
//! Under left increments `T <- exp(xi) T` (`xi` = rotation vector, translation) its gradient is
//! `[P x N, N]` for `T_i` and the negative for `T_j` (moving both by the same increment changes
//! nothing, which is why one pose must be held fixed).

use glam::{DVec3, Vec3};
use limbrig_geometry::icp::RobustKernel;
use limbrig_geometry::{KdTree, RigidTransform};
use rayon::prelude::*;

/// One acquisition as the optimiser sees it.
#[derive(Debug)]
pub struct View<'a> {
    /// Its full-resolution points, ring frame.
    pub points: &'a [Vec3],
    /// Their unit normals.
    pub normals: &'a [Vec3],
    /// A k-d tree over `points`.
    pub tree: &'a KdTree,
    /// Sample points used as sources (ring frame), a subset of the surface.
    pub samples: Vec<Vec3>,
}

/// One stage of the schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage {
    /// Pairs farther apart are dropped, metres.
    pub max_distance: f64,
    /// Gauss-Newton iterations.
    pub iterations: usize,
    /// Residual weighting.
    pub kernel: RobustKernel,
    /// Every `stride`-th sample is used (1: all): the wide first stages only need to bring the
    /// poses within the next stage's reach, and fewer samples do that as well, for less time.
    pub stride: usize,
}

/// The schedule the registration uses: 4 mm, 2 mm, then 1 mm correspondences (a stage ends
/// early once no pose moves by more than 2 micrometres or radians x 1e-6), on a third, a half,
/// then all of the samples.
pub const SCHEDULE: [Stage; 3] = [
    Stage {
        max_distance: 0.004,
        iterations: 4,
        kernel: RobustKernel::Huber { scale: 0.001 },
        stride: 3,
    },
    Stage {
        max_distance: 0.002,
        iterations: 4,
        kernel: RobustKernel::Huber { scale: 0.0005 },
        stride: 2,
    },
    Stage {
        max_distance: 0.001,
        iterations: 6,
        kernel: RobustKernel::Tukey { scale: 0.001 },
        stride: 1,
    },
];

/// Figures of one directed pair at the current poses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PairStats {
    /// Samples of the source with a target point within the distance.
    pub matched: usize,
    /// Samples tried.
    pub samples: usize,
    /// RMS point-to-plane residual of the matched samples, metres.
    pub rms_plane: f64,
    /// RMS point-to-point distance of the matched samples, metres.
    pub rms_point: f64,
}

impl PairStats {
    /// Fraction of samples matched.
    #[must_use]
    pub fn overlap(&self) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            self.matched as f64 / self.samples as f64
        }
    }
}

fn weight(kernel: RobustKernel, r: f64) -> f64 {
    match kernel {
        RobustKernel::L2 => 1.0,
        RobustKernel::Huber { scale } => {
            if r.abs() <= scale {
                1.0
            } else {
                scale / r.abs()
            }
        }
        RobustKernel::Tukey { scale } => {
            let u = r / scale;
            if u.abs() >= 1.0 {
                0.0
            } else {
                (1.0 - u * u).powi(2)
            }
        }
    }
}

/// Per directed pair: `sum w J J^T` (upper triangle, 21), `sum w J r` (6), and figures.
#[derive(Clone, Copy)]
struct Acc {
    jtj: [f64; 21],
    jtr: [f64; 6],
    stats: (usize, usize, f64, f64),
}

/// `hints`: per sample of view `i`, the leaf of view `j`'s tree its last search ended in (or
/// [`KdTree::NO_HINT`]); a sample moves little between iterations, so its next search starts
/// there (same answers, a fraction of the descent). `None`: search from the root.
fn accumulate(
    views: &[View<'_>],
    poses: &[RigidTransform],
    (i, j): (usize, usize),
    max_distance: f64,
    kernel: RobustKernel,
    stride: usize,
    mut hints: Option<&mut [u32]>,
) -> Acc {
    let j_from_i = (poses[j].inverse() * poses[i]).to_f32();
    let scan_from_j = poses[j].to_f32();
    let scan_from_i = poses[i].to_f32();
    let mut acc = Acc {
        jtj: [0.0; 21],
        jtr: [0.0; 6],
        stats: (0, 0, 0.0, 0.0),
    };
    let target = &views[j];
    for (s, &p) in views[i].samples.iter().enumerate().step_by(stride.max(1)) {
        acc.stats.1 += 1;
        let x = j_from_i.transform_point(p);
        let found = match hints.as_deref_mut().and_then(|h| h.get_mut(s)) {
            Some(hint) => {
                let (found, next) =
                    target
                        .tree
                        .nearest_within_hinted(x, max_distance as f32, *hint);
                *hint = next;
                found
            }
            None => target.tree.nearest_within(x, max_distance as f32),
        };
        let Some(nb) = found else {
            continue;
        };
        let k = nb.index as usize;
        let (q, n) = (target.points[k], target.normals[k]);
        let r = f64::from(n.dot(x - q));
        acc.stats.0 += 1;
        acc.stats.2 += r * r;
        acc.stats.3 += f64::from(nb.distance_squared);
        let w = weight(kernel, r);
        if w == 0.0 {
            continue;
        }
        let big_p = scan_from_i.transform_point(p).as_dvec3();
        let big_n = scan_from_j.transform_vector(n).as_dvec3();
        let c = big_p.cross(big_n);
        let jac = [c.x, c.y, c.z, big_n.x, big_n.y, big_n.z];
        let mut t = 0;
        for a in 0..6 {
            for b in a..6 {
                acc.jtj[t] += w * jac[a] * jac[b];
                t += 1;
            }
            acc.jtr[a] += w * jac[a] * r;
        }
    }
    acc
}

/// Figures of every directed pair at the poses given (no optimisation).
#[must_use]
pub fn pair_stats(
    views: &[View<'_>],
    poses: &[RigidTransform],
    pairs: &[(usize, usize)],
    max_distance: f64,
) -> Vec<PairStats> {
    pairs
        .par_iter()
        .map(|&pair| {
            let a = accumulate(views, poses, pair, max_distance, RobustKernel::L2, 1, None);
            stats_of(&a)
        })
        .collect()
}

fn stats_of(a: &Acc) -> PairStats {
    let (m, s, r2, d2) = a.stats;
    let div = |v: f64| {
        if m == 0 {
            f64::NAN
        } else {
            (v / m as f64).sqrt()
        }
    };
    PairStats {
        matched: m,
        samples: s,
        rms_plane: div(r2),
        rms_point: div(d2),
    }
}

/// What the optimisation did.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Iterations run over all stages.
    pub iterations: usize,
    /// Largest pose change of the last iteration: rotation, radians, and translation, metres.
    pub last_step: (f64, f64),
    /// Whether a step was refused as diverging (a pose jumped by more than 5 deg or 10 mm).
    pub diverged: bool,
}

/// Refine `poses` (scan_from_ring per view) over the directed `pairs`, holding `reference` fixed.
#[must_use]
pub fn optimise(
    views: &[View<'_>],
    poses: &mut [RigidTransform],
    pairs: &[(usize, usize)],
    reference: usize,
    schedule: &[Stage],
) -> Outcome {
    let n = views.len();
    let free: Vec<usize> = (0..n).filter(|&k| k != reference).collect();
    let slot = |k: usize| free.iter().position(|&f| f == k);
    let dim = 6 * free.len();
    let mut out = Outcome {
        iterations: 0,
        last_step: (0.0, 0.0),
        diverged: false,
    };
    if dim == 0 {
        return out;
    }
    let mut hints: Vec<Vec<u32>> = pairs
        .iter()
        .map(|&(i, _)| vec![KdTree::NO_HINT; views[i].samples.len()])
        .collect();
    for stage in schedule {
        for _ in 0..stage.iterations {
            let accs: Vec<Acc> = pairs
                .par_iter()
                .zip(hints.par_iter_mut())
                .map(|(&pair, hints)| {
                    accumulate(
                        views,
                        poses,
                        pair,
                        stage.max_distance,
                        stage.kernel,
                        stage.stride,
                        Some(hints),
                    )
                })
                .collect();
            let mut h = nalgebra::DMatrix::<f64>::zeros(dim, dim);
            let mut g = nalgebra::DVector::<f64>::zeros(dim);
            for (&(i, j), a) in pairs.iter().zip(&accs) {
                let mut m = [[0.0; 6]; 6];
                let mut t = 0;
                #[allow(clippy::needless_range_loop)] // the upper triangle, mirrored
                for r in 0..6 {
                    for c in r..6 {
                        m[r][c] = a.jtj[t];
                        m[c][r] = a.jtj[t];
                        t += 1;
                    }
                }
                let blocks = [(slot(i), 1.0), (slot(j), -1.0)];
                for &(bi, si) in &blocks {
                    let Some(bi) = bi else { continue };
                    for r in 0..6 {
                        g[6 * bi + r] += si * a.jtr[r];
                    }
                    for &(bj, sj) in &blocks {
                        let Some(bj) = bj else { continue };
                        for r in 0..6 {
                            for c in 0..6 {
                                h[(6 * bi + r, 6 * bj + c)] += si * sj * m[r][c];
                            }
                        }
                    }
                }
            }
            let trace: f64 = (0..dim).map(|k| h[(k, k)]).sum::<f64>() / dim as f64;
            for k in 0..dim {
                h[(k, k)] += 1e-9 * trace.max(1e-12);
            }
            let Some(chol) = h.cholesky() else {
                break;
            };
            let step = chol.solve(&(-g));
            let mut worst = (0.0f64, 0.0f64);
            let mut updated = poses.to_vec();
            for (s, &k) in free.iter().enumerate() {
                let w = DVec3::new(step[6 * s], step[6 * s + 1], step[6 * s + 2]);
                let v = DVec3::new(step[6 * s + 3], step[6 * s + 4], step[6 * s + 5]);
                worst = (worst.0.max(w.length()), worst.1.max(v.length()));
                updated[k] = RigidTransform::from_scaled_axis(w, v) * poses[k];
            }
            out.iterations += 1;
            out.last_step = worst;
            if worst.0 > 5f64.to_radians() || worst.1 > 0.010 {
                out.diverged = true;
                return out;
            }
            poses.copy_from_slice(&updated);
            if worst.0 < 2e-6 && worst.1 < 2e-6 {
                break;
            }
        }
    }
    out
}
