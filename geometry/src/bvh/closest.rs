//! Closest-point queries: the nearest point of the mesh to a query point, with its triangle,
//! barycentric coordinates and the feature (face, edge or vertex) it lies on.

use glam::{Vec3, Vec4};

use super::Bvh;
use super::wide::EMPTY;

/// Which part of a triangle a closest point lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    /// The interior of the face.
    Face,
    /// Edge `i` runs from corner `i` to corner `(i + 1) % 3`.
    Edge(u8),
    /// Corner `i`.
    Vertex(u8),
}

/// The answer to a closest-point query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestPoint {
    /// The closest point on the mesh, metres.
    pub point: Vec3,
    /// Original index of the triangle it lies on.
    pub triangle: u32,
    /// Barycentric weights of the triangle's three corners (sum to 1).
    pub barycentric: [f32; 3],
    /// Squared distance from the query, square metres.
    pub distance_squared: f32,
    /// The feature of the triangle the point lies on.
    pub feature: Feature,
}

impl ClosestPoint {
    /// Distance from the query, metres.
    #[must_use]
    pub fn distance(&self) -> f32 {
        self.distance_squared.sqrt()
    }
}

/// The point of triangle `abc` closest to `p`: (point, barycentric weights, feature).
///
/// Voronoi-region classification (Ericson, *Real-Time Collision Detection*, 5.1.5): the
/// sign tests pick the corner, edge or face region of `p`, so the feature is exact.
#[must_use]
#[inline]
pub fn closest_on_triangle(p: Vec3, [a, b, c]: [Vec3; 3]) -> (Vec3, [f32; 3], Feature) {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0], Feature::Vertex(0));
    }
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0], Feature::Vertex(1));
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + ab * v, [1.0 - v, v, 0.0], Feature::Edge(0));
    }
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0], Feature::Vertex(2));
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + ac * w, [1.0 - w, 0.0, w], Feature::Edge(2));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + (c - b) * w, [0.0, 1.0 - w, w], Feature::Edge(1));
    }
    let denom = va + vb + vc;
    if denom.abs() <= f32::MIN_POSITIVE {
        // Degenerate (zero-area) triangle whose tests all failed: fall back to its corners.
        let da = ap.length_squared();
        let db = bp.length_squared();
        let dc = cp.length_squared();
        return if da <= db && da <= dc {
            (a, [1.0, 0.0, 0.0], Feature::Vertex(0))
        } else if db <= dc {
            (b, [0.0, 1.0, 0.0], Feature::Vertex(1))
        } else {
            (c, [0.0, 0.0, 1.0], Feature::Vertex(2))
        };
    }
    let inv = 1.0 / denom;
    let v = vb * inv;
    let w = vc * inv;
    (a + ab * v + ac * w, [1.0 - v - w, v, w], Feature::Face)
}

impl Bvh {
    /// The closest point of the mesh to `q` (`None` for an empty mesh).
    #[must_use]
    pub fn closest_point(&self, q: Vec3) -> Option<ClosestPoint> {
        self.closest_point_within(q, f32::INFINITY)
    }

    /// The closest point of the mesh to `q` if it is within `max_distance` metres.
    ///
    /// A finite bound prunes the search and makes far queries cheap.
    #[must_use]
    pub fn closest_point_within(&self, q: Vec3, max_distance: f32) -> Option<ClosestPoint> {
        let mut stack = Vec::with_capacity(64);
        self.closest_seeded(q, max_distance * max_distance, None, &mut stack)
            .map(|(_, c)| c)
    }

    /// The search behind every closest-point query: the nearest triangle to `q` within squared
    /// distance `bound`, returned with its leaf slot.
    ///
    /// `seed` is a leaf slot to try first (a neighbouring query's answer): its exact distance to
    /// `q` bounds the answer from above, so the traversal starts with that bound and drops far
    /// children as soon as it meets them. The gain depends on query density: on the peer inputs
    /// (queries ~2 mm apart over 0.5 mm triangles) it saves ~5 % of node visits; queries denser
    /// than the triangles (many points per triangle) gain more. The answer's distance is the same with or without a seed (it is the
    /// minimum over all triangles either way); only which of several equally near triangles is
    /// reported may differ.
    ///
    /// `stack` is the traversal stack, reused between queries: a fixed array zeroed per query
    /// (3.5 KB) cost more instructions than the search itself on 0.5-1 mm scan points.
    fn closest_seeded(
        &self,
        q: Vec3,
        bound: f32,
        seed: Option<u32>,
        stack: &mut Vec<(u32, u32, f32)>,
    ) -> Option<(u32, ClosestPoint)> {
        if self.tris.is_empty() || !q.is_finite() || bound.is_nan() {
            return None;
        }
        let mut best = bound;
        let mut found: Option<(usize, Vec3, [f32; 3], Feature)> = None;
        if let Some(s) = seed.map(|s| s as usize).filter(|&s| s < self.tris.len()) {
            let (p, bary, feature) = closest_on_triangle(q, self.tris[s]);
            let d2 = (p - q).length_squared();
            if d2 <= best {
                best = d2;
                found = Some((s, p, bary, feature));
            }
        }
        let root_d = self.nodes[0].distance_squared(q);
        if root_d > best || self.wide.is_empty() {
            return found.map(|f| self.answer(f, best));
        }
        let (qx, qy, qz) = (Vec4::splat(q.x), Vec4::splat(q.y), Vec4::splat(q.z));
        // (first, count, squared box distance): a wide node when count == 0, else a leaf.
        stack.clear();
        stack.push((0, 0, root_d));
        while let Some((first, count, d)) = stack.pop() {
            if d > best {
                continue;
            }
            if count > 0 {
                let first = first as usize;
                for s in first..first + count as usize {
                    let (p, bary, feature) = closest_on_triangle(q, self.tris[s]);
                    let d2 = (p - q).length_squared();
                    if d2 < best || (found.is_none() && d2 <= best) {
                        best = d2;
                        found = Some((s, p, bary, feature));
                    }
                }
                continue;
            }
            let node = &self.wide[first as usize];
            let dist = node.distances_squared(qx, qy, qz);
            // Push the surviving lanes farthest first, so the nearest is searched first.
            let mut lanes = [(0.0f32, 0usize); 4];
            let mut n = 0;
            for (lane, &dl) in dist.iter().enumerate() {
                if node.count[lane] != EMPTY && dl <= best {
                    // Insertion sort, descending by distance.
                    let mut k = n;
                    while k > 0 && lanes[k - 1].0 < dl {
                        lanes[k] = lanes[k - 1];
                        k -= 1;
                    }
                    lanes[k] = (dl, lane);
                    n += 1;
                }
            }
            for &(dl, lane) in &lanes[..n] {
                stack.push((node.first[lane], node.count[lane], dl));
            }
        }
        found.map(|f| self.answer(f, best))
    }

    /// Package a search result found at leaf slot `s`.
    #[inline]
    fn answer(
        &self,
        (s, point, barycentric, feature): (usize, Vec3, [f32; 3], Feature),
        distance_squared: f32,
    ) -> (u32, ClosestPoint) {
        (
            s as u32,
            ClosestPoint {
                point,
                triangle: self.ids[s],
                barycentric,
                distance_squared,
                feature,
            },
        )
    }

    /// Closest points for many queries, in query order.
    ///
    /// Queries are answered in Morton order, in parallel on the current rayon pool, in chunks
    /// of 512; within a chunk each query is seeded with the previous query's
    /// triangle (see [`Bvh::closest_point`] for the answer; distances are identical to it).
    #[must_use]
    pub fn closest_points(&self, queries: &[Vec3]) -> Vec<Option<ClosestPoint>> {
        self.batch(queries, |_, c| c)
    }

    /// Answer every query in Morton order with warm starts, map each answer with `f(query,
    /// answer)`, and return the results in query order.
    pub(crate) fn batch<T, F>(&self, queries: &[Vec3], f: F) -> Vec<Option<T>>
    where
        T: Send + Clone,
        F: Fn(Vec3, ClosestPoint) -> T + Sync,
    {
        use rayon::prelude::*;
        let order = crate::kdtree::morton_order(queries);
        let mut answers: Vec<Option<T>> = vec![None; order.len()];
        answers
            .par_chunks_mut(BATCH_CHUNK)
            .zip(order.par_chunks(BATCH_CHUNK))
            .for_each(|(out, idx)| {
                let mut seed = None;
                let mut stack = Vec::with_capacity(64);
                for (o, &i) in out.iter_mut().zip(idx) {
                    let q = queries[i as usize];
                    let hit = self.closest_seeded(q, f32::INFINITY, seed, &mut stack);
                    if let Some((s, _)) = hit {
                        seed = Some(s);
                    }
                    *o = hit.map(|(_, c)| f(q, c));
                }
            });
        let mut out = vec![None; queries.len()];
        for (&i, a) in order.iter().zip(answers) {
            out[i as usize] = a;
        }
        out
    }
}

/// Queries per parallel work item in [`Bvh::closest_points`]: each item starts cold and then
/// warm-starts every query from its Morton predecessor.
const BATCH_CHUNK: usize = 512;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::tests::random_mesh;
    use crate::synthetic::SplitMix64;
    use crate::{TriangleMesh, synthetic};

    fn brute(mesh: &TriangleMesh, q: Vec3) -> (f32, usize) {
        (0..mesh.triangle_count())
            .map(|t| {
                let (p, _, _) = closest_on_triangle(q, mesh.triangle(t));
                ((p - q).length_squared(), t)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap()
    }

    #[test]
    fn closest_points_equal_brute_force_on_random_meshes() {
        let mut rng = SplitMix64::new(99);
        for seed in 0..4 {
            let mesh = random_mesh(1500 + 700 * seed as usize, seed);
            let bvh = Bvh::build(&mesh).unwrap();
            for _ in 0..300 {
                let q = Vec3::new(
                    rng.range(-0.3, 1.3) as f32,
                    rng.range(-0.3, 1.3) as f32,
                    rng.range(-0.3, 1.3) as f32,
                );
                let got = bvh.closest_point(q).unwrap();
                let (d2, t) = brute(&mesh, q);
                assert_eq!(got.distance_squared, d2, "query {q}");
                // Ties between triangles may pick either; the distance must be the same.
                if got.triangle as usize != t {
                    let (p, _, _) = closest_on_triangle(q, mesh.triangle(got.triangle as usize));
                    assert_eq!((p - q).length_squared(), d2);
                }
                // Barycentrics reproduce the point on the reported triangle.
                let [a, b, c] = mesh.triangle(got.triangle as usize);
                let [u, v, w] = got.barycentric;
                assert!((a * u + b * v + c * w - got.point).length() < 1e-5);
                assert!((u + v + w - 1.0).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn warm_started_batch_equals_brute_force() {
        // Dense queries near the surface (the warm start's case) and scattered far ones, with
        // non-finite queries mixed in; more than one chunk so chunk boundaries are crossed.
        let mesh = random_mesh(4000, 21);
        let bvh = Bvh::build(&mesh).unwrap();
        let mut rng = SplitMix64::new(7);
        let mut qs: Vec<Vec3> = (0..1500)
            .map(|i| {
                let [a, b, c] = mesh.triangle(i % mesh.triangle_count());
                let (u, v) = (rng.uniform() as f32, rng.uniform() as f32);
                let (u, v) = if u + v > 1.0 {
                    (1.0 - u, 1.0 - v)
                } else {
                    (u, v)
                };
                let jitter = Vec3::new(
                    rng.range(-0.01, 0.01) as f32,
                    rng.range(-0.01, 0.01) as f32,
                    rng.range(-0.01, 0.01) as f32,
                );
                a + (b - a) * u + (c - a) * v + jitter
            })
            .collect();
        qs.extend((0..300).map(|_| {
            Vec3::new(
                rng.range(-2.0, 3.0) as f32,
                rng.range(-2.0, 3.0) as f32,
                rng.range(-2.0, 3.0) as f32,
            )
        }));
        qs[17] = Vec3::NAN;
        qs[900] = Vec3::new(f32::INFINITY, 0.0, 0.0);
        let batch = bvh.closest_points(&qs);
        assert_eq!(batch.len(), qs.len());
        for (i, (q, got)) in qs.iter().zip(&batch).enumerate() {
            if !q.is_finite() {
                assert!(got.is_none(), "query {i}");
                continue;
            }
            let got = got.unwrap();
            let (d2, _) = brute(&mesh, *q);
            assert_eq!(got.distance_squared, d2, "query {i} at {q}");
            let (p, _, _) = closest_on_triangle(*q, mesh.triangle(got.triangle as usize));
            assert_eq!(
                (p - *q).length_squared(),
                d2,
                "query {i}: reported triangle"
            );
            assert_eq!(got.point, p);
        }
        assert!(bvh.closest_points(&[]).is_empty());
    }

    #[test]
    fn sphere_closest_points_lie_on_the_sphere() {
        let (v, t) = synthetic::uv_sphere(Vec3::ZERO, 1.0, 64, 128);
        let mesh = TriangleMesh::new(v, t).unwrap();
        let bvh = Bvh::build(&mesh).unwrap();
        let (dirs, _) = synthetic::sphere(500, Vec3::ZERO, 1.0, 3);
        for (i, d) in dirs.iter().enumerate() {
            let q = *d * (0.5 + i as f32 / 500.0);
            let c = bvh.closest_point(q).unwrap();
            // The faceted sphere is within sagitta (~1.2e-3) of the true one.
            assert!((c.point.length() - 1.0).abs() < 2e-3);
            assert!((c.distance() - (1.0 - q.length()).abs()).abs() < 2e-3);
        }
    }

    #[test]
    fn bounded_query_respects_its_bound() {
        let mesh = random_mesh(500, 11);
        let bvh = Bvh::build(&mesh).unwrap();
        let q = Vec3::splat(5.0);
        let full = bvh.closest_point(q).unwrap();
        assert!(
            bvh.closest_point_within(q, full.distance() * 0.99)
                .is_none()
        );
        let near = bvh.closest_point_within(q, full.distance() * 1.01).unwrap();
        assert_eq!(near.distance_squared, full.distance_squared);
        assert!(bvh.closest_point(Vec3::NAN).is_none());
    }

    #[test]
    fn features_are_classified() {
        let tri = [Vec3::ZERO, Vec3::X, Vec3::Y];
        assert_eq!(
            closest_on_triangle(Vec3::new(-1.0, -1.0, 0.0), tri).2,
            Feature::Vertex(0)
        );
        assert_eq!(
            closest_on_triangle(Vec3::new(0.5, -1.0, 0.3), tri).2,
            Feature::Edge(0)
        );
        assert_eq!(
            closest_on_triangle(Vec3::new(1.0, 1.0, 0.0), tri).2,
            Feature::Edge(1)
        );
        assert_eq!(
            closest_on_triangle(Vec3::new(-1.0, 0.5, 0.0), tri).2,
            Feature::Edge(2)
        );
        let (p, b, f) = closest_on_triangle(Vec3::new(0.25, 0.25, 2.0), tri);
        assert_eq!(f, Feature::Face);
        assert!((p - Vec3::new(0.25, 0.25, 0.0)).length() < 1e-6);
        assert!((b[0] - 0.5).abs() < 1e-6);
    }
}
