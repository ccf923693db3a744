//! The last step before the checks: a model that still self-intersects after `untangle` is
//! repaired, never given up on.
//!
//! Round by round (at most [`ROUNDS`]): the vertices of the intersecting triangles and a few
//! rings around them (more each round) are moved toward the reference surface (the posed
//! template on the model's own topology, before any scan pull; the scan's data term is off
//! there), fully in the core and fading out over the outer rings, then `untangle` runs again.
//! If pairs are still left, the last resort puts every vertex of the bones that carry them
//! (and two rings more) on the reference, and untangles once more with wider rings; if the
//! reference folds there too, those vertices go to the safe pose (the fitted pose with the
//! fingers in the template's own angles) and are untangled again. Each step
//! is recorded ([`Repair`]) and said as a warning in `fit.json` and the run's report.

use glam::Vec3;

use crate::surface::{self, Adjacency, untangle};

/// Relax-and-untangle rounds before the last resort.
pub const ROUNDS: usize = 4;
/// Rings around the intersecting triangles moved in the first round (one more each round).
pub const FIRST_RINGS: usize = 3;
/// Safe-pose steps grown by the pairs' bones before the whole `escalate` set is taken.
pub const SAFE_STEPS: usize = 2;
/// `untangle` rounds after each move.
pub const UNTANGLE_ROUNDS: usize = 4;
/// Outer rings over which the move toward the reference fades out.
pub const FADE_RINGS: usize = 3;

/// What the repair did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Repair {
    /// Self-intersecting pairs before the repair.
    pub pairs_before: usize,
    /// Pairs after each relax-and-untangle round.
    pub pairs_after_rounds: Vec<usize>,
    /// Vertices moved toward the reference (union over the rounds).
    pub relaxed_vertices: usize,
    /// Bones whose region was put on the reference by the last resort (template names).
    pub replaced_bones: Vec<String>,
    /// Vertices put on the reference by the last resort.
    pub replaced_vertices: usize,
    /// Whether the last resort had to use the safe pose (the fingers in the template's own
    /// angles) because the posed template folded there too.
    pub safe_pose: bool,
    /// Pairs left at the end (0 unless even the safe pose intersects there).
    pub pairs_left: usize,
}

impl Repair {
    /// The warnings to show the user (empty when nothing was needed).
    #[must_use]
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if self.pairs_before == 0 {
            return w;
        }
        w.push(format!(
            "the fitted surface self-intersected in {} triangle pairs; {} vertices there were \
             moved back toward the posed template (the scan not followed there)",
            self.pairs_before, self.relaxed_vertices
        ));
        if !self.replaced_bones.is_empty() {
            w.push(format!(
                "{} vertices of {} are the posed template's surface, not the scan's{}",
                self.replaced_vertices,
                self.replaced_bones.join(", "),
                if self.safe_pose {
                    " (with the fingers in the template's own angles, not the fitted ones)"
                } else {
                    ""
                }
            ));
        }
        if self.pairs_left > 0 {
            w.push(format!(
                "{} self-intersecting pairs could not be repaired",
                self.pairs_left
            ));
        }
        w
    }
}

/// Vertices of the pairs' triangles, grown by `rings`; returns each marked vertex's ring
/// (0 = on an intersecting triangle).
fn grow(
    pairs: &[(u32, u32)],
    triangles: &[[u32; 3]],
    adj: &Adjacency,
    rings: usize,
) -> Vec<Option<usize>> {
    adj.rings(&surface::pair_vertices(pairs, triangles), rings)
}

/// Repair `positions` (see the module docs). `reference`: the posed template on the same
/// topology; `fixed`: vertices that never move (the cap's rim); `dominant_bone[v]`: the bone of
/// `v`'s largest skin weight; `bone_names` for the record; `safe(v, x)`: where reference point
/// `x` of vertex `v` goes in a pose that cannot fold (the fit's pose with the fingers in the
/// template's own angles), used by the last resort when the reference itself folds there;
/// `escalate`: the bones put in the safe pose when growing by the pairs' bones
/// ([`SAFE_STEPS`] times) has not sufficed (the whole hand).
#[must_use]
pub fn repair(
    positions: &mut [Vec3],
    triangles: &[[u32; 3]],
    reference: &[Vec3],
    fixed: &[bool],
    dominant_bone: &[usize],
    bone_names: &[String],
    safe: &dyn Fn(usize, Vec3) -> Vec3,
    escalate: &[usize],
) -> Repair {
    let mut rec = Repair::default();
    let pairs = crate::check::self_intersecting_pairs(positions, triangles);
    rec.pairs_before = pairs.len();
    if pairs.is_empty() || reference.len() != positions.len() {
        rec.pairs_left = pairs.len();
        return rec;
    }
    let n = positions.len();
    let adj = Adjacency::new(n, triangles);
    let mut relaxed = vec![false; n];
    let mut pairs = pairs;
    for round in 0..ROUNDS {
        let rings = FIRST_RINGS + round + FADE_RINGS;
        let ring = grow(&pairs, triangles, &adj, rings);
        for v in 0..n {
            let Some(r) = ring[v] else { continue };
            if fixed.get(v).copied().unwrap_or(false) {
                continue;
            }
            let core = FIRST_RINGS + round;
            let t = if r <= core {
                1.0
            } else {
                1.0 - (r - core) as f32 / (FADE_RINGS + 1) as f32
            };
            positions[v] = positions[v].lerp(reference[v], t);
            relaxed[v] = true;
        }
        let left = untangle(positions, triangles, fixed, 2, UNTANGLE_ROUNDS);
        rec.pairs_after_rounds.push(left);
        if left == 0 {
            rec.relaxed_vertices = relaxed.iter().filter(|&&r| r).count();
            return rec;
        }
        pairs = crate::check::self_intersecting_pairs(positions, triangles);
    }
    rec.relaxed_vertices = relaxed.iter().filter(|&&r| r).count();
    // Last resort: the bones carrying the pairs on the reference, two rings beyond.
    let mut bones: Vec<usize> = pairs
        .iter()
        .flat_map(|(a, b)| {
            triangles[*a as usize]
                .into_iter()
                .chain(triangles[*b as usize])
        })
        .filter_map(|v| dominant_bone.get(v as usize).copied())
        .collect();
    bones.sort_unstable();
    bones.dedup();
    let mark = bone_rings(&bones, dominant_bone, &adj, n, 2);
    for v in 0..n {
        if mark[v] && !fixed.get(v).copied().unwrap_or(false) {
            positions[v] = reference[v];
            rec.replaced_vertices += 1;
        }
    }
    rec.pairs_left = untangle(positions, triangles, fixed, 4, 24);
    // The reference folds there too (the posed fingers cross): those vertices in the safe pose
    // instead, the bones of what is still left added each time, and at last every bone of
    // `escalate` (the whole hand).
    let mut step = 0;
    while rec.pairs_left > 0 && step <= SAFE_STEPS {
        rec.safe_pose = true;
        let left = crate::check::self_intersecting_pairs(positions, triangles);
        let mut more: Vec<usize> = if step == SAFE_STEPS {
            escalate.to_vec()
        } else {
            left.iter()
                .flat_map(|(a, b)| {
                    triangles[*a as usize]
                        .into_iter()
                        .chain(triangles[*b as usize])
                })
                .filter_map(|v| dominant_bone.get(v as usize).copied())
                .collect()
        };
        bones.append(&mut more);
        bones.sort_unstable();
        bones.dedup();
        let mark = bone_rings(&bones, dominant_bone, &adj, n, 2);
        rec.replaced_vertices = 0;
        for v in 0..n {
            if mark[v] && !fixed.get(v).copied().unwrap_or(false) {
                positions[v] = safe(v, reference[v]);
                rec.replaced_vertices += 1;
            }
        }
        rec.pairs_left = untangle(positions, triangles, fixed, 4, 24);
        step += 1;
    }
    if rec.pairs_left > 0 {
        // Even the safe pose touches itself: a wide, long untangle.
        rec.pairs_left = untangle(positions, triangles, fixed, 6, 40);
    }
    rec.replaced_bones = bones
        .iter()
        .map(|&b| {
            bone_names
                .get(b)
                .cloned()
                .unwrap_or_else(|| format!("bone {b}"))
        })
        .collect();
    rec
}

/// Vertices whose dominant bone is in `bones`, grown by `rings`.
fn bone_rings(
    bones: &[usize],
    dominant_bone: &[usize],
    adj: &Adjacency,
    n: usize,
    rings: usize,
) -> Vec<bool> {
    let seeds: Vec<u32> = (0..n as u32)
        .filter(|&v| {
            dominant_bone
                .get(v as usize)
                .is_some_and(|b| bones.contains(b))
        })
        .collect();
    adj.rings(&seeds, rings)
        .into_iter()
        .map(|r| r.is_some())
        .collect()
}
