//! The scan as the fit queries it: a k-d tree over the points with their outward normals, and
//! the correspondence rule every stage uses (nearest points, normal-compatible, distance-
//! rejected, averaged into a local plane so one noisy point does not decide).

use glam::Vec3;
use limbrig_geometry::{KdTree, Neighbour};

/// The scan points and their index.
#[derive(Debug)]
pub struct ScanIndex {
    points: Vec<Vec3>,
    normals: Vec<Vec3>,
    tree: KdTree,
    forearm_axis: Option<(Vec3, Vec3)>,
}

/// A correspondence target: a point on the scan's local plane and its unit normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Point on the scan surface, metres.
    pub point: Vec3,
    /// Outward unit normal.
    pub normal: Vec3,
    /// Distance from the query to the nearest scan point, metres.
    pub distance: f32,
}

/// Errors from indexing the scan.
#[derive(Debug, thiserror::Error)]
pub enum ScanIndexError {
    /// Tree build failed (non-finite points are rejected before).
    #[error("cannot index the scan: {0}")]
    Tree(#[from] limbrig_geometry::KdTreeError),
}

impl ScanIndex {
    /// Index the means of `points` and `normals` over cubes of side `cell` (metres): a 1 mm
    /// grid over a 0.5 mm scan averages ~4-8 points into each, so a single nearest point is
    /// already a denoised local plane, and the tree is a quarter the size.
    ///
    /// # Errors
    /// [`ScanIndexError::Tree`].
    pub fn averaged(points: &[Vec3], normals: &[Vec3], cell: f32) -> Result<Self, ScanIndexError> {
        let mut slot: crate::fasthash::FastMap<(i32, i32, i32), u32> =
            crate::fasthash::with_capacity(points.len() / 3);
        let mut sums: Vec<(Vec3, Vec3, u32)> = Vec::with_capacity(points.len() / 3);
        for (p, n) in points.iter().zip(normals) {
            let q = (*p / cell).floor();
            let key = (q.x as i32, q.y as i32, q.z as i32);
            let next = sums.len() as u32;
            let s = *slot.entry(key).or_insert(next);
            if s == next {
                sums.push((Vec3::ZERO, Vec3::ZERO, 0));
            }
            let e = &mut sums[s as usize];
            e.0 += *p;
            e.1 += *n;
            e.2 += 1;
        }
        let (pts, nrm): (Vec<Vec3>, Vec<Vec3>) = sums
            .into_iter()
            .filter_map(|(p, n, c)| {
                let n = n.normalize_or_zero();
                (n != Vec3::ZERO).then(|| (p / c as f32, n))
            })
            .unzip();
        Self::new(pts, nrm)
    }

    /// Index points with their unit normals.
    ///
    /// # Errors
    /// [`ScanIndexError::Tree`].
    pub fn new(points: Vec<Vec3>, normals: Vec<Vec3>) -> Result<Self, ScanIndexError> {
        let tree = KdTree::build(&points)?;
        Ok(Self {
            points,
            normals,
            tree,
            forearm_axis: None,
        })
    }

    /// The same scan with the forearm's axis registration fitted to it (a point on it and its
    /// unit direction; [`crate::FitInput::forearm_axis`]).
    #[must_use]
    pub fn with_forearm_axis(mut self, axis: Option<(Vec3, Vec3)>) -> Self {
        self.forearm_axis = axis;
        self
    }

    /// The forearm's axis registration fitted, when it was given.
    #[must_use]
    pub fn forearm_axis(&self) -> Option<(Vec3, Vec3)> {
        self.forearm_axis
    }

    /// The points.
    #[must_use]
    pub fn points(&self) -> &[Vec3] {
        &self.points
    }

    /// The normals.
    #[must_use]
    pub fn normals(&self) -> &[Vec3] {
        &self.normals
    }

    /// Nearest scan point to `q` within `max_distance`.
    #[must_use]
    pub fn nearest(&self, q: Vec3, max_distance: f32) -> Option<Neighbour> {
        self.tree.nearest_within(q, max_distance)
    }

    /// The nearest indexed point to `q` within `max_distance` if its normal is within
    /// `acos(min_cos)` of `n`.
    #[must_use]
    pub fn nearest_compatible(
        &self,
        q: Vec3,
        n: Vec3,
        max_distance: f32,
        min_cos: f32,
    ) -> Option<Target> {
        let nb = self.tree.nearest_within(q, max_distance)?;
        let i = nb.index as usize;
        (self.normals[i].dot(n) >= min_cos).then(|| Target {
            point: self.points[i],
            normal: self.normals[i],
            distance: nb.distance_squared.sqrt(),
        })
    }

    /// [`Self::nearest_compatible`] warm-started from `hint` (the leaf this vertex's last query
    /// ended in; `KdTree::NO_HINT` the first time): the same answer, and the next hint.
    #[must_use]
    pub fn nearest_compatible_hinted(
        &self,
        q: Vec3,
        n: Vec3,
        max_distance: f32,
        min_cos: f32,
        hint: u32,
    ) -> (Option<Target>, u32) {
        let (nb, next) = self.tree.nearest_within_hinted(q, max_distance, hint);
        let t = nb.and_then(|nb| {
            let i = nb.index as usize;
            (self.normals[i].dot(n) >= min_cos).then(|| Target {
                point: self.points[i],
                normal: self.normals[i],
                distance: nb.distance_squared.sqrt(),
            })
        });
        (t, next)
    }

    /// The correspondence of a model point `q` with outward normal `n`: the `k` scan points
    /// nearest to `q` within `max_distance` whose normals are within `acos(min_cos)` of `n`,
    /// averaged (position and normal). `None` when none qualifies.
    #[must_use]
    pub fn target(
        &self,
        q: Vec3,
        n: Vec3,
        max_distance: f32,
        min_cos: f32,
        k: usize,
        scratch: &mut Vec<Neighbour>,
    ) -> Option<Target> {
        self.tree.knn_into(q, k, scratch);
        let mut sum_p = Vec3::ZERO;
        let mut sum_n = Vec3::ZERO;
        let mut count = 0u32;
        let mut nearest = f32::INFINITY;
        let max2 = max_distance * max_distance;
        for nb in scratch.iter() {
            if nb.distance_squared > max2 {
                continue;
            }
            let i = nb.index as usize;
            if self.normals[i].dot(n) < min_cos {
                continue;
            }
            sum_p += self.points[i];
            sum_n += self.normals[i];
            count += 1;
            nearest = nearest.min(nb.distance_squared);
        }
        if count == 0 {
            return None;
        }
        let normal = sum_n.normalize_or_zero();
        if normal == Vec3::ZERO {
            return None;
        }
        Some(Target {
            point: sum_p / count as f32,
            normal,
            distance: nearest.sqrt(),
        })
    }
}
