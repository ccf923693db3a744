//! Polygonising an implicit [`Field`] into a closed triangle mesh: marching cubes over a sparse
//! narrow band of 8x8x8-cell blocks, with face ambiguities resolved by the bilinear saddle
//! (the same decision on both sides of a face, so the mesh is closed and edge-manifold), each
//! cell's contour loops triangulated directly, vertices on the grid edges refined onto the zero
//! set.
//!
//! Only blocks the surface can pass through are sampled (the field is Lipschitz-bounded, so a
//! block whose centre value exceeds `L * half-diagonal` holds no sign change), and inside a block
//! only the groups that can change a bit of the field there are evaluated
//! ([`Field::active_groups`]), so corner samples shared by two blocks are bitwise equal and the
//! mesh closes across block seams. The result is closed whenever the surface lies inside the grid.

use std::collections::{HashMap, HashSet};

use glam::{IVec3, Vec3};
use rayon::prelude::*;

use crate::implicit::{ActiveGroup, Field};

/// Cells per block side.
const BLOCK: i32 = 8;
/// Samples per block side (cells + 1).
const SAMPLES: i32 = BLOCK + 1;
/// Most cells a polygonisation may sample (guards against a tiny cell size on a huge field).
const MAX_BLOCKS: usize = 400_000;

/// Errors from polygonising.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SurfaceError {
    /// The cell size is not positive and finite.
    #[error("cell size {0} m must be positive and finite (try 0.0005)")]
    CellSize(f32),
    /// The narrow band would need too many blocks.
    #[error(
        "the surface needs {blocks} blocks at cell size {cell} m (limit {MAX_BLOCKS}); use a larger cell"
    )]
    TooManyBlocks {
        /// Blocks needed.
        blocks: usize,
        /// Cell size asked for.
        cell: f32,
    },
    /// The field has no groups.
    #[error("the implicit surface is empty")]
    Empty,
}

/// A polygonised surface: positions, outward normals, triangles (counter-clockwise outward).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Polygonised {
    /// Vertex positions, metres.
    pub vertices: Vec<Vec3>,
    /// Unit outward normals from the field gradient.
    pub normals: Vec<Vec3>,
    /// Triangles.
    pub triangles: Vec<[u32; 3]>,
    /// Grid edges with a sign change whose four cells were not all present (0 for a closed mesh).
    pub missing_quads: usize,
}

struct BlockSamples {
    key: IVec3,
    groups: Vec<ActiveGroup>,
    values: Vec<f32>,
}

#[inline]
fn sample_index(l: IVec3) -> usize {
    (l.x + SAMPLES * (l.y + SAMPLES * l.z)) as usize
}

/// Polygonise `field` with cubic cells of side `cell` metres.
///
/// # Errors
/// [`SurfaceError`] for a bad cell size, an empty field or a band too large to sample.
pub fn polygonise(field: &Field, cell: f32) -> Result<Polygonised, SurfaceError> {
    if !(cell.is_finite() && cell > 0.0) {
        return Err(SurfaceError::CellSize(cell));
    }
    if field.groups.is_empty() {
        return Err(SurfaceError::Empty);
    }
    let mut lo = Vec3::splat(f32::MAX);
    let mut hi = Vec3::splat(f32::MIN);
    for g in &field.groups {
        let (c, r) = g.bounds();
        lo = lo.min(c - Vec3::splat(r));
        hi = hi.max(c + Vec3::splat(r));
    }
    let block_size = cell * BLOCK as f32;
    let b_lo = (lo / block_size).floor().as_ivec3() - IVec3::ONE;
    let b_hi = (hi / block_size).ceil().as_ivec3() + IVec3::ONE;
    let span = (b_hi - b_lo + IVec3::ONE).as_i64vec3();
    let total = (span.x * span.y * span.z) as usize;
    // The coarse test touches every block of the box; bound it too.
    if total > MAX_BLOCKS * 64 {
        return Err(SurfaceError::TooManyBlocks {
            blocks: total,
            cell,
        });
    }
    let lip = field.lipschitz();
    let half_diag = block_size * 0.5 * 3.0_f32.sqrt();
    // The grid is offset by an odd fraction of a cell so that samples rarely fall exactly on the
    // zero set of analytic shapes (an exact zero makes an ambiguous, non-manifold face).
    let grid_offset = Vec3::new(0.3137, 0.2718, 0.1414) * cell;
    let origin = |key: IVec3| key.as_vec3() * block_size + grid_offset;

    // Coarse pass: which blocks can the surface pass through?
    let keys: Vec<IVec3> = (b_lo.z..=b_hi.z)
        .flat_map(|z| {
            (b_lo.y..=b_hi.y).flat_map(move |y| (b_lo.x..=b_hi.x).map(move |x| IVec3::new(x, y, z)))
        })
        .collect();
    let active: Vec<(IVec3, Vec<ActiveGroup>)> = keys
        .par_iter()
        .filter_map(|&key| {
            let c = origin(key) + Vec3::splat(block_size * 0.5);
            let (groups, v) = field.active_groups(c, half_diag);
            (v.abs() <= lip * half_diag + cell).then_some((key, groups))
        })
        .collect();
    if active.len() > MAX_BLOCKS {
        return Err(SurfaceError::TooManyBlocks {
            blocks: active.len(),
            cell,
        });
    }

    // Fine pass: sample each active block's 9^3 corners.
    let blocks: Vec<BlockSamples> = active
        .into_par_iter()
        .map(|(key, groups)| {
            let mut values = Vec::with_capacity((SAMPLES * SAMPLES * SAMPLES) as usize);
            for z in 0..SAMPLES {
                for y in 0..SAMPLES {
                    for x in 0..SAMPLES {
                        // From the global lattice index, so that a sample shared by two blocks
                        // is taken at the same point, bit for bit.
                        let p = lattice_point(key * BLOCK + IVec3::new(x, y, z), cell, grid_offset);
                        values.push(field.eval_subset(p, &groups));
                    }
                }
            }
            BlockSamples {
                key,
                groups,
                values,
            }
        })
        .collect();

    // Vertices: one per sign-changing grid edge, on the edge, refined onto the zero set. Each
    // block makes the vertices of the edges that start inside it (the block holding the other
    // cells of a boundary edge is active too: the surface passes through it).
    // Where the field's Lipschitz bound is loose the neighbour may have been skipped; then the
    // block makes those edges' vertices itself.
    let active_keys: HashSet<IVec3> = blocks.iter().map(|b| b.key).collect();
    let per_block: Vec<Vec<(u64, Vec3, Vec3)>> = blocks
        .par_iter()
        .map(|b| block_edge_vertices(field, b, cell, grid_offset, &active_keys))
        .collect();
    let mut edge_index: HashMap<u64, u32> = HashMap::new();
    let mut vertices = Vec::new();
    let mut normals = Vec::new();
    for list in per_block {
        for (k, p, n) in list {
            if let std::collections::hash_map::Entry::Vacant(e) = edge_index.entry(k) {
                e.insert(vertices.len() as u32);
                vertices.push(p);
                normals.push(n);
            }
        }
    }

    // Faces: per cell, the loops of the marching-cubes contour on the cell's faces, each
    // triangulated; loops that use a face twice get a centre vertex (kept per block).
    let faces: Vec<BlockFaces> = blocks
        .par_iter()
        .map(|b| {
            block_faces(
                field,
                b,
                cell,
                block_size,
                grid_offset,
                &edge_index,
                &vertices,
            )
        })
        .collect();
    let mut triangles = Vec::new();
    let mut missing_quads = 0;
    for f in faces {
        let base = vertices.len() as u32;
        vertices.extend(f.centres.iter().map(|c| c.0));
        normals.extend(f.centres.iter().map(|c| c.1));
        triangles.extend(f.triangles.into_iter().map(|t| {
            t.map(|i| {
                if i & CENTRE_FLAG != 0 {
                    base + (i & !CENTRE_FLAG)
                } else {
                    i
                }
            })
        }));
        missing_quads += f.missing;
    }
    Ok(Polygonised {
        vertices,
        normals,
        triangles,
        missing_quads,
    })
}

/// Side of the cubes over which [`subdivide`] shares one list of active groups, metres.
const GROUP_CELL: f32 = 0.004;

/// A polygonised surface refined once onto the field (see [`subdivide`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Subdivided {
    /// The refined surface: the original vertices first, then one per original edge.
    pub surface: Polygonised,
    /// For each new vertex (index `n + i`, `n` original vertices), the edge it splits.
    pub parents: Vec<[u32; 2]>,
}

/// Split every triangle of `poly` into four at its edge midpoints and move each midpoint onto
/// the zero set of `field` (two Newton steps along the interpolated normal), halving the edge
/// lengths: a closed, manifold input stays closed and manifold, with the same genus.
///
/// This is how a fine truth mesh is made at a fraction of the cost of polygonising at half
/// the cell: one field evaluation pair per new vertex, against a whole narrow band of samples
/// plus root finding and gradients. Evaluations use the groups active within a few millimetres
/// ([`Field::active_groups`], shared per 4 mm cube), so they are exact.
#[must_use]
pub fn subdivide(field: &Field, poly: &Polygonised) -> Subdivided {
    let n = poly.vertices.len() as u32;
    // Unique edges, by sorting the triangles' half-edges.
    let key = |a: u32, b: u32| (u64::from(a.min(b)) << 32) | u64::from(a.max(b));
    let mut half: Vec<(u64, u32)> = poly
        .triangles
        .iter()
        .enumerate()
        .flat_map(|(t, &[a, b, c])| {
            let t = t as u32 * 3;
            [(key(a, b), t), (key(b, c), t + 1), (key(c, a), t + 2)]
        })
        .collect();
    half.par_sort_unstable();
    // Midpoint index per half-edge slot (triangle * 3 + corner), and the parents per midpoint.
    let mut slot_mid = vec![0_u32; half.len()];
    let mut parents: Vec<[u32; 2]> = Vec::with_capacity(half.len() / 2 + 1);
    let mut last = u64::MAX;
    for &(k, slot) in &half {
        if k != last {
            last = k;
            parents.push([(k >> 32) as u32, k as u32]);
        }
        slot_mid[slot as usize] = n + parents.len() as u32 - 1;
    }
    drop(half);
    // Start points and normals.
    let starts: Vec<(Vec3, Vec3)> = parents
        .iter()
        .map(|&[a, b]| {
            let (pa, pb) = (poly.vertices[a as usize], poly.vertices[b as usize]);
            let (na, nb) = (poly.normals[a as usize], poly.normals[b as usize]);
            ((pa + pb) * 0.5, (na + nb).normalize_or(Vec3::Z))
        })
        .collect();
    // Active groups per 4 mm cube holding a midpoint (radius: the cube's half-diagonal plus
    // room for the Newton steps).
    let cube = |p: Vec3| (p / GROUP_CELL).floor().as_ivec3();
    let mut cubes: Vec<IVec3> = starts.iter().map(|&(p, _)| cube(p)).collect();
    cubes.par_sort_unstable_by_key(|c| (c.z, c.y, c.x));
    cubes.dedup();
    let radius = GROUP_CELL * 0.5 * 3.0_f32.sqrt() + 0.001;
    let groups: Vec<Vec<ActiveGroup>> = cubes
        .par_iter()
        .map(|c| {
            let centre = (c.as_vec3() + Vec3::splat(0.5)) * GROUP_CELL;
            field.active_groups(centre, radius).0
        })
        .collect();
    let moved: Vec<(Vec3, Vec3)> = starts
        .par_iter()
        .map(|&(p, nrm)| {
            let c = cube(p);
            let Ok(i) = cubes.binary_search_by_key(&(c.z, c.y, c.x), |c| (c.z, c.y, c.x)) else {
                return (p, nrm);
            };
            let g = &groups[i];
            let mut q = p;
            for _ in 0..2 {
                let f = field.eval_subset(q, g);
                // Steps are tiny (the chord's sagitta); a wild value (never seen) is ignored.
                if f.abs() < 0.001 {
                    q -= nrm * f;
                }
            }
            (q, nrm)
        })
        .collect();
    let mut vertices = poly.vertices.clone();
    let mut normals = poly.normals.clone();
    vertices.extend(moved.iter().map(|m| m.0));
    normals.extend(moved.iter().map(|m| m.1));
    let triangles: Vec<[u32; 3]> = poly
        .triangles
        .iter()
        .enumerate()
        .flat_map(|(t, &[a, b, c])| {
            let [ab, bc, ca] = [slot_mid[t * 3], slot_mid[t * 3 + 1], slot_mid[t * 3 + 2]];
            [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]
        })
        .collect();
    Subdivided {
        surface: Polygonised {
            vertices,
            normals,
            triangles,
            missing_quads: poly.missing_quads,
        },
        parents,
    }
}

/// Corner offsets of a cell: corner `i` is `(i & 1, (i >> 1) & 1, (i >> 2) & 1)`.
const CORNERS: [IVec3; 8] = [
    IVec3::new(0, 0, 0),
    IVec3::new(1, 0, 0),
    IVec3::new(0, 1, 0),
    IVec3::new(1, 1, 0),
    IVec3::new(0, 0, 1),
    IVec3::new(1, 0, 1),
    IVec3::new(0, 1, 1),
    IVec3::new(1, 1, 1),
];

/// The six faces of a cell: corners counter-clockwise seen from outside the cell.
const FACES: [[usize; 4]; 6] = [
    [0, 2, 3, 1], // z = 0, outward -z
    [4, 5, 7, 6], // z = 1, outward +z
    [0, 1, 5, 4], // y = 0, outward -y
    [2, 6, 7, 3], // y = 1, outward +y
    [0, 4, 6, 2], // x = 0, outward -x
    [1, 3, 7, 5], // x = 1, outward +x
];

/// Flag on a triangle corner index that refers to a block's centre vertex.
const CENTRE_FLAG: u32 = 1 << 31;

/// Bits per lattice coordinate in an edge key, and the offset making coordinates non-negative.
const KEY_BITS: u32 = 20;
const KEY_OFFSET: i32 = 1 << (KEY_BITS - 1);

/// Key of the grid edge from lattice point `g` along axis `axis` (0, 1, 2).
#[inline]
fn edge_key(g: IVec3, axis: usize) -> u64 {
    let c = |v: i32| (v + KEY_OFFSET) as u64 & ((1 << KEY_BITS) - 1);
    c(g.x) | (c(g.y) << KEY_BITS) | (c(g.z) << (2 * KEY_BITS)) | ((axis as u64) << (3 * KEY_BITS))
}

/// The cell edge between corners `a` and `b` as (lattice start offset, axis).
#[inline]
fn cell_edge(a: usize, b: usize) -> (IVec3, usize) {
    let (lo, hi) = (a.min(b), a.max(b));
    let axis = match hi ^ lo {
        1 => 0,
        2 => 1,
        _ => 2,
    };
    (CORNERS[lo], axis)
}

const AXES: [IVec3; 3] = [IVec3::X, IVec3::Y, IVec3::Z];

/// Position of global lattice point `g`.
#[inline]
fn lattice_point(g: IVec3, cell: f32, grid_offset: Vec3) -> Vec3 {
    g.as_vec3() * cell + grid_offset
}

fn block_edge_vertices(
    field: &Field,
    b: &BlockSamples,
    cell: f32,
    grid_offset: Vec3,
    active_keys: &HashSet<IVec3>,
) -> Vec<(u64, Vec3, Vec3)> {
    let mut out = Vec::new();
    for z in 0..=BLOCK {
        for y in 0..=BLOCK {
            for x in 0..=BLOCK {
                let l = IVec3::new(x, y, z);
                let v0 = b.values[sample_index(l)];
                // Edges starting on the block's upper faces belong to the next block, unless
                // that block was not sampled.
                let on_upper = l.cmpeq(IVec3::splat(BLOCK));
                let owner_missing = on_upper.any()
                    && !active_keys
                        .contains(&(b.key + IVec3::select(on_upper, IVec3::ONE, IVec3::ZERO)));
                if on_upper.any() && !owner_missing {
                    continue;
                }
                for (axis, &e) in AXES.iter().enumerate() {
                    if l[axis] == BLOCK {
                        continue;
                    }
                    let v1 = b.values[sample_index(l + e)];
                    if (v0 < 0.0) == (v1 < 0.0) {
                        continue;
                    }
                    let g = b.key * BLOCK + l;
                    let p0 = lattice_point(g, cell, grid_offset);
                    let p1 = lattice_point(g + e, cell, grid_offset);
                    let p = edge_root(field, &b.groups, p0, v0, p1, v1);
                    let normal = field
                        .gradient(p, &b.groups, cell * 0.25)
                        .normalize_or(Vec3::Z);
                    out.push((edge_key(b.key * BLOCK + l, axis), p, normal));
                }
            }
        }
    }
    out
}

/// The zero of the field on the segment `p0`-`p1` (values of opposite sign), by the Illinois
/// variant of regula falsi: the vertex stays on its grid edge, so the contour's topology is the
/// sampled one, and lands on the surface to well under a micrometre.
fn edge_root(field: &Field, groups: &[ActiveGroup], p0: Vec3, v0: f32, p1: Vec3, v1: f32) -> Vec3 {
    let (mut a, mut fa, mut b, mut fb) = (0.0_f32, v0, 1.0_f32, v1);
    let mut side = 0;
    let mut t = fa / (fa - fb);
    for _ in 0..3 {
        let ft = field.eval_subset(p0.lerp(p1, t), groups);
        if ft == 0.0 {
            break;
        }
        if (ft < 0.0) == (fa < 0.0) {
            a = t;
            fa = ft;
            if side == -1 {
                fb *= 0.5;
            }
            side = -1;
        } else {
            b = t;
            fb = ft;
            if side == 1 {
                fa *= 0.5;
            }
            side = 1;
        }
        let d = fa - fb;
        t = if d != 0.0 {
            a + (b - a) * (fa / d)
        } else {
            0.5 * (a + b)
        };
        t = t.clamp(a, b);
    }
    p0.lerp(p1, t)
}

struct BlockFaces {
    triangles: Vec<[u32; 3]>,
    /// Centre vertices of loops that use a face twice: position, normal.
    centres: Vec<(Vec3, Vec3)>,
    /// Crossings whose vertex was not found (0 for a closed mesh).
    missing: usize,
}

fn block_faces(
    field: &Field,
    b: &BlockSamples,
    cell: f32,
    block_size: f32,
    grid_offset: Vec3,
    edge_index: &HashMap<u64, u32>,
    vertices: &[Vec3],
) -> BlockFaces {
    let o = b.key.as_vec3() * block_size + grid_offset;
    let mut out = BlockFaces {
        triangles: Vec::new(),
        centres: Vec::new(),
        missing: 0,
    };
    for z in 0..BLOCK {
        for y in 0..BLOCK {
            for x in 0..BLOCK {
                let l = IVec3::new(x, y, z);
                let v: [f32; 8] = CORNERS.map(|c| b.values[sample_index(l + c)]);
                let inside = v.iter().filter(|&&s| s < 0.0).count();
                if inside == 0 || inside == 8 {
                    continue;
                }
                cell_loops(field, b, &v, l, o, cell, edge_index, vertices, &mut out);
            }
        }
    }
    out
}

/// The contour loops of one cell, triangulated into `out`.
///
/// On each face, taken counter-clockwise from outside, every crossing where the boundary
/// enters the inside (sign + to -) is joined to a crossing where it leaves: the next one, or,
/// on a face with four crossings whose bilinear saddle is inside, the one after (the insides
/// join). The two cells sharing a face decide alike from the same four values and traverse it
/// in opposite directions, so every contour segment is used once in each direction: the mesh
/// is closed and edge-manifold, and the loops run counter-clockwise about the outward normal.
#[allow(clippy::too_many_arguments)]
fn cell_loops(
    field: &Field,
    b: &BlockSamples,
    v: &[f32; 8],
    l: IVec3,
    o: Vec3,
    cell: f32,
    edge_index: &HashMap<u64, u32>,
    vertices: &[Vec3],
    out: &mut BlockFaces,
) {
    // Cell edges are named by the lower corner and the axis: slot = corner * 3 + axis.
    let slot = |a: usize, c: usize| {
        let (start, axis) = cell_edge(a, c);
        let corner = (start.x | (start.y << 1) | (start.z << 2)) as usize;
        corner * 3 + axis
    };
    let mut next = [u8::MAX; 24];
    let mut face_of = [u8::MAX; 24];
    for (fi, f) in FACES.iter().enumerate() {
        // Crossings in order round the face: (edge slot, entering the inside).
        let mut cross = [(0_usize, false); 4];
        let mut n = 0;
        for k in 0..4 {
            let (a, c) = (f[k], f[(k + 1) % 4]);
            if (v[a] < 0.0) != (v[c] < 0.0) {
                cross[n] = (slot(a, c), v[c] < 0.0);
                n += 1;
            }
        }
        let mut link = |from: usize, to: usize| {
            next[from] = to as u8;
            face_of[from] = fi as u8;
        };
        match n {
            2 => {
                let (e, x) = if cross[0].1 {
                    (cross[0].0, cross[1].0)
                } else {
                    (cross[1].0, cross[0].0)
                };
                link(e, x);
            }
            4 => {
                // Alternating corners: the bilinear interpolant's saddle value decides whether
                // the two inside corners connect across the face.
                let [c0, c1, c2, c3] = f.map(|i| v[i]);
                let den = c0 + c2 - c1 - c3;
                let saddle = if den != 0.0 {
                    (c0 * c2 - c1 * c3) / den
                } else {
                    0.25 * (c0 + c1 + c2 + c3)
                };
                let join = saddle < 0.0;
                // Entering crossings are at positions i with cross[i].1; the exit is the next
                // crossing (separate insides) or the one three steps on (joined insides).
                for i in 0..4 {
                    if cross[i].1 {
                        let j = if join { (i + 3) % 4 } else { (i + 1) % 4 };
                        link(cross[i].0, cross[j].0);
                    }
                }
            }
            _ => {}
        }
    }
    let global = |s: usize| -> Option<u32> {
        let corner = s / 3;
        let axis = s % 3;
        let start = CORNERS[corner];
        edge_index
            .get(&edge_key(b.key * BLOCK + l + start, axis))
            .copied()
    };
    let mut seen = [false; 24];
    for s0 in 0..24 {
        if next[s0] == u8::MAX || seen[s0] {
            continue;
        }
        // Follow the loop.
        let mut ids = [0_u32; 12];
        let mut faces_used = 0_u8;
        let mut repeated = false;
        let mut n = 0;
        let mut s = s0;
        let mut broken = false;
        while !seen[s] {
            seen[s] = true;
            let Some(id) = global(s) else {
                broken = true;
                break;
            };
            if n < ids.len() {
                ids[n] = id;
                n += 1;
            }
            let f = face_of[s];
            if f == u8::MAX {
                broken = true;
                break;
            }
            if faces_used & (1 << f) != 0 {
                repeated = true;
            }
            faces_used |= 1 << f;
            s = next[s] as usize;
            if s >= 24 {
                broken = true;
                break;
            }
        }
        if broken || n < 3 {
            out.missing += 1;
            continue;
        }
        let ids = &ids[..n];
        if repeated {
            // A loop that crosses one face twice: a centre vertex keeps every triangle edge
            // either a contour segment or private to this loop.
            let mut c = ids.iter().map(|&i| vertices[i as usize]).sum::<Vec3>() / n as f32;
            let cell_lo = o + l.as_vec3() * cell;
            let gr = field.gradient(c, &b.groups, cell * 0.25);
            let fc = field.eval_subset(c, &b.groups);
            let gg = gr.length_squared();
            if gg > 1e-12 {
                c = (c - gr * (fc / gg)).clamp(cell_lo, cell_lo + Vec3::splat(cell));
            }
            let ci = CENTRE_FLAG | out.centres.len() as u32;
            out.centres.push((c, gr.normalize_or(Vec3::Z)));
            for k in 0..n {
                out.triangles.push([ci, ids[k], ids[(k + 1) % n]]);
            }
        } else if n == 4 {
            let p = [ids[0], ids[1], ids[2], ids[3]].map(|i| vertices[i as usize]);
            if p[0].distance_squared(p[2]) <= p[1].distance_squared(p[3]) {
                out.triangles.push([ids[0], ids[1], ids[2]]);
                out.triangles.push([ids[0], ids[2], ids[3]]);
            } else {
                out.triangles.push([ids[1], ids[2], ids[3]]);
                out.triangles.push([ids[1], ids[3], ids[0]]);
            }
        } else {
            // Every face differs, so no two loop vertices off the loop's own segments share a
            // face: the fan's diagonals belong to this cell alone.
            for k in 1..n - 1 {
                out.triangles.push([ids[0], ids[k], ids[k + 1]]);
            }
        }
    }
}

/// Count undirected edges used by other than exactly two triangles with opposite directions;
/// 0 means the mesh is closed and edge-manifold.
#[must_use]
pub fn open_or_nonmanifold_edges(triangles: &[[u32; 3]]) -> usize {
    // Sort (min, max, direction) keys: an edge is good when exactly one forward and one
    // backward use appear.
    let mut keys: Vec<u64> = Vec::with_capacity(triangles.len() * 3);
    for t in triangles {
        for i in 0..3 {
            let (a, b) = (t[i], t[(i + 1) % 3]);
            let (lo, hi, dir) = if a < b { (a, b, 0) } else { (b, a, 1) };
            keys.push((u64::from(lo) << 33) | (u64::from(hi) << 1) | dir);
        }
    }
    keys.sort_unstable();
    let mut bad = 0;
    let mut i = 0;
    while i < keys.len() {
        let edge = keys[i] >> 1;
        let mut j = i;
        while j < keys.len() && keys[j] >> 1 == edge {
            j += 1;
        }
        let good = j - i == 2 && keys[i] & 1 == 0 && keys[i + 1] & 1 == 1;
        if !good {
            bad += 1;
        }
        i = j;
    }
    bad
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::implicit::{Group, Primitive};

    #[test]
    fn sphere_is_closed_and_accurate() {
        let field = Field {
            groups: vec![Group {
                name: "ball",
                prims: vec![Primitive::sphere(Vec3::new(0.001, 0.002, 0.0), 0.02)],
                k_inner: 0.0,
                k_outer: 0.0,
                inflations: vec![],
            }],
        };
        let m = polygonise(&field, 0.001).unwrap();
        eprintln!(
            "missing {} open {}",
            m.missing_quads,
            open_or_nonmanifold_edges(&m.triangles)
        );
        assert_eq!(m.missing_quads, 0);
        assert_eq!(open_or_nonmanifold_edges(&m.triangles), 0);
        for p in &m.vertices {
            let r = (*p - Vec3::new(0.001, 0.002, 0.0)).length();
            assert!((r - 0.02).abs() < 1e-5, "{r}");
        }
        // Outward orientation: positive signed volume close to the sphere's.
        let vol: f64 = m
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.vertices[i as usize].as_dvec3());
                a.dot(b.cross(c)) / 6.0
            })
            .sum();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.02f64.powi(3);
        assert!((vol / exact - 1.0).abs() < 0.01, "{vol} vs {exact}");
        assert!(polygonise(&field, 0.0).is_err());
    }

    #[test]
    fn subdivision_halves_edges_on_the_surface_and_stays_closed() {
        let centre = Vec3::new(0.001, 0.002, 0.0);
        let field = Field {
            groups: vec![Group {
                name: "ball",
                prims: vec![Primitive::sphere(centre, 0.02)],
                k_inner: 0.0,
                k_outer: 0.0,
                inflations: vec![],
            }],
        };
        let coarse = polygonise(&field, 0.002).unwrap();
        let fine = subdivide(&field, &coarse);
        let m = &fine.surface;
        assert_eq!(m.triangles.len(), 4 * coarse.triangles.len());
        assert_eq!(m.vertices.len(), coarse.vertices.len() + fine.parents.len());
        assert_eq!(open_or_nonmanifold_edges(&m.triangles), 0);
        // Euler characteristic 2 (V - E + F with E = 3F / 2): still one sphere.
        let (v, f) = (m.vertices.len() as i64, m.triangles.len() as i64);
        assert_eq!(v - 3 * f / 2 + f, 2);
        for p in &m.vertices {
            let r = (*p - centre).length();
            assert!((r - 0.02).abs() < 1e-5, "{r}");
        }
        let longest = |m: &Polygonised| {
            m.triangles
                .iter()
                .flat_map(|t| (0..3).map(move |i| (t[i], t[(i + 1) % 3])))
                .map(|(a, b)| m.vertices[a as usize].distance(m.vertices[b as usize]))
                .fold(0.0_f32, f32::max)
        };
        let (lc, lf) = (longest(&coarse), longest(m));
        assert!(lf < 0.55 * lc, "longest edge {lf} vs {lc}");
        // Each new vertex splits an edge of the coarse mesh.
        for (i, &[a, b]) in fine.parents.iter().enumerate() {
            let mid = (coarse.vertices[a as usize] + coarse.vertices[b as usize]) * 0.5;
            assert!(m.vertices[coarse.vertices.len() + i].distance(mid) < 1e-4);
        }
    }
}
