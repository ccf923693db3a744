//! Surface: the posed, subdivided template deformed onto the scan.
//!
//! limbrig's fit ([`nonrigid`]) solves for a displacement `d` of every vertex from the posed
//! template, minimising
//!
//! ```text
//! sum_i  w_i [ (n_i . (x_i + d_i - q_i))^2 + beta |x_i + d_i - q_i|^2 ]      data
//!   + lambda sum_(i,j) |d_i - d_j|^2                                        smoothness
//!   + eps |d|^2
//! ```
//!
//! `q_i`, `n_i` the scan's local plane near vertex `i` ([`crate::scan::ScanIndex::target`]:
//! nearest points within the step's distance, normal-compatible), `w_i` the weight map (the data
//! weight: lower on the hand). The smoothness acts on the displacement, so where the scan has
//! no point (between the fingers, under holes, the palm's hidden side) the surface keeps the
//! template's shape and follows its neighbours. Each schedule step fixes `lambda` and the
//! correspondence distance and runs a few ICP rounds (correspondences, then a conjugate-gradient
//! solve with a block-Jacobi preconditioner, warm-started). The shoulder cap's vertices stay on
//! the cap plane.
//!
//! The paper's baseline ([`shrinkwrap`]): each vertex moves toward its nearest scan surface by
//! its weight-map value (1 on the arm, low on the hand), no smoothing; subdivision after.

use glam::{Mat3, Vec3};
use rayon::prelude::*;

use crate::scan::ScanIndex;

/// One row of the stiffness schedule.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Step {
    /// Smoothness weight `lambda` (per edge, relative to a data weight of 1).
    pub smoothness: f32,
    /// Correspondences farther than this are rejected, millimetres.
    pub max_distance_mm: f32,
    /// ICP rounds at this row.
    pub rounds: u32,
}

impl Step {
    /// A row: smoothness, rejection distance (mm), rounds.
    #[must_use]
    pub const fn new(smoothness: f32, max_distance_mm: f32, rounds: u32) -> Self {
        Self {
            smoothness,
            max_distance_mm,
            rounds,
        }
    }
}

/// The stiffness schedule: stiff and far-reaching first, then supple and close. See the crate
/// README for how it was tuned.
pub const SCHEDULE: [Step; 6] = [
    //        smoothness  gate mm  rounds
    Step::new(50.0, 25.0, 3),
    Step::new(15.0, 12.0, 2),
    Step::new(5.0, 6.0, 2),
    Step::new(3.0, 4.0, 2),
    Step::new(1.0, 3.0, 1),
    Step::new(0.4, 2.0, 2),
];

/// The first this many rows of [`SCHEDULE`] run on the coarse mesh (one Loop level), before
/// its long edges are split to the final resolution.
pub const COARSE_ROWS: usize = 0;

/// Settings of the non-rigid fit.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceSettings {
    /// The schedule.
    pub schedule: Vec<Step>,
    /// Point-to-point share of the data term (`beta`).
    pub point_weight: f32,
    /// Scan points averaged per correspondence.
    pub neighbours: usize,
    /// Smallest cosine between model and scan normals for a correspondence.
    pub min_normal_cos: f32,
    /// Conjugate-gradient iterations per solve.
    pub cg_iterations: usize,
    /// Every n-th scan point also pulls its nearest model vertex (0 = off): the scan-to-model
    /// direction, which catches what sticks out of the model (an olecranon the template lacks).
    pub reverse_stride: usize,
}

impl Default for SurfaceSettings {
    fn default() -> Self {
        Self {
            schedule: SCHEDULE.to_vec(),
            point_weight: 0.05,
            neighbours: 1,
            min_normal_cos: 0.5,
            cg_iterations: 25,
            reverse_stride: 3,
        }
    }
}

/// What one round did.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Round {
    /// Smoothness.
    pub smoothness: f32,
    /// Rejection distance, mm.
    pub max_distance_mm: f32,
    /// Vertices with a correspondence.
    pub matched: usize,
    /// RMS point-to-plane residual of the matched vertices before the solve, mm.
    pub rms_mm: f32,
}

/// Vertex adjacency in CSR form.
#[derive(Debug, Clone)]
pub struct Adjacency {
    start: Vec<u32>,
    nbr: Vec<u32>,
}

impl Adjacency {
    /// From triangles.
    #[must_use]
    pub fn new(n: usize, triangles: &[[u32; 3]]) -> Self {
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); n];
        for t in triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                lists[a as usize].push(b);
                lists[b as usize].push(a);
            }
        }
        let mut start = Vec::with_capacity(n + 1);
        let mut nbr = Vec::new();
        start.push(0);
        for l in &mut lists {
            l.sort_unstable();
            l.dedup();
            nbr.extend_from_slice(l);
            start.push(nbr.len() as u32);
        }
        Self { start, nbr }
    }

    /// Neighbours of `v`.
    #[must_use]
    pub fn of(&self, v: usize) -> &[u32] {
        &self.nbr[self.start[v] as usize..self.start[v + 1] as usize]
    }

    /// The `seeds` grown by `rings` rings of neighbours: each reached vertex's ring (0 for a
    /// seed), `None` for the others.
    #[must_use]
    pub fn rings(&self, seeds: &[u32], rings: usize) -> Vec<Option<usize>> {
        let mut ring = vec![None; self.start.len().saturating_sub(1)];
        let mut front: Vec<u32> = Vec::with_capacity(seeds.len());
        for &v in seeds {
            if ring[v as usize].is_none() {
                ring[v as usize] = Some(0);
                front.push(v);
            }
        }
        for r in 1..=rings {
            let mut next = Vec::new();
            for &v in &front {
                for &u in self.of(v as usize) {
                    if ring[u as usize].is_none() {
                        ring[u as usize] = Some(r);
                        next.push(u);
                    }
                }
            }
            front = next;
        }
        ring
    }
}

/// The vertices of the triangles of intersecting `pairs` (repeats kept).
#[must_use]
pub fn pair_vertices(pairs: &[(u32, u32)], triangles: &[[u32; 3]]) -> Vec<u32> {
    pairs
        .iter()
        .flat_map(|(a, b)| {
            triangles[*a as usize]
                .into_iter()
                .chain(triangles[*b as usize])
        })
        .collect()
}

pub use limbrig_template::gltf::vertex_normals;

/// A plane the cap vertices are held on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CapPlane {
    /// A point on it.
    pub origin: Vec3,
    /// Unit normal.
    pub normal: Vec3,
}

impl CapPlane {
    /// `p` moved along the normal onto the plane.
    #[must_use]
    pub fn project(&self, p: Vec3) -> Vec3 {
        p - self.normal * self.normal.dot(p - self.origin)
    }
}

/// limbrig's regularised non-rigid fit (see the module docs). Returns the fitted positions and
/// the per-round record.
#[must_use]
pub fn nonrigid(
    rest: &[Vec3],
    triangles: &[[u32; 3]],
    data_weight: &[f32],
    cap: &[bool],
    cap_plane: Option<CapPlane>,
    scan: &ScanIndex,
    settings: &SurfaceSettings,
) -> (Vec<Vec3>, Vec<Round>) {
    nonrigid_with_prior(
        rest,
        triangles,
        data_weight,
        cap,
        cap_plane,
        scan,
        settings,
        None,
    )
}

/// A shape the surface follows where the scan has no point: vertex `i` with `weight[i] > 0`
/// whose nearest compatible scan point is missing or farther than [`PRIOR_GATE_M`] is pulled
/// (point to plane, weight `weight[i]` times its data weight) onto `cone` instead.
#[derive(Debug, Clone, Copy)]
pub struct SurfacePrior<'a> {
    /// The upper arm's cone.
    pub cone: crate::prior::Cone,
    /// The elbow's prior near the joint ([`crate::prior::Elbow`]).
    pub elbow: Option<crate::prior::Elbow>,
    /// Per vertex, 0 = no prior.
    pub weight: &'a [f32],
}

/// Scan correspondences farther than this leave a vertex with a prior to the prior, metres
/// (the seen surface lies within ~0.5 mm of the cone after the prior's projection).
pub const PRIOR_GATE_M: f32 = 0.003;

/// [`nonrigid`] with a [`SurfacePrior`] for the parts the scan did not see.
#[must_use]
#[allow(clippy::too_many_arguments)]
pub fn nonrigid_with_prior(
    rest: &[Vec3],
    triangles: &[[u32; 3]],
    data_weight: &[f32],
    cap: &[bool],
    cap_plane: Option<CapPlane>,
    scan: &ScanIndex,
    settings: &SurfaceSettings,
    prior: Option<&SurfacePrior<'_>>,
) -> (Vec<Vec3>, Vec<Round>) {
    let n = rest.len();
    let adj = Adjacency::new(n, triangles);
    let mut d = vec![Vec3::ZERO; n];
    // Each vertex's last leaf in the scan's tree: a vertex moves little between rounds, so its
    // next nearest-point search starts there (same answers, a fraction of the descent).
    let mut hints = vec![limbrig_geometry::KdTree::NO_HINT; n];
    let mut rounds = Vec::new();
    let beta = settings.point_weight;
    let eps = 1e-4f32;
    for step in &settings.schedule {
        let lambda = step.smoothness;
        let max_d = step.max_distance_mm * 1e-3;
        for _ in 0..step.rounds {
            let t0 = std::time::Instant::now();
            let x: Vec<Vec3> = rest.iter().zip(&d).map(|(a, b)| *a + *b).collect();
            let normals = vertex_normals(&x, triangles);
            // Per vertex: data block and right-hand side.
            let data: Vec<(Mat3, Vec3, f32)> = x
                .par_iter()
                .zip(normals.par_iter())
                .zip(hints.par_iter_mut())
                .enumerate()
                .map_init(Vec::new, |scratch, (i, ((&p, &nrm), hint))| {
                    let w = data_weight[i];
                    if w <= 0.0 || cap[i] {
                        return (Mat3::ZERO, Vec3::ZERO, f32::NAN);
                    }
                    let t = if settings.neighbours <= 1 {
                        let (t, next) = scan.nearest_compatible_hinted(
                            p,
                            nrm,
                            max_d,
                            settings.min_normal_cos,
                            *hint,
                        );
                        *hint = next;
                        t
                    } else {
                        scan.target(
                            p,
                            nrm,
                            max_d,
                            settings.min_normal_cos,
                            settings.neighbours,
                            scratch,
                        )
                    };
                    let pw = prior.map_or(0.0, |pr| pr.weight[i]);
                    let t = t.filter(|t| pw <= 0.0 || t.point.distance(p) <= PRIOR_GATE_M);
                    let Some(t) = t else {
                        let Some(pr) = prior.filter(|_| pw > 0.0) else {
                            return (Mat3::ZERO, Vec3::ZERO, f32::NAN);
                        };
                        let q = crate::prior::target(&pr.cone, pr.elbow.as_ref(), p);
                        let m = (Mat3::from_cols(nrm * nrm.x, nrm * nrm.y, nrm * nrm.z)
                            + Mat3::IDENTITY * beta)
                            * (w * pw);
                        return (m, m * (q - rest[i]), f32::NAN);
                    };
                    let nn = t.normal;
                    let r = nn.dot(p - t.point);
                    // A smooth down-weighting of far residuals within the gate.
                    let g = 1.0 / (1.0 + (r / (0.5 * max_d)).powi(2));
                    let m = (Mat3::from_cols(nn * nn.x, nn * nn.y, nn * nn.z)
                        + Mat3::IDENTITY * beta)
                        * (w * g);
                    (m, m * (t.point - rest[i]), r)
                })
                .collect();
            let matched: Vec<f32> = data.iter().map(|e| e.2).filter(|r| r.is_finite()).collect();
            let rms = if matched.is_empty() {
                0.0
            } else {
                (matched.iter().map(|r| r * r).sum::<f32>() / matched.len() as f32).sqrt()
            };
            rounds.push(Round {
                smoothness: lambda,
                max_distance_mm: step.max_distance_mm,
                matched: matched.len(),
                rms_mm: rms * 1e3,
            });
            let t1 = t0.elapsed();
            let mut data = data;
            if settings.reverse_stride > 0 {
                add_reverse(
                    &mut data,
                    &x,
                    &normals,
                    rest,
                    data_weight,
                    cap,
                    scan,
                    max_d,
                    settings,
                );
            }
            let t2 = t0.elapsed();
            solve_cg(&data, &adj, lambda, eps, &mut d, settings.cg_iterations);
            tracing::debug!(
                "round: forward {:?} reverse {:?} solve {:?}",
                t1,
                t2 - t1,
                t0.elapsed() - t2
            );
            if let Some(plane) = cap_plane {
                for i in 0..n {
                    if cap[i] {
                        d[i] = plane.project(rest[i] + d[i]) - rest[i];
                    }
                }
            }
        }
    }
    let out = rest.iter().zip(&d).map(|(a, b)| *a + *b).collect();
    (out, rounds)
}

/// Add the scan-to-model terms: every `reverse_stride`-th scan point finds its nearest model
/// vertex (within the gate, normal-compatible); each vertex gets the mean of the planes that
/// chose it, with its weight-map weight.
fn add_reverse(
    data: &mut [(Mat3, Vec3, f32)],
    x: &[Vec3],
    normals: &[Vec3],
    rest: &[Vec3],
    data_weight: &[f32],
    cap: &[bool],
    scan: &ScanIndex,
    max_d: f32,
    settings: &SurfaceSettings,
) {
    let Ok(tree) = limbrig_geometry::KdTree::build(x) else {
        return;
    };
    let pts = scan.points();
    let nrm = scan.normals();
    let picks: Vec<(u32, u32)> = (0..pts.len())
        .into_par_iter()
        .step_by(settings.reverse_stride)
        .filter_map(|i| {
            let nb = tree.nearest_within(pts[i], max_d)?;
            let v = nb.index as usize;
            (normals[v].dot(nrm[i]) >= settings.min_normal_cos && !cap[v])
                .then_some((nb.index, i as u32))
        })
        .collect();
    let mut acc: Vec<(Vec3, Vec3, u32)> = vec![(Vec3::ZERO, Vec3::ZERO, 0); x.len()];
    for (v, i) in picks {
        let e = &mut acc[v as usize];
        e.0 += pts[i as usize];
        e.1 += nrm[i as usize];
        e.2 += 1;
    }
    let beta = settings.point_weight;
    for (v, (sp, sn, c)) in acc.into_iter().enumerate() {
        if c == 0 || data_weight[v] <= 0.0 {
            continue;
        }
        let q = sp / c as f32;
        let nn = sn.normalize_or_zero();
        if nn == Vec3::ZERO {
            continue;
        }
        let r = nn.dot(x[v] - q);
        let g = 1.0 / (1.0 + (r / (0.5 * max_d)).powi(2));
        let m = (Mat3::from_cols(nn * nn.x, nn * nn.y, nn * nn.z) + Mat3::IDENTITY * beta)
            * (data_weight[v] * g);
        data[v].0 += m;
        data[v].1 += m * (q - rest[v]);
    }
}

/// Solve `(B + lambda L + eps I) d = rhs` by preconditioned conjugate gradients from `d`.
fn solve_cg(
    data: &[(Mat3, Vec3, f32)],
    adj: &Adjacency,
    lambda: f32,
    eps: f32,
    d: &mut [Vec3],
    iterations: usize,
) {
    let n = d.len();
    let apply = |x: &[Vec3], y: &mut [Vec3]| {
        y.par_iter_mut().enumerate().for_each(|(i, yi)| {
            let nb = adj.of(i);
            let mut lap = x[i] * nb.len() as f32;
            for &j in nb {
                lap -= x[j as usize];
            }
            *yi = data[i].0 * x[i] + lap * lambda + x[i] * eps;
        });
    };
    let precond: Vec<Mat3> = (0..n)
        .into_par_iter()
        .map(|i| {
            let m = data[i].0 + Mat3::IDENTITY * (lambda * adj.of(i).len() as f32 + eps);
            if m.determinant().abs() > 1e-20 {
                m.inverse()
            } else {
                Mat3::IDENTITY
            }
        })
        .collect();
    let mut r = vec![Vec3::ZERO; n];
    apply(d, &mut r);
    r.par_iter_mut()
        .zip(data.par_iter())
        .for_each(|(ri, di)| *ri = di.1 - *ri);
    let mut z: Vec<Vec3> = r.iter().zip(&precond).map(|(ri, m)| *m * *ri).collect();
    let mut p = z.clone();
    let dot = |a: &[Vec3], b: &[Vec3]| -> f64 {
        a.par_iter()
            .zip(b.par_iter())
            .map(|(x, y)| f64::from(x.dot(*y)))
            .sum()
    };
    let mut rz = dot(&r, &z);
    let r0 = dot(&r, &r).sqrt();
    if r0 == 0.0 {
        return;
    }
    let mut ap = vec![Vec3::ZERO; n];
    // Each iteration in three passes over the vertices (the operator with p.Ap; d, r, z with
    // r.r and r.z; p), not eight: the solve is memory-bound.
    for _ in 0..iterations {
        let pap: f64 = ap
            .par_iter_mut()
            .enumerate()
            .map(|(i, yi)| {
                let nb = adj.of(i);
                let pi = p[i];
                let mut lap = pi * nb.len() as f32;
                for &j in nb {
                    lap -= p[j as usize];
                }
                *yi = data[i].0 * pi + lap * lambda + pi * eps;
                f64::from(pi.dot(*yi))
            })
            .sum();
        if pap <= 0.0 {
            break;
        }
        let alpha = (rz / pap) as f32;
        let (rr, rz_new) = d
            .par_iter_mut()
            .zip(r.par_iter_mut())
            .zip(z.par_iter_mut())
            .zip(p.par_iter().zip(ap.par_iter()).zip(precond.par_iter()))
            .map(|(((di, ri), zi), ((pi, api), m))| {
                *di += *pi * alpha;
                *ri -= *api * alpha;
                *zi = *m * *ri;
                (f64::from(ri.dot(*ri)), f64::from(ri.dot(*zi)))
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        if rr.sqrt() < 1e-6 * r0 {
            break;
        }
        let b = (rz_new / rz) as f32;
        rz = rz_new;
        p.par_iter_mut()
            .zip(z.par_iter())
            .for_each(|(pi, zi)| *pi = *zi + *pi * b);
    }
}

/// Remove self-intersections by local smoothing: the vertices of intersecting triangles and
/// `rings` rings around them are relaxed toward their neighbours' mean (a few passes), until no
/// pair is left or `max_rounds` rounds have run. Returns the pairs left. The crease inside a
/// flexed elbow is where linear blend skinning folds the template into itself; this relaxes
/// only there. Vertices marked `fixed` (the cap, held on its plane) do not move.
pub fn untangle(
    positions: &mut [Vec3],
    triangles: &[[u32; 3]],
    fixed: &[bool],
    rings: usize,
    max_rounds: usize,
) -> usize {
    let mut adj: Option<Adjacency> = None;
    let mut left = 0;
    for round in 0..=max_rounds {
        let pairs = crate::check::self_intersecting_pairs(positions, triangles);
        left = pairs.len();
        if left == 0 || round == max_rounds {
            break;
        }
        let adj = adj.get_or_insert_with(|| Adjacency::new(positions.len(), triangles));
        let mark = adj.rings(&pair_vertices(&pairs, triangles), rings + round);
        let moving: Vec<usize> = (0..positions.len())
            .filter(|&v| mark[v].is_some() && !fixed.get(v).copied().unwrap_or(false))
            .collect();
        for _ in 0..4 {
            let new: Vec<Vec3> = moving
                .iter()
                .map(|&v| {
                    let nb = adj.of(v);
                    let mean = nb.iter().map(|&u| positions[u as usize]).sum::<Vec3>()
                        / nb.len().max(1) as f32;
                    0.5 * (positions[v] + mean)
                })
                .collect();
            for (&v, p) in moving.iter().zip(new) {
                positions[v] = p;
            }
        }
    }
    left
}

/// The paper's baseline: each vertex moves toward the scan's nearest local surface by its
/// weight (nearest-surface shrinkwrap with a weight map). Vertices with no scan point within
/// `max_distance` stay.
#[must_use]
pub fn shrinkwrap(
    positions: &[Vec3],
    weight: &[f32],
    scan: &ScanIndex,
    max_distance: f32,
) -> Vec<Vec3> {
    positions
        .par_iter()
        .zip(weight.par_iter())
        .map_init(Vec::new, |scratch, (&p, &w)| {
            // Blender's nearest-surface mode ignores normals: any direction qualifies.
            let mut best = None;
            for n in [Vec3::X, -Vec3::X] {
                if let Some(t) = scan.target(p, n, max_distance, -1.0, 6, scratch) {
                    best = Some(t);
                    break;
                }
            }
            match best {
                Some(t) => {
                    let proj = p - t.normal * t.normal.dot(p - t.point);
                    p + (proj - p) * w
                }
                None => p,
            }
        })
        .collect()
}
