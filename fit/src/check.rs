//! The checks every model must pass: watertight, consistently oriented (outward), one
//! component, no unreferenced vertex, no self-intersection, skin weights of at most four
//! influences summing to 1.

use glam::Vec3;
use limbrig_geometry::{MeshTopology, TriangleMesh};
use rayon::prelude::*;

use crate::subdiv::RigMesh;

/// What the checks found.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ModelChecks {
    /// Vertices.
    pub vertices: usize,
    /// Triangles.
    pub triangles: usize,
    /// Every edge shared by exactly two triangles, no non-manifold vertex.
    pub watertight: bool,
    /// Every interior edge traversed both ways.
    pub consistently_oriented: bool,
    /// Positive enclosed volume (normals point out).
    pub outward: bool,
    /// Edge-connected components.
    pub components: usize,
    /// Vertices no triangle uses.
    pub unreferenced_vertices: usize,
    /// Pairs of non-adjacent triangles that intersect.
    pub self_intersections: usize,
    /// Vertices whose weights do not sum to 1 (within 1e-4), are negative or not finite.
    pub bad_weights: usize,
    /// Enclosed volume, cm^3.
    pub volume_cm3: f64,
}

impl ModelChecks {
    /// Whether every check passed.
    #[must_use]
    pub fn ok(&self) -> bool {
        self.watertight
            && self.consistently_oriented
            && self.outward
            && self.components == 1
            && self.unreferenced_vertices == 0
            && self.self_intersections == 0
            && self.bad_weights == 0
    }

    /// The first failed check, in words.
    #[must_use]
    pub fn failure(&self) -> Option<String> {
        if self.ok() {
            return None;
        }
        Some(format!(
            "watertight {}, oriented {}, outward {}, {} components, {} unreferenced vertices, {} self-intersecting triangle pairs, {} vertices with bad weights",
            self.watertight,
            self.consistently_oriented,
            self.outward,
            self.components,
            self.unreferenced_vertices,
            self.self_intersections,
            self.bad_weights
        ))
    }
}

/// Run every check on `m`.
#[must_use]
pub fn check(m: &RigMesh) -> ModelChecks {
    let Ok(mesh) = TriangleMesh::new(m.positions.clone(), m.triangles.clone()) else {
        return ModelChecks {
            vertices: m.positions.len(),
            triangles: m.triangles.len(),
            watertight: false,
            consistently_oriented: false,
            outward: false,
            components: 0,
            unreferenced_vertices: 0,
            self_intersections: 0,
            bad_weights: 0,
            volume_cm3: 0.0,
        };
    };
    let topo = MeshTopology::new(&mesh);
    let report = topo.report();
    let volume = mesh.signed_volume();
    let bad_weights = m
        .skin
        .iter()
        .filter(|(_, w)| {
            let s: f32 = w.iter().sum();
            w.iter().any(|x| !x.is_finite() || *x < 0.0) || (s - 1.0).abs() > 1e-4
        })
        .count()
        + m.positions.len().abs_diff(m.skin.len());
    ModelChecks {
        vertices: report.vertices,
        triangles: report.faces,
        watertight: report.watertight,
        consistently_oriented: report.consistently_oriented,
        outward: volume > 0.0,
        components: report.components,
        unreferenced_vertices: report.vertices - report.referenced_vertices,
        self_intersections: self_intersections(&m.positions, &m.triangles),
        bad_weights,
        volume_cm3: volume * 1e6,
    }
}

/// Does segment `p0 -> p1` cross triangle `[a, b, c]` (strictly inside both)?
fn segment_hits_triangle(p0: Vec3, p1: Vec3, [a, b, c]: [Vec3; 3]) -> bool {
    let d = p1 - p0;
    let e1 = b - a;
    let e2 = c - a;
    let h = d.cross(e2);
    let det = e1.dot(h);
    if det.abs() < 1e-14 {
        return false;
    }
    let inv = 1.0 / det;
    let s = p0 - a;
    let u = inv * s.dot(h);
    if !(0.0..=1.0).contains(&u) {
        return false;
    }
    let q = s.cross(e1);
    let v = inv * d.dot(q);
    if v < 0.0 || u + v > 1.0 {
        return false;
    }
    let t = inv * e2.dot(q);
    t > 1e-6 && t < 1.0 - 1e-6
}

/// Count intersecting pairs of triangles that share no vertex (uniform-grid broad phase, edge
/// against triangle narrow phase).
#[must_use]
pub fn self_intersections(positions: &[Vec3], triangles: &[[u32; 3]]) -> usize {
    self_intersecting_pairs(positions, triangles).len()
}

/// The intersecting pairs of triangles that share no vertex, sorted.
#[must_use]
pub fn self_intersecting_pairs(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<(u32, u32)> {
    if triangles.is_empty() {
        return Vec::new();
    }
    let tri = |t: usize| triangles[t].map(|i| positions[i as usize]);
    let boxes: Vec<(Vec3, Vec3)> = (0..triangles.len())
        .map(|t| {
            let [a, b, c] = tri(t);
            (a.min(b).min(c), a.max(b).max(c))
        })
        .collect();
    let mean_size = boxes
        .iter()
        .map(|(lo, hi)| (*hi - *lo).max_element())
        .sum::<f32>()
        / boxes.len() as f32;
    let cell = (mean_size * 2.0).max(1e-5);
    let key = |p: Vec3| {
        let q = (p / cell).floor();
        (q.x as i32, q.y as i32, q.z as i32)
    };
    // The grid as a sorted list of (cell, triangle): a sort groups each cell's triangles
    // faster than a map of lists (a third of the check's time went to the map).
    let pack = |x: i32, y: i32, z: i32| {
        let f = |v: i32| u64::from((v as u32) & 0x1f_ffff);
        (f(x) << 42) | (f(y) << 21) | f(z)
    };
    let mut entries: Vec<(u64, u32)> = boxes
        .par_iter()
        .enumerate()
        .flat_map_iter(|(t, (lo, hi))| {
            let (a, b) = (key(*lo), key(*hi));
            let mut out = Vec::with_capacity(8);
            for x in a.0..=b.0 {
                for y in a.1..=b.1 {
                    for z in a.2..=b.2 {
                        out.push((pack(x, y, z), t as u32));
                    }
                }
            }
            out
        })
        .collect();
    entries.par_sort_unstable();
    let mut starts: Vec<usize> = Vec::new();
    for i in 0..entries.len() {
        if i == 0 || entries[i].0 != entries[i - 1].0 {
            starts.push(i);
        }
    }
    starts.push(entries.len());
    let mut pairs: Vec<(u32, u32)> = starts
        .par_windows(2)
        .flat_map_iter(|w| {
            let list = &entries[w[0]..w[1]];
            let mut out = Vec::new();
            for (i, &(_, s)) in list.iter().enumerate() {
                for &(_, t) in &list[i + 1..] {
                    let (s, t) = (s.min(t), s.max(t));
                    let (bs, bt) = (boxes[s as usize], boxes[t as usize]);
                    if bs.0.cmple(bt.1).all() && bt.0.cmple(bs.1).all() {
                        let (ts, tt) = (triangles[s as usize], triangles[t as usize]);
                        if ts.iter().any(|v| tt.contains(v)) {
                            continue;
                        }
                        let (ps, pt) = (tri(s as usize), tri(t as usize));
                        let hit = (0..3).any(|k| segment_hits_triangle(ps[k], ps[(k + 1) % 3], pt))
                            || (0..3).any(|k| segment_hits_triangle(pt[k], pt[(k + 1) % 3], ps));
                        if hit {
                            out.push((s, t));
                        }
                    }
                }
            }
            out
        })
        .collect();
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}
