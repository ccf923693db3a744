//! Loop subdivision of a closed triangle mesh, carrying per-vertex skin weights and flags.
//!
//! Each level splits every triangle in four: a new (odd) vertex on each edge at
//! `3/8 (a + b) + 1/8 (c + d)` (`c`, `d` opposite the edge), old (even) vertices moved to
//! `(1 - n beta) v + beta sum(neighbours)` with Loop's `beta = 3 / (8 n)` (`3/16` for `n = 3`).
//! Skin weights of a new vertex are the mean of its edge's ends (at most four kept,
//! renormalised); old vertices keep theirs. The fit subdivides before it deforms, so Loop's
//! shrinkage of a cylinder (`~e^2 / (6 R)`, FITTING.md) is removed by the data term where there
//! is data.

use crate::fasthash::{self, FastMap};

use glam::Vec3;

/// Up to four (bone, weight) influences summing to 1.
pub type Skin = ([u8; 4], [f32; 4]);

/// A mesh with what the fit carries on its vertices.
#[derive(Debug, Clone, PartialEq)]
pub struct RigMesh {
    /// Positions, metres.
    pub positions: Vec<Vec3>,
    /// Triangles, counter-clockwise from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Skin per vertex.
    pub skin: Vec<Skin>,
    /// Data weight per vertex (the weight map).
    pub data_weight: Vec<f32>,
    /// Vertex lies on the shoulder cap.
    pub cap: Vec<bool>,
}

/// Merge weighted influences into at most four, renormalised.
#[must_use]
pub fn merge_skin(parts: &[(Skin, f32)]) -> Skin {
    let mut acc: Vec<(u8, f32)> = Vec::with_capacity(8);
    for (s, f) in parts {
        for k in 0..4 {
            if s.1[k] <= 0.0 {
                continue;
            }
            match acc.iter_mut().find(|(b, _)| *b == s.0[k]) {
                Some(e) => e.1 += s.1[k] * f,
                None => acc.push((s.0[k], s.1[k] * f)),
            }
        }
    }
    acc.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    acc.truncate(4);
    let sum: f32 = acc.iter().map(|e| e.1).sum();
    let mut out = ([0u8; 4], [0.0f32; 4]);
    if sum <= 0.0 {
        out.1[0] = 1.0;
        return out;
    }
    for (k, (b, w)) in acc.iter().enumerate() {
        out.0[k] = *b;
        out.1[k] = w / sum;
    }
    // Exact sum of 1 in f32: the rounding goes on the largest weight.
    let s: f32 = out.1.iter().sum();
    out.1[0] += 1.0 - s;
    out
}

/// Longest edge of a mesh, metres.
#[must_use]
pub fn max_edge(positions: &[Vec3], triangles: &[[u32; 3]]) -> f32 {
    triangles
        .iter()
        .flat_map(|t| (0..3).map(move |k| (t[k], t[(k + 1) % 3])))
        .map(|(a, b)| positions[a as usize].distance(positions[b as usize]))
        .fold(0.0, f32::max)
}

/// A quantile of the edge lengths (0..1), metres.
#[must_use]
pub fn edge_quantile(positions: &[Vec3], triangles: &[[u32; 3]], q: f32) -> f32 {
    let mut e: Vec<f32> = triangles
        .iter()
        .flat_map(|t| (0..3).map(move |k| (t[k], t[(k + 1) % 3])))
        .filter(|(a, b)| a < b)
        .map(|(a, b)| positions[a as usize].distance(positions[b as usize]))
        .collect();
    if e.is_empty() {
        return 0.0;
    }
    e.sort_by(f32::total_cmp);
    e[((e.len() - 1) as f32 * q.clamp(0.0, 1.0)) as usize]
}

/// One level of Loop subdivision.
#[must_use]
pub fn loop_once(m: &RigMesh) -> RigMesh {
    let n = m.positions.len();
    // Undirected edge -> (new vertex, opposite corners).
    let mut edges: FastMap<(u32, u32), (u32, [u32; 2], u8)> =
        fasthash::with_capacity(m.triangles.len() * 3 / 2 + 1);
    let mut order: Vec<(u32, u32)> = Vec::with_capacity(m.triangles.len() * 3 / 2 + 1);
    for t in &m.triangles {
        for k in 0..3 {
            let (a, b, c) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
            let key = (a.min(b), a.max(b));
            let next = (n + order.len()) as u32;
            let e = edges.entry(key).or_insert_with(|| {
                order.push(key);
                (next, [c, c], 0)
            });
            if e.2 < 2 {
                e.1[usize::from(e.2)] = c;
            }
            e.2 += 1;
        }
    }
    // Neighbours of each old vertex.
    let mut nbrs: Vec<Vec<u32>> = vec![Vec::new(); n];
    for &(a, b) in &order {
        nbrs[a as usize].push(b);
        nbrs[b as usize].push(a);
    }
    let mut positions = Vec::with_capacity(n + order.len());
    for (v, nb) in nbrs.iter().enumerate() {
        let k = nb.len();
        if k < 3 {
            positions.push(m.positions[v]);
            continue;
        }
        let beta = if k == 3 {
            3.0 / 16.0
        } else {
            3.0 / (8.0 * k as f32)
        };
        let sum: Vec3 = nb.iter().map(|&u| m.positions[u as usize]).sum();
        positions.push((1.0 - k as f32 * beta) * m.positions[v] + beta * sum);
    }
    let mut skin = m.skin.clone();
    let mut data_weight = m.data_weight.clone();
    let mut cap = m.cap.clone();
    for &(a, b) in &order {
        let (_, opp, uses) = edges[&(a, b)];
        let (pa, pb) = (m.positions[a as usize], m.positions[b as usize]);
        let p = if uses == 2 {
            0.375 * (pa + pb)
                + 0.125 * (m.positions[opp[0] as usize] + m.positions[opp[1] as usize])
        } else {
            0.5 * (pa + pb)
        };
        positions.push(p);
        skin.push(merge_skin(&[
            (m.skin[a as usize], 0.5),
            (m.skin[b as usize], 0.5),
        ]));
        data_weight.push(0.5 * (m.data_weight[a as usize] + m.data_weight[b as usize]));
        cap.push(m.cap[a as usize] && m.cap[b as usize]);
    }
    let mut triangles = Vec::with_capacity(m.triangles.len() * 4);
    for t in &m.triangles {
        let mid = |i: usize, j: usize| {
            let (a, b) = (t[i], t[j]);
            edges[&(a.min(b), a.max(b))].0
        };
        let (m01, m12, m20) = (mid(0, 1), mid(1, 2), mid(2, 0));
        triangles.push([t[0], m01, m20]);
        triangles.push([t[1], m12, m01]);
        triangles.push([t[2], m20, m12]);
        triangles.push([m01, m12, m20]);
    }
    RigMesh {
        positions,
        triangles,
        skin,
        data_weight,
        cap,
    }
}

/// Split every edge longer than `max_edge` at its midpoint (longest first, one edge per
/// triangle per pass, passes until none is left; at most `max_passes`). Attributes of a new
/// vertex are its edge's mean, like [`loop_once`]'s. Keeps the mesh closed and oriented.
#[must_use]
pub fn split_long_edges(m: &RigMesh, max_edge: f32, max_passes: usize) -> RigMesh {
    let mut out = m.clone();
    let max2 = max_edge * max_edge;
    for _ in 0..max_passes {
        // Directed edge -> triangle.
        let mut owner: FastMap<(u32, u32), u32> = fasthash::with_capacity(out.triangles.len() * 3);
        for (t, tri) in out.triangles.iter().enumerate() {
            for k in 0..3 {
                owner.insert((tri[k], tri[(k + 1) % 3]), t as u32);
            }
        }
        let mut long: Vec<(f32, u32, u32)> = owner
            .keys()
            .filter(|(a, b)| a < b)
            .map(|&(a, b)| {
                (
                    out.positions[a as usize].distance_squared(out.positions[b as usize]),
                    a,
                    b,
                )
            })
            .filter(|e| e.0 > max2)
            .collect();
        if long.is_empty() {
            break;
        }
        long.sort_by(|x, y| y.0.total_cmp(&x.0).then((x.1, x.2).cmp(&(y.1, y.2))));
        let mut busy = vec![false; out.triangles.len()];
        for (_, a, b) in long {
            let (Some(&t1), Some(&t2)) = (owner.get(&(a, b)), owner.get(&(b, a))) else {
                continue;
            };
            if busy[t1 as usize] || busy[t2 as usize] {
                continue;
            }
            busy[t1 as usize] = true;
            busy[t2 as usize] = true;
            let mid = out.positions.len() as u32;
            let (ia, ib) = (a as usize, b as usize);
            out.positions
                .push(0.5 * (out.positions[ia] + out.positions[ib]));
            out.skin
                .push(merge_skin(&[(out.skin[ia], 0.5), (out.skin[ib], 0.5)]));
            out.data_weight
                .push(0.5 * (out.data_weight[ia] + out.data_weight[ib]));
            out.cap.push(out.cap[ia] && out.cap[ib]);
            for (t, (p, q)) in [(t1, (a, b)), (t2, (b, a))] {
                let tri = out.triangles[t as usize];
                let k = (0..3)
                    .find(|&k| tri[k] == p && tri[(k + 1) % 3] == q)
                    .unwrap_or(0);
                let c = tri[(k + 2) % 3];
                out.triangles[t as usize] = [p, mid, c];
                out.triangles.push([mid, q, c]);
                busy.push(true);
            }
        }
    }
    out
}
