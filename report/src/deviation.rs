//! 3D deviation: for every tester point (scan or true surface), the signed distance to the model
//! surface under [`crate::sign::SIGN_RULE`], with the closest triangle and its barycentric
//! weights (for regions and the per-vertex colour map).
//!
//! A closed model is signed by angle-weighted pseudo-normals (exact inside/outside,
//! `limbrig_geometry::SignedDistance`). A model with holes cannot say inside from outside; it is
//! then signed by the closest triangle's normal, as CloudCompare does, and the report says so.

use glam::Vec3;
use limbrig_geometry::{Bvh, SignedDistance, SignedDistanceError, TriangleMesh};
use serde::Serialize;

use crate::sign::SIGN_RULE;

/// Errors from preparing the model for deviation queries.
#[derive(Debug, thiserror::Error)]
pub enum DeviationError {
    /// The model has no triangles.
    #[error("the model has no triangles; check model.glb")]
    Empty,
    /// The tree could not be built.
    #[error("cannot index the model: {0}")]
    Bvh(#[from] limbrig_geometry::BvhError),
}

/// How deviations are signed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SignMethod {
    /// The model is closed: inside/outside by pseudo-normals (exact).
    PseudoNormal,
    /// The model has holes or bad edges: by the closest triangle's normal (CloudCompare's way).
    FaceNormal,
}

/// One tester point's deviation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointDeviation {
    /// Signed deviation, metres ([`SIGN_RULE`]).
    pub deviation_m: f32,
    /// The model triangle closest to the point.
    pub triangle: u32,
    /// Barycentric weights of the closest point on that triangle.
    pub barycentric: [f32; 3],
}

/// The model surface prepared for deviation queries.
#[derive(Debug, Clone)]
pub struct ModelSurface {
    signed: Option<SignedDistance>,
    bvh: Bvh,
    face_normals: Vec<Vec3>,
    /// How deviations are signed.
    pub sign_method: SignMethod,
    /// Vertices merged because they sat at the same position (a glTF exporter may split
    /// vertices along seams).
    pub welded_vertices: usize,
}

/// The mesh with vertices at bit-identical positions merged (same triangles, same order), and
/// how many were merged.
fn weld_exact(mesh: &TriangleMesh) -> (TriangleMesh, usize) {
    // Sorted by (position bits, index): each run of one position maps to its first index.
    // (Sorting in parallel is several times cheaper than hashing 800k positions.)
    use rayon::slice::ParallelSliceMut as _;
    let mut keyed: Vec<([u32; 3], u32)> = mesh
        .vertices()
        .iter()
        .enumerate()
        .map(|(i, v)| (v.to_array().map(f32::to_bits), i as u32))
        .collect();
    keyed.par_sort_unstable();
    let mut remap = vec![0u32; keyed.len()];
    let mut distinct = 0usize;
    let mut i = 0;
    while i < keyed.len() {
        let (key, first) = keyed[i];
        distinct += 1;
        while i < keyed.len() && keyed[i].0 == key {
            remap[keyed[i].1 as usize] = first;
            i += 1;
        }
    }
    let merged = mesh.vertex_count() - distinct;
    let tris = mesh
        .triangles()
        .iter()
        .map(|t| t.map(|i| remap[i as usize]))
        .collect();
    // Unused vertices stay in place (unreferenced), which the signed distance ignores.
    match TriangleMesh::new(mesh.vertices().to_vec(), tris) {
        Ok(m) => (m, merged),
        Err(_) => (mesh.clone(), 0),
    }
}

impl ModelSurface {
    /// Index the model: signed by pseudo-normals when it is closed (after merging duplicate
    /// vertices), else by face normals.
    ///
    /// # Errors
    /// [`DeviationError`] for an empty mesh.
    pub fn new(mesh: &TriangleMesh) -> Result<Self, DeviationError> {
        if mesh.triangle_count() == 0 {
            return Err(DeviationError::Empty);
        }
        let (welded, welded_vertices) = weld_exact(mesh);
        let signed = match SignedDistance::new(&welded) {
            Ok(s) => Some(s),
            Err(SignedDistanceError::Empty) => return Err(DeviationError::Empty),
            Err(SignedDistanceError::Bvh(e)) => return Err(e.into()),
            Err(SignedDistanceError::OpenEdge(..) | SignedDistanceError::BadEdge(..)) => None,
        };
        let bvh = match &signed {
            Some(s) => s.bvh().clone(),
            None => Bvh::build(mesh)?,
        };
        let face_normals = (0..mesh.triangle_count())
            .map(|t| {
                let [a, b, c] = mesh.triangle(t);
                (b - a).cross(c - a).normalize_or_zero()
            })
            .collect();
        Ok(Self {
            sign_method: if signed.is_some() {
                SignMethod::PseudoNormal
            } else {
                SignMethod::FaceNormal
            },
            signed,
            bvh,
            face_normals,
            welded_vertices,
        })
    }

    /// The model's BVH (ray casts, closest points).
    #[must_use]
    pub fn bvh(&self) -> &Bvh {
        &self.bvh
    }

    /// Deviations of `points`, in order (`None` for a non-finite point).
    #[must_use]
    pub fn deviations(&self, points: &[Vec3]) -> Vec<Option<PointDeviation>> {
        match &self.signed {
            Some(sd) => sd
                .signed_distances(points)
                .into_iter()
                .map(|s| {
                    s.map(|s| PointDeviation {
                        deviation_m: SIGN_RULE.from_signed_distance(s.distance),
                        triangle: s.closest.triangle,
                        barycentric: s.closest.barycentric,
                    })
                })
                .collect(),
            None => self
                .bvh
                .closest_points(points)
                .into_iter()
                .zip(points)
                .map(|(c, &q)| {
                    c.map(|c| {
                        let n = self.face_normals[c.triangle as usize];
                        let d = c.distance();
                        let signed = if (q - c.point).dot(n) < 0.0 { -d } else { d };
                        PointDeviation {
                            deviation_m: SIGN_RULE.from_signed_distance(signed),
                            triangle: c.triangle,
                            barycentric: c.barycentric,
                        }
                    })
                })
                .collect(),
        }
    }
}

/// Least weight a vertex must gather to carry a deviation in the colour map (a tenth of one
/// point's worth, spread by barycentric weights over the triangle's corners). A vertex with
/// less takes the mean of its neighbours when at least [`FILL_SHARE`] of them have a value, so a
/// model finer than the scan shows no speckle while the scan's holes stay grey.
pub const MIN_VERTEX_WEIGHT: f32 = 0.1;

/// Share of a vertex's neighbours that must have a value for it to take their mean.
pub const FILL_SHARE: f32 = 0.75;

/// Per model vertex: the barycentric-weighted mean deviation (metres) of the tester points whose
/// closest point lies on its triangles; NaN where fewer than [`MIN_VERTEX_WEIGHT`] gathered
/// (a hole in the scan).
#[must_use]
pub fn vertex_deviations(mesh: &TriangleMesh, devs: &[Option<PointDeviation>]) -> Vec<f32> {
    let n = mesh.vertex_count();
    let mut sum = vec![0.0f64; n];
    let mut weight = vec![0.0f32; n];
    let tris = mesh.triangles();
    for d in devs.iter().flatten() {
        let t = tris[d.triangle as usize];
        for k in 0..3 {
            let w = d.barycentric[k];
            sum[t[k] as usize] += f64::from(w * d.deviation_m);
            weight[t[k] as usize] += w;
        }
    }
    let own: Vec<f32> = sum
        .iter()
        .zip(&weight)
        .map(|(&s, &w)| {
            if w >= MIN_VERTEX_WEIGHT {
                (s / f64::from(w)) as f32
            } else {
                f32::NAN
            }
        })
        .collect();
    // One pass over the edges: each empty vertex sums its neighbours' values.
    let mut nsum = vec![0.0f32; n];
    let mut nval = vec![0u32; n];
    let mut nall = vec![0u32; n];
    for t in tris {
        for k in 0..3 {
            let (a, b) = (t[k] as usize, t[(k + 1) % 3] as usize);
            for (x, y) in [(a, b), (b, a)] {
                if own[x].is_nan() {
                    nall[x] += 1;
                    if !own[y].is_nan() {
                        nval[x] += 1;
                        nsum[x] += own[y];
                    }
                }
            }
        }
    }
    own.iter()
        .enumerate()
        .map(|(i, &v)| {
            if v.is_nan() && nval[i] > 0 && nval[i] as f32 >= FILL_SHARE * nall[i] as f32 {
                nsum[i] / nval[i] as f32
            } else {
                v
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use limbrig_geometry::synthetic;

    #[test]
    fn duplicate_vertices_are_welded_so_a_split_sphere_is_still_closed() {
        let (v, t) = synthetic::uv_sphere(Vec3::ZERO, 0.05, 16, 32);
        let mesh = TriangleMesh::new(v, t).unwrap();
        // Split every triangle's vertices apart (as a flat-shaded exporter would).
        let mut vs = Vec::new();
        let mut ts = Vec::new();
        for k in 0..mesh.triangle_count() {
            let base = vs.len() as u32;
            vs.extend(mesh.triangle(k));
            ts.push([base, base + 1, base + 2]);
        }
        let split = TriangleMesh::new(vs, ts).unwrap();
        let s = ModelSurface::new(&split).unwrap();
        assert_eq!(s.sign_method, SignMethod::PseudoNormal);
        assert!(s.welded_vertices > 0);
    }
}
