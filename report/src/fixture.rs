//! Report inputs made from any closed surface and its 23 keypoints: a model directory (a rigged
//! `model.glb` skinned rigidly to the nearest bone of a skeleton built from the keypoints with
//! the template's bone names), a scan directory (points sampled on a surface, with noise and
//! holes) and a truth directory. Tests and benches use them, and so can anyone who wants the
//! report of the simulator's true surface itself before a fitted model exists.

use std::path::Path;

use glam::{DVec3, Vec3};
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT, KEYPOINT_NAMES};
use limbrig_geometry::synthetic::SplitMix64;
use limbrig_geometry::{PlyFormat, PointCloud, TriangleMesh};
use limbrig_template::Side;

/// Errors from writing a fixture.
#[derive(Debug, thiserror::Error)]
pub enum FixtureError {
    /// A keypoint the skeleton needs is missing.
    #[error("keypoint {0} is missing; the fixture skeleton needs all 23")]
    MissingKeypoint(&'static str),
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The PLY writer failed.
    #[error(transparent)]
    Ply(#[from] limbrig_geometry::PlyError),
    /// The glTF could not be serialised.
    #[error("cannot serialise the glTF: {0}")]
    Json(String),
    /// The template's rig does not fit the fixture's skeleton.
    #[error("the template arm cannot rig the fixture: {0}")]
    Template(String),
}

/// The 24 bones of the template's arm rig (names without the side suffix), each with its parent
/// and its head and tail as functions of the keypoints.
const BONES: [(&str, Option<usize>); 24] = [
    ("upperarm01", None),
    ("upperarm02", Some(0)),
    ("lowerarm01", Some(1)),
    ("lowerarm02", Some(2)),
    ("wrist", Some(3)),
    ("metacarpal1", Some(4)),
    ("metacarpal2", Some(4)),
    ("metacarpal3", Some(4)),
    ("metacarpal4", Some(4)),
    ("finger1-1", Some(4)),
    ("finger1-2", Some(9)),
    ("finger1-3", Some(10)),
    ("finger2-1", Some(5)),
    ("finger2-2", Some(12)),
    ("finger2-3", Some(13)),
    ("finger3-1", Some(6)),
    ("finger3-2", Some(15)),
    ("finger3-3", Some(16)),
    ("finger4-1", Some(7)),
    ("finger4-2", Some(18)),
    ("finger4-3", Some(19)),
    ("finger5-1", Some(8)),
    ("finger5-2", Some(21)),
    ("finger5-3", Some(22)),
];

/// Head and tail of each bone from the keypoints.
fn segments(k: &[Vec3; KEYPOINT_COUNT]) -> Vec<(Vec3, Vec3)> {
    let (w, e, a) = (k[0], k[ELBOW], k[ARM_START]);
    let (um, fm) = ((a + e) * 0.5, (e + w) * 0.5);
    let mut s = vec![
        (a, um),
        (um, e),
        (e, fm),
        (fm, w),
        (w, w + (k[9] - w) * 0.3),
        (w, k[5]),
        (w, k[9]),
        (w, k[13]),
        (w, k[17]),
    ];
    for d in 0..5 {
        let b = 1 + 4 * d;
        for j in 0..3 {
            s.push((k[b + j], k[b + j + 1]));
        }
    }
    s
}

fn segment_distance(p: Vec3, (a, b): (Vec3, Vec3)) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (a + ab * t).distance(p)
}

/// Each vertex's bone: the nearest bone segment.
#[must_use]
pub fn nearest_bones(mesh: &TriangleMesh, k: &[Vec3; KEYPOINT_COUNT]) -> Vec<u16> {
    let segs = segments(k);
    mesh.vertices()
        .iter()
        .map(|&p| {
            segs.iter()
                .enumerate()
                .map(|(i, s)| (i, segment_distance(p, *s)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map_or(0, |(i, _)| i as u16)
        })
        .collect()
}

fn all_keypoints(
    k: &[Option<Vec3>; KEYPOINT_COUNT],
) -> Result<[Vec3; KEYPOINT_COUNT], FixtureError> {
    let mut out = [Vec3::ZERO; KEYPOINT_COUNT];
    for i in 0..KEYPOINT_COUNT {
        out[i] = k[i].ok_or(FixtureError::MissingKeypoint(KEYPOINT_NAMES[i]))?;
    }
    Ok(out)
}

/// A rigged glb of `mesh` (metres, identity node transforms), skinned rigidly to the nearest
/// bone of the keypoint skeleton, with the template's bones for `side` (names, hierarchy),
/// written by the one glTF skin writer, `limbrig_template::gltf::skinned_glb`. The skeleton's
/// bones sit at their keypoint heads (no rotation); template bones outside it (none carry
/// weight) sit at their nearest skeleton ancestor's head.
///
/// # Errors
/// [`FixtureError`] for a missing keypoint, a template bone name the skeleton lacks, or a
/// writer failure.
pub fn model_glb(
    mesh: &TriangleMesh,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    side: Side,
) -> Result<Vec<u8>, FixtureError> {
    let k = all_keypoints(keypoints)?;
    let segs = segments(&k);
    let bone = nearest_bones(mesh, &k);
    let arm = limbrig_template::builtin(side).map_err(|e| FixtureError::Template(e.to_string()))?;
    let tbones = arm.bones();
    let suffix = side.bone_suffix();
    // Skeleton bone -> template bone index, and each template bone's head.
    let mut index = [0u8; BONES.len()];
    for (i, (name, _)) in BONES.iter().enumerate() {
        let full = format!("{name}{suffix}");
        let t = tbones
            .iter()
            .position(|b| b.name == full)
            .ok_or_else(|| FixtureError::Template(format!("the template has no bone {full}")))?;
        index[i] = u8::try_from(t)
            .map_err(|_| FixtureError::Template(format!("bone {full} past index 255")))?;
    }
    let mut heads: Vec<Vec3> = Vec::with_capacity(tbones.len());
    for (t, b) in tbones.iter().enumerate() {
        let own = index.iter().position(|&x| usize::from(x) == t);
        let head = match (own, b.parent) {
            (Some(i), _) => segs[i].0,
            (None, Some(p)) => heads[usize::from(p)],
            (None, None) => segs[0].0,
        };
        heads.push(head);
    }
    let bones: Vec<(glam::Quat, Vec3)> = heads.iter().map(|&h| (glam::Quat::IDENTITY, h)).collect();
    let normals = mesh.compute_vertex_normals();
    let joints: Vec<[u8; 4]> = bone
        .iter()
        .map(|&b| [index[usize::from(b)], 0, 0, 0])
        .collect();
    let weights = vec![[1.0f32, 0.0, 0.0, 0.0]; bone.len()];
    limbrig_template::gltf::skinned_glb(
        &arm,
        &limbrig_template::gltf::SkinnedMesh {
            positions: mesh.vertices(),
            normals: &normals,
            triangles: mesh.triangles(),
            joints: &joints,
            weights: &weights,
            bones: &bones,
        },
        &limbrig_template::gltf::GlbInfo {
            name: "model".into(),
            scene: "limbrig-report fixture".into(),
            generator: "limbrig-report fixture".into(),
            copyright: String::new(),
            extras: None,
        },
    )
    .map_err(|e| FixtureError::Json(e.to_string()))
}

/// `keypoints.json` (`limbrig-keypoints/1`) for keypoints with one source.
#[must_use]
pub fn keypoints_json(k: &[Option<Vec3>; KEYPOINT_COUNT], source: &str) -> serde_json::Value {
    let list: Vec<serde_json::Value> = (0..KEYPOINT_COUNT)
        .map(|i| {
            serde_json::json!({
                "index": i,
                "name": KEYPOINT_NAMES[i],
                "position": k[i].map(|p| p.to_array()),
                "source": if k[i].is_some() { source } else { "missing" },
                "spread_mm": null,
            })
        })
        .collect();
    serde_json::json!({"format": "limbrig-keypoints/1", "frame": "scan", "units": "m", "keypoints": list})
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), FixtureError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|source| FixtureError::Write {
            path: d.to_owned(),
            source,
        })?;
    }
    limbrig_geometry::fsio::write_atomic(path, bytes).map_err(|source| FixtureError::Write {
        path: path.to_owned(),
        source,
    })
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), FixtureError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| FixtureError::Json(e.to_string()))?;
    write(path, text.as_bytes())
}

/// Write a model directory: `model.glb`, `model.ply`, `keypoints.json`, `fit.json` (naming
/// `scan_dir`, if given).
///
/// # Errors
/// [`FixtureError`].
pub fn write_model_dir(
    dir: &Path,
    mesh: &TriangleMesh,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    side: Side,
    scan_dir: Option<&Path>,
) -> Result<(), FixtureError> {
    write(&dir.join("model.glb"), &model_glb(mesh, keypoints, side)?)?;
    limbrig_geometry::write_ply_mesh(dir.join("model.ply"), mesh, PlyFormat::BinaryLittleEndian)?;
    write_json(
        &dir.join("keypoints.json"),
        &keypoints_json(keypoints, "measured"),
    )?;
    write_json(
        &dir.join("fit.json"),
        &serde_json::json!({
            "format": "limbrig-fit/1",
            "side": side.name(),
            "scan_dir": scan_dir.map(|p| p.display().to_string()),
            "fixture": "limbrig-report: the given surface skinned to the keypoint skeleton",
        }),
    )
}

/// Write a scan directory: `scan.ply`, `keypoints.json`, `registration.json` (one acquisition).
///
/// # Errors
/// [`FixtureError`].
pub fn write_scan_dir(
    dir: &Path,
    cloud: &PointCloud,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    side: Side,
) -> Result<(), FixtureError> {
    std::fs::create_dir_all(dir).map_err(|source| FixtureError::Write {
        path: dir.to_owned(),
        source,
    })?;
    limbrig_geometry::write_ply_cloud(dir.join("scan.ply"), cloud, PlyFormat::BinaryLittleEndian)?;
    write_json(
        &dir.join("keypoints.json"),
        &keypoints_json(keypoints, "landmarks"),
    )?;
    write_json(
        &dir.join("registration.json"),
        &serde_json::json!({
            "format": "limbrig-registration/1",
            "session": "fixture",
            "side": side.name(),
            "scan_frame": "the fixture's own frame",
            "acquisitions": [{"seq": 1, "file": "fixture", "seed": "reference",
                              "overlap_residual_mm": 0.0, "final_residual_mm": 0.0, "hand": "registered"}],
        }),
    )
}

/// Write a truth directory: `truth.json` (with `meta`'s fields) and `surface-scan.ply`.
///
/// # Errors
/// [`FixtureError`].
pub fn write_truth_dir(
    dir: &Path,
    surface: &TriangleMesh,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    meta: &serde_json::Value,
) -> Result<(), FixtureError> {
    std::fs::create_dir_all(dir).map_err(|source| FixtureError::Write {
        path: dir.to_owned(),
        source,
    })?;
    limbrig_geometry::write_ply_mesh(
        dir.join("surface-scan.ply"),
        surface,
        PlyFormat::BinaryLittleEndian,
    )?;
    let kp: Vec<serde_json::Value> = keypoints
        .iter()
        .map(|p| serde_json::json!(p.map(|p| p.to_array())))
        .collect();
    let mut j = serde_json::json!({
        "format": "limbrig-truth/1",
        "scan_from_world": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],
        "keypoints_world": kp.clone(),
        "keypoints_scan": kp,
        "acquisitions": [],
    });
    if let (Some(o), Some(m)) = (j.as_object_mut(), meta.as_object()) {
        for (k, v) in m {
            o.insert(k.clone(), v.clone());
        }
    }
    write_json(&dir.join("truth.json"), &j)
}

/// How a scan-like cloud is sampled from a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanLike {
    /// Mean spacing of the points, metres (area per point = spacing^2).
    pub spacing_m: f32,
    /// Gaussian noise along the surface normal, metres (one sigma).
    pub noise_m: f32,
    /// Number of round holes cut into the surface.
    pub holes: usize,
    /// Hole radius, metres.
    pub hole_radius_m: f32,
    /// Random seed.
    pub seed: u64,
}

impl Default for ScanLike {
    fn default() -> Self {
        Self {
            spacing_m: 0.001,
            noise_m: 0.00015,
            holes: 6,
            hole_radius_m: 0.012,
            seed: 1,
        }
    }
}

/// Points sampled uniformly by area on `mesh`, moved along the normal by Gaussian noise, with
/// holes; normals from the triangles (outward).
#[must_use]
pub fn scan_like(mesh: &TriangleMesh, s: &ScanLike) -> PointCloud {
    let mut rng = SplitMix64::new(s.seed);
    let area = mesh.area();
    let n = (area / f64::from(s.spacing_m).powi(2)).round() as usize;
    let mut cum = Vec::with_capacity(mesh.triangle_count());
    let mut acc = 0.0f64;
    for t in 0..mesh.triangle_count() {
        let [a, b, c] = mesh.triangle(t).map(|v| v.as_dvec3());
        acc += 0.5 * (b - a).cross(c - a).length();
        cum.push(acc);
    }
    let verts = mesh.vertices();
    let holes: Vec<Vec3> = (0..s.holes)
        .filter_map(|_| {
            verts
                .get((rng.uniform() * verts.len() as f64) as usize)
                .copied()
        })
        .collect();
    let mut pts = Vec::with_capacity(n);
    let mut nrm = Vec::with_capacity(n);
    for _ in 0..n {
        let r = rng.uniform() * acc;
        let t = cum.partition_point(|&c| c < r).min(cum.len() - 1);
        let [a, b, c] = mesh.triangle(t).map(|v| v.as_dvec3());
        let (mut u, mut v) = (rng.uniform(), rng.uniform());
        if u + v > 1.0 {
            (u, v) = (1.0 - u, 1.0 - v);
        }
        let p = a + (b - a) * u + (c - a) * v;
        let normal = (b - a).cross(c - a).normalize_or(DVec3::Z);
        let q = p + normal * (rng.normal() * f64::from(s.noise_m));
        let q = q.as_vec3();
        if holes.iter().any(|h| h.distance(q) < s.hole_radius_m) {
            continue;
        }
        pts.push(q);
        nrm.push(normal.as_vec3());
    }
    PointCloud::new(pts).with_normals(nrm).unwrap_or_default()
}

/// Points on `mesh`, area-uniform, about one per `spacing_m` squared: each triangle takes
/// `floor(area / spacing^2 + u)` points (u uniform in [0, 1)), placed uniformly inside it. One
/// pass over the triangles in order (no search per point), so a 1.6 M-triangle surface is
/// sampled in a few tens of milliseconds; the same `seed` gives the same points.
#[must_use]
pub fn sample_surface(mesh: &TriangleMesh, spacing_m: f32, seed: u64) -> Vec<Vec3> {
    let mut rng = SplitMix64::new(seed);
    let per_area = 1.0 / f64::from(spacing_m).powi(2);
    let mut pts = Vec::with_capacity((mesh.area() * per_area * 1.01) as usize + 16);
    for t in 0..mesh.triangle_count() {
        let [a, b, c] = mesh.triangle(t).map(|v| v.as_dvec3());
        let expected = 0.5 * (b - a).cross(c - a).length() * per_area;
        let k = (expected + rng.uniform()).floor() as usize;
        for _ in 0..k {
            let (mut u, mut v) = (rng.uniform(), rng.uniform());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            pts.push((a + (b - a) * u + (c - a) * v).as_vec3());
        }
    }
    pts
}

/// `mesh` with every vertex moved along its normal by `offset(vertex)` metres (positive
/// outwards).
#[must_use]
pub fn offset_mesh(mesh: &TriangleMesh, offset: impl Fn(Vec3) -> f32) -> TriangleMesh {
    let normals = mesh.compute_vertex_normals();
    let v: Vec<Vec3> = mesh
        .vertices()
        .iter()
        .zip(&normals)
        .map(|(&p, &n)| p + n * offset(p))
        .collect();
    TriangleMesh::new(v, mesh.triangles().to_vec()).unwrap_or_else(|_| mesh.clone())
}
