//! BVH construction: Morton-code splits at the top, binned surface area heuristic (SAH) below.
//!
//! The triangles are sorted by the 30-bit Morton code of their centroids (three radix passes)
//! and split top-down at the highest differing code bit (the LBVH construction: each split is a
//! spatial-median plane of an octree cell, found by binary search) until a node holds at most
//! [`MORTON_NODE`] triangles. Those small nodes are finished by binned SAH: bin the centroids
//! into [`BINS`] slabs along the widest centroid axis, sweep for the cheapest split (traversal
//! cost 1, intersection cost 1 per triangle), and split down to leaves of at most [`MAX_LEAF`]
//! triangles. Below [`MAX_DEPTH`] - 40 levels a node falls back to median splits, so the depth
//! (and the traversal stack) is bounded whatever the input.
//!
//! Why: the peer benchmark builds 301k triangles on one core, and every SAH level is two passes
//! over all triangles; Morton splits cost one radix sort for all the top levels together (see
//! [`MORTON_NODE`] for the measurements). In the SAH part the children's boxes come from the
//! bins of the chosen split and the partition pass gathers their centroid boxes, so no pass is
//! spent on bounds; binning alternates between two bin sets, because consecutive triangles
//! usually fall in the same bin and one set would chain every update on the previous store.
//! Triangles are 28-byte records (box and id; the centroid is recomputed as `min + max`, twice
//! the centroid, which bins the same) permuted in place, so every pass reads contiguous memory.

use glam::Vec3;

use super::{Bvh, Node};

/// Centroid bins per axis.
pub const BINS: usize = 16;
/// Most triangles in a leaf.
pub const MAX_LEAF: usize = 4;
/// Deepest a leaf can be.
pub const MAX_DEPTH: usize = 96;
/// Depth after which splits are object medians (halving: at most 32 more levels for u32 counts).
const SAH_DEPTH: usize = MAX_DEPTH - 40;

#[derive(Clone, Copy)]
struct Bin {
    min: Vec3,
    max: Vec3,
    count: u32,
}

const EMPTY_BIN: Bin = Bin {
    min: Vec3::splat(f32::INFINITY),
    max: Vec3::splat(f32::NEG_INFINITY),
    count: 0,
};

impl Bin {
    #[inline]
    fn add(&mut self, p: &Prim) {
        self.min = self.min.min(p.min);
        self.max = self.max.max(p.max);
        self.count += 1;
    }

    #[inline]
    fn merge(&self, o: &Bin) -> Bin {
        Bin {
            min: self.min.min(o.min),
            max: self.max.max(o.max),
            count: self.count + o.count,
        }
    }
}

#[inline]
fn half_area(min: Vec3, max: Vec3) -> f32 {
    let e = (max - min).max(Vec3::ZERO);
    e.x * e.y + e.y * e.z + e.z * e.x
}

/// A triangle's box and id.
#[derive(Clone, Copy)]
struct Prim {
    min: Vec3,
    max: Vec3,
    id: u32,
}

impl Prim {
    /// Twice the box centre.
    #[inline]
    fn c2(&self) -> Vec3 {
        self.min + self.max
    }
}

/// A node waiting to be split: its slot, its triangles `start..end`, its depth and the box of
/// its triangles' doubled centroids (its own box is already in its slot).
struct Task {
    node: usize,
    start: usize,
    end: usize,
    depth: usize,
    cmin: Vec3,
    cmax: Vec3,
}

fn widest(e: Vec3) -> usize {
    if e.x >= e.y && e.x >= e.z {
        0
    } else if e.y >= e.z {
        1
    } else {
        2
    }
}

/// Build the tree over triangles given by their corners.
pub(crate) fn build(tris: Vec<[Vec3; 3]>) -> Bvh {
    let n = tris.len();
    let mut clo = Vec3::splat(f32::INFINITY);
    let mut chi = Vec3::splat(f32::NEG_INFINITY);
    let prims: Vec<Prim> = tris
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let p = Prim {
                min: t[0].min(t[1]).min(t[2]),
                max: t[0].max(t[1]).max(t[2]),
                id: i as u32,
            };
            clo = clo.min(p.c2());
            chi = chi.max(p.c2());
            p
        })
        .collect();
    let mut nodes: Vec<Node> = Vec::with_capacity((2 * n / MAX_LEAF).max(1) + 1);
    nodes.push(Node {
        min: Vec3::ZERO,
        count: 0,
        max: Vec3::ZERO,
        first: 0,
    });
    if n == 0 {
        return Bvh {
            nodes,
            tris,
            ids: Vec::new(),
            wide: Vec::new(),
        };
    }
    let (codes, mut prims) = morton_sort(prims, clo, chi);
    morton_rec(&mut prims, &codes, 0, n, 0, 0, &mut nodes);
    let sorted: Vec<[Vec3; 3]> = prims.iter().map(|p| tris[p.id as usize]).collect();
    let ids = prims.iter().map(|p| p.id).collect();
    let wide = super::wide::collapse(&nodes, n);
    Bvh {
        nodes,
        tris: sorted,
        ids,
        wide,
    }
}

/// Most triangles under a node split by Morton code; below this, binned SAH. Measured on the
/// peer mesh (301k triangles, one core, CPU time on a loaded machine): all-SAH builds in
/// ~120 ms, 1024 in ~75, 16 in ~50, 8 in ~45, pure Morton (4) in ~38, and the 20k
/// closest-point queries take the same time (within 5 %) on all of them, so the Morton top
/// costs the queries nothing there while the SAH bottom keeps leaves tight on unevenly
/// tessellated meshes.
pub const MORTON_NODE: usize = 8;

/// The prims sorted by the 30-bit Morton code of their centroid over `lo..hi` (doubled
/// centroids), with the sorted codes. LSD radix sort, three 10-bit passes.
fn morton_sort(prims: Vec<Prim>, lo: Vec3, hi: Vec3) -> (Vec<u32>, Vec<Prim>) {
    let scale = Vec3::splat(1023.0) / (hi - lo).max(Vec3::splat(f32::MIN_POSITIVE));
    let spread = |v: u32| {
        let mut x = v & 0x3ff;
        x = (x | (x << 16)) & 0x0300_00ff;
        x = (x | (x << 8)) & 0x0300_f00f;
        x = (x | (x << 4)) & 0x030c_30c3;
        (x | (x << 2)) & 0x0924_9249
    };
    let mut keys: Vec<(u32, u32)> = prims
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let g = ((p.c2() - lo) * scale)
                .max(Vec3::ZERO)
                .min(Vec3::splat(1023.0));
            let code = spread(g.x as u32) | (spread(g.y as u32) << 1) | (spread(g.z as u32) << 2);
            (code, i as u32)
        })
        .collect();
    let mut tmp = vec![(0u32, 0u32); keys.len()];
    for pass in 0..3 {
        let shift = 10 * pass;
        let mut count = [0usize; 1025];
        for &(c, _) in &keys {
            count[((c >> shift) & 0x3ff) as usize + 1] += 1;
        }
        for b in 0..1024 {
            count[b + 1] += count[b];
        }
        for &kv in &keys {
            let b = ((kv.0 >> shift) & 0x3ff) as usize;
            tmp[count[b]] = kv;
            count[b] += 1;
        }
        std::mem::swap(&mut keys, &mut tmp);
    }
    let sorted = keys.iter().map(|&(_, i)| prims[i as usize]).collect();
    (keys.into_iter().map(|(c, _)| c).collect(), sorted)
}

/// Build node `node` over `prims[start..end]` (sorted by Morton code): split at the highest
/// differing code bit while the node is large, then binned SAH. Returns the node's box.
fn morton_rec(
    prims: &mut [Prim],
    codes: &[u32],
    start: usize,
    end: usize,
    node: usize,
    depth: usize,
    nodes: &mut Vec<Node>,
) -> (Vec3, Vec3) {
    let (a, b) = (codes[start], codes[end - 1]);
    if end - start <= MORTON_NODE || a == b {
        let mut side = Side::new(EMPTY_BIN);
        for p in &prims[start..end] {
            side.bounds.add(p);
            side.add_centroid(p.c2());
        }
        nodes[node].min = side.bounds.min;
        nodes[node].max = side.bounds.max;
        sah_subtree(
            prims,
            nodes,
            Task {
                node,
                start,
                end,
                depth,
                cmin: side.cmin,
                cmax: side.cmax,
            },
        );
        return (side.bounds.min, side.bounds.max);
    }
    let bit = 31 - (a ^ b).leading_zeros();
    // Codes in the range share every bit above `bit`; the split is where `bit` turns on.
    let mid = start + codes[start..end].partition_point(|c| c & (1 << bit) == 0);
    let left = nodes.len();
    for _ in 0..2 {
        nodes.push(Node {
            min: Vec3::ZERO,
            count: 0,
            max: Vec3::ZERO,
            first: 0,
        });
    }
    nodes[node].count = 0;
    nodes[node].first = left as u32;
    let (l0, l1) = morton_rec(prims, codes, start, mid, left, depth + 1, nodes);
    let (r0, r1) = morton_rec(prims, codes, mid, end, left + 1, depth + 1, nodes);
    let (lo, hi) = (l0.min(r0), l1.max(r1));
    nodes[node].min = lo;
    nodes[node].max = hi;
    (lo, hi)
}

/// Binned-SAH build of the subtree of `root` (whose box is already set).
fn sah_subtree(prims: &mut [Prim], nodes: &mut Vec<Node>, root: Task) {
    let mut work = vec![root];
    while let Some(t) = work.pop() {
        let count = t.end - t.start;
        if count <= MAX_LEAF {
            nodes[t.node].count = count as u32;
            nodes[t.node].first = t.start as u32;
            continue;
        }
        let idx = &mut prims[t.start..t.end];
        let cext = t.cmax - t.cmin;
        let axis = widest(cext);
        let split = if t.depth < SAH_DEPTH && cext[axis] > 0.0 {
            sah_split(idx, axis, t.cmin[axis], cext[axis])
        } else {
            None
        };
        let (mid, l, r) = match split {
            Some(s) => s,
            None => median_split(idx, axis),
        };
        let left = nodes.len();
        nodes.push(Node {
            min: l.bounds.min,
            count: 0,
            max: l.bounds.max,
            first: 0,
        });
        nodes.push(Node {
            min: r.bounds.min,
            count: 0,
            max: r.bounds.max,
            first: 0,
        });
        nodes[t.node].count = 0;
        nodes[t.node].first = left as u32;
        let depth = t.depth + 1;
        work.push(Task {
            node: left + 1,
            start: t.start + mid,
            end: t.end,
            depth,
            cmin: r.cmin,
            cmax: r.cmax,
        });
        work.push(Task {
            node: left,
            start: t.start,
            end: t.start + mid,
            depth,
            cmin: l.cmin,
            cmax: l.cmax,
        });
    }
}

/// A child's box and the box of its doubled centroids.
struct Side {
    bounds: Bin,
    cmin: Vec3,
    cmax: Vec3,
}

impl Side {
    fn new(bounds: Bin) -> Self {
        Self {
            bounds,
            cmin: Vec3::splat(f32::INFINITY),
            cmax: Vec3::splat(f32::NEG_INFINITY),
        }
    }

    #[inline]
    fn add_centroid(&mut self, c: Vec3) {
        self.cmin = self.cmin.min(c);
        self.cmax = self.cmax.max(c);
    }
}

#[inline]
fn bin_of(c: f32, lo: f32, scale: f32) -> usize {
    // `as usize` saturates: negative rounding noise lands in bin 0.
    (((c - lo) * scale) as usize).min(BINS - 1)
}

/// Split `idx` at the cheapest SAH bin boundary along `axis` (doubled-centroid range `lo` +
/// `ext`): partitions in place and returns the left count and both sides, or `None` if every
/// triangle falls in one bin.
fn sah_split(idx: &mut [Prim], axis: usize, lo: f32, ext: f32) -> Option<(usize, Side, Side)> {
    let scale = BINS as f32 / ext;
    let mut bins = [[EMPTY_BIN; BINS]; 2];
    let mut pairs = idx.chunks_exact(2);
    for pair in &mut pairs {
        bins[0][bin_of(pair[0].c2()[axis], lo, scale)].add(&pair[0]);
        bins[1][bin_of(pair[1].c2()[axis], lo, scale)].add(&pair[1]);
    }
    for p in pairs.remainder() {
        bins[0][bin_of(p.c2()[axis], lo, scale)].add(p);
    }
    let bins: [Bin; BINS] = std::array::from_fn(|b| bins[0][b].merge(&bins[1][b]));
    // Right-to-left sweep: the union of bins b.. for every b.
    let mut right = [EMPTY_BIN; BINS];
    let mut acc = EMPTY_BIN;
    for b in (1..BINS).rev() {
        acc = acc.merge(&bins[b]);
        right[b] = acc;
    }
    let mut best = (f32::INFINITY, 0usize, EMPTY_BIN);
    let mut acc = EMPTY_BIN;
    for b in 1..BINS {
        acc = acc.merge(&bins[b - 1]);
        let rb = &right[b];
        if acc.count == 0 || rb.count == 0 {
            continue;
        }
        let cost = half_area(acc.min, acc.max) * acc.count as f32
            + half_area(rb.min, rb.max) * rb.count as f32;
        if cost < best.0 {
            best = (cost, b, acc);
        }
    }
    if !best.0.is_finite() {
        return None;
    }
    let (_, split, lbin) = best;
    let mut l = Side::new(lbin);
    let mut r = Side::new(right[split]);
    // Hoare partition on the same bin computation as the binning, so the counts (and boxes)
    // of the two sides are exactly the bins'.
    let goes_left = |p: &Prim| bin_of(p.c2()[axis], lo, scale) < split;
    let (mut i, mut j) = (0usize, idx.len());
    loop {
        while i < j && goes_left(&idx[i]) {
            l.add_centroid(idx[i].c2());
            i += 1;
        }
        while i < j && !goes_left(&idx[j - 1]) {
            r.add_centroid(idx[j - 1].c2());
            j -= 1;
        }
        if i >= j {
            break;
        }
        idx.swap(i, j - 1);
        l.add_centroid(idx[i].c2());
        r.add_centroid(idx[j - 1].c2());
        i += 1;
        j -= 1;
    }
    debug_assert_eq!(i as u32, lbin.count);
    Some((i, l, r))
}

/// Split at the median centroid along `axis`; returns the left count and both sides.
fn median_split(idx: &mut [Prim], axis: usize) -> (usize, Side, Side) {
    let mid = idx.len() / 2;
    idx.select_nth_unstable_by(mid, |a, b| a.c2()[axis].total_cmp(&b.c2()[axis]));
    let side = |part: &[Prim]| {
        let mut s = Side::new(EMPTY_BIN);
        for p in part {
            s.bounds.add(p);
            s.add_centroid(p.c2());
        }
        s
    };
    (mid, side(&idx[..mid]), side(&idx[mid..]))
}
