//! A 4-wide copy of the binary tree for closest-point queries.
//!
//! Closest-point traversal over the binary tree spends about two thirds of its time in box
//! tests on the way down (about 40 node visits for 19 triangle tests per query on the peer
//! mesh). Collapsing every other level gives nodes of up to four children whose boxes are
//! stored lane-wise, so one set of SIMD operations measures all four boxes, and the descent is
//! half as deep. The binary tree stays for building and ray casts.

use glam::{Vec3, Vec4};

use super::Node;

/// `count` of an unused child lane.
pub(crate) const EMPTY: u32 = u32::MAX;

/// Up to four children, boxes stored lane-wise (128 bytes). Child lane `i` is a leaf of
/// `count[i]` triangles from slot `first[i]`, an interior node at `first[i]` when
/// `count[i] == 0`, or unused when `count[i] == EMPTY`.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
pub(crate) struct Wide {
    min_x: Vec4,
    min_y: Vec4,
    min_z: Vec4,
    max_x: Vec4,
    max_y: Vec4,
    max_z: Vec4,
    pub(crate) first: [u32; 4],
    pub(crate) count: [u32; 4],
}

const UNUSED: Wide = Wide {
    min_x: Vec4::INFINITY,
    min_y: Vec4::INFINITY,
    min_z: Vec4::INFINITY,
    max_x: Vec4::INFINITY,
    max_y: Vec4::INFINITY,
    max_z: Vec4::INFINITY,
    first: [0; 4],
    count: [EMPTY; 4],
};

impl Wide {
    /// Squared distances from `q` (splatted per axis) to the four child boxes (infinite for
    /// unused lanes).
    #[inline]
    pub(crate) fn distances_squared(&self, qx: Vec4, qy: Vec4, qz: Vec4) -> [f32; 4] {
        let dx = (self.min_x - qx).max(qx - self.max_x).max(Vec4::ZERO);
        let dy = (self.min_y - qy).max(qy - self.max_y).max(Vec4::ZERO);
        let dz = (self.min_z - qz).max(qz - self.max_z).max(Vec4::ZERO);
        (dx * dx + dy * dy + dz * dz).to_array()
    }

    fn set(&mut self, lane: usize, min: Vec3, max: Vec3, first: u32, count: u32) {
        self.min_x[lane] = min.x;
        self.min_y[lane] = min.y;
        self.min_z[lane] = min.z;
        self.max_x[lane] = max.x;
        self.max_y[lane] = max.y;
        self.max_z[lane] = max.z;
        self.first[lane] = first;
        self.count[lane] = count;
    }
}

fn half_area(n: &Node) -> f32 {
    let e = (n.max - n.min).max(Vec3::ZERO);
    e.x * e.y + e.y * e.z + e.z * e.x
}

/// Collapse the binary tree `nodes` (root at 0) into 4-wide nodes (root at 0). Each wide node
/// takes its binary node's two children and repeatedly opens the largest interior child until
/// it has four. A leaf root becomes one wide node with a single leaf lane; an empty tree gives
/// no nodes.
pub(crate) fn collapse(nodes: &[Node], triangles: usize) -> Vec<Wide> {
    let Some(root) = nodes.first() else {
        return Vec::new();
    };
    if triangles == 0 {
        return Vec::new();
    }
    let mut wide = Vec::with_capacity(nodes.len() / 3 + 1);
    wide.push(UNUSED);
    if root.count > 0 {
        wide[0].set(0, root.min, root.max, root.first, root.count);
        return wide;
    }
    // (binary interior node, wide node it becomes)
    let mut work = vec![(0usize, 0usize)];
    while let Some((b, w)) = work.pop() {
        let l = nodes[b].first as usize;
        let mut kids = [l, l + 1, 0, 0];
        let mut n = 2;
        while n < 4 {
            let open = (0..n)
                .filter(|&k| nodes[kids[k]].count == 0)
                .max_by(|&i, &j| half_area(&nodes[kids[i]]).total_cmp(&half_area(&nodes[kids[j]])));
            let Some(k) = open else { break };
            let c = nodes[kids[k]].first as usize;
            kids[k] = c;
            kids[n] = c + 1;
            n += 1;
        }
        for (lane, &k) in kids[..n].iter().enumerate() {
            let node = &nodes[k];
            if node.count > 0 {
                wide[w].set(lane, node.min, node.max, node.first, node.count);
            } else {
                let id = wide.len();
                wide.push(UNUSED);
                wide[w].set(lane, node.min, node.max, id as u32, 0);
                work.push((k, id));
            }
        }
    }
    wide
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::Bvh;
    use crate::bvh::tests::random_mesh;

    /// Every triangle slot is in exactly one wide leaf lane, inside that lane's box and every
    /// box above it.
    fn check(bvh: &Bvh) {
        let mut seen = vec![0u32; bvh.tris.len()];
        let root = &bvh.nodes[0];
        let mut work = vec![(0usize, root.min, root.max)];
        while let Some((w, lo, hi)) = work.pop() {
            let node = &bvh.wide[w];
            for lane in 0..4 {
                if node.count[lane] == EMPTY {
                    continue;
                }
                let min = Vec3::new(node.min_x[lane], node.min_y[lane], node.min_z[lane]);
                let max = Vec3::new(node.max_x[lane], node.max_y[lane], node.max_z[lane]);
                assert!(min.cmpge(lo).all() && max.cmple(hi).all(), "lane box nests");
                if node.count[lane] == 0 {
                    work.push((node.first[lane] as usize, min, max));
                    continue;
                }
                let slots =
                    node.first[lane] as usize..(node.first[lane] + node.count[lane]) as usize;
                for (k, tri) in seen[slots.clone()].iter_mut().zip(&bvh.tris[slots]) {
                    *k += 1;
                    for &c in tri {
                        assert!(c.cmpge(min).all() && c.cmple(max).all(), "triangle in box");
                    }
                }
            }
        }
        assert!(
            seen.iter().all(|&k| k == 1),
            "each slot in exactly one leaf"
        );
    }

    #[test]
    fn collapsed_tree_covers_every_triangle_once() {
        for n in [1, 3, 4, 5, 17, 1000, 5000] {
            let bvh = Bvh::build(&random_mesh(n, n as u64)).unwrap();
            check(&bvh);
            // Wide nodes fill most of their four lanes (a lane can only be opened while it is not
            // a leaf).
            let lanes: usize = bvh
                .wide
                .iter()
                .map(|w| w.count.iter().filter(|&&c| c != EMPTY).count())
                .sum();
            if n >= 1000 {
                let fill = lanes as f64 / bvh.wide.len() as f64;
                // Measured 3.1 on 1000 random triangles; plain binary pairs would give 2.
                assert!(fill > 3.0, "{n}: {lanes} lanes in {} nodes", bvh.wide.len());
            }
        }
    }

    #[test]
    fn single_leaf_tree_answers_queries() {
        let bvh = Bvh::build(&random_mesh(2, 3)).unwrap();
        assert_eq!(bvh.wide.len(), 1);
        let c = bvh.closest_point(Vec3::splat(2.0)).unwrap();
        let (p, _, _) = crate::bvh::closest::closest_on_triangle(
            Vec3::splat(2.0),
            bvh.tris[bvh.ids.iter().position(|&i| i == c.triangle).unwrap()],
        );
        assert_eq!(p, c.point);
    }
}
