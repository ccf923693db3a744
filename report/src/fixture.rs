//! Report inputs made from any closed surface and its 23 keypoints: a model directory (a rigged
//! `model.glb` skinned rigidly to the nearest bone of a skeleton built from the keypoints with
//! the template's bone names), a scan directory (points sampled on a surface, with noise and
//! holes) and a truth directory. Tests and benches use them, and so can anyone who wants the
//! report of the simulator's true surface itself before a fitted model exists.

use std::path::Path;

use glam::{DVec3, Mat4, Vec3};
use gltf_json as json;
use json::validation::{Checked, USize64};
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
/// bone of the keypoint skeleton, bones named as the template's for `side`.
///
/// # Errors
/// [`FixtureError`] for a missing keypoint or a serialisation failure.
pub fn model_glb(
    mesh: &TriangleMesh,
    keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    side: Side,
) -> Result<Vec<u8>, FixtureError> {
    use json::accessor::{ComponentType, Type};
    let k = all_keypoints(keypoints)?;
    let segs = segments(&k);
    let bone = nearest_bones(mesh, &k);
    let positions: Vec<[f32; 3]> = mesh.vertices().iter().map(|v| v.to_array()).collect();
    let normals: Vec<[f32; 3]> = mesh
        .compute_vertex_normals()
        .iter()
        .map(|v| v.to_array())
        .collect();
    let joints: Vec<[u16; 4]> = bone.iter().map(|&b| [b, 0, 0, 0]).collect();
    let weights: Vec<[f32; 4]> = bone.iter().map(|_| [1.0, 0.0, 0.0, 0.0]).collect();
    let ibm: Vec<[f32; 16]> = segs
        .iter()
        .map(|(h, _)| Mat4::from_translation(-*h).to_cols_array())
        .collect();
    let indices: Vec<u32> = mesh.triangles().iter().flatten().copied().collect();
    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut push = |bytes: &[u8], target: Option<json::buffer::Target>| {
        while bin.len() % 4 != 0 {
            bin.push(0);
        }
        let offset = bin.len();
        bin.extend_from_slice(bytes);
        views.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Checked::Valid),
            extensions: None,
            extras: json::Extras::default(),
        });
        json::Index::<json::buffer::View>::new(views.len() as u32 - 1)
    };
    let array = Some(json::buffer::Target::ArrayBuffer);
    let flat =
        |v: &[[f32; 3]]| -> Vec<u8> { v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect() };
    let v_pos = push(&flat(&positions), array);
    let v_nor = push(&flat(&normals), array);
    let jb: Vec<u8> = joints
        .iter()
        .flatten()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let v_joi = push(&jb, array);
    let wb: Vec<u8> = weights
        .iter()
        .flatten()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let v_wei = push(&wb, array);
    let ib: Vec<u8> = ibm.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
    let v_ibm = push(&ib, None);
    let xb: Vec<u8> = indices.iter().flat_map(|x| x.to_le_bytes()).collect();
    let v_idx = push(&xb, Some(json::buffer::Target::ElementArrayBuffer));
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for v in mesh.vertices() {
        lo = lo.min(*v);
        hi = hi.max(*v);
    }
    let accessor = |view, count: usize, ct, ty, mm: Option<(Vec3, Vec3)>| json::Accessor {
        buffer_view: Some(view),
        byte_offset: Some(USize64(0)),
        count: USize64::from(count),
        component_type: Checked::Valid(json::accessor::GenericComponentType(ct)),
        extensions: None,
        extras: json::Extras::default(),
        type_: Checked::Valid(ty),
        min: mm.map(|(l, _): (Vec3, Vec3)| json::Value::from(l.to_array().to_vec())),
        max: mm.map(|(_, h): (Vec3, Vec3)| json::Value::from(h.to_array().to_vec())),
        name: None,
        normalized: false,
        sparse: None,
    };
    let mut root = json::Root {
        asset: json::Asset {
            generator: Some("limbrig-report fixture".into()),
            version: "2.0".into(),
            ..Default::default()
        },
        ..Default::default()
    };
    root.buffers.push(json::Buffer {
        byte_length: USize64::from(bin.len()),
        name: None,
        uri: None,
        extensions: None,
        extras: json::Extras::default(),
    });
    root.buffer_views = views;
    let n = positions.len();
    let a_pos = root.push(accessor(
        v_pos,
        n,
        ComponentType::F32,
        Type::Vec3,
        Some((lo, hi)),
    ));
    let a_nor = root.push(accessor(v_nor, n, ComponentType::F32, Type::Vec3, None));
    let a_joi = root.push(accessor(v_joi, n, ComponentType::U16, Type::Vec4, None));
    let a_wei = root.push(accessor(v_wei, n, ComponentType::F32, Type::Vec4, None));
    let a_ibm = root.push(accessor(
        v_ibm,
        ibm.len(),
        ComponentType::F32,
        Type::Mat4,
        None,
    ));
    let a_idx = root.push(accessor(
        v_idx,
        indices.len(),
        ComponentType::U32,
        Type::Scalar,
        None,
    ));
    let mut attributes = std::collections::BTreeMap::new();
    attributes.insert(Checked::Valid(json::mesh::Semantic::Positions), a_pos);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Normals), a_nor);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Joints(0)), a_joi);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Weights(0)), a_wei);
    let gmesh = root.push(json::Mesh {
        extensions: None,
        extras: json::Extras::default(),
        name: Some("model".into()),
        primitives: vec![json::mesh::Primitive {
            attributes,
            extensions: None,
            extras: json::Extras::default(),
            indices: Some(a_idx),
            material: None,
            mode: Checked::Valid(json::mesh::Mode::Triangles),
            targets: None,
        }],
        weights: None,
    });
    let suffix = side.bone_suffix();
    let mut children: Vec<Vec<json::Index<json::Node>>> = vec![Vec::new(); BONES.len()];
    for (i, (_, p)) in BONES.iter().enumerate() {
        if let Some(p) = p {
            children[*p].push(json::Index::new(i as u32));
        }
    }
    for (i, (name, parent)) in BONES.iter().enumerate() {
        let head = segs[i].0;
        let local = match parent {
            Some(p) => head - segs[*p].0,
            None => head,
        };
        let kids = std::mem::take(&mut children[i]);
        root.push(json::Node {
            children: (!kids.is_empty()).then_some(kids),
            name: Some(format!("{name}{suffix}")),
            translation: Some(local.to_array()),
            ..Default::default()
        });
    }
    let skin = root.push(json::Skin {
        extensions: None,
        extras: json::Extras::default(),
        inverse_bind_matrices: Some(a_ibm),
        joints: (0..BONES.len() as u32).map(json::Index::new).collect(),
        name: Some("rig".into()),
        skeleton: Some(json::Index::new(0)),
    });
    let mesh_node = root.push(json::Node {
        mesh: Some(gmesh),
        skin: Some(skin),
        name: Some("model".into()),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        extensions: None,
        extras: json::Extras::default(),
        name: None,
        nodes: vec![json::Index::new(0), mesh_node],
    });
    root.scene = Some(scene);
    let mut text = root
        .to_vec()
        .map_err(|e| FixtureError::Json(e.to_string()))?;
    while text.len() % 4 != 0 {
        text.push(b' ');
    }
    let total = 12 + 8 + text.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(text.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&text);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    Ok(out)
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
