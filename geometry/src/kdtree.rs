//! A static k-d tree over 3D points for nearest, k-nearest and radius queries.
//!
//! Our own rather than `kiddo`: the geometry benchmark (`limbrig bench geometry`, and the
//! `kdtree_*` criterion benches, which run kiddo 5's `ImmutableKdTree` beside it) showed kiddo's
//! k-nearest query several times slower than needed for outlier removal and normal estimation
//! (it allocates and heap-sorts per query), and its 1-NN no faster. This tree:
//!
//! - splits at the median of the widest axis of each node's points, so it is balanced and the
//!   build is `O(n log n)` with `select_nth_unstable`;
//! - stores the points themselves (not indices) in leaf order, [`LEAF`] per leaf, so a leaf scan
//!   reads contiguous memory;
//! - lays nodes out depth-first (left child next to its parent), 32 bytes each, holding the
//!   tight box of their points: pruning by the distance to that box, rather than to the
//!   (unbounded) k-d cell, is what makes queries off the surface cheap (ICP's first iterations,
//!   closest-point queries near a scan);
//! - keeps the k best in a small sorted array, with no allocation per query;
//! - records each node's k-d cell and parent, so a query near an earlier one can start at the
//!   earlier answer's leaf and climb only until its ball fits inside a cell
//!   (`nearest_from`, ICP's correspondence search: once the alignment settles that is a leaf
//!   and a few box tests, not a descent from the root).
//!
//! "k-NN of every point" jobs (normals, outlier removal) go leaf by leaf through
//! [`KdTree::self_knn_in_leaf_unordered`]: one k-NN query from the leaf's centre (seeded with
//! the previous leaf's answer) bounds every leaf point's k-th distance, the leaves near the leaf
//! are gathered once, and each point scans only those within its own bound. Exact (tested
//! against brute force), and several times faster than one query per point.
//! [`KdTree::self_knn_distances_in_leaf`] is the distances-only form for outlier removal: it
//! scans the gathered leaves from per-coordinate copies of the points in a vectorised loop and
//! picks the k-th by interpolated counting instead of a general selection.

use glam::Vec3;

/// Most points per leaf.
pub const LEAF: usize = 12;

/// The next leaf's k-th distance is predicted as the last leaf's largest times 1.2 (squared
/// here): neighbouring leaves of a scan have similar density, and a miss only costs that point
/// a single query.
const PREDICT_MARGIN: f32 = 1.21;

/// The same for [`KdTree::self_knn_distances_in_leaf`], whose selection is cheap enough that
/// fewer misses (each a full query) pay for the wider gather: 1.2 in distance, squared.
const DISTANCES_MARGIN: f32 = 1.44;

/// Errors from building a tree.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KdTreeError {
    /// More points than a `u32` index can address.
    #[error("{0} points is more than the k-d tree supports (2^31 - 1); split the cloud")]
    TooManyPoints(usize),
    /// A point is NaN or infinite.
    #[error("point {0} has a non-finite coordinate; filter invalid points before indexing")]
    NonFinite(usize),
}

/// A neighbour found by a query: the point's index and its squared distance (m^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Index into the indexed point slice.
    pub index: u32,
    /// Squared Euclidean distance, square metres.
    pub distance_squared: f32,
}

/// A node with the tight box of its points. Interior: left child is the next node, right child
/// at `b`. Leaf (`a` has [`LEAF_BIT`]): points `a & !LEAF_BIT .. b` in leaf order.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: Vec3,
    a: u32,
    max: Vec3,
    b: u32,
}

const LEAF_BIT: u32 = 1 << 31;

impl Node {
    #[inline]
    fn dist2(&self, q: Vec3) -> f32 {
        let d = (self.min - q).max(q - self.max).max(Vec3::ZERO);
        d.length_squared()
    }

    #[inline]
    fn leaf(&self) -> Option<std::ops::Range<usize>> {
        (self.a & LEAF_BIT != 0).then_some((self.a & !LEAF_BIT) as usize..self.b as usize)
    }
}

/// A static k-d tree over a point slice (indices refer to that slice).
#[derive(Clone)]
pub struct KdTree {
    nodes: Vec<Node>,
    /// Points in leaf order.
    points: Vec<Vec3>,
    /// Original index of each point in leaf order.
    ids: Vec<u32>,
    /// Node index of each leaf, in leaf order.
    leaves: Vec<u32>,
    /// Each node's k-d cell (the region its splits assign to it, unbounded at the outside) and
    /// parent, for searches that start at a leaf and climb ([`Self::nearest_from`]).
    cells: Vec<Cell>,
    /// The points in leaf order again, one coordinate per array, for vectorised scans
    /// ([`Self::self_knn_distances_in_leaf`]).
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Distinguishes trees, so a scratch reused across trees never reuses another's gather.
    id: u64,
}

/// Source of [`KdTree`] ids.
static NEXT_TREE_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// A node's k-d cell and its parent ([`NO_NODE`] for the root). Every indexed point outside
/// the node's subtree lies outside the cell (on the far side of an ancestor's split plane), so
/// a query ball inside the cell meets only the subtree's points.
#[derive(Debug, Clone, Copy)]
struct Cell {
    min: Vec3,
    parent: u32,
    max: Vec3,
}

impl Cell {
    /// Whether the box `lo..=hi` lies strictly inside the cell.
    #[inline]
    fn contains_box(&self, lo: Vec3, hi: Vec3) -> bool {
        lo.cmpgt(self.min).all() && hi.cmplt(self.max).all()
    }

    /// Whether the ball of radius `r` about `q` lies strictly inside the cell.
    #[inline]
    fn contains_ball(&self, q: Vec3, r: f32) -> bool {
        (q - r).cmpgt(self.min).all() && (q + r).cmplt(self.max).all()
    }
}

/// No node (a root's parent, an absent hint).
pub(crate) const NO_NODE: u32 = u32::MAX;

/// Reusable buffers for [`KdTree::self_knn_in_leaf`].
#[derive(Debug, Default, Clone)]
pub struct SelfKnnScratch {
    centre: Vec<Neighbour>,
    /// Leaf nodes that may hold neighbours of the current leaf's points.
    near: Vec<u32>,
    distances: Vec<Neighbour>,
    stack: Vec<usize>,
    /// Predicted squared k-th distance for the next leaf (0: none), from the last leaf.
    predict: f32,
    /// The gathered points as ranges of leaf-order slots (adjacent leaves merged), for
    /// [`KdTree::self_knn_distances_in_leaf`]'s vectorised scan.
    ranges: Vec<(u32, u32)>,
    /// The leaves gathered for a pair of sibling leaves (`pair`: tree id, parent node, squared
    /// radius), shared by both.
    pair_near: Vec<u32>,
    pair: (u64, u32, f32),
    /// One point's squared distances to the gathered points.
    d2: Vec<f32>,
    /// Those within the bound.
    within: Vec<f32>,
    /// The k squared distances handed to the caller.
    kd: Vec<f32>,
}

impl std::fmt::Debug for KdTree {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdTree")
            .field("len", &self.points.len())
            .field("nodes", &self.nodes.len())
            .finish()
    }
}

/// The k best so far, sorted by distance (a small insertion-sorted array).
struct Best<'a> {
    buf: &'a mut Vec<Neighbour>,
    k: usize,
    /// Distance of the k-th best (infinite until k are found).
    worst: f32,
}

impl Best<'_> {
    #[inline]
    fn push(&mut self, index: u32, d: f32) {
        let item = Neighbour {
            index,
            distance_squared: d,
        };
        if self.buf.len() < self.k {
            self.buf.push(item);
        } else if let Some(last) = self.buf.last_mut() {
            *last = item;
        }
        // Shift larger entries up one slot, then write: element moves rather than swaps
        // (a swap's 16-byte load overlaps the previous iteration's store, which stalls
        // store-to-load forwarding; this was 40 % of the k-NN search).
        let mut i = self.buf.len() - 1;
        while i > 0 && self.buf[i - 1].distance_squared > d {
            self.buf[i] = self.buf[i - 1];
            i -= 1;
        }
        self.buf[i] = item;
        if self.buf.len() == self.k {
            self.worst = self.buf[self.k - 1].distance_squared;
        }
    }
}

/// The best point of a nearest-point search so far: squared distance, slot, leaf node.
struct Nearest {
    d2: f32,
    slot: u32,
    leaf: u32,
}

impl Nearest {
    /// Nothing found yet, searching within `max_distance` (pushes need `d < d2`; one ulp up
    /// keeps a point exactly at the bound).
    fn within(max_distance: f32) -> Self {
        let bound = max_distance * max_distance;
        Self {
            d2: if bound.is_finite() {
                bound.next_up_()
            } else {
                bound
            },
            slot: NO_NODE,
            leaf: NO_NODE,
        }
    }

    fn found(&self) -> Option<Neighbour> {
        (self.slot != NO_NODE).then_some(Neighbour {
            index: self.slot,
            distance_squared: self.d2,
        })
    }
}

impl KdTree {
    /// Build over the points.
    ///
    /// # Errors
    /// [`KdTreeError::TooManyPoints`], [`KdTreeError::NonFinite`].
    pub fn build(points: &[Vec3]) -> Result<Self, KdTreeError> {
        if points.len() >= LEAF_BIT as usize {
            return Err(KdTreeError::TooManyPoints(points.len()));
        }
        if let Some(i) = points.iter().position(|p| !p.is_finite()) {
            return Err(KdTreeError::NonFinite(i));
        }
        let mut items: Vec<(Vec3, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (*p, i as u32))
            .collect();
        let mut nodes = Vec::with_capacity(2 * points.len() / LEAF + 2);
        let mut cells = Vec::with_capacity(2 * points.len() / LEAF + 2);
        if !items.is_empty() {
            let all = Cell {
                min: Vec3::NEG_INFINITY,
                parent: NO_NODE,
                max: Vec3::INFINITY,
            };
            build_rec(&mut items, 0, all, &mut nodes, &mut cells);
        }
        let (points, ids): (Vec<Vec3>, Vec<u32>) = items.into_iter().unzip();
        let leaves = (0..nodes.len() as u32)
            .filter(|&i| nodes[i as usize].leaf().is_some())
            .collect();
        let points: Vec<Vec3> = points;
        Ok(Self {
            xs: points.iter().map(|p| p.x).collect(),
            ys: points.iter().map(|p| p.y).collect(),
            zs: points.iter().map(|p| p.z).collect(),
            id: NEXT_TREE_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            nodes,
            points,
            ids,
            leaves,
            cells,
        })
    }

    /// Number of indexed points.
    #[must_use]
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the tree is empty.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The original indices of the points in the tree's leaf order: iterating batch queries in
    /// this order keeps consecutive queries in the same leaves (much better cache use).
    #[must_use]
    pub fn leaf_order(&self) -> &[u32] {
        &self.ids
    }

    /// Number of leaves (for [`Self::self_knn_in_leaf`]).
    #[must_use]
    pub fn leaf_count(&self) -> usize {
        self.leaves.len()
    }

    /// The `k` nearest indexed points of every indexed point of leaf `leaf` (`0..leaf_count()`),
    /// closest first and including the point itself: `f(point_index, neighbours)` per point.
    ///
    /// The batch form of [`Self::knn_into`] for "k-NN of every point" jobs, several times
    /// faster (see [`Self::self_knn_in_leaf_unordered`], which this sorts). Exact: the same
    /// distances as `knn_into` (ties may order differently).
    pub fn self_knn_in_leaf(
        &self,
        leaf: usize,
        k: usize,
        scratch: &mut SelfKnnScratch,
        mut f: impl FnMut(u32, &[Neighbour]),
    ) {
        self.self_knn_core(leaf, k, scratch, |i, nb| {
            nb.sort_unstable_by(|a, b| a.distance_squared.total_cmp(&b.distance_squared));
            f(i, nb);
        });
    }

    /// As [`Self::self_knn_in_leaf`], but each point's `k` neighbours come in no particular
    /// order: for jobs that only sum or accumulate over them (outlier statistics, covariances),
    /// which saves the sort.
    ///
    /// Fast path: the previous leaf's largest k-th distance (times a margin) predicts this
    /// leaf's; the leaves within it are gathered and every point whose k-th neighbour is inside
    /// it is exact (all points not gathered are farther); misses are answered alone.
    /// Otherwise one k-NN query from the leaf's box centre gives k points; the farthest of them from a
    /// leaf point `p` bounds `p`'s k-th neighbour distance (they are k distinct points). The
    /// leaves within the largest such bound of the leaf's box are gathered once; each point then
    /// scans only those gathered leaves whose box is within its own bound, keeps the candidates
    /// inside the bound (a branch-free compaction) and selects its k nearest among them. Exact:
    /// the same distances as `knn_into`.
    pub fn self_knn_in_leaf_unordered(
        &self,
        leaf: usize,
        k: usize,
        scratch: &mut SelfKnnScratch,
        mut f: impl FnMut(u32, &[Neighbour]),
    ) {
        self.self_knn_core(leaf, k, scratch, |i, nb| f(i, nb));
    }

    /// Leaf `leaf`'s node, point range and the k a self k-NN over it can return (None: no such
    /// leaf, or nothing to find).
    fn self_knn_leaf(
        &self,
        leaf: usize,
        k: usize,
    ) -> Option<(Node, std::ops::Range<usize>, usize)> {
        let node = self.leaves.get(leaf).map(|&n| self.nodes[n as usize])?;
        let range = node.leaf()?;
        let k = k.min(self.points.len());
        (k > 0).then_some((node, range, k))
    }

    /// The squared distances from every point of leaf `leaf` to its `k` nearest indexed
    /// points (itself included), in no particular order: `f(point_index, distances)` per point.
    /// For jobs that need only the distances (statistical outlier removal).
    ///
    /// The same distances as [`Self::self_knn_in_leaf_unordered`], faster: on the predicted
    /// path the gathered leaves' points are copied once per leaf into one array per
    /// coordinate, so each point's distances are a branch-free loop the compiler vectorises,
    /// and the k-th is selected among plain `u32` keys.
    pub fn self_knn_distances_in_leaf(
        &self,
        leaf: usize,
        k: usize,
        scratch: &mut SelfKnnScratch,
        mut f: impl FnMut(u32, &[f32]),
    ) {
        let Some((node, range, k)) = self.self_knn_leaf(leaf, k) else {
            return;
        };
        // The second of two sibling leaves keeps the radius its sibling gathered with (the
        // gather is shared, see `gather_ranges`).
        let me = self.leaves[leaf];
        let r2 = match scratch.pair {
            (id, parent, pair_r2) if id == self.id && parent == self.cells[me as usize].parent => {
                pair_r2
            }
            _ => scratch.predict,
        };
        if r2 > 0.0 && r2.is_finite() {
            if self.gather_ranges(leaf, &node, r2, k, scratch).is_some() {
                let (mut kth_max, mut failed) = (0.0f32, 0usize);
                let len = range.len();
                for s in range {
                    let p = self.points[s];
                    if let Some(kth) = self.scan_ranges(p, r2, k, scratch) {
                        kth_max = kth_max.max(kth);
                    } else {
                        failed += 1;
                        self.knn_into(p, k, &mut scratch.distances);
                        scratch.kd.clear();
                        scratch
                            .kd
                            .extend(scratch.distances.iter().map(|n| n.distance_squared));
                    }
                    f(self.ids[s], &scratch.kd);
                }
                // As in `self_knn_predicted`.
                scratch.predict = if 2 * failed > len {
                    0.0
                } else {
                    kth_max * DISTANCES_MARGIN
                };
                return;
            }
            scratch.predict = 0.0;
        }
        // No usable prediction: the general path (which finds none either and starts from the
        // leaf's centre), handing on only the distances.
        let mut kd = std::mem::take(&mut scratch.kd);
        self.self_knn_core(leaf, k, scratch, |i, nb| {
            kd.clear();
            kd.extend(nb.iter().map(|n| n.distance_squared));
            f(i, &kd);
        });
        scratch.kd = kd;
    }

    /// Gather into `scratch.ranges` the points of the leaves within squared distance `r2` of
    /// leaf `leaf`'s box (as [`Self::gather_near`] does); their count, or `None` past the cap.
    ///
    /// Two sibling leaves share one tree walk: the first gathers for their parent's box and
    /// keeps the list; the second (if its radius is no larger) only keeps the listed leaves
    /// within its own radius of its own box, which are all the leaves that are (a leaf near
    /// the child's box is as near the parent's box, which holds it).
    fn gather_ranges(
        &self,
        leaf: usize,
        node: &Node,
        r2: f32,
        k: usize,
        scratch: &mut SelfKnnScratch,
    ) -> Option<usize> {
        let me = self.leaves[leaf] as usize;
        let parent = self.cells[me].parent;
        let pair = self.nodes.get(parent as usize).filter(|p| {
            let right = p.b as usize;
            self.nodes[parent as usize + 1].leaf().is_some() && self.nodes[right].leaf().is_some()
        });
        let cap = 64 * k + 8 * LEAF;
        let bound2 = inflate(r2);
        let list = match pair {
            Some(pnode) => {
                let (id, node_id, pair_r2) = scratch.pair;
                if !(id == self.id && node_id == parent && r2 <= pair_r2) {
                    scratch.pair = (self.id, NO_NODE, 0.0);
                    let mut near = std::mem::take(&mut scratch.pair_near);
                    let got =
                        self.gather_into(parent as usize, pnode, r2, 2 * cap, &mut near, scratch);
                    scratch.pair_near = near;
                    got?;
                    scratch.pair = (self.id, parent, r2);
                }
                &scratch.pair_near
            }
            None => {
                self.gather_near(leaf, node, r2, k, scratch)?;
                &scratch.near
            }
        };
        let ranges = &mut scratch.ranges;
        ranges.clear();
        let mut gathered = 0usize;
        for &ni in list {
            let n = &self.nodes[ni as usize];
            let d = (n.min - node.max).max(node.min - n.max).max(Vec3::ZERO);
            if d.length_squared() > bound2 {
                continue;
            }
            let Some(r) = n.leaf() else { continue };
            gathered += r.len();
            match ranges.last_mut() {
                Some(last) if last.1 as usize == r.start => last.1 = r.end as u32,
                _ => ranges.push((r.start as u32, r.end as u32)),
            }
        }
        (gathered <= cap).then_some(gathered)
    }

    /// The k smallest squared distances from `p` to the points of `scratch.ranges` that are
    /// within `r2`, into `scratch.kd` (unordered); a bound from the k-th up to (excluding) the
    /// next, or `None` if fewer than `k` are that close. The distance is the same f32
    /// expression as everywhere in this tree (`(q - p).length_squared()`), so results agree
    /// bit for bit.
    fn scan_ranges(&self, p: Vec3, r2: f32, k: usize, scratch: &mut SelfKnnScratch) -> Option<f32> {
        let d2 = &mut scratch.d2;
        d2.clear();
        for &(a, b) in &scratch.ranges {
            let (a, b) = (a as usize, b as usize);
            d2.extend(
                self.xs[a..b]
                    .iter()
                    .zip(&self.ys[a..b])
                    .zip(&self.zs[a..b])
                    .map(|((&x, &y), &z)| {
                        let (dx, dy, dz) = (x - p.x, y - p.y, z - p.z);
                        dx * dx + dy * dy + dz * dz
                    }),
            );
        }
        // Keep those within the bound, eight at a time: a block with none (most of them: the
        // gathered points come leaf by leaf, so near and far ones cluster) costs one compare
        // mask; the others are compacted branch-free.
        let m = d2.len();
        let within = &mut scratch.within;
        within.resize(m + 8, 0.0);
        let mut n = 0usize;
        let blocks = d2.chunks_exact(8);
        let rest = blocks.remainder();
        for block in blocks {
            let mut mask = 0u32;
            for (i, &d) in block.iter().enumerate() {
                mask |= u32::from(d <= r2) << i;
            }
            if mask != 0 {
                for (i, &d) in block.iter().enumerate() {
                    within[n] = d;
                    n += ((mask >> i) & 1) as usize;
                }
            }
        }
        for &d in rest {
            within[n] = d;
            n += usize::from(d <= r2);
        }
        if n < k {
            return None;
        }
        Some(k_smallest(&within[..n], k, r2, &mut scratch.kd))
    }

    fn self_knn_core(
        &self,
        leaf: usize,
        k: usize,
        scratch: &mut SelfKnnScratch,
        mut f: impl FnMut(u32, &mut [Neighbour]),
    ) {
        let Some((node, range, k)) = self.self_knn_leaf(leaf, k) else {
            return;
        };
        if self.self_knn_predicted(leaf, &node, k, scratch, &mut f) {
            return;
        }
        let centre = (node.min + node.max) * 0.5;
        // Seed the centre's query with the previous leaf's answer: any k distinct points of
        // this tree bound the k-th distance, and the previous leaf is usually the neighbour.
        let prev = &scratch.centre;
        let seed = (prev.len() == k && prev.iter().all(|n| (n.index as usize) < self.points.len()))
            .then(|| {
                prev.iter().fold(0.0f32, |m, n| {
                    m.max((self.points[n.index as usize] - centre).length_squared())
                })
            });
        match seed {
            Some(b) => self.knn_bounded_slots(centre, k, b, &mut scratch.centre),
            None => self.knn_slots_into(centre, k, &mut scratch.centre),
        }
        // Each point's bound: the squared distance to the farthest of the centre's k
        // neighbours. The same f32 expression as the scan below, so those k points pass it.
        let mut own = [0.0f32; LEAF];
        let len = range.len();
        for (o, s) in own.iter_mut().zip(range.clone()) {
            let p = self.points[s];
            let mut m = 0.0f32;
            for nb in &scratch.centre {
                m = m.max((self.points[nb.index as usize] - p).length_squared());
            }
            *o = m;
        }
        // A point whose bound is far above the leaf's tightest (an outlier sharing a leaf with
        // surface points) would widen the gather for all: it is answered alone, pruned by its
        // bound from the start. Four times the tightest distance, squared.
        let lone = 16.0 * own[..len].iter().fold(f32::INFINITY, |a, &b| a.min(b));
        let widest = own[..len]
            .iter()
            .filter(|&&o| o <= lone)
            .fold(0.0f32, |a, &b| a.max(b));
        let Some(gathered) = self.gather_near(leaf, &node, widest, k, scratch) else {
            for (s, own2) in range.zip(own) {
                self.knn_bounded_into(self.points[s], k, own2, &mut scratch.distances);
                f(self.ids[s], &mut scratch.distances);
            }
            scratch.predict = 0.0;
            return;
        };
        let mut kth_max = 0.0f32;
        for (s, own2) in range.zip(own) {
            let p = self.points[s];
            if own2 > lone {
                self.knn_bounded_into(p, k, own2, &mut scratch.distances);
                f(self.ids[s], &mut scratch.distances);
                continue;
            }
            match self.scan_near(p, own2, k, gathered, scratch) {
                Some(kth) => {
                    kth_max = kth_max.max(kth);
                    f(self.ids[s], &mut scratch.distances[..k]);
                }
                None => {
                    // Cannot happen (the centre's k neighbours are within the bound); stay
                    // exact regardless.
                    self.knn_into(p, k, &mut scratch.distances);
                    f(self.ids[s], &mut scratch.distances);
                }
            }
        }
        scratch.predict = kth_max * PREDICT_MARGIN;
    }

    /// The fast path of [`Self::self_knn_core`]: gather the leaves within the predicted k-th
    /// distance `r` of the leaf (from the previous leaf) and answer every point whose k-th
    /// neighbour lies within `r`, which is then exact: every point not gathered is farther than
    /// `r`. Points whose k-th neighbour is farther are answered alone. Returns `false`, having
    /// answered nothing, if there is no prediction or it gathers too much.
    fn self_knn_predicted(
        &self,
        leaf: usize,
        node: &Node,
        k: usize,
        scratch: &mut SelfKnnScratch,
        f: &mut impl FnMut(u32, &mut [Neighbour]),
    ) -> bool {
        let r2 = scratch.predict;
        let Some(range) = node.leaf() else {
            return false;
        };
        if !(r2 > 0.0 && r2.is_finite()) {
            return false;
        }
        let Some(gathered) = self.gather_near(leaf, node, r2, k, scratch) else {
            scratch.predict = 0.0;
            return false;
        };
        let (mut kth_max, mut failed) = (0.0f32, 0usize);
        let len = range.len();
        for s in range {
            let p = self.points[s];
            if let Some(kth) = self.scan_near(p, r2, k, gathered, scratch) {
                kth_max = kth_max.max(kth);
                f(self.ids[s], &mut scratch.distances[..k]);
            } else {
                failed += 1;
                self.knn_into(p, k, &mut scratch.distances);
                f(self.ids[s], &mut scratch.distances);
            }
        }
        // A leaf where the prediction mostly failed (a density change, outliers): start the
        // next leaf from its own centre query.
        scratch.predict = if 2 * failed > len {
            0.0
        } else {
            kth_max * PREDICT_MARGIN
        };
        true
    }

    /// Gather into `scratch.near` the leaves whose box is within squared distance `r2` of
    /// `node`'s box (slightly inflated against rounding); their point count, or `None` past a
    /// cap (a sparse leaf, whose bound would gather half the cloud).
    fn gather_near(
        &self,
        leaf: usize,
        node: &Node,
        r2: f32,
        k: usize,
        scratch: &mut SelfKnnScratch,
    ) -> Option<usize> {
        let mut near = std::mem::take(&mut scratch.near);
        let cap = 64 * k + 8 * LEAF;
        let got = self.gather_into(
            self.leaves[leaf] as usize,
            node,
            r2,
            cap,
            &mut near,
            scratch,
        );
        scratch.near = near;
        got
    }

    /// The leaves within squared distance `r2` (inflated against rounding) of the box of node
    /// `me` (`node`), into `near`; their point count, or `None` past `cap`.
    fn gather_into(
        &self,
        me: usize,
        node: &Node,
        r2: f32,
        cap: usize,
        near: &mut Vec<u32>,
        scratch: &mut SelfKnnScratch,
    ) -> Option<usize> {
        let bound2 = inflate(r2);
        let bound = bound2.sqrt();
        let box_dist2 = |n: &Node| {
            let d = (n.min - node.max).max(node.min - n.max).max(Vec3::ZERO);
            d.length_squared()
        };
        let mut gathered = 0usize;
        near.clear();
        scratch.stack.clear();
        // Start from the lowest ancestor whose k-d cell holds the node's box grown by the
        // bound: every point within the bound of the box is inside that cell, hence in that
        // subtree, so the leaves gathered are those a search from the root would find.
        let mut top = me;
        while top != 0 && !self.cells[top].contains_box(node.min - bound, node.max + bound) {
            top = self.cells[top].parent as usize;
        }
        scratch.stack.push(top);
        while let Some(ni) = scratch.stack.pop() {
            let n = &self.nodes[ni];
            if box_dist2(n) > bound2 {
                continue;
            }
            if let Some(r) = n.leaf() {
                near.push(ni as u32);
                gathered += r.len();
                if gathered > cap {
                    return None;
                }
                continue;
            }
            scratch.stack.push(n.b as usize);
            scratch.stack.push(ni + 1);
        }
        Some(gathered)
    }

    /// The k nearest of `p` among the gathered leaves' points with squared distance at most
    /// `r2`, into `scratch.distances[..k]` (original indices, unordered); returns the k-th
    /// squared distance, or `None` if fewer than `k` are that close.
    fn scan_near(
        &self,
        p: Vec3,
        r2: f32,
        k: usize,
        gathered: usize,
        scratch: &mut SelfKnnScratch,
    ) -> Option<f32> {
        let buf = &mut scratch.distances;
        buf.clear();
        buf.resize(
            gathered + 1,
            Neighbour {
                index: 0,
                distance_squared: 0.0,
            },
        );
        let mut n = 0usize;
        for &ni in &scratch.near {
            let leaf_node = &self.nodes[ni as usize];
            if leaf_node.dist2(p) > r2 {
                continue;
            }
            let Some(r) = leaf_node.leaf() else {
                continue;
            };
            for t in r {
                let d = (self.points[t] - p).length_squared();
                buf[n] = Neighbour {
                    index: t as u32,
                    distance_squared: d,
                };
                // Branch-free compaction: the slot is kept only if within the bound.
                n += usize::from(d <= r2);
            }
        }
        if n < k {
            return None;
        }
        let kth = if n > k {
            // Squared distances are non-negative, so their bit patterns order as they do.
            buf[..n].select_nth_unstable_by_key(k - 1, |a| a.distance_squared.to_bits());
            buf[k - 1].distance_squared
        } else {
            buf[..k]
                .iter()
                .fold(0.0f32, |m, nb| m.max(nb.distance_squared))
        };
        for nb in &mut buf[..k] {
            nb.index = self.ids[nb.index as usize];
        }
        Some(kth)
    }

    /// The nearest point (`None` for an empty tree).
    #[must_use]
    #[inline]
    pub fn nearest(&self, q: Vec3) -> Option<Neighbour> {
        self.nearest_within(q, f32::INFINITY)
    }

    /// The nearest point within `max_distance` metres (`None` if there is none). A finite bound
    /// prunes the search, so far queries are cheap.
    #[must_use]
    pub fn nearest_within(&self, q: Vec3, max_distance: f32) -> Option<Neighbour> {
        if self.points.is_empty() || !q.is_finite() || max_distance.is_nan() {
            return None;
        }
        let mut best = Nearest::within(max_distance);
        if self.nodes[0].dist2(q) < best.d2 {
            self.nn_rec(0, q, &mut best);
        }
        best.found().map(|n| Neighbour {
            index: self.ids[n.index as usize],
            distance_squared: n.distance_squared,
        })
    }

    /// [`Self::nearest_within`] for a query near an earlier one, starting from the leaf node
    /// `hint` that answered it (ICP's previous iteration, or the previous query of a spatially
    /// sorted batch). Returns the nearest point within `max_distance` with its index as a slot
    /// in leaf order ([`Self::leaf_points`]), and the leaf to start from next time (the
    /// answer's leaf, or `hint` when nothing is that close).
    ///
    /// The hint's leaf is scanned first, then the search climbs, visiting each ancestor's other
    /// subtree only if its box is nearer than the best so far, until the ball through the best
    /// point (or of radius `max_distance`) lies inside an ancestor's k-d cell, outside which
    /// every point is farther. Once a query sits where it was, that is one leaf and a few box
    /// tests instead of a descent from the root. Exact: the same distance as
    /// [`Self::nearest_within`] for any hint (an invalid one, such as [`NO_NODE`], searches
    /// from the root).
    pub(crate) fn nearest_from(
        &self,
        q: Vec3,
        hint: u32,
        max_distance: f32,
    ) -> (Option<Neighbour>, u32) {
        let mut best = Nearest::within(max_distance);
        if self.points.is_empty() || !q.is_finite() || max_distance.is_nan() {
            return (None, hint);
        }
        let leaf = hint as usize;
        let Some(range) = self.nodes.get(leaf).and_then(Node::leaf) else {
            if self.nodes[0].dist2(q) < best.d2 {
                self.nn_rec(0, q, &mut best);
            }
            return (best.found(), best.leaf);
        };
        for s in range {
            let d = (self.points[s] - q).length_squared();
            if d < best.d2 {
                best = Nearest {
                    d2: d,
                    slot: s as u32,
                    leaf: hint,
                };
            }
        }
        // The radius is inflated against rounding: a larger ball only climbs further.
        let radius = |d2: f32| d2.sqrt() * (1.0 + 1e-5) + 1e-9;
        let mut r = radius(best.d2);
        let mut child = leaf;
        loop {
            let cell = &self.cells[child];
            if cell.parent == NO_NODE || cell.contains_ball(q, r) {
                break;
            }
            let parent = cell.parent as usize;
            let sibling = if child == parent + 1 {
                self.nodes[parent].b as usize
            } else {
                parent + 1
            };
            if self.nodes[sibling].dist2(q) < best.d2 {
                let before = best.d2;
                self.nn_rec(sibling, q, &mut best);
                if best.d2 < before {
                    r = radius(best.d2);
                }
            }
            child = parent;
        }
        let next = if best.slot == NO_NODE {
            hint
        } else {
            best.leaf
        };
        (best.found(), next)
    }

    fn nn_rec(&self, ni: usize, q: Vec3, best: &mut Nearest) {
        let n = &self.nodes[ni];
        if let Some(range) = n.leaf() {
            for s in range {
                let d = (self.points[s] - q).length_squared();
                if d < best.d2 {
                    *best = Nearest {
                        d2: d,
                        slot: s as u32,
                        leaf: ni as u32,
                    };
                }
            }
            return;
        }
        let (l, r) = (ni + 1, n.b as usize);
        let (dl, dr) = (self.nodes[l].dist2(q), self.nodes[r].dist2(q));
        let (near, dn, far, df) = if dl <= dr {
            (l, dl, r, dr)
        } else {
            (r, dr, l, dl)
        };
        if dn < best.d2 {
            self.nn_rec(near, q, best);
        }
        if df < best.d2 {
            self.nn_rec(far, q, best);
        }
    }

    /// [`Self::nearest_within`] warm-started from the leaf `hint` of an earlier, nearby query
    /// (a vertex's previous round in a non-rigid fit): returns the nearest point (its index as
    /// given to [`Self::build`]) and the leaf to start from next time. Exact for any hint;
    /// pass [`Self::NO_HINT`] the first time.
    #[must_use]
    pub fn nearest_within_hinted(
        &self,
        q: Vec3,
        max_distance: f32,
        hint: u32,
    ) -> (Option<Neighbour>, u32) {
        let (found, next) = self.nearest_from(q, hint, max_distance);
        (
            found.map(|n| Neighbour {
                index: self.ids[n.index as usize],
                distance_squared: n.distance_squared,
            }),
            next,
        )
    }

    /// The hint of a query with no earlier one ([`Self::nearest_within_hinted`]).
    pub const NO_HINT: u32 = NO_NODE;

    /// The indexed points in leaf order (the slots [`Self::nearest_from`] returns).
    pub(crate) fn leaf_points(&self) -> &[Vec3] {
        &self.points
    }

    /// The nearest point of each query (answered in Morton order for cache locality; the result
    /// is in query order).
    #[must_use]
    pub fn nearest_batch(&self, queries: &[Vec3]) -> Vec<Option<Neighbour>> {
        let mut out = vec![None; queries.len()];
        for i in morton_order(queries) {
            out[i as usize] = self.nearest(queries[i as usize]);
        }
        out
    }

    /// The `k` nearest points, closest first, written into `out` (cleared first).
    pub fn knn_into(&self, q: Vec3, k: usize, out: &mut Vec<Neighbour>) {
        out.clear();
        if k == 0 || self.points.is_empty() || !q.is_finite() {
            return;
        }
        self.knn_slots_into(q, k, out);
        for n in out.iter_mut() {
            n.index = self.ids[n.index as usize];
        }
    }

    /// [`Self::knn_into`] for a query known to have at least `k` points within squared
    /// distance `bound2`: the search prunes by the bound from the start.
    fn knn_bounded_into(&self, q: Vec3, k: usize, bound2: f32, out: &mut Vec<Neighbour>) {
        self.knn_bounded_slots(q, k, bound2, out);
        for n in out.iter_mut() {
            n.index = self.ids[n.index as usize];
        }
    }

    /// [`Self::knn_bounded_into`] with indices into the tree's leaf order.
    fn knn_bounded_slots(&self, q: Vec3, k: usize, bound2: f32, out: &mut Vec<Neighbour>) {
        out.clear();
        let k = k.min(self.points.len());
        if k == 0 {
            return;
        }
        out.reserve(k + 1);
        let mut best = Best {
            buf: out,
            k,
            // Pushes need `d < worst`; one ulp up keeps a point exactly at the bound.
            worst: bound2.next_up_(),
        };
        self.knn_rec(0, q, &mut best);
        if out.len() < k {
            // The bound was not one (cannot happen for bounds from real points): search fully.
            self.knn_slots_into(q, k, out);
        }
    }

    /// [`Self::knn_into`] with indices into the tree's leaf order (finite `q`, `k > 0`).
    fn knn_slots_into(&self, q: Vec3, k: usize, out: &mut Vec<Neighbour>) {
        out.clear();
        if k == 0 || self.points.is_empty() {
            return;
        }
        let k = k.min(self.points.len());
        out.reserve(k + 1);
        let mut best = Best {
            buf: out,
            k,
            worst: f32::INFINITY,
        };
        self.knn_rec(0, q, &mut best);
    }

    fn knn_rec(&self, ni: usize, q: Vec3, best: &mut Best<'_>) {
        let n = &self.nodes[ni];
        if let Some(range) = n.leaf() {
            for s in range {
                let d = (self.points[s] - q).length_squared();
                if d < best.worst {
                    best.push(s as u32, d);
                }
            }
            return;
        }
        let (l, r) = (ni + 1, n.b as usize);
        let (dl, dr) = (self.nodes[l].dist2(q), self.nodes[r].dist2(q));
        let (near, dn, far, df) = if dl <= dr {
            (l, dl, r, dr)
        } else {
            (r, dr, l, dl)
        };
        if dn < best.worst {
            self.knn_rec(near, q, best);
        }
        if df < best.worst {
            self.knn_rec(far, q, best);
        }
    }

    /// The `k` nearest points, closest first.
    #[must_use]
    pub fn knn(&self, q: Vec3, k: usize) -> Vec<Neighbour> {
        let mut out = Vec::with_capacity(k + 1);
        self.knn_into(q, k, &mut out);
        out
    }

    /// All points within `radius` (metres) of `q`, closest first.
    #[must_use]
    pub fn within_radius(&self, q: Vec3, radius: f32) -> Vec<Neighbour> {
        let mut out = Vec::new();
        if self.points.is_empty() || !q.is_finite() || radius.is_nan() || radius < 0.0 {
            return out;
        }
        let r2 = radius * radius;
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let n = &self.nodes[ni];
            if n.dist2(q) > r2 {
                continue;
            }
            if let Some(range) = n.leaf() {
                for s in range {
                    let d = (self.points[s] - q).length_squared();
                    if d <= r2 {
                        out.push(Neighbour {
                            index: self.ids[s],
                            distance_squared: d,
                        });
                    }
                }
                continue;
            }
            stack.push(n.b as usize);
            stack.push(ni + 1);
        }
        out.sort_by(|a, b| a.distance_squared.total_cmp(&b.distance_squared));
        out
    }
}

/// A squared radius grown slightly against rounding, so that gathering by it never misses a
/// leaf that a point within the radius is in (exactness needs it only not to be too small).
fn inflate(r2: f32) -> f32 {
    let bound = r2.sqrt() * (1.0 + 1e-5) + 1e-12;
    bound * bound
}

/// The `k` smallest of `values` (squared distances in `0..=max`, `k <= values.len()`) into
/// `out`, unordered; returns a bound between the k-th smallest (inclusive) and the next value
/// (exclusive), at most `max`.
///
/// Finds a threshold `t` with exactly `k` values at most `t` by interpolating on the counts
/// (each count is a compare-and-add loop the compiler vectorises; a few rounds suffice, since
/// the values are spread), then takes those `k`: the k smallest, exactly. Many equal values
/// (no such threshold) fall back to a general selection.
fn k_smallest(values: &[f32], k: usize, max: f32, out: &mut Vec<f32>) -> f32 {
    let n = values.len();
    let count = |t: f32| values.iter().map(|&d| u32::from(d <= t)).sum::<u32>() as usize;
    let mut found = None;
    if n == k {
        found = Some(max);
    } else {
        let (mut lo, mut c_lo, mut hi, mut c_hi) = (-f32::MIN_POSITIVE, 0usize, max, n);
        for _ in 0..24 {
            let frac = ((k - c_lo) as f32 - 0.5) / (c_hi - c_lo) as f32;
            let mut t = lo + (hi - lo) * frac;
            if !(t > lo && t < hi) {
                t = 0.5 * (lo + hi);
                if !(t > lo && t < hi) {
                    break;
                }
            }
            let c = count(t);
            match c.cmp(&k) {
                std::cmp::Ordering::Equal => {
                    found = Some(t);
                    break;
                }
                std::cmp::Ordering::Greater => (hi, c_hi) = (t, c),
                std::cmp::Ordering::Less => (lo, c_lo) = (t, c),
            }
        }
    }
    out.clear();
    if let Some(t) = found {
        out.resize(n + 1, 0.0);
        let mut j = 0usize;
        for &d in values {
            out[j] = d;
            j += usize::from(d <= t);
        }
        out.truncate(k);
        return t;
    }
    out.extend_from_slice(values);
    out.select_nth_unstable_by(k - 1, f32::total_cmp);
    let kth = out[k - 1];
    out.truncate(k);
    kth
}

/// The indices of `points` sorted along a Morton (Z-order) curve over their bounding box (10
/// bits per axis): spatially close points come close in the order. Answering batch queries in
/// this order keeps the tree's working set in cache. Non-finite points sort last.
#[must_use]
pub fn morton_order(points: &[Vec3]) -> Vec<u32> {
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for p in points.iter().filter(|p| p.is_finite()) {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let scale = Vec3::splat(1023.0) / (hi - lo).max(Vec3::splat(f32::MIN_POSITIVE));
    let spread = |v: u32| {
        // Insert two zero bits between each of the 10 low bits.
        let mut x = v & 0x3ff;
        x = (x | (x << 16)) & 0x0300_00ff;
        x = (x | (x << 8)) & 0x0300_f00f;
        x = (x | (x << 4)) & 0x030c_30c3;
        (x | (x << 2)) & 0x0924_9249
    };
    let mut keyed: Vec<(u32, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let key = if p.is_finite() {
                let g = ((*p - lo) * scale).max(Vec3::ZERO).min(Vec3::splat(1023.0));
                spread(g.x as u32) | (spread(g.y as u32) << 1) | (spread(g.z as u32) << 2)
            } else {
                u32::MAX
            };
            (key, i as u32)
        })
        .collect();
    keyed.sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

trait NextUp {
    fn next_up_(self) -> Self;
}

impl NextUp for f32 {
    /// The next representable value above (for finite, non-negative values).
    fn next_up_(self) -> Self {
        f32::from_bits(self.to_bits() + 1)
    }
}

/// Build the subtree over `items` (all of them are at offset `base` in leaf order), whose k-d
/// cell is `cell` (with its parent).
fn build_rec(
    items: &mut [(Vec3, u32)],
    base: usize,
    cell: Cell,
    nodes: &mut Vec<Node>,
    cells: &mut Vec<Cell>,
) {
    let n = items.len();
    let me = nodes.len();
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for (p, _) in items.iter() {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    cells.push(cell);
    if n <= LEAF {
        nodes.push(Node {
            min: lo,
            a: base as u32 | LEAF_BIT,
            max: hi,
            b: (base + n) as u32,
        });
        return;
    }
    let e = hi - lo;
    let axis = if e.x >= e.y && e.x >= e.z {
        0
    } else if e.y >= e.z {
        1
    } else {
        2
    };
    let mid = n / 2;
    // One comparator per axis (not `p[axis]`): the build is mostly this selection.
    match axis {
        0 => items.select_nth_unstable_by(mid, |a, b| a.0.x.total_cmp(&b.0.x)),
        1 => items.select_nth_unstable_by(mid, |a, b| a.0.y.total_cmp(&b.0.y)),
        _ => items.select_nth_unstable_by(mid, |a, b| a.0.z.total_cmp(&b.0.z)),
    };
    // Left points are at most the split value along the axis, right points at least it.
    let split = items[mid].0[axis];
    nodes.push(Node {
        min: lo,
        a: 0,
        max: hi,
        b: 0,
    });
    let (mut left_cell, mut right_cell) = (cell, cell);
    left_cell.parent = me as u32;
    right_cell.parent = me as u32;
    left_cell.max[axis] = split;
    right_cell.min[axis] = split;
    let (left, right) = items.split_at_mut(mid);
    build_rec(left, base, left_cell, nodes, cells);
    nodes[me].b = nodes.len() as u32;
    build_rec(right, base + mid, right_cell, nodes, cells);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::SplitMix64;

    fn random_points(n: usize, seed: u64) -> Vec<Vec3> {
        let mut r = SplitMix64::new(seed);
        (0..n)
            .map(|_| Vec3::new(r.uniform() as f32, r.uniform() as f32, r.uniform() as f32))
            .collect()
    }

    fn brute(pts: &[Vec3], q: Vec3) -> Vec<(f32, usize)> {
        let mut b: Vec<(f32, usize)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| ((*p - q).length_squared(), i))
            .collect();
        b.sort_by(|a, b| a.0.total_cmp(&b.0));
        b
    }

    #[test]
    fn knn_equals_brute_force() {
        for (n, seed) in [(5000, 1), (37, 5), (1, 6)] {
            let pts = random_points(n, seed);
            let tree = KdTree::build(&pts).unwrap();
            for q in random_points(200, seed + 100) {
                let b = brute(&pts, q);
                for k in [1, 8, 20] {
                    let got = tree.knn(q, k);
                    assert_eq!(got.len(), k.min(n));
                    for (g, b) in got.iter().zip(&b) {
                        assert_eq!(g.distance_squared, b.0);
                        assert_eq!((pts[g.index as usize] - q).length_squared(), b.0);
                    }
                }
                let nn = tree.nearest(q).unwrap();
                assert_eq!(nn.distance_squared, b[0].0);
                assert_eq!((pts[nn.index as usize] - q).length_squared(), b[0].0);
            }
        }
    }

    #[test]
    fn duplicates_and_clustered_points() {
        // Many identical points and a tight cluster: the median split must still terminate.
        let mut pts = vec![Vec3::splat(0.5); 1000];
        pts.extend(random_points(1000, 9).iter().map(|p| *p * 1e-4));
        let tree = KdTree::build(&pts).unwrap();
        assert_eq!(tree.knn(Vec3::splat(0.5), 30).len(), 30);
        assert!(
            tree.knn(Vec3::splat(0.5), 30)
                .iter()
                .all(|n| n.distance_squared == 0.0)
        );
        let nn = tree.nearest(Vec3::ZERO).unwrap();
        assert_eq!(nn.distance_squared, brute(&pts, Vec3::ZERO)[0].0);
        let mut order = tree.leaf_order().to_vec();
        order.sort_unstable();
        assert!(order.iter().enumerate().all(|(i, &o)| o as usize == i));
    }

    #[test]
    fn bounded_nearest_and_radius_equal_brute_force() {
        let pts = random_points(3000, 3);
        let tree = KdTree::build(&pts).unwrap();
        for q in random_points(100, 4) {
            let b = brute(&pts, q);
            let r = 0.05f32;
            let got = tree.within_radius(q, r);
            let want: Vec<f32> = b.iter().filter(|x| x.0 <= r * r).map(|x| x.0).collect();
            let got_d: Vec<f32> = got.iter().map(|n| n.distance_squared).collect();
            assert_eq!(got_d, want);
            let d = b[0].0.sqrt();
            assert!(tree.nearest_within(q, d * 0.999).is_none());
            assert_eq!(
                tree.nearest_within(q, d * 1.001).unwrap().distance_squared,
                b[0].0
            );
        }
    }

    #[test]
    fn the_hinted_nearest_search_answers_with_the_build_index() {
        let pts = random_points(3000, 61);
        let tree = KdTree::build(&pts).unwrap();
        let mut hint = KdTree::NO_HINT;
        for q in random_points(300, 62) {
            let want = tree.nearest_within(q, 0.2);
            let (got, next) = tree.nearest_within_hinted(q, 0.2, hint);
            assert_eq!(got, want);
            if let Some(g) = got {
                assert_eq!(
                    (pts[g.index as usize] - q).length_squared(),
                    g.distance_squared
                );
            }
            hint = next;
        }
    }

    #[test]
    fn nearest_from_any_hint_equals_brute_force() {
        // Uniform points and a noisy sheet (thin leaves, where climbing matters); hints from
        // every leaf, a previous query, nowhere, an interior node and past the end.
        let mut rng = SplitMix64::new(77);
        let sheet: Vec<Vec3> = (0..4000)
            .map(|_| {
                let (u, v) = (rng.uniform() as f32, rng.uniform() as f32);
                Vec3::new(u, v, 0.05 * (u * 9.0).sin()) + rng.gaussian_vec(0.003).as_vec3()
            })
            .collect();
        for pts in [random_points(3000, 51), sheet] {
            let tree = KdTree::build(&pts).unwrap();
            let slots = tree.leaf_points();
            let mut last = NO_NODE;
            for (i, q) in random_points(400, 52).into_iter().enumerate() {
                let q = q * Vec3::new(1.0, 1.0, 0.1);
                let want = brute(&pts, q)[0].0;
                let leaf = tree.leaves[i % tree.leaves.len()];
                let hints = [leaf, last, NO_NODE, 0, tree.nodes.len() as u32 + 5];
                for max_d in [
                    f32::INFINITY,
                    0.02,
                    want.sqrt() * 1.0001,
                    want.sqrt() * 0.9999,
                ] {
                    for hint in hints {
                        let (got, next) = tree.nearest_from(q, hint, max_d);
                        if want <= max_d * max_d {
                            let got = got.unwrap();
                            assert_eq!(got.distance_squared, want, "hint {hint}");
                            assert_eq!((slots[got.index as usize] - q).length_squared(), want);
                            let range = tree.nodes[next as usize].leaf().unwrap();
                            assert!(range.contains(&(got.index as usize)));
                            last = next;
                        } else {
                            assert!(got.is_none(), "hint {hint}, max {max_d}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn batch_and_morton_order() {
        let pts = random_points(2000, 12);
        let tree = KdTree::build(&pts).unwrap();
        let qs = random_points(500, 13);
        let batch = tree.nearest_batch(&qs);
        for (q, b) in qs.iter().zip(&batch) {
            assert_eq!(*b, tree.nearest(*q));
        }
        let mut o = morton_order(&qs);
        o.sort_unstable();
        assert!(o.iter().enumerate().all(|(i, &v)| v as usize == i));
    }

    #[test]
    fn self_knn_in_leaves_equals_knn() {
        // A dense cluster plus sparse outliers exercises both the batched and fallback paths.
        let mut pts: Vec<Vec3> = random_points(4000, 21).iter().map(|p| *p * 0.01).collect();
        pts.extend(random_points(300, 22));
        let tree = KdTree::build(&pts).unwrap();
        let mut scratch = SelfKnnScratch::default();
        let mut seen = 0;
        for leaf in 0..tree.leaf_count() {
            tree.self_knn_in_leaf(leaf, 20, &mut scratch, |i, nb| {
                seen += 1;
                let want = tree.knn(pts[i as usize], 20);
                let a: Vec<f32> = nb.iter().map(|n| n.distance_squared).collect();
                let b: Vec<f32> = want.iter().map(|n| n.distance_squared).collect();
                assert_eq!(a, b);
                assert_eq!(nb[0].distance_squared, 0.0);
            });
        }
        assert_eq!(seen, pts.len());
    }

    #[test]
    fn unordered_batches_equal_knn_with_a_reused_scratch() {
        // One scratch across two trees of different density (a stale prediction and stale
        // centre neighbours from the other tree) must not change any answer.
        let dense: Vec<Vec3> = random_points(3000, 41).iter().map(|p| *p * 0.01).collect();
        let mut sparse = random_points(2000, 42);
        sparse.extend(random_points(50, 43).iter().map(|p| *p * 0.001));
        let mut scratch = SelfKnnScratch::default();
        for pts in [&dense, &sparse, &dense] {
            let tree = KdTree::build(pts).unwrap();
            let mut seen = vec![false; pts.len()];
            for leaf in 0..tree.leaf_count() {
                tree.self_knn_in_leaf_unordered(leaf, 16, &mut scratch, |i, nb| {
                    seen[i as usize] = true;
                    let mut got: Vec<f32> = nb.iter().map(|n| n.distance_squared).collect();
                    got.sort_by(f32::total_cmp);
                    let want: Vec<f32> = brute(pts, pts[i as usize])[..16]
                        .iter()
                        .map(|b| b.0)
                        .collect();
                    assert_eq!(got, want);
                    for n in nb {
                        let d = (pts[n.index as usize] - pts[i as usize]).length_squared();
                        assert_eq!(d, n.distance_squared);
                    }
                });
            }
            assert!(seen.iter().all(|&s| s));
        }
    }

    #[test]
    fn distances_in_leaves_equal_brute_force() {
        // A dense noisy sheet (the predicted path), sparse outliers (misses and the centre
        // path), and exact duplicates (ties), with one scratch across two trees.
        let mut rng = SplitMix64::new(61);
        let mut sheet: Vec<Vec3> = (0..5000)
            .map(|_| {
                let (u, v) = (rng.range(0.0, 0.06) as f32, rng.range(0.0, 0.04) as f32);
                Vec3::new(u, v, 0.004 * (u * 80.0).sin()) + rng.gaussian_vec(0.0003).as_vec3()
            })
            .collect();
        sheet.extend(random_points(80, 62).iter().map(|p| *p * 0.08));
        sheet.extend(vec![Vec3::new(0.03, 0.02, 0.0); 30]);
        let sparse = random_points(1500, 63);
        let mut scratch = SelfKnnScratch::default();
        for (pts, k) in [(&sheet, 20), (&sparse, 7), (&sheet, 20)] {
            let tree = KdTree::build(pts).unwrap();
            let mut seen = vec![0u32; pts.len()];
            for leaf in 0..tree.leaf_count() {
                tree.self_knn_distances_in_leaf(leaf, k, &mut scratch, |i, d2| {
                    seen[i as usize] += 1;
                    let mut got = d2.to_vec();
                    got.sort_by(f32::total_cmp);
                    let want: Vec<f32> = brute(pts, pts[i as usize])[..k]
                        .iter()
                        .map(|b| b.0)
                        .collect();
                    assert_eq!(got, want, "point {i}");
                });
            }
            assert!(seen.iter().all(|&s| s == 1));
        }
    }

    #[test]
    fn k_smallest_selects_exactly_with_ties() {
        let mut rng = SplitMix64::new(64);
        let mut out = Vec::new();
        for n in [1usize, 2, 5, 21, 40, 200] {
            for k in [1, n / 2 + 1, n] {
                let spread: Vec<f32> = (0..n).map(|_| rng.uniform() as f32).collect();
                // Few distinct values: no threshold holds exactly k, the fallback answers.
                let tied: Vec<f32> = (0..n).map(|i| (i % 3) as f32).collect();
                for v in [spread, tied] {
                    let max = v.iter().fold(0.0f32, |a, &b| a.max(b));
                    let bound = k_smallest(&v, k, max, &mut out);
                    let mut want = v.clone();
                    want.sort_by(f32::total_cmp);
                    out.sort_by(f32::total_cmp);
                    assert_eq!(out, want[..k], "n {n} k {k}");
                    assert!(want[k - 1] <= bound && bound <= max);
                    assert!(
                        want.get(k)
                            .is_none_or(|&next| bound < next || next == want[k - 1])
                    );
                }
            }
        }
    }

    #[test]
    fn empty_and_invalid() {
        let t = KdTree::build(&[]).unwrap();
        assert!(t.nearest(Vec3::ZERO).is_none());
        assert!(t.knn(Vec3::ZERO, 3).is_empty());
        assert!(t.within_radius(Vec3::ZERO, 1.0).is_empty());
        assert_eq!(
            KdTree::build(&[Vec3::ZERO, Vec3::NAN]).unwrap_err(),
            KdTreeError::NonFinite(1)
        );
        let t = KdTree::build(&[Vec3::ZERO]).unwrap();
        assert!(t.nearest(Vec3::NAN).is_none());
    }
}
