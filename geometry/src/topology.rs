//! Edge topology of a [`TriangleMesh`]: edges and their faces, boundary and non-manifold
//! edges, non-manifold vertices, connected components, Euler characteristic, closedness and
//! orientation (check, make consistent, make outward), degenerate and duplicate triangles.
//!
//! Conventions:
//! - An edge is an unordered vertex pair `[a, b]` with `a < b`. A triangle `[i, j, k]` traverses
//!   `i->j`, `j->k`, `k->i`; an [`EdgeUse`] records whether that direction is `a->b` (`forward`).
//! - A triangle with a repeated vertex contributes no edge between a vertex and itself (so
//!   `[a, a, b]` uses `a-b` twice, once each way). Remove such triangles
//!   ([`degenerate_triangles`]) before trusting the Euler characteristic.
//! - Components are connected through shared edges (a vertex alone does not join faces).
//! - A vertex is non-manifold when its triangles do not form a single fan joined by edges
//!   (a "bowtie"), or when it lies on a non-manifold edge.

use glam::DVec3;
use serde::Serialize;

use crate::mesh::TriangleMesh;

/// Errors from changing a mesh's orientation.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TopologyError {
    /// The surface cannot be oriented consistently (a Möbius strip or Klein bottle, or
    /// triangles glued with a twist).
    #[error(
        "the surface is not orientable: propagating orientation from face {seed} reaches face \
         {face} both ways round; repair the mesh (split the twisted edge) first"
    )]
    NonOrientable {
        /// The face the component's orientation was taken from.
        seed: usize,
        /// A face reached with conflicting orientations.
        face: usize,
    },
}

/// One triangle's use of an edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct EdgeUse {
    /// The triangle.
    pub face: u32,
    /// Whether the triangle traverses the edge from `a` to `b` (its smaller vertex first).
    pub forward: bool,
}

/// The undirected edges of a mesh with the triangles that use each.
#[derive(Debug, Clone)]
pub struct EdgeMap {
    edges: Vec<[u32; 2]>,
    use_start: Vec<u32>,
    uses: Vec<EdgeUse>,
    /// Edge id of each triangle's sides `(t0,t1)`, `(t1,t2)`, `(t2,t0)`; `u32::MAX` for a side
    /// between a vertex and itself.
    face_edges: Vec<[u32; 3]>,
}

const NONE: u32 = u32::MAX;

impl EdgeMap {
    /// Build the edge map. Half-edges are bucketed by their smaller vertex (a counting sort),
    /// then each small bucket is sorted by the larger vertex: linear time, cache friendly.
    ///
    /// # Panics
    /// Never for meshes of fewer than ~1.4 billion triangles (half-edge slots are u32).
    #[must_use]
    pub fn new(mesh: &TriangleMesh) -> Self {
        let tris = mesh.triangles();
        let nv = mesh.vertex_count();
        let side = |t: &[u32; 3], k: usize| (t[k], t[(k + 1) % 3]);
        // Counting sort of half-edges by their smaller vertex.
        let mut start = vec![0u32; nv + 1];
        for t in tris {
            for k in 0..3 {
                let (i, j) = side(t, k);
                if i != j {
                    start[i.min(j) as usize + 1] += 1;
                }
            }
        }
        for v in 0..nv {
            start[v + 1] += start[v];
        }
        let mut fill = start.clone();
        let mut bucket = vec![(0u32, 0u32); start[nv] as usize];
        for (f, t) in tris.iter().enumerate() {
            for k in 0..3 {
                let (i, j) = side(t, k);
                if i != j {
                    let at = &mut fill[i.min(j) as usize];
                    bucket[*at as usize] = (i.max(j), (f * 3 + k) as u32);
                    *at += 1;
                }
            }
        }
        let mut edges = Vec::with_capacity(bucket.len() / 2 + 1);
        let mut use_start = Vec::with_capacity(bucket.len() / 2 + 2);
        let mut uses = Vec::with_capacity(bucket.len());
        let mut face_edges = vec![[NONE; 3]; tris.len()];
        for lo in 0..nv {
            let b = &mut bucket[start[lo] as usize..start[lo + 1] as usize];
            b.sort_unstable();
            let mut last = None;
            for &(hi, slot) in b.iter() {
                if last != Some(hi) {
                    edges.push([lo as u32, hi]);
                    use_start.push(uses.len() as u32);
                    last = Some(hi);
                }
                let (f, k) = (slot as usize / 3, slot as usize % 3);
                let (i, j) = side(&tris[f], k);
                uses.push(EdgeUse {
                    face: f as u32,
                    forward: i < j,
                });
                face_edges[f][k] = (edges.len() - 1) as u32;
            }
        }
        use_start.push(uses.len() as u32);
        Self {
            edges,
            use_start,
            uses,
            face_edges,
        }
    }

    /// Number of distinct edges.
    #[must_use]
    pub fn len(&self) -> usize {
        self.edges.len()
    }

    /// Whether there are no edges.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// The edge's vertices, smaller first.
    #[must_use]
    pub fn vertices(&self, edge: usize) -> [u32; 2] {
        self.edges[edge]
    }

    /// The triangles using the edge, in triangle order.
    #[must_use]
    pub fn uses(&self, edge: usize) -> &[EdgeUse] {
        &self.uses[self.use_start[edge] as usize..self.use_start[edge + 1] as usize]
    }

    /// The id of edge `a-b` (either order), if the mesh has it.
    #[must_use]
    pub fn find(&self, a: u32, b: u32) -> Option<usize> {
        self.edges.binary_search(&[a.min(b), a.max(b)]).ok()
    }

    /// The edges of triangle `face`'s sides `(t0,t1)`, `(t1,t2)`, `(t2,t0)` (`None` for a side
    /// between a repeated vertex and itself).
    #[must_use]
    pub fn face_edges(&self, face: usize) -> [Option<usize>; 3] {
        self.face_edges[face].map(|e| (e != NONE).then_some(e as usize))
    }

    fn count(&self, edge: usize) -> usize {
        (self.use_start[edge + 1] - self.use_start[edge]) as usize
    }

    /// Edges used by exactly one triangle.
    #[must_use]
    pub fn boundary_edges(&self) -> Vec<usize> {
        (0..self.len()).filter(|&e| self.count(e) == 1).collect()
    }

    /// Edges used by more than two triangles.
    #[must_use]
    pub fn non_manifold_edges(&self) -> Vec<usize> {
        (0..self.len()).filter(|&e| self.count(e) > 2).collect()
    }

    /// Interior (two-triangle) edges that both triangles traverse the same way: where the
    /// orientation flips.
    #[must_use]
    pub fn inconsistent_edges(&self) -> Vec<usize> {
        (0..self.len())
            .filter(|&e| {
                let u = self.uses(e);
                u.len() == 2 && u[0].forward == u[1].forward
            })
            .collect()
    }
}

/// Disjoint-set forest with path halving and union by size.
#[derive(Debug)]
struct UnionFind {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
            size: vec![1; n],
        }
    }

    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            self.parent[x as usize] = self.parent[p as usize];
            x = p;
        }
        x
    }

    fn union(&mut self, a: u32, b: u32) {
        let (mut a, mut b) = (self.find(a), self.find(b));
        if a == b {
            return;
        }
        if self.size[a as usize] < self.size[b as usize] {
            std::mem::swap(&mut a, &mut b);
        }
        self.parent[b as usize] = a;
        self.size[a as usize] += self.size[b as usize];
    }
}

/// Connected components of a mesh's triangles (joined through shared edges).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Components {
    /// Component of each triangle, numbered `0..count` in order of each component's first triangle.
    pub face_component: Vec<u32>,
    /// Number of components.
    pub count: usize,
}

impl Components {
    /// The triangles of each component.
    #[must_use]
    pub fn faces(&self) -> Vec<Vec<usize>> {
        let mut out = vec![Vec::new(); self.count];
        for (f, &c) in self.face_component.iter().enumerate() {
            out[c as usize].push(f);
        }
        out
    }
}

/// Why a triangle is degenerate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum DegenerateKind {
    /// Two corners are the same vertex.
    RepeatedVertex,
    /// Distinct vertices, but (numerically) no area: twice the area is at most
    /// [`ZERO_AREA_RELATIVE`] times the squared longest side.
    ZeroArea,
}

/// A triangle counts as zero-area when `|(b-a) x (c-a)| <= ZERO_AREA_RELATIVE * longest_side^2`,
/// i.e. its height is below about `1e-7` of its longest side: the resolution of f32 coordinates.
pub const ZERO_AREA_RELATIVE: f64 = 1e-7;

/// A degenerate triangle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Degenerate {
    /// The triangle.
    pub face: usize,
    /// Why.
    pub kind: DegenerateKind,
}

/// A triangle over the same three vertices as an earlier one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct DuplicateFace {
    /// The later triangle.
    pub face: usize,
    /// The first triangle with the same vertices.
    pub original: usize,
    /// Whether both go round the same way (false: they face opposite ways).
    pub same_orientation: bool,
}

/// A summary of a mesh's topology.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TopologyReport {
    /// All vertices.
    pub vertices: usize,
    /// Vertices used by at least one triangle.
    pub referenced_vertices: usize,
    /// Distinct edges.
    pub edges: usize,
    /// Triangles.
    pub faces: usize,
    /// Edges with one triangle.
    pub boundary_edges: usize,
    /// Edges with more than two triangles.
    pub non_manifold_edges: usize,
    /// Bowtie vertices and vertices on non-manifold edges.
    pub non_manifold_vertices: usize,
    /// Interior edges traversed the same way by both triangles.
    pub inconsistent_edges: usize,
    /// Edge-connected components.
    pub components: usize,
    /// `referenced_vertices - edges + faces`.
    pub euler_characteristic: i64,
    /// Triangles with a repeated vertex or no area.
    pub degenerate_faces: usize,
    /// Triangles repeating an earlier triangle's vertices.
    pub duplicate_faces: usize,
    /// No boundary edges, no non-manifold edges or vertices.
    pub watertight: bool,
    /// Every interior edge traversed both ways.
    pub consistently_oriented: bool,
}

/// Topology queries on one mesh (the edge map is built once).
#[derive(Debug, Clone)]
pub struct MeshTopology<'a> {
    mesh: &'a TriangleMesh,
    edges: EdgeMap,
}

impl<'a> MeshTopology<'a> {
    /// Build the edge map of `mesh`.
    #[must_use]
    pub fn new(mesh: &'a TriangleMesh) -> Self {
        Self {
            mesh,
            edges: EdgeMap::new(mesh),
        }
    }

    /// The edge map.
    #[must_use]
    pub fn edges(&self) -> &EdgeMap {
        &self.edges
    }

    /// Edges with one triangle.
    #[must_use]
    pub fn boundary_edges(&self) -> Vec<usize> {
        self.edges.boundary_edges()
    }

    /// Edges with more than two triangles.
    #[must_use]
    pub fn non_manifold_edges(&self) -> Vec<usize> {
        self.edges.non_manifold_edges()
    }

    /// Vertices whose triangles form more than one edge-connected fan, or that lie on a
    /// non-manifold edge; sorted.
    #[must_use]
    pub fn non_manifold_vertices(&self) -> Vec<u32> {
        let tris = self.mesh.triangles();
        // Corners (face, slot) at the same vertex are joined when their faces share an edge
        // through that vertex; a vertex is a single fan when all its corners end up joined.
        let mut uf = UnionFind::new(tris.len() * 3);
        let corner = |f: u32, v: u32| -> u32 {
            let t = tris[f as usize];
            let k = t.iter().position(|&x| x == v).unwrap_or(0);
            f * 3 + k as u32
        };
        let mut bad = vec![false; self.mesh.vertex_count()];
        for e in 0..self.edges.len() {
            let uses = self.edges.uses(e);
            let [a, b] = self.edges.vertices(e);
            if uses.len() > 2 {
                bad[a as usize] = true;
                bad[b as usize] = true;
            }
            for w in uses.windows(2) {
                uf.union(corner(w[0].face, a), corner(w[1].face, a));
                uf.union(corner(w[0].face, b), corner(w[1].face, b));
            }
        }
        // A triangle with a repeated vertex has two corners at it; they are one fan.
        for (f, t) in tris.iter().enumerate() {
            for k in 0..3 {
                for m in k + 1..3 {
                    if t[k] == t[m] {
                        uf.union((f * 3 + k) as u32, (f * 3 + m) as u32);
                    }
                }
            }
        }
        let mut root = vec![NONE; self.mesh.vertex_count()];
        for (f, t) in tris.iter().enumerate() {
            for (k, &v) in t.iter().enumerate() {
                let r = uf.find((f * 3 + k) as u32);
                let slot = &mut root[v as usize];
                if *slot == NONE {
                    *slot = r;
                } else if *slot != r {
                    bad[v as usize] = true;
                }
            }
        }
        (0..bad.len() as u32).filter(|&v| bad[v as usize]).collect()
    }

    /// Edge-connected components of the triangles.
    #[must_use]
    pub fn components(&self) -> Components {
        let n = self.mesh.triangle_count();
        let mut uf = UnionFind::new(n);
        for e in 0..self.edges.len() {
            for w in self.edges.uses(e).windows(2) {
                uf.union(w[0].face, w[1].face);
            }
        }
        let mut label = vec![NONE; n];
        let mut face_component = vec![0; n];
        let mut count = 0;
        for (f, out) in face_component.iter_mut().enumerate() {
            let r = uf.find(f as u32) as usize;
            if label[r] == NONE {
                label[r] = count;
                count += 1;
            }
            *out = label[r];
        }
        Components {
            face_component,
            count: count as usize,
        }
    }

    /// Number of vertices used by at least one triangle.
    #[must_use]
    pub fn referenced_vertex_count(&self) -> usize {
        let mut used = vec![false; self.mesh.vertex_count()];
        for t in self.mesh.triangles() {
            for &v in t {
                used[v as usize] = true;
            }
        }
        used.iter().filter(|&&u| u).count()
    }

    /// `V - E + F` with V the referenced vertices (2 for a sphere, 0 for a torus, 2 - 2g in
    /// general for a closed orientable surface of genus g, summed over components).
    #[must_use]
    pub fn euler_characteristic(&self) -> i64 {
        self.referenced_vertex_count() as i64 - self.edges.len() as i64
            + self.mesh.triangle_count() as i64
    }

    /// No boundary edges.
    #[must_use]
    pub fn is_closed(&self) -> bool {
        self.edges.boundary_edges().is_empty()
    }

    /// Closed, and manifold at every edge and vertex.
    #[must_use]
    pub fn is_watertight(&self) -> bool {
        self.is_closed()
            && self.edges.non_manifold_edges().is_empty()
            && self.non_manifold_vertices().is_empty()
    }

    /// Every two-triangle edge is traversed once each way.
    #[must_use]
    pub fn is_consistently_oriented(&self) -> bool {
        self.edges.inconsistent_edges().is_empty()
    }

    /// Everything above in one summary.
    #[must_use]
    pub fn report(&self) -> TopologyReport {
        let boundary_edges = self.edges.boundary_edges().len();
        let non_manifold_edges = self.edges.non_manifold_edges().len();
        let non_manifold_vertices = self.non_manifold_vertices().len();
        let inconsistent_edges = self.edges.inconsistent_edges().len();
        TopologyReport {
            vertices: self.mesh.vertex_count(),
            referenced_vertices: self.referenced_vertex_count(),
            edges: self.edges.len(),
            faces: self.mesh.triangle_count(),
            boundary_edges,
            non_manifold_edges,
            non_manifold_vertices,
            inconsistent_edges,
            components: self.components().count,
            euler_characteristic: self.euler_characteristic(),
            degenerate_faces: degenerate_triangles(self.mesh).len(),
            duplicate_faces: duplicate_faces(self.mesh).len(),
            watertight: boundary_edges == 0
                && non_manifold_edges == 0
                && non_manifold_vertices == 0,
            consistently_oriented: inconsistent_edges == 0,
        }
    }

    /// Which triangles to flip so every manifold edge is traversed both ways: breadth-first over
    /// each component from its first triangle (which keeps its orientation), across two-triangle
    /// edges only (non-manifold edges have no consistent answer and are not crossed).
    fn flips(&self) -> Result<Vec<bool>, TopologyError> {
        let n = self.mesh.triangle_count();
        let mut state: Vec<Option<bool>> = vec![None; n];
        let mut queue = std::collections::VecDeque::new();
        for seed in 0..n {
            if state[seed].is_some() {
                continue;
            }
            state[seed] = Some(false);
            queue.push_back(seed);
            while let Some(f) = queue.pop_front() {
                let flip_f = state[f].unwrap_or(false);
                for e in self.edges.face_edges(f).into_iter().flatten() {
                    let uses = self.edges.uses(e);
                    if uses.len() != 2 {
                        continue;
                    }
                    let (me, other) = if uses[0].face as usize == f {
                        (uses[0], uses[1])
                    } else {
                        (uses[1], uses[0])
                    };
                    let g = other.face as usize;
                    if g == f {
                        continue; // a degenerate triangle using the edge both ways
                    }
                    // After flips, the two directions must differ.
                    let want = (me.forward != flip_f) == other.forward;
                    match state[g] {
                        None => {
                            state[g] = Some(want);
                            queue.push_back(g);
                        }
                        Some(s) if s != want => {
                            return Err(TopologyError::NonOrientable { seed, face: g });
                        }
                        Some(_) => {}
                    }
                }
            }
        }
        Ok(state.into_iter().map(|s| s.unwrap_or(false)).collect())
    }
}

fn flipped(mesh: &TriangleMesh, flip: &[bool]) -> TriangleMesh {
    let tris: Vec<[u32; 3]> = mesh
        .triangles()
        .iter()
        .zip(flip)
        .map(|(&[a, b, c], &f)| if f { [a, c, b] } else { [a, b, c] })
        .collect();
    rebuild(mesh, tris)
}

fn rebuild(mesh: &TriangleMesh, tris: Vec<[u32; 3]>) -> TriangleMesh {
    let mut out = TriangleMesh::default();
    // Same vertices, same index set: the constructor's checks cannot fail.
    if let Ok(m) = TriangleMesh::new(mesh.vertices().to_vec(), tris) {
        out = m;
        if let Some(n) = mesh.normals() {
            if let Ok(m) = out.clone().with_normals(n.to_vec()) {
                out = m;
            }
        }
    }
    out
}

/// The result of re-orienting a mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct Oriented {
    /// The re-oriented mesh (same vertices and normals, some triangles reversed).
    pub mesh: TriangleMesh,
    /// How many triangles were reversed.
    pub flipped: usize,
    /// Components that are not closed, so "outward" is undefined; left as the consistent pass
    /// made them (only counted by [`orient_outward`]).
    pub open_components: usize,
}

/// Reverse triangles so that every two-triangle edge is traversed once each way. Each component
/// keeps the orientation of its first triangle.
///
/// # Errors
/// [`TopologyError::NonOrientable`] for a non-orientable surface.
pub fn orient_consistently(mesh: &TriangleMesh) -> Result<Oriented, TopologyError> {
    let flips = MeshTopology::new(mesh).flips()?;
    Ok(Oriented {
        mesh: flipped(mesh, &flips),
        flipped: flips.iter().filter(|&&f| f).count(),
        open_components: 0,
    })
}

/// Orient consistently, then reverse every closed component whose signed volume is negative, so
/// closed components face outward. Open components keep the consistent orientation of their
/// first triangle and are counted in [`Oriented::open_components`].
///
/// # Errors
/// [`TopologyError::NonOrientable`] for a non-orientable surface.
pub fn orient_outward(mesh: &TriangleMesh) -> Result<Oriented, TopologyError> {
    let topo = MeshTopology::new(mesh);
    let mut flips = topo.flips()?;
    let comps = topo.components();
    let mut volume = vec![0.0f64; comps.count];
    let mut open = vec![false; comps.count];
    for (f, (&c, t)) in comps
        .face_component
        .iter()
        .zip(mesh.triangles())
        .enumerate()
    {
        let [a, b, cc] = mesh.triangle(f).map(|v| v.as_dvec3());
        let v = a.dot(b.cross(cc)) / 6.0;
        volume[c as usize] += if flips[f] { -v } else { v };
        let _ = t;
        for e in topo.edges.face_edges(f).into_iter().flatten() {
            if topo.edges.uses(e).len() != 2 {
                open[c as usize] = true;
            }
        }
    }
    for (f, &c) in comps.face_component.iter().enumerate() {
        if !open[c as usize] && volume[c as usize] < 0.0 {
            flips[f] = !flips[f];
        }
    }
    Ok(Oriented {
        mesh: flipped(mesh, &flips),
        flipped: flips.iter().filter(|&&f| f).count(),
        open_components: open.iter().filter(|&&o| o).count(),
    })
}

/// Triangles with a repeated vertex or (numerically) zero area; see [`ZERO_AREA_RELATIVE`].
#[must_use]
pub fn degenerate_triangles(mesh: &TriangleMesh) -> Vec<Degenerate> {
    let mut out = Vec::new();
    for (face, &[a, b, c]) in mesh.triangles().iter().enumerate() {
        if a == b || b == c || a == c {
            out.push(Degenerate {
                face,
                kind: DegenerateKind::RepeatedVertex,
            });
            continue;
        }
        let [p, q, r] = mesh.triangle(face).map(|v| v.as_dvec3());
        let longest = (q - p)
            .length_squared()
            .max((r - q).length_squared())
            .max((p - r).length_squared());
        let twice_area = (q - p).cross(r - p).length();
        if twice_area <= ZERO_AREA_RELATIVE * longest {
            out.push(Degenerate {
                face,
                kind: DegenerateKind::ZeroArea,
            });
        }
    }
    out
}

/// Triangles over the same vertex set as an earlier triangle (in either orientation).
#[must_use]
pub fn duplicate_faces(mesh: &TriangleMesh) -> Vec<DuplicateFace> {
    let tris = mesh.triangles();
    let nv = mesh.vertex_count();
    // Counting sort by smallest vertex, then sort each small bucket by the other two.
    let sorted = |t: &[u32; 3]| {
        let mut k = *t;
        k.sort_unstable();
        k
    };
    let mut start = vec![0u32; nv + 1];
    for t in tris {
        start[sorted(t)[0] as usize + 1] += 1;
    }
    for v in 0..nv {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut bucket = vec![([0u32; 2], 0u32); tris.len()];
    for (f, t) in tris.iter().enumerate() {
        let k = sorted(t);
        let at = &mut fill[k[0] as usize];
        bucket[*at as usize] = ([k[1], k[2]], f as u32);
        *at += 1;
    }
    let mut out = Vec::new();
    for lo in 0..nv {
        let b = &mut bucket[start[lo] as usize..start[lo + 1] as usize];
        if b.len() < 2 {
            continue;
        }
        b.sort_unstable();
        let mut i = 0;
        while i < b.len() {
            let mut j = i + 1;
            while j < b.len() && b[j].0 == b[i].0 {
                let (original, face) = (b[i].1 as usize, b[j].1 as usize);
                out.push(DuplicateFace {
                    face,
                    original,
                    same_orientation: cyclic_eq(tris[face], tris[original]),
                });
                j += 1;
            }
            i = j;
        }
    }
    out.sort_unstable_by_key(|d| d.face);
    out
}

fn cyclic_eq(a: [u32; 3], b: [u32; 3]) -> bool {
    a == b || a == [b[1], b[2], b[0]] || a == [b[2], b[0], b[1]]
}

/// Signed volume of the triangles of one component, cubic metres.
#[must_use]
pub fn component_volume(mesh: &TriangleMesh, faces: &[usize]) -> f64 {
    faces
        .iter()
        .map(|&f| {
            let [a, b, c]: [DVec3; 3] = mesh.triangle(f).map(|v| v.as_dvec3());
            a.dot(b.cross(c)) / 6.0
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn cube() -> TriangleMesh {
        let (v, t) = crate::synthetic::cuboid(Vec3::ZERO, Vec3::ONE);
        TriangleMesh::new(v, t).unwrap()
    }

    /// A torus of `n x m` quads (major radius 1, minor 0.3), outward facing.
    fn torus(n: u32, m: u32) -> TriangleMesh {
        let mut v = Vec::new();
        for i in 0..n {
            for j in 0..m {
                let (u, w) = (
                    i as f32 / n as f32 * std::f32::consts::TAU,
                    j as f32 / m as f32 * std::f32::consts::TAU,
                );
                let r = 1.0 + 0.3 * w.cos();
                v.push(Vec3::new(r * u.cos(), r * u.sin(), 0.3 * w.sin()));
            }
        }
        let id = |i: u32, j: u32| (i % n) * m + (j % m);
        let mut t = Vec::new();
        for i in 0..n {
            for j in 0..m {
                t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        TriangleMesh::new(v, t).unwrap()
    }

    /// An open `n x n` grid of quads in the z = 0 plane.
    fn grid(n: u32) -> TriangleMesh {
        let v = (0..=n)
            .flat_map(|i| (0..=n).map(move |j| Vec3::new(i as f32, j as f32, 0.0)))
            .collect();
        let id = |i: u32, j: u32| i * (n + 1) + j;
        let mut t = Vec::new();
        for i in 0..n {
            for j in 0..n {
                t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        TriangleMesh::new(v, t).unwrap()
    }

    #[test]
    fn cube_is_a_watertight_sphere() {
        let c = cube();
        let r = MeshTopology::new(&c).report();
        assert_eq!(r.edges, 18);
        assert_eq!(r.euler_characteristic, 2);
        assert_eq!(r.components, 1);
        assert!(r.watertight && r.consistently_oriented);
        assert_eq!(
            (
                r.boundary_edges,
                r.non_manifold_edges,
                r.non_manifold_vertices
            ),
            (0, 0, 0)
        );
        assert_eq!((r.degenerate_faces, r.duplicate_faces), (0, 0));
        let e = MeshTopology::new(&c);
        let id = e.edges().find(2, 1).unwrap();
        assert_eq!(e.edges().vertices(id), [1, 2]);
        // Triangle [0,2,1] traverses 2->1 (backward), [1,2,3] traverses 1->2 (forward).
        assert_eq!(
            e.edges().uses(id),
            &[
                EdgeUse {
                    face: 0,
                    forward: false
                },
                EdgeUse {
                    face: 1,
                    forward: true
                }
            ]
        );
    }

    #[test]
    fn torus_has_euler_zero() {
        let t = torus(48, 32);
        let topo = MeshTopology::new(&t);
        assert_eq!(topo.euler_characteristic(), 0);
        assert!(topo.is_watertight());
        assert!(topo.is_consistently_oriented());
        assert!(t.signed_volume() > 0.0);
        // Volume of a torus: 2 pi^2 R r^2 (the polygon approximation is a little smaller).
        let exact = 2.0 * std::f64::consts::PI.powi(2) * 0.09;
        assert!((t.signed_volume() - exact).abs() / exact < 0.02);
    }

    #[test]
    fn open_grid_has_a_boundary() {
        let g = grid(4);
        let topo = MeshTopology::new(&g);
        assert_eq!(topo.boundary_edges().len(), 16);
        assert!(!topo.is_closed() && !topo.is_watertight());
        assert!(topo.is_consistently_oriented());
        assert_eq!(topo.euler_characteristic(), 1, "a disc");
        for e in topo.boundary_edges() {
            let [a, b] = topo.edges().vertices(e);
            let on_rim = |v: u32| {
                let (i, j) = (v / 5, v % 5);
                i == 0 || i == 4 || j == 0 || j == 4
            };
            assert!(on_rim(a) && on_rim(b));
        }
        let o = orient_outward(&g).unwrap();
        assert_eq!((o.flipped, o.open_components), (0, 1));
    }

    #[test]
    fn non_manifold_edge_and_bowtie_vertex() {
        // Three triangles on edge 0-1 (a "book"), plus a bowtie pair touching at vertex 5.
        let v = vec![
            Vec3::ZERO,
            Vec3::X,
            Vec3::Y,
            Vec3::Z,
            Vec3::new(0.0, -1.0, 0.0),
            Vec3::new(5.0, 0.0, 0.0),
            Vec3::new(6.0, 0.0, 0.0),
            Vec3::new(6.0, 1.0, 0.0),
            Vec3::new(4.0, 0.0, 0.0),
            Vec3::new(4.0, -1.0, 0.0),
        ];
        let t = vec![[0, 1, 2], [1, 0, 3], [0, 1, 4], [5, 6, 7], [5, 8, 9]];
        let m = TriangleMesh::new(v, t).unwrap();
        let topo = MeshTopology::new(&m);
        let nm = topo.non_manifold_edges();
        assert_eq!(nm.len(), 1);
        assert_eq!(topo.edges().vertices(nm[0]), [0, 1]);
        assert_eq!(topo.non_manifold_vertices(), vec![0, 1, 5]);
        let c = topo.components();
        assert_eq!(
            c.count, 3,
            "the book, and each bowtie wing (a vertex does not join)"
        );
        assert_eq!(c.face_component, vec![0, 0, 0, 1, 2]);
        assert!(!topo.is_watertight());
    }

    #[test]
    fn flipped_face_is_found_and_fixed() {
        let c = cube();
        let mut t = c.triangles().to_vec();
        t[5] = [t[5][0], t[5][2], t[5][1]];
        let bad = TriangleMesh::new(c.vertices().to_vec(), t).unwrap();
        let topo = MeshTopology::new(&bad);
        assert_eq!(topo.edges().inconsistent_edges().len(), 3);
        assert!(!topo.is_consistently_oriented());
        let fixed = orient_consistently(&bad).unwrap();
        assert_eq!(fixed.flipped, 1);
        assert_eq!(fixed.mesh, c);

        // A whole cube turned inside out is consistent but faces inward; orient_outward fixes it.
        let inside_out: Vec<[u32; 3]> = c.triangles().iter().map(|&[a, b, c]| [a, c, b]).collect();
        let inv = TriangleMesh::new(c.vertices().to_vec(), inside_out).unwrap();
        assert!(MeshTopology::new(&inv).is_consistently_oriented());
        assert!(inv.signed_volume() < 0.0);
        let out = orient_outward(&inv).unwrap();
        assert_eq!((out.flipped, out.open_components), (12, 0));
        assert!((out.mesh.signed_volume() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn moebius_strip_is_not_orientable() {
        let n = 8u32;
        let mut v = Vec::new();
        for i in 0..n {
            let u = i as f32 / n as f32 * std::f32::consts::TAU;
            for s in [-0.2f32, 0.2] {
                let (w, h) = (s * (u / 2.0).cos(), s * (u / 2.0).sin());
                v.push(Vec3::new((1.0 + w) * u.cos(), (1.0 + w) * u.sin(), h));
            }
        }
        let mut t = Vec::new();
        for i in 0..n {
            let (a, b) = (2 * i, 2 * i + 1);
            let (c, d) = if i + 1 < n {
                (2 * i + 2, 2 * i + 3)
            } else {
                (1, 0)
            };
            t.push([a, c, b]);
            t.push([b, c, d]);
        }
        let m = TriangleMesh::new(v, t).unwrap();
        assert!(matches!(
            orient_consistently(&m),
            Err(TopologyError::NonOrientable { .. })
        ));
    }

    #[test]
    fn degenerate_and_duplicate_faces() {
        let v = vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::new(2.0, 0.0, 0.0)];
        let t = vec![[0, 1, 2], [0, 0, 1], [0, 1, 3], [1, 2, 0], [0, 2, 1]];
        let m = TriangleMesh::new(v, t).unwrap();
        assert_eq!(
            degenerate_triangles(&m),
            vec![
                Degenerate {
                    face: 1,
                    kind: DegenerateKind::RepeatedVertex
                },
                Degenerate {
                    face: 2,
                    kind: DegenerateKind::ZeroArea
                },
            ]
        );
        assert_eq!(
            duplicate_faces(&m),
            vec![
                DuplicateFace {
                    face: 3,
                    original: 0,
                    same_orientation: true
                },
                DuplicateFace {
                    face: 4,
                    original: 0,
                    same_orientation: false
                },
            ]
        );
        let comps = MeshTopology::new(&cube()).components().faces();
        assert!((component_volume(&cube(), &comps[0]) - 1.0).abs() < 1e-9);
    }

    proptest::proptest! {
        #[test]
        fn edge_map_and_duplicates_match_brute_force(
            tris in proptest::collection::vec(proptest::array::uniform3(0u32..12), 0..60)
        ) {
            let v = (0..12).map(|i| Vec3::new(i as f32, (i * i % 7) as f32, (i % 3) as f32)).collect();
            let m = TriangleMesh::new(v, tris.clone()).unwrap();
            let em = EdgeMap::new(&m);
            let mut naive: std::collections::BTreeMap<[u32; 2], Vec<EdgeUse>> = Default::default();
            for (f, t) in tris.iter().enumerate() {
                for k in 0..3 {
                    let (i, j) = (t[k], t[(k + 1) % 3]);
                    if i != j {
                        naive.entry([i.min(j), i.max(j)]).or_default().push(EdgeUse { face: f as u32, forward: i < j });
                    }
                }
            }
            proptest::prop_assert_eq!(em.len(), naive.len());
            for (e, (key, uses)) in naive.iter().enumerate() {
                proptest::prop_assert_eq!(em.vertices(e), *key);
                proptest::prop_assert_eq!(em.uses(e), uses.as_slice());
                proptest::prop_assert_eq!(em.find(key[1], key[0]), Some(e));
            }
            for (f, t) in tris.iter().enumerate() {
                for (k, e) in em.face_edges(f).into_iter().enumerate() {
                    let (i, j) = (t[k], t[(k + 1) % 3]);
                    proptest::prop_assert_eq!(e.map(|e| em.vertices(e)), (i != j).then_some([i.min(j), i.max(j)]));
                }
            }
            let mut dups = Vec::new();
            for f in 0..tris.len() {
                let mut a = tris[f];
                a.sort_unstable();
                if let Some(o) = (0..f).find(|&g| { let mut b = tris[g]; b.sort_unstable(); a == b }) {
                    dups.push((f, o));
                }
            }
            let got: Vec<(usize, usize)> = duplicate_faces(&m).iter().map(|d| (d.face, d.original)).collect();
            proptest::prop_assert_eq!(got, dups);
        }
    }
}
