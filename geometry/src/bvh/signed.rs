//! Signed distance to a closed mesh, signed by angle-weighted pseudo-normals.
//!
//! Bærentzen and Aanæs (2005) show that for a closed, consistently oriented mesh, the sign of
//! `(q - c) . n` is the inside/outside sign of `q` when `c` is the closest point and `n` is the
//! pseudo-normal of the feature `c` lies on: the face normal inside a face, the sum of the two
//! face normals on an edge, and the angle-weighted sum of incident face normals at a vertex.
//! Negative distances are inside.

use glam::{DVec3, Vec3};

use super::closest::Feature;
use super::{Bvh, BvhError, ClosestPoint};
use crate::mesh::TriangleMesh;

/// Errors from preparing a mesh for signed distance.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SignedDistanceError {
    /// The tree could not be built.
    #[error(transparent)]
    Bvh(#[from] BvhError),
    /// An edge is used by one triangle only: the mesh has a hole, so inside is undefined.
    #[error(
        "edge ({0}, {1}) is on a boundary: signed distance needs a closed mesh; \
         fill the holes (or use unsigned closest-point distance)"
    )]
    OpenEdge(u32, u32),
    /// An edge is used by more than two triangles, or twice in the same direction.
    #[error(
        "edge ({0}, {1}) is non-manifold or inconsistently oriented: signed distance needs \
         every edge shared by exactly two triangles with opposite directions; repair the mesh"
    )]
    BadEdge(u32, u32),
    /// The mesh has no triangles.
    #[error("the mesh has no triangles; signed distance needs a closed surface")]
    Empty,
}

/// A closed mesh prepared for signed-distance queries.
#[derive(Debug, Clone)]
pub struct SignedDistance {
    bvh: Bvh,
    /// Per original triangle: its vertex indices.
    triangles: Vec<[u32; 3]>,
    /// Per original triangle: unit face normal.
    face_normals: Vec<Vec3>,
    /// Per original triangle: pseudo-normal of edges 0 (v0v1), 1 (v1v2), 2 (v2v0).
    edge_normals: Vec<[Vec3; 3]>,
    /// Per vertex: angle-weighted pseudo-normal.
    vertex_normals: Vec<Vec3>,
}

/// A signed-distance answer: the closest point and the signed distance (negative inside).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignedPoint {
    /// The closest point on the surface.
    pub closest: ClosestPoint,
    /// Signed distance, metres (negative inside).
    pub distance: f32,
}

impl SignedDistance {
    /// Prepare a closed, consistently oriented mesh (builds its BVH and pseudo-normals).
    ///
    /// # Errors
    /// [`SignedDistanceError::OpenEdge`], [`SignedDistanceError::BadEdge`],
    /// [`SignedDistanceError::Empty`], [`SignedDistanceError::Bvh`].
    pub fn new(mesh: &TriangleMesh) -> Result<Self, SignedDistanceError> {
        if mesh.triangle_count() == 0 {
            return Err(SignedDistanceError::Empty);
        }
        // The tree and the pseudo-normals are independent: build them side by side.
        let (bvh, normals) = rayon::join(|| Bvh::build(mesh), || Self::pseudo_normals(mesh));
        let bvh = bvh?;
        let (triangles, face_normals, edge_normals, vertex_normals) = normals?;
        Ok(Self {
            bvh,
            triangles,
            face_normals,
            edge_normals,
            vertex_normals,
        })
    }

    /// Face, edge and vertex pseudo-normals of a closed, consistently oriented mesh.
    #[allow(clippy::type_complexity)]
    fn pseudo_normals(
        mesh: &TriangleMesh,
    ) -> Result<(Vec<[u32; 3]>, Vec<Vec3>, Vec<[Vec3; 3]>, Vec<Vec3>), SignedDistanceError> {
        let triangles = mesh.triangles().to_vec();
        let verts = mesh.vertices();
        let mut face_normals = Vec::with_capacity(triangles.len());
        let mut vertex_acc = vec![DVec3::ZERO; verts.len()];
        // Every directed edge as (undirected key, corner slot 3 t + k); sorted, each closed,
        // consistently oriented edge is a run of exactly two opposite halves. (Sorting is ~10x
        // cheaper than hashing the 3 t directed edges of a large mesh.)
        let mut halves: Vec<(u64, u32)> = Vec::with_capacity(triangles.len() * 3);
        for (t, tri) in triangles.iter().enumerate() {
            let p = tri.map(|i| verts[i as usize].as_dvec3());
            let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
            face_normals.push(n.as_vec3());
            for k in 0..3 {
                let e1 = (p[(k + 1) % 3] - p[k]).normalize_or_zero();
                let e2 = (p[(k + 2) % 3] - p[k]).normalize_or_zero();
                let angle = e1.dot(e2).clamp(-1.0, 1.0).acos();
                vertex_acc[tri[k] as usize] += n * angle;
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                halves.push((
                    (u64::from(a.min(b)) << 32) | u64::from(a.max(b)),
                    (3 * t + k) as u32,
                ));
            }
        }
        {
            use rayon::slice::ParallelSliceMut as _;
            halves.par_sort_unstable();
        }
        let ends = |slot: u32| {
            let (t, k) = (slot as usize / 3, slot as usize % 3);
            (triangles[t][k], triangles[t][(k + 1) % 3])
        };
        let split = |key: u64| ((key >> 32) as u32, key as u32);
        let mut edge_normals = vec![[Vec3::ZERO; 3]; triangles.len()];
        let mut open = None;
        let mut i = 0;
        while i < halves.len() {
            let key = halves[i].0;
            let mut j = i + 1;
            while j < halves.len() && halves[j].0 == key {
                j += 1;
            }
            let (lo, hi) = split(key);
            let run = &halves[i..j];
            if lo == hi {
                // A repeated index (degenerate triangle): the edge is its own opposite.
                for &(_, slot) in run {
                    let t = slot as usize / 3;
                    edge_normals[t][slot as usize % 3] = face_normals[t] * 2.0;
                }
            } else if run.len() == 2 && ends(run[0].1) != ends(run[1].1) {
                let (s0, s1) = (run[0].1 as usize, run[1].1 as usize);
                let sum = face_normals[s0 / 3] + face_normals[s1 / 3];
                edge_normals[s0 / 3][s0 % 3] = sum;
                edge_normals[s1 / 3][s1 % 3] = sum;
            } else if run.len() == 1 {
                open.get_or_insert((lo, hi));
            } else {
                return Err(SignedDistanceError::BadEdge(lo, hi));
            }
            i = j;
        }
        if let Some((a, b)) = open {
            return Err(SignedDistanceError::OpenEdge(a, b));
        }
        let vertex_normals = vertex_acc
            .into_iter()
            .map(|n| n.normalize_or_zero().as_vec3())
            .collect();
        Ok((triangles, face_normals, edge_normals, vertex_normals))
    }

    /// The BVH (for unsigned closest points and ray casts on the same mesh).
    #[must_use]
    pub fn bvh(&self) -> &Bvh {
        &self.bvh
    }

    /// Signed distance from `q` to the surface, metres, negative inside (`None` for a
    /// non-finite query).
    #[must_use]
    pub fn signed_distance(&self, q: Vec3) -> Option<SignedPoint> {
        Some(self.sign(q, self.bvh.closest_point(q)?))
    }

    /// Signed distances for many queries, in query order (`None` for non-finite queries).
    ///
    /// Answered like [`Bvh::closest_points`]: in Morton order, in parallel, each query's
    /// search seeded with its predecessor's triangle. Distances equal [`Self::signed_distance`]'s;
    /// where several triangles are equally near, either may be reported, and each gives the
    /// right sign.
    #[must_use]
    pub fn signed_distances(&self, queries: &[Vec3]) -> Vec<Option<SignedPoint>> {
        self.bvh.batch(queries, |q, c| self.sign(q, c))
    }

    /// Sign the closest point `c` of query `q` by its feature's pseudo-normal.
    fn sign(&self, q: Vec3, c: ClosestPoint) -> SignedPoint {
        let t = c.triangle as usize;
        let n = match c.feature {
            Feature::Face => self.face_normals[t],
            Feature::Edge(k) => self.edge_normals[t][k as usize],
            Feature::Vertex(k) => self.vertex_normals[self.triangles[t][k as usize] as usize],
        };
        let d = c.distance();
        let side = (q - c.point).dot(n);
        SignedPoint {
            closest: c,
            distance: if side < 0.0 { -d } else { d },
        }
    }

    /// Whether `q` is strictly inside the closed surface.
    #[must_use]
    pub fn contains(&self, q: Vec3) -> bool {
        self.signed_distance(q).is_some_and(|s| s.distance < 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{self, SplitMix64};

    fn cube() -> TriangleMesh {
        let (v, t) = crate::synthetic::cuboid(Vec3::ZERO, Vec3::ONE);
        TriangleMesh::new(v, t).unwrap()
    }

    #[test]
    fn cube_sign_is_right_everywhere_including_near_edges_and_corners() {
        let sd = SignedDistance::new(&cube()).unwrap();
        let mut rng = SplitMix64::new(5);
        for _ in 0..20_000 {
            let q = Vec3::new(
                rng.range(-0.5, 1.5) as f32,
                rng.range(-0.5, 1.5) as f32,
                rng.range(-0.5, 1.5) as f32,
            );
            let inside = q.cmpgt(Vec3::ZERO).all() && q.cmplt(Vec3::ONE).all();
            // Exact distance to the unit cube.
            let d_out = (Vec3::ZERO - q).max(q - Vec3::ONE).max(Vec3::ZERO).length();
            let d_in = q.min(Vec3::ONE - q).min_element();
            let truth = if inside { -d_in } else { d_out };
            let got = sd.signed_distance(q).unwrap().distance;
            if truth.abs() > 1e-5 {
                assert_eq!(got < 0.0, inside, "q {q} got {got} truth {truth}");
            }
            assert!((got - truth).abs() < 1e-5, "q {q} got {got} truth {truth}");
        }
    }

    #[test]
    fn batch_signs_match_the_cube_truth_and_single_queries() {
        let sd = SignedDistance::new(&cube()).unwrap();
        let mut rng = SplitMix64::new(17);
        // Dense in a thin shell around the surface, so warm starts are exercised near edges
        // and corners where several triangles tie.
        let mut qs: Vec<Vec3> = (0..5000)
            .map(|_| {
                Vec3::new(
                    rng.range(-0.1, 1.1) as f32,
                    rng.range(-0.1, 1.1) as f32,
                    rng.range(-0.1, 1.1) as f32,
                )
            })
            .collect();
        qs[123] = Vec3::NAN;
        let batch = sd.signed_distances(&qs);
        for (q, got) in qs.iter().zip(&batch) {
            let Some(got) = got else {
                assert!(!q.is_finite());
                continue;
            };
            let single = sd.signed_distance(*q).unwrap();
            assert_eq!(
                got.closest.distance_squared,
                single.closest.distance_squared
            );
            let inside = q.cmpgt(Vec3::ZERO).all() && q.cmplt(Vec3::ONE).all();
            let d_out = (Vec3::ZERO - *q)
                .max(*q - Vec3::ONE)
                .max(Vec3::ZERO)
                .length();
            let d_in = q.min(Vec3::ONE - *q).min_element();
            let truth = if inside { -d_in } else { d_out };
            if truth.abs() > 1e-5 {
                assert_eq!(
                    got.distance < 0.0,
                    inside,
                    "q {q} got {} truth {truth}",
                    got.distance
                );
            }
            assert!((got.distance - truth).abs() < 1e-5);
        }
        assert!(batch[123].is_none());
    }

    #[test]
    fn sphere_sign_and_distance() {
        let (v, t) = synthetic::uv_sphere(Vec3::splat(0.2), 0.1, 48, 96);
        let sd = SignedDistance::new(&TriangleMesh::new(v, t).unwrap()).unwrap();
        let (dirs, _) = synthetic::sphere(2000, Vec3::ZERO, 1.0, 8);
        for (i, d) in dirs.iter().enumerate() {
            let r = 0.02 + 0.16 * (i as f32 / 2000.0);
            let q = Vec3::splat(0.2) + *d * r;
            let s = sd.signed_distance(q).unwrap();
            let truth = r - 0.1;
            if truth.abs() > 1e-3 {
                assert_eq!(s.distance < 0.0, truth < 0.0, "r {r}");
            }
            assert!((s.distance - truth).abs() < 1e-3);
        }
        assert!(sd.contains(Vec3::splat(0.2)));
        assert!(!sd.contains(Vec3::splat(0.5)));
    }

    #[test]
    fn open_or_inconsistent_meshes_are_rejected() {
        let c = cube();
        let (v, mut t) = c.clone().into_parts();
        t.pop();
        let open = TriangleMesh::new(v.clone(), t.clone()).unwrap();
        assert!(matches!(
            SignedDistance::new(&open),
            Err(SignedDistanceError::OpenEdge(..))
        ));
        let (_, mut t) = c.into_parts();
        t[0] = [0, 1, 2];
        let flipped = TriangleMesh::new(v, t).unwrap();
        assert!(matches!(
            SignedDistance::new(&flipped),
            Err(SignedDistanceError::BadEdge(..))
        ));
    }
}
