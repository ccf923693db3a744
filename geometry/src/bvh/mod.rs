//! A bounding volume hierarchy over a [`TriangleMesh`]: closest point, signed distance, ray casts.
//!
//! Split by phase, like parry: [`build`] makes the tree (Morton splits, then binned SAH),
//! [`closest`] answers closest-point queries, [`ray`] first-hit and any-hit ray casts, and
//! [`signed`] signs distances with angle-weighted pseudo-normals (exact for closed meshes).
//! Closest-point queries walk a 4-wide copy of the tree (`wide`, lane-wise box tests).
//!
//! The tree keeps its own copy of the triangles, reordered to leaf order, so queries touch
//! contiguous memory and the tree does not borrow the mesh. Triangle ids in answers are the
//! mesh's original indices.

pub mod build;
pub mod closest;
pub mod ray;
pub mod signed;
mod wide;

use glam::Vec3;

use crate::aabb::Aabb;
use crate::mesh::TriangleMesh;

pub use closest::{ClosestPoint, Feature};
pub use ray::{Ray, RayHit};
pub use signed::{SignedDistance, SignedDistanceError};

/// Errors from building a BVH.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BvhError {
    /// More triangles than a `u32` index can address.
    #[error("{0} triangles is more than the BVH supports (u32::MAX); split the mesh")]
    TooManyTriangles(usize),
}

/// One tree node, 32 bytes. A leaf holds `count > 0` triangles starting at slot `first`; an
/// interior node (`count == 0`) has its children at `first` and `first + 1`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Node {
    pub(crate) min: Vec3,
    pub(crate) count: u32,
    pub(crate) max: Vec3,
    pub(crate) first: u32,
}

impl Node {
    /// Squared distance from `p` to the node's box (zero inside).
    #[inline]
    pub(crate) fn distance_squared(&self, p: Vec3) -> f32 {
        let d = (self.min - p).max(p - self.max).max(Vec3::ZERO);
        d.length_squared()
    }
}

/// Deepest stack a traversal can need: the build limits depth to [`build::MAX_DEPTH`].
pub(crate) const STACK: usize = build::MAX_DEPTH + 2;

/// A BVH over a triangle mesh.
#[derive(Clone)]
pub struct Bvh {
    pub(crate) nodes: Vec<Node>,
    /// Triangle corners in leaf order.
    pub(crate) tris: Vec<[Vec3; 3]>,
    /// Original mesh triangle index of each slot.
    pub(crate) ids: Vec<u32>,
    /// The same tree collapsed to 4-wide nodes, for closest-point queries.
    pub(crate) wide: Vec<wide::Wide>,
}

impl std::fmt::Debug for Bvh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bvh")
            .field("nodes", &self.nodes.len())
            .field("triangles", &self.tris.len())
            .finish()
    }
}

impl Bvh {
    /// Build over all triangles of the mesh (Morton top, binned SAH bottom, at most 4 triangles
    /// per leaf).
    ///
    /// # Errors
    /// [`BvhError::TooManyTriangles`].
    pub fn build(mesh: &TriangleMesh) -> Result<Self, BvhError> {
        let n = mesh.triangle_count();
        if u32::try_from(n).is_err() {
            return Err(BvhError::TooManyTriangles(n));
        }
        let tris: Vec<[Vec3; 3]> = (0..n).map(|t| mesh.triangle(t)).collect();
        Ok(build::build(tris))
    }

    /// Number of triangles.
    #[must_use]
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// Number of nodes.
    #[must_use]
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the tree holds no triangles.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.tris.is_empty()
    }

    /// Box around the whole mesh (`None` when empty).
    #[must_use]
    pub fn bounds(&self) -> Option<Aabb> {
        let root = self.nodes.first()?;
        (!self.tris.is_empty()).then_some(Aabb {
            min: root.min,
            max: root.max,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::synthetic;

    pub(crate) fn random_mesh(n: usize, seed: u64) -> TriangleMesh {
        let (v, t) = synthetic::random_triangles(n, seed);
        TriangleMesh::new(v, t).unwrap()
    }

    #[test]
    fn every_triangle_is_in_exactly_one_leaf_inside_its_boxes() {
        let mesh = random_mesh(3000, 5);
        let bvh = Bvh::build(&mesh).unwrap();
        let mut seen = vec![0u32; mesh.triangle_count()];
        // Walk the tree checking boxes nest and contain their triangles.
        let mut stack = vec![(0usize, Aabb::EMPTY, true)];
        while let Some((i, parent, root)) = stack.pop() {
            let n = bvh.nodes[i];
            let b = Aabb {
                min: n.min,
                max: n.max,
            };
            if !root {
                assert!(parent.contains(b.min) && parent.contains(b.max));
            }
            if n.count > 0 {
                assert!(n.count <= build::MAX_LEAF as u32);
                for s in n.first..n.first + n.count {
                    let s = s as usize;
                    seen[bvh.ids[s] as usize] += 1;
                    assert_eq!(bvh.tris[s], mesh.triangle(bvh.ids[s] as usize));
                    for c in bvh.tris[s] {
                        assert!(b.contains(c));
                    }
                }
            } else {
                stack.push((n.first as usize, b, false));
                stack.push((n.first as usize + 1, b, false));
            }
        }
        assert!(seen.iter().all(|&c| c == 1));
    }

    #[test]
    fn duplicate_and_clustered_triangles_build_and_answer_exactly() {
        // Thousands of copies of one triangle (one Morton code, zero centroid extent) plus a
        // tiny far cluster and a random mesh: the build must terminate within its depth bound
        // and closest points must still equal brute force.
        let base = random_mesh(800, 21);
        let mut v = base.vertices().to_vec();
        let mut t = base.triangles().to_vec();
        let o = v.len() as u32;
        v.extend([
            Vec3::new(0.2, 0.3, 0.4),
            Vec3::new(0.25, 0.3, 0.4),
            Vec3::new(0.2, 0.35, 0.4),
        ]);
        t.extend(std::iter::repeat_n([o, o + 1, o + 2], 3000));
        let c = v.len() as u32;
        for i in 0..200 {
            let p = Vec3::new(5.0, 5.0, 5.0) + Vec3::splat(i as f32 * 1e-6);
            v.extend([p, p + Vec3::X * 1e-5, p + Vec3::Y * 1e-5]);
            t.push([c + 3 * i, c + 3 * i + 1, c + 3 * i + 2]);
        }
        let mesh = TriangleMesh::new(v, t).unwrap();
        let bvh = Bvh::build(&mesh).unwrap();
        let mut seen = vec![0u32; mesh.triangle_count()];
        let mut stack = vec![(0usize, 0usize)];
        while let Some((i, depth)) = stack.pop() {
            assert!(depth <= build::MAX_DEPTH);
            let n = bvh.nodes[i];
            if n.count > 0 {
                for s in n.first..n.first + n.count {
                    seen[bvh.ids[s as usize] as usize] += 1;
                }
            } else {
                stack.push((n.first as usize, depth + 1));
                stack.push((n.first as usize + 1, depth + 1));
            }
        }
        assert!(seen.iter().all(|&c| c == 1));
        let mut rng = crate::synthetic::SplitMix64::new(4);
        for _ in 0..200 {
            let q = Vec3::new(
                rng.range(-0.5, 6.0) as f32,
                rng.range(-0.5, 6.0) as f32,
                rng.range(-0.5, 6.0) as f32,
            );
            let want = (0..mesh.triangle_count())
                .map(|t| {
                    let (p, _, _) = closest::closest_on_triangle(q, mesh.triangle(t));
                    (p - q).length_squared()
                })
                .fold(f32::INFINITY, f32::min);
            assert_eq!(bvh.closest_point(q).unwrap().distance_squared, want);
        }
    }

    #[test]
    fn empty_mesh_builds_and_answers_nothing() {
        let mesh = TriangleMesh::new(vec![], vec![]).unwrap();
        let bvh = Bvh::build(&mesh).unwrap();
        assert!(bvh.is_empty());
        assert!(bvh.bounds().is_none());
        assert!(bvh.closest_point(Vec3::ZERO).is_none());
        assert!(
            bvh.ray_cast(&Ray::new(Vec3::ZERO, Vec3::X), f32::INFINITY)
                .is_none()
        );
    }
}
