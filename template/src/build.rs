//! Building the template arm from MPFB2's base mesh, rig, weights and targets.
//!
//! Every template vertex is a fixed linear combination of source vertices (a body vertex, a
//! point on a cut edge, or the cap's centre). Positions, skin weights and modifier offsets are all
//! evaluated through those combinations, so they stay consistent with one another: a modifier moves
//! a cut vertex exactly as it moves the edge it lies on. Bone ends and keypoints are combinations
//! too (the mean of a joint helper cube's vertices), so modifiers move them with the mesh.
//!
//! The cut: a plane through the upper arm, its normal the humerus axis (shoulder -> elbow) tilted
//! in the body's frontal plane by one of [`TILTS_DEG`]. For each tilt, the offset from the shoulder
//! joint grows in [`OFFSET_STEP_M`] steps until the part of the body beyond the plane that holds
//! the hand is separate from the torso and every one of its vertices is at least
//! [`MIN_ARM_FRACTION`] weighted to arm bones. The candidate nearest the shoulder wins. The cut
//! loop is closed by a fan around its centre.

use std::collections::{BTreeMap, HashMap};

use glam::DVec3;
use limbrig_geometry::topology::MeshTopology;

use crate::asset::{
    Bone, CutPlane, KEYPOINT_COUNT, Modifier, NamedPoint, Offsets, Provenance, Side, TemplateArm,
};
use crate::source::{DATA_PREFIX, RIG_JSON, RigPlacement, SourceData, Target, WEIGHTS_JSON};

/// MakeHuman units (decimetres) to metres.
pub const METRES_PER_SOURCE_UNIT: f64 = 0.1;
/// The tilts of the cut plane tried, degrees, in the frontal plane (positive = towards the
/// horizontal, away from the torso).
pub const TILTS_DEG: [f64; 13] = [
    -30.0, -25.0, -20.0, -15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0,
];
/// Offset search step along the plane normal, metres.
pub const OFFSET_STEP_M: f64 = 0.002;
/// Largest offset tried, metres (beyond it the cut would be below mid-humerus).
pub const MAX_OFFSET_M: f64 = 0.15;
/// The smallest share of a kept vertex's skin weight that must be on arm bones.
pub const MIN_ARM_FRACTION: f64 = 0.75;
/// The body group of `base.obj`.
pub const BODY_GROUP: &str = "body";

/// The arm bones kept, parents first (the side suffix is added).
pub const ARM_BONES: [&str; 24] = [
    "upperarm01",
    "upperarm02",
    "lowerarm01",
    "lowerarm02",
    "wrist",
    "metacarpal1",
    "metacarpal2",
    "metacarpal3",
    "metacarpal4",
    "finger1-1",
    "finger1-2",
    "finger1-3",
    "finger2-1",
    "finger2-2",
    "finger2-3",
    "finger3-1",
    "finger3-2",
    "finger3-3",
    "finger4-1",
    "finger4-2",
    "finger4-3",
    "finger5-1",
    "finger5-2",
    "finger5-3",
];

/// The joint helper cube of keypoint `k` (0..23) on `side`.
#[must_use]
pub fn keypoint_cube(side: Side, k: usize) -> String {
    let s = side.letter();
    match k {
        0 => format!("joint-{s}-hand"),
        1..=20 => {
            let finger = (k - 1) / 4 + 1;
            let joint = (k - 1) % 4 + 1;
            format!("joint-{s}-finger-{finger}-{joint}")
        }
        21 => format!("joint-{s}-elbow"),
        _ => format!("joint-{s}-shoulder"),
    }
}

/// Errors from building the template.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// A group the builder needs is not in `base.obj`.
    #[error("base.obj has no group {0}; is this MakeHuman's hm08 base mesh?")]
    MissingGroup(String),
    /// A body face is neither a triangle nor a quad.
    #[error("body face {face} has {corners} corners; only triangles and quads are supported")]
    BadFace {
        /// Face number within the body group.
        face: usize,
        /// Its corner count.
        corners: usize,
    },
    /// A bone is missing from the rig, or its parent is not kept.
    #[error("{DATA_PREFIX}{RIG_JSON}: {0}")]
    Rig(String),
    /// A target named by the catalogue was not read.
    #[error("target {0} is named in target.json but was not read")]
    MissingTarget(String),
    /// No cut plane separates the arm cleanly.
    #[error(
        "no shoulder cut within {max_mm} mm of the shoulder joint separates the arm with every vertex at least {min_fraction} weighted to arm bones; check {DATA_PREFIX}{WEIGHTS_JSON}"
    )]
    NoCleanCut {
        /// Search limit, mm.
        max_mm: f64,
        /// Required arm share.
        min_fraction: f64,
    },
    /// The cut boundary is not one simple loop.
    #[error("the shoulder cut leaves {0}; expected one closed loop")]
    CutNotOneLoop(String),
    /// The cap fan would fold over.
    #[error("the cut loop is not star-shaped around its centre, so the fan cap would fold")]
    CapNotStarShaped,
    /// The result is not a closed, consistently oriented 2-manifold sphere.
    #[error("the extracted arm is not watertight: {0}")]
    NotWatertight(String),
    /// Too many vertices, points or bones for the asset's index types.
    #[error("too many {0} for the asset format")]
    TooMany(&'static str),
}

/// A sparse linear combination of source vertices.
type Combo = Vec<(u32, f64)>;

fn eval(combo: &Combo, values: &[DVec3]) -> DVec3 {
    combo.iter().map(|&(i, c)| c * values[i as usize]).sum()
}

fn mean_combo(indices: &[u32]) -> Combo {
    let w = 1.0 / indices.len() as f64;
    indices.iter().map(|&i| (i, w)).collect()
}

/// Merge a weighted sum of combinations, summing repeated indices (sorted by index).
fn merge_combos<'a>(parts: impl Iterator<Item = (&'a Combo, f64)>) -> Combo {
    let mut acc: BTreeMap<u32, f64> = BTreeMap::new();
    for (combo, w) in parts {
        for &(i, c) in combo {
            *acc.entry(i).or_insert(0.0) += w * c;
        }
    }
    acc.into_iter().collect()
}

/// The cut plane chosen for an arm, in source units.
#[derive(Debug, Clone, Copy)]
struct Plane {
    origin: DVec3,
    normal: DVec3,
}

impl Plane {
    fn distance(&self, p: DVec3) -> f64 {
        (p - self.origin).dot(self.normal)
    }
}

/// Union-find over vertex indices.
struct Dsu(Vec<u32>);

impl Dsu {
    fn new(n: usize) -> Self {
        Dsu((0..n as u32).collect())
    }
    fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let up = self.0[self.0[x as usize] as usize];
            self.0[x as usize] = up;
            x = up;
        }
        x
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.0[hi as usize] = lo;
        }
    }
}

/// The vertices kept by `plane`: the positive-side vertices connected (through positive-side
/// surface) to `seed`. `None` if `seed` is not on the positive side.
fn kept_vertices(
    positions: &[DVec3],
    triangles: &[[u32; 3]],
    plane: &Plane,
    seed: u32,
) -> Option<Vec<bool>> {
    let n = positions.len();
    let positive: Vec<bool> = positions.iter().map(|&p| plane.distance(p) > 0.0).collect();
    if !positive[seed as usize] {
        return None;
    }
    let mut dsu = Dsu::new(n);
    for t in triangles {
        let pos: Vec<u32> = t
            .iter()
            .copied()
            .filter(|&v| positive[v as usize])
            .collect();
        for w in pos.windows(2) {
            dsu.union(w[0], w[1]);
        }
    }
    let root = dsu.find(seed);
    Some(
        (0..n as u32)
            .map(|v| positive[v as usize] && dsu.find(v) == root)
            .collect(),
    )
}

struct SkinSource {
    /// Per body vertex: (arm bone index, weight normalised over the arm bones).
    arm: Vec<Vec<(u8, f64)>>,
    /// Per body vertex: share of the total weight on arm bones.
    fraction: Vec<f64>,
}

fn skin_source(src: &SourceData, bone_names: &[String], n: usize) -> SkinSource {
    let mut total = vec![0.0f64; n];
    let mut arm: Vec<Vec<(u8, f64)>> = vec![Vec::new(); n];
    for (bone, list) in &src.weights {
        let kept = bone_names.iter().position(|b| b == bone);
        for &(v, w) in list {
            let v = v as usize;
            if v >= n || !(w.is_finite() && w > 0.0) {
                continue;
            }
            total[v] += w;
            if let Some(b) = kept {
                arm[v].push((b as u8, w));
            }
        }
    }
    let mut fraction = vec![0.0; n];
    for v in 0..n {
        let s: f64 = arm[v].iter().map(|&(_, w)| w).sum();
        fraction[v] = if total[v] > 0.0 { s / total[v] } else { 0.0 };
        if s > 0.0 {
            for e in &mut arm[v] {
                e.1 /= s;
            }
        }
    }
    SkinSource { arm, fraction }
}

/// The cut plane for tilt `tilt_deg` and offset `offset` (source units) from the shoulder.
fn plane_for(shoulder: DVec3, axis: DVec3, side: Side, tilt_deg: f64, offset: f64) -> Plane {
    // Rotate the humerus axis about +Z (the body's forward axis), mirrored for the right arm so
    // positive tilts lift both normals towards the horizontal.
    let sign = match side {
        Side::Left => 1.0,
        Side::Right => -1.0,
    };
    let (s, c) = (sign * tilt_deg.to_radians()).sin_cos();
    let normal = DVec3::new(c * axis.x - s * axis.y, s * axis.x + c * axis.y, axis.z).normalize();
    Plane {
        origin: shoulder + offset * normal,
        normal,
    }
}

/// Find the cut nearest the shoulder that separates the arm cleanly.
fn choose_plane(
    positions: &[DVec3],
    triangles: &[[u32; 3]],
    skin: &SkinSource,
    shoulder: DVec3,
    axis: DVec3,
    side: Side,
    seed: u32,
) -> Result<(Plane, f64, f64), BuildError> {
    let step = OFFSET_STEP_M / METRES_PER_SOURCE_UNIT;
    let steps = (MAX_OFFSET_M / OFFSET_STEP_M).round() as usize;
    let mut best: Option<(usize, f64, Plane)> = None;
    for &tilt in &TILTS_DEG {
        for k in 1..=steps {
            if best.as_ref().is_some_and(|(bk, _, _)| k >= *bk) {
                break;
            }
            let plane = plane_for(shoulder, axis, side, tilt, k as f64 * step);
            let Some(kept) = kept_vertices(positions, triangles, &plane, seed) else {
                continue;
            };
            let clean = kept
                .iter()
                .zip(&skin.fraction)
                .all(|(&k, &f)| !k || f >= MIN_ARM_FRACTION);
            if clean {
                let better = best
                    .as_ref()
                    .is_none_or(|(bk, bt, _)| k < *bk || (k == *bk && tilt.abs() < bt.abs()));
                if better {
                    best = Some((k, tilt, plane));
                }
                break;
            }
        }
    }
    best.map(|(k, tilt, plane)| (plane, k as f64 * OFFSET_STEP_M, tilt))
        .ok_or(BuildError::NoCleanCut {
            max_mm: MAX_OFFSET_M * 1000.0,
            min_fraction: MIN_ARM_FRACTION,
        })
}

/// The cut arm surface: vertex combinations and triangles (before capping).
struct CutSurface {
    combos: Vec<Combo>,
    triangles: Vec<[u32; 3]>,
    /// Whether each vertex lies on the cut.
    on_cut: Vec<bool>,
}

fn cut_surface(
    positions: &[DVec3],
    triangles: &[[u32; 3]],
    plane: &Plane,
    kept: &[bool],
) -> CutSurface {
    let d: Vec<f64> = positions.iter().map(|&p| plane.distance(p)).collect();
    let mut index: Vec<u32> = vec![u32::MAX; positions.len()];
    let mut combos: Vec<Combo> = Vec::new();
    let mut on_cut = Vec::new();
    for (v, &k) in kept.iter().enumerate() {
        if k {
            index[v] = combos.len() as u32;
            combos.push(vec![(v as u32, 1.0)]);
            on_cut.push(false);
        }
    }
    let mut edge_vertex: HashMap<(u32, u32), u32> = HashMap::new();
    let mut cut_vertex = |p: u32, q: u32, combos: &mut Vec<Combo>, on_cut: &mut Vec<bool>| -> u32 {
        // p is kept (positive), q is negative.
        let key = (p.min(q), p.max(q));
        *edge_vertex.entry(key).or_insert_with(|| {
            let (dp, dq) = (d[p as usize], d[q as usize]);
            let t = dp / (dp - dq);
            combos.push(vec![(p, 1.0 - t), (q, t)]);
            on_cut.push(true);
            (combos.len() - 1) as u32
        })
    };
    let mut out = Vec::new();
    for t in triangles {
        let k = t.map(|v| kept[v as usize]);
        let count = k.iter().filter(|&&x| x).count();
        if count == 0 {
            continue;
        }
        // Rotate so the pattern starts at a kept vertex followed, for one or two kept corners,
        // by the right neighbours; winding is preserved.
        let r = (0..3)
            .find(|&i| match count {
                3 => i == 0,
                2 => k[i] && k[(i + 1) % 3],
                _ => k[i],
            })
            .unwrap_or(0);
        let [a, b, c] = [t[r], t[(r + 1) % 3], t[(r + 2) % 3]];
        match count {
            3 => out.push([index[a as usize], index[b as usize], index[c as usize]]),
            2 => {
                // a, b kept; c cut away.
                let pbc = cut_vertex(b, c, &mut combos, &mut on_cut);
                let pca = cut_vertex(a, c, &mut combos, &mut on_cut);
                let (ia, ib) = (index[a as usize], index[b as usize]);
                out.push([ia, ib, pbc]);
                out.push([ia, pbc, pca]);
            }
            _ => {
                // a kept; b, c cut away.
                let pab = cut_vertex(a, b, &mut combos, &mut on_cut);
                let pca = cut_vertex(a, c, &mut combos, &mut on_cut);
                out.push([index[a as usize], pab, pca]);
            }
        }
    }
    CutSurface {
        combos,
        triangles: out,
        on_cut,
    }
}

/// The boundary of `triangles` as one loop of directed edges, in order.
fn boundary_loop(triangles: &[[u32; 3]]) -> Result<Vec<u32>, BuildError> {
    let mut half: HashMap<(u32, u32), u32> = HashMap::new();
    for t in triangles {
        for i in 0..3 {
            *half.entry((t[i], t[(i + 1) % 3])).or_insert(0) += 1;
        }
    }
    if half.values().any(|&c| c > 1) {
        return Err(BuildError::CutNotOneLoop(
            "a repeated directed edge (inconsistent orientation)".into(),
        ));
    }
    let mut next: BTreeMap<u32, u32> = BTreeMap::new();
    for &(u, v) in half.keys() {
        if !half.contains_key(&(v, u)) && next.insert(u, v).is_some() {
            return Err(BuildError::CutNotOneLoop(
                "a vertex where two boundary loops touch".into(),
            ));
        }
    }
    let Some((&start, _)) = next.iter().next() else {
        return Err(BuildError::CutNotOneLoop("no boundary at all".into()));
    };
    let mut lp = vec![start];
    let mut cur = start;
    loop {
        let Some(&nx) = next.get(&cur) else {
            return Err(BuildError::CutNotOneLoop("an open boundary chain".into()));
        };
        if nx == start {
            break;
        }
        if lp.len() > next.len() {
            return Err(BuildError::CutNotOneLoop(
                "a boundary that does not close".into(),
            ));
        }
        lp.push(nx);
        cur = nx;
    }
    if lp.len() != next.len() {
        return Err(BuildError::CutNotOneLoop(format!(
            "{} boundary edges in more than one loop",
            next.len()
        )));
    }
    Ok(lp)
}

fn placement_combo(src: &SourceData, p: &RigPlacement) -> Result<Combo, BuildError> {
    match p {
        RigPlacement::Cube { cube_name } => {
            let v = src
                .mesh
                .group_vertices(cube_name)
                .filter(|v| !v.is_empty())
                .ok_or_else(|| BuildError::MissingGroup(cube_name.clone()))?;
            Ok(mean_combo(&v))
        }
        RigPlacement::Vertex { vertex_index } => Ok(vec![(*vertex_index, 1.0)]),
        RigPlacement::Mean { vertex_indices } if !vertex_indices.is_empty() => {
            Ok(mean_combo(vertex_indices))
        }
        RigPlacement::Mean { .. } => {
            Err(BuildError::Rig("a MEAN placement with no vertices".into()))
        }
    }
}

fn to_f32(p: DVec3) -> [f32; 3] {
    (p * METRES_PER_SOURCE_UNIT).as_vec3().to_array()
}

/// The name a modifier gets from its category: `lowerarm-fat-decr-incr` -> `lowerarm-fat`.
fn modifier_name(category: &str, negative: &str, positive: &str) -> String {
    let last = |s: &str| s.rsplit('-').next().unwrap_or("").to_owned();
    let suffix = format!("-{}-{}", last(negative), last(positive));
    category
        .strip_suffix(&suffix)
        .unwrap_or(category)
        .to_owned()
}

fn sparse_offsets(
    target: &Target,
    source_vertices: usize,
    vertex_combos: &[Combo],
    point_combos: &[Combo],
) -> Offsets {
    let mut dense = vec![DVec3::ZERO; source_vertices];
    for &(i, d) in target {
        dense[i as usize] += d;
    }
    let mut out = Offsets::default();
    for (v, c) in vertex_combos.iter().enumerate() {
        let d = to_f32(eval(c, &dense));
        if d != [0.0; 3] {
            out.vertices.push(v as u32);
            out.vertex_offsets.push(d);
        }
    }
    for (p, c) in point_combos.iter().enumerate() {
        let d = to_f32(eval(c, &dense));
        if d != [0.0; 3] {
            out.points.push(p as u16);
            out.point_offsets.push(d);
        }
    }
    out
}

/// What the build decided, for the report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BuildReport {
    /// Distance of the cut plane from the shoulder joint, metres.
    pub cut_offset_m: f64,
    /// Tilt of the cut plane from the humerus-perpendicular, degrees.
    pub cut_tilt_deg: f64,
    /// Vertices on the cut loop.
    pub cut_loop_vertices: usize,
    /// Smallest arm share of the skin weight among kept body vertices.
    pub min_arm_fraction: f64,
    /// Vertices that had more than four influences before pruning.
    pub pruned_vertices: usize,
}

/// Build the template arm of `side` from the wheel's data.
///
/// # Errors
/// Any [`BuildError`]: a missing group, bone or target, or no clean cut.
pub fn build(src: &SourceData, side: Side) -> Result<(TemplateArm, BuildReport), BuildError> {
    let positions = &src.mesh.positions;
    let body = src
        .mesh
        .group_faces(BODY_GROUP)
        .ok_or_else(|| BuildError::MissingGroup(BODY_GROUP.into()))?;
    let body_vertices = body
        .iter()
        .flat_map(|f| f.iter())
        .map(|&i| i as usize + 1)
        .max()
        .unwrap_or(0);
    let body_positions = &positions[..body_vertices.min(positions.len())];
    let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(body.len() * 2);
    for (face, f) in body.iter().enumerate() {
        match **f {
            [a, b, c] => triangles.push([a, b, c]),
            [a, b, c, d] => {
                // Split along the shorter diagonal.
                let p = |i: u32| positions[i as usize];
                if p(a).distance_squared(p(c)) <= p(b).distance_squared(p(d)) {
                    triangles.push([a, b, c]);
                    triangles.push([a, c, d]);
                } else {
                    triangles.push([a, b, d]);
                    triangles.push([b, c, d]);
                }
            }
            _ => {
                return Err(BuildError::BadFace {
                    face,
                    corners: f.len(),
                });
            }
        }
    }

    // Bones and their parent chain.
    let suffix = side.bone_suffix();
    let bone_names: Vec<String> = ARM_BONES.iter().map(|b| format!("{b}{suffix}")).collect();
    let mut point_index: BTreeMap<RigPlacement, u16> = BTreeMap::new();
    let mut point_combos: Vec<Combo> = Vec::new();
    let mut points: Vec<NamedPoint> = Vec::new();
    let mut add_point = |placement: RigPlacement,
                         name: String,
                         points: &mut Vec<NamedPoint>|
     -> Result<u16, BuildError> {
        if let Some(&i) = point_index.get(&placement) {
            return Ok(i);
        }
        let combo = placement_combo(src, &placement)?;
        let i = u16::try_from(points.len()).map_err(|_| BuildError::TooMany("points"))?;
        points.push(NamedPoint {
            name,
            position: to_f32(eval(&combo, positions)),
        });
        point_combos.push(combo);
        point_index.insert(placement, i);
        Ok(i)
    };
    let mut bones = Vec::new();
    for (i, name) in bone_names.iter().enumerate() {
        let rb = src
            .rig
            .get(name)
            .ok_or_else(|| BuildError::Rig(format!("no bone {name}")))?;
        let parent = if i == 0 {
            None
        } else {
            let p = bone_names[..i]
                .iter()
                .position(|b| *b == rb.parent)
                .ok_or_else(|| {
                    BuildError::Rig(format!(
                        "bone {name}'s parent {:?} is not among the arm bones before it",
                        rb.parent
                    ))
                })?;
            Some(p as u16)
        };
        let label = |p: &RigPlacement, end: &str| match p {
            RigPlacement::Cube { cube_name } => cube_name.clone(),
            _ => format!("{name}-{end}"),
        };
        let head = add_point(rb.head.clone(), label(&rb.head, "head"), &mut points)?;
        let tail = add_point(rb.tail.clone(), label(&rb.tail, "tail"), &mut points)?;
        bones.push(Bone {
            name: name.clone(),
            parent,
            head,
            tail,
        });
    }
    let mut keypoints = Vec::with_capacity(KEYPOINT_COUNT);
    for k in 0..KEYPOINT_COUNT {
        let cube = keypoint_cube(side, k);
        keypoints.push(add_point(
            RigPlacement::Cube {
                cube_name: cube.clone(),
            },
            cube,
            &mut points,
        )?);
    }
    let point_pos = |k: usize| eval(&point_combos[usize::from(keypoints[k])], positions);
    let shoulder = point_pos(22);
    let elbow = point_pos(21);
    let fingertip = point_pos(12);
    let axis = (elbow - shoulder).normalize();

    // Skin, cut and cap.
    let skin = skin_source(src, &bone_names, body_positions.len());
    let seed = body_positions
        .iter()
        .enumerate()
        .min_by(|a, b| {
            a.1.distance_squared(fingertip)
                .total_cmp(&b.1.distance_squared(fingertip))
        })
        .map(|(i, _)| i as u32)
        .ok_or_else(|| BuildError::MissingGroup(BODY_GROUP.into()))?;
    let (plane, cut_offset_m, cut_tilt_deg) = choose_plane(
        body_positions,
        &triangles,
        &skin,
        shoulder,
        axis,
        side,
        seed,
    )?;
    let kept =
        kept_vertices(body_positions, &triangles, &plane, seed).ok_or(BuildError::NoCleanCut {
            max_mm: MAX_OFFSET_M * 1000.0,
            min_fraction: MIN_ARM_FRACTION,
        })?;
    let min_arm_fraction = kept
        .iter()
        .zip(&skin.fraction)
        .filter(|(k, _)| **k)
        .map(|(_, &f)| f)
        .fold(1.0, f64::min);
    let mut surface = cut_surface(body_positions, &triangles, &plane, &kept);
    let lp = boundary_loop(&surface.triangles)?;
    if let Some(&v) = lp.iter().find(|&&v| !surface.on_cut[v as usize]) {
        return Err(BuildError::CutNotOneLoop(format!(
            "a boundary through uncut vertex {v} (the body mesh has a hole)"
        )));
    }
    let centre = merge_combos(
        lp.iter()
            .map(|&v| (&surface.combos[v as usize], 1.0 / lp.len() as f64)),
    );
    let c = surface.combos.len() as u32;
    surface.combos.push(centre);
    let mut cap_sign = 0.0f64;
    for i in 0..lp.len() {
        let (u, v) = (lp[i], lp[(i + 1) % lp.len()]);
        // The surface has u -> v; the cap runs v -> u.
        let tri = [v, u, c];
        let [pa, pb, pc] = tri.map(|x| eval(&surface.combos[x as usize], positions));
        let s = (pb - pa).cross(pc - pa).dot(plane.normal);
        if s == 0.0 || (cap_sign != 0.0 && s.signum() != cap_sign) {
            return Err(BuildError::CapNotStarShaped);
        }
        cap_sign = s.signum();
        surface.triangles.push(tri);
    }
    // Outward orientation: positive signed volume.
    let vpos: Vec<DVec3> = surface.combos.iter().map(|c| eval(c, positions)).collect();
    let volume: f64 = surface
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| vpos[i as usize]);
            a.dot(b.cross(c))
        })
        .sum();
    if volume < 0.0 {
        for t in &mut surface.triangles {
            t.swap(1, 2);
        }
    }

    // Skin weights: interpolate the arm-normalised weights, keep the four largest.
    let mut joints = Vec::with_capacity(surface.combos.len());
    let mut weights = Vec::with_capacity(surface.combos.len());
    let mut pruned_vertices = 0;
    for combo in &surface.combos {
        let mut acc: BTreeMap<u8, f64> = BTreeMap::new();
        for &(v, c) in combo {
            let list = &skin.arm[v as usize];
            if list.is_empty() {
                // No arm weight at all (a vertex beyond the cut): the root bone carries it.
                *acc.entry(0).or_insert(0.0) += c;
            }
            for &(b, w) in list {
                *acc.entry(b).or_insert(0.0) += c * w;
            }
        }
        let mut list: Vec<(u8, f64)> = acc.into_iter().filter(|&(_, w)| w > 0.0).collect();
        list.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        if list.len() > 4 {
            pruned_vertices += 1;
            list.truncate(4);
        }
        let sum: f64 = list.iter().map(|&(_, w)| w).sum();
        let mut j = [0u8; 4];
        let mut w = [0f32; 4];
        for (slot, &(b, x)) in list.iter().enumerate() {
            j[slot] = b;
            w[slot] = (x / sum) as f32;
        }
        // Put the f32 rounding residue on the largest weight so the sum is 1 to f32 precision.
        let residue = 1.0 - w.iter().sum::<f32>();
        w[0] += residue;
        joints.push(j);
        weights.push(w);
    }

    // Modifiers.
    let mut modifiers = Vec::new();
    let (neg_key, pos_key) = match side {
        Side::Left => ("negative-left", "positive-left"),
        Side::Right => ("negative-right", "positive-right"),
    };
    for cat in &src.categories {
        let (nk, pk) = if cat.has_left_and_right {
            (neg_key, pos_key)
        } else {
            ("negative-unsided", "positive-unsided")
        };
        let get = |k: &str| cat.opposites.get(k).cloned().unwrap_or_default();
        let (neg, pos) = (get(nk), get(pk));
        let offsets = |t: &str| -> Result<Offsets, BuildError> {
            if t.is_empty() {
                return Ok(Offsets::default());
            }
            let target = src
                .targets
                .get(t)
                .ok_or_else(|| BuildError::MissingTarget(t.to_owned()))?;
            Ok(sparse_offsets(
                target,
                positions.len(),
                &surface.combos,
                &point_combos,
            ))
        };
        let negative = offsets(&neg)?;
        let positive = offsets(&pos)?;
        if negative.vertices.is_empty() && positive.vertices.is_empty() {
            continue;
        }
        modifiers.push(Modifier {
            name: modifier_name(&cat.name, &neg, &pos),
            min: -1.0,
            max: 1.0,
            negative_target: neg,
            positive_target: pos,
            negative,
            positive,
        });
    }

    let positions_out: Vec<[f32; 3]> = vpos.iter().map(|&p| to_f32(p)).collect();
    if u32::try_from(positions_out.len()).is_err() {
        return Err(BuildError::TooMany("vertices"));
    }
    let arm = TemplateArm {
        side,
        provenance: Provenance {
            wheel: src.wheel_name.clone(),
            wheel_sha256: src.wheel_sha256.clone(),
            rig: format!("{DATA_PREFIX}{RIG_JSON}"),
            weights: format!("{DATA_PREFIX}{WEIGHTS_JSON}"),
        },
        positions: positions_out,
        triangles: surface.triangles,
        joints,
        weights,
        points,
        bones,
        keypoints,
        modifiers,
        cut: CutPlane {
            origin: to_f32(plane.origin),
            normal: plane.normal.as_vec3().to_array(),
        },
    };
    arm.validate().map_err(BuildError::Rig)?;
    let mesh = arm
        .mesh(&arm.default_shape())
        .map_err(|e| BuildError::NotWatertight(e.to_string()))?;
    let topo = MeshTopology::new(&mesh).report();
    if !(topo.watertight
        && topo.consistently_oriented
        && topo.components == 1
        && topo.euler_characteristic == 2
        && topo.referenced_vertices == topo.vertices)
    {
        return Err(BuildError::NotWatertight(format!("{topo:?}")));
    }
    let report = BuildReport {
        cut_offset_m,
        cut_tilt_deg,
        cut_loop_vertices: lp.len(),
        min_arm_fraction,
        pruned_vertices,
    };
    Ok((arm, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A closed tube of radius 1 along +Y from y = 0 to y = `rings`, capped by two centre
    /// vertices (the last two).
    fn cylinder(segments: u32, rings: u32) -> (Vec<DVec3>, Vec<[u32; 3]>) {
        let mut p = Vec::new();
        for r in 0..=rings {
            for s in 0..segments {
                let a = f64::from(s) / f64::from(segments) * std::f64::consts::TAU;
                p.push(DVec3::new(a.cos(), f64::from(r), a.sin()));
            }
        }
        let bottom = p.len() as u32;
        p.push(DVec3::new(0.0, 0.0, 0.0));
        let top = p.len() as u32;
        p.push(DVec3::new(0.0, f64::from(rings), 0.0));
        let idx = |r: u32, s: u32| r * segments + s % segments;
        let mut t = Vec::new();
        for r in 0..rings {
            for s in 0..segments {
                let (a, b, c, d) = (idx(r, s), idx(r, s + 1), idx(r + 1, s + 1), idx(r + 1, s));
                t.push([a, c, b]);
                t.push([a, d, c]);
            }
        }
        for s in 0..segments {
            t.push([bottom, idx(0, s), idx(0, s + 1)]);
            t.push([top, idx(rings, s + 1), idx(rings, s)]);
        }
        (p, t)
    }

    #[test]
    fn modifier_names_drop_the_slider_ends() {
        assert_eq!(
            modifier_name(
                "lowerarm-fat-decr-incr",
                "l-lowerarm-fat-decr",
                "l-lowerarm-fat-incr"
            ),
            "lowerarm-fat"
        );
        assert_eq!(
            modifier_name("hand-trans-in-out", "r-hand-trans-in", "r-hand-trans-out"),
            "hand-trans"
        );
    }

    #[test]
    fn keypoint_cubes_follow_mediapipe_order() {
        assert_eq!(keypoint_cube(Side::Left, 0), "joint-l-hand");
        assert_eq!(keypoint_cube(Side::Left, 1), "joint-l-finger-1-1");
        assert_eq!(keypoint_cube(Side::Right, 8), "joint-r-finger-2-4");
        assert_eq!(keypoint_cube(Side::Right, 17), "joint-r-finger-5-1");
        assert_eq!(keypoint_cube(Side::Right, 20), "joint-r-finger-5-4");
        assert_eq!(keypoint_cube(Side::Left, 21), "joint-l-elbow");
        assert_eq!(keypoint_cube(Side::Left, 22), "joint-l-shoulder");
    }

    #[test]
    fn cutting_a_tube_leaves_one_loop_on_the_plane() {
        let (p, t) = cylinder(16, 6);
        let plane = Plane {
            origin: DVec3::new(0.0, 2.5, 0.0),
            normal: DVec3::Y,
        };
        let seed = (p.len() - 1) as u32; // top centre
        let kept = kept_vertices(&p, &t, &plane, seed).expect("seed is above the plane");
        let surface = cut_surface(&p, &t, &plane, &kept);
        let lp = boundary_loop(&surface.triangles).expect("one loop");
        // Each quad band crossing the plane is cut on its vertical edge and its diagonal.
        assert_eq!(lp.len(), 2 * 16);
        for &v in &lp {
            assert!(surface.on_cut[v as usize]);
            let y = eval(&surface.combos[v as usize], &p).y;
            assert!((y - 2.5).abs() < 1e-12, "cut vertex at y = {y}");
        }
        // Kept: rings 3..=6 and the top centre.
        assert_eq!(kept.iter().filter(|&&k| k).count(), 4 * 16 + 1);
    }

    #[test]
    fn cutting_keeps_only_the_seeds_component_and_refuses_two_loops() {
        // Two separate tubes side by side, cut by one plane: only the seed's tube is kept, and
        // its cut is one loop.
        let (mut p, mut t) = cylinder(8, 4);
        let (p2, t2) = cylinder(8, 4);
        let off = p.len() as u32;
        p.extend(p2.iter().map(|q| *q + DVec3::new(5.0, 0.0, 0.0)));
        t.extend(t2.iter().map(|tri| tri.map(|i| i + off)));
        let plane = Plane {
            origin: DVec3::new(0.0, 1.5, 0.0),
            normal: DVec3::Y,
        };
        let kept = kept_vertices(&p, &t, &plane, off - 1).expect("seed above");
        assert!(kept[..off as usize].iter().any(|&k| k));
        assert!(kept[off as usize..].iter().all(|&k| !k));
        let s = cut_surface(&p, &t, &plane, &kept);
        assert_eq!(boundary_loop(&s.triangles).expect("one loop").len(), 2 * 8);
        // Keeping both tubes gives two loops, which is refused.
        let both: Vec<bool> = p.iter().map(|q| plane.distance(*q) > 0.0).collect();
        let s2 = cut_surface(&p, &t, &plane, &both);
        assert!(matches!(
            boundary_loop(&s2.triangles),
            Err(BuildError::CutNotOneLoop(_))
        ));
    }
}
