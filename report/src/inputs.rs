//! Reading the report's inputs through their file formats (`/work/notes/INTERFACES.md`, kept in
//! the workspace's ARCHITECTURE.md): the model directory (`model.glb`, `keypoints.json`,
//! `fit.json`), the scan directory (`scan.ply`, `keypoints.json`, `registration.json`) and, on
//! the simulator, the truth directory (`truth.json`, `surface-scan.ply`).
//!
//! The report needs no other crate's Rust API for these: the scan directory is read here with
//! the geometry crate's PLY reader until `limbrig_register::scandir` lands on main.

use std::path::{Path, PathBuf};

use glam::Vec3;
use limbrig_geometry::keypoints::KEYPOINT_COUNT;
use limbrig_geometry::{PointCloud, TriangleMesh};
use limbrig_template::Side;

use crate::region::Region;

/// Errors from reading the inputs.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A JSON file is not what its format says.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, and what was expected.
        message: String,
    },
    /// A PLY file could not be read.
    #[error(transparent)]
    Ply(#[from] limbrig_geometry::PlyError),
    /// The glTF file could not be parsed.
    #[error(
        "{path}: not a readable glTF 2.0 file ({message}); give the model.glb `limbrig fit` wrote"
    )]
    Gltf {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The glTF file has no usable mesh.
    #[error("{path}: {message}")]
    Model {
        /// The file.
        path: PathBuf,
        /// What is missing.
        message: String,
    },
    /// The mesh is invalid.
    #[error("{path}: {source}")]
    Mesh {
        /// The file.
        path: PathBuf,
        /// Why.
        source: limbrig_geometry::MeshError,
    },
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, InputError> {
    std::fs::read(path).map_err(|source| InputError::Read {
        path: path.to_owned(),
        source,
    })
}

fn read_json(path: &Path) -> Result<serde_json::Value, InputError> {
    let bytes = read_bytes(path)?;
    serde_json::from_slice(&bytes).map_err(|e| InputError::Format {
        path: path.to_owned(),
        message: format!("not valid JSON: {e}"),
    })
}

fn format_error(path: &Path, message: impl Into<String>) -> InputError {
    InputError::Format {
        path: path.to_owned(),
        message: message.into(),
    }
}

/// A point `[x, y, z]` from JSON (`None` for `null`).
fn json_point(v: &serde_json::Value) -> Result<Option<Vec3>, String> {
    if v.is_null() {
        return Ok(None);
    }
    let a = v
        .as_array()
        .filter(|a| a.len() == 3)
        .ok_or_else(|| format!("expected [x, y, z] or null, found {v}"))?;
    let mut p = [0.0f32; 3];
    for (o, x) in p.iter_mut().zip(a) {
        *o = x
            .as_f64()
            .ok_or_else(|| format!("expected a number, found {x}"))? as f32;
    }
    let p = Vec3::from(p);
    if !p.is_finite() {
        return Err("a coordinate is not finite".into());
    }
    Ok(Some(p))
}

/// The 23 keypoints (`limbrig_geometry::keypoints` order), metres, `None` where not found.
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints {
    /// Positions.
    pub positions: [Option<Vec3>; KEYPOINT_COUNT],
    /// Each keypoint's `source` as the file gives it (empty when the file has none).
    pub sources: Vec<String>,
}

impl Keypoints {
    /// All 23 present.
    #[must_use]
    pub fn from_positions(p: [Vec3; KEYPOINT_COUNT]) -> Self {
        Self {
            positions: p.map(Some),
            sources: vec![String::new(); KEYPOINT_COUNT],
        }
    }

    /// Keypoint `i`, if found.
    #[must_use]
    pub fn get(&self, i: usize) -> Option<Vec3> {
        self.positions.get(i).copied().flatten()
    }

    /// Read `keypoints.json` (`limbrig-keypoints/1`).
    ///
    /// # Errors
    /// [`InputError`] naming the file and the bad entry.
    pub fn read(path: &Path) -> Result<Self, InputError> {
        let v = read_json(path)?;
        Self::from_json(&v).map_err(|m| format_error(path, m))
    }

    /// Parse the `limbrig-keypoints/1` JSON value.
    ///
    /// # Errors
    /// A message naming the bad entry.
    pub fn from_json(v: &serde_json::Value) -> Result<Self, String> {
        match v.get("format").and_then(|f| f.as_str()) {
            Some("limbrig-keypoints/1") => {}
            other => {
                return Err(format!(
                    "format is {other:?}, expected \"limbrig-keypoints/1\""
                ));
            }
        }
        if let Some(u) = v.get("units").and_then(|u| u.as_str())
            && u != "m"
        {
            return Err(format!(
                "units are {u:?}; limbrig keypoints are in metres (\"m\")"
            ));
        }
        let list = v
            .get("keypoints")
            .and_then(|k| k.as_array())
            .ok_or("no \"keypoints\" list")?;
        if list.len() != KEYPOINT_COUNT {
            return Err(format!(
                "{} keypoints, expected {KEYPOINT_COUNT}",
                list.len()
            ));
        }
        let mut positions = [None; KEYPOINT_COUNT];
        let mut sources = vec![String::new(); KEYPOINT_COUNT];
        for (k, e) in list.iter().enumerate() {
            let index = e.get("index").and_then(serde_json::Value::as_u64);
            let i = index.map_or(k, |i| i as usize);
            if i >= KEYPOINT_COUNT {
                return Err(format!("keypoint entry {k} has index {i}"));
            }
            positions[i] = json_point(e.get("position").unwrap_or(&serde_json::Value::Null))
                .map_err(|m| format!("keypoint {i}: {m}"))?;
            sources[i] = e
                .get("source")
                .and_then(|s| s.as_str())
                .unwrap_or("")
                .to_owned();
        }
        Ok(Self { positions, sources })
    }
}

/// The rigged model: its mesh (scan frame, metres) and each vertex's region.
#[derive(Debug, Clone)]
pub struct Model {
    /// The mesh.
    pub mesh: TriangleMesh,
    /// Each vertex's dominant region (`None`: no weight on a known bone).
    pub vertex_region: Vec<Option<Region>>,
    /// The skin's joint names, in joint order.
    pub bone_names: Vec<String>,
    /// The side the bone names say (`.R` / `.L`), if they agree.
    pub side_from_bones: Option<Side>,
}

/// Read a rigged `model.glb`: the first skinned mesh's POSITION, indices, JOINTS_0, WEIGHTS_0
/// and its skin's joint names.
///
/// Positions are taken as they are: the model directory's glb is in the scan frame with
/// identity node transforms (and glTF ignores a skinned mesh node's own transform).
///
/// # Errors
/// [`InputError`] for an unreadable or unskinned file.
pub fn read_model_glb(path: &Path) -> Result<Model, InputError> {
    let bytes = read_bytes(path)?;
    let gltf = gltf::Gltf::from_slice(&bytes).map_err(|e| InputError::Gltf {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    let missing = |m: &str| InputError::Model {
        path: path.to_owned(),
        message: m.to_owned(),
    };
    let blob = gltf.blob.as_deref();
    let node = gltf
        .nodes()
        .find(|n| n.mesh().is_some() && n.skin().is_some())
        .ok_or_else(|| {
            missing("no skinned mesh node: the report needs the rigged model (skin weights give the regions)")
        })?;
    let (Some(mesh), Some(skin)) = (node.mesh(), node.skin()) else {
        return Err(missing("no skinned mesh node"));
    };
    let bone_names: Vec<String> = skin
        .joints()
        .map(|j| j.name().unwrap_or("").to_owned())
        .collect();
    let bone_regions: Vec<Option<Region>> = bone_names.iter().map(|n| Region::of_bone(n)).collect();
    if bone_regions.iter().all(Option::is_none) {
        return Err(missing(&format!(
            "none of the skin's joints has a template bone name ({}); the regions come from \
             names such as upperarm01.R, lowerarm02.L, finger2-1.R",
            bone_names.join(", ")
        )));
    }
    let side_from_bones = {
        let r = bone_names.iter().filter(|n| n.ends_with(".R")).count();
        let l = bone_names.iter().filter(|n| n.ends_with(".L")).count();
        match (r, l) {
            (r, 0) if r > 0 => Some(Side::Right),
            (0, l) if l > 0 => Some(Side::Left),
            _ => None,
        }
    };
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let mut joints = Vec::new();
    let mut weights = Vec::new();
    for prim in mesh.primitives() {
        if prim.mode() != gltf::mesh::Mode::Triangles {
            return Err(missing("a primitive is not a triangle list"));
        }
        let reader = prim.reader(|b| match b.source() {
            gltf::buffer::Source::Bin => blob,
            gltf::buffer::Source::Uri(_) => None,
        });
        let base = positions.len() as u32;
        let pos: Vec<Vec3> = reader
            .read_positions()
            .ok_or_else(|| missing("a primitive has no POSITION"))?
            .map(Vec3::from)
            .collect();
        let n = pos.len();
        let j: Vec<[u16; 4]> = reader
            .read_joints(0)
            .ok_or_else(|| missing("a primitive has no JOINTS_0: the model is not skinned"))?
            .into_u16()
            .collect();
        let w: Vec<[f32; 4]> = reader
            .read_weights(0)
            .ok_or_else(|| missing("a primitive has no WEIGHTS_0: the model is not skinned"))?
            .into_f32()
            .collect();
        if j.len() != n || w.len() != n {
            return Err(missing("JOINTS_0 / WEIGHTS_0 counts differ from POSITION"));
        }
        let idx: Vec<u32> = match reader.read_indices() {
            Some(i) => i.into_u32().collect(),
            None => (0..n as u32).collect(),
        };
        if idx.len() % 3 != 0 {
            return Err(missing("the index count is not a multiple of 3"));
        }
        triangles.extend(
            idx.chunks_exact(3)
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
        positions.extend(pos);
        joints.extend(j);
        weights.extend(w);
    }
    if triangles.is_empty() {
        return Err(missing("the mesh has no triangles"));
    }
    let vertex_region = crate::region::vertex_regions(&joints, &weights, &bone_regions);
    let mesh = TriangleMesh::new(positions, triangles).map_err(|source| InputError::Mesh {
        path: path.to_owned(),
        source,
    })?;
    Ok(Model {
        mesh,
        vertex_region,
        bone_names,
        side_from_bones,
    })
}

/// A model directory as `limbrig fit` writes it.
#[derive(Debug, Clone)]
pub struct ModelDir {
    /// Where it is.
    pub dir: PathBuf,
    /// `model.glb`.
    pub model: Model,
    /// `keypoints.json`.
    pub keypoints: Keypoints,
    /// `fit.json`, if present.
    pub fit: Option<serde_json::Value>,
}

impl ModelDir {
    /// Read `dir/model.glb`, `dir/keypoints.json` and (if present) `dir/fit.json`.
    ///
    /// # Errors
    /// [`InputError`] naming the file.
    pub fn read(dir: &Path) -> Result<Self, InputError> {
        let model = read_model_glb(&dir.join("model.glb"))?;
        let keypoints = Keypoints::read(&dir.join("keypoints.json"))?;
        let fit_path = dir.join("fit.json");
        let fit = if fit_path.exists() {
            Some(read_json(&fit_path)?)
        } else {
            None
        };
        Ok(Self {
            dir: dir.to_owned(),
            model,
            keypoints,
            fit,
        })
    }

    /// The scan directory `fit.json` names, if it names one.
    #[must_use]
    pub fn scan_dir_hint(&self) -> Option<PathBuf> {
        let s = self.fit.as_ref()?.get("scan_dir")?.as_str()?;
        Some(PathBuf::from(s))
    }

    /// The side: `fit.json`'s, else the bone names'.
    #[must_use]
    pub fn side(&self) -> Option<Side> {
        self.fit
            .as_ref()
            .and_then(|f| f.get("side"))
            .and_then(|s| s.as_str())
            .and_then(|s| s.parse().ok())
            .or(self.model.side_from_bones)
    }
}

/// A scan directory as `limbrig register` writes it.
#[derive(Debug, Clone)]
pub struct ScanDir {
    /// Where it is.
    pub dir: PathBuf,
    /// `scan.ply` (scan frame, metres; normals and colours when present).
    pub cloud: PointCloud,
    /// `keypoints.json`, if present.
    pub keypoints: Option<Keypoints>,
    /// `registration.json`, if present.
    pub registration: Option<serde_json::Value>,
}

impl ScanDir {
    /// Read `dir/scan.ply` and, when present, `keypoints.json` and `registration.json`.
    ///
    /// # Errors
    /// [`InputError`] naming the file.
    pub fn read(dir: &Path) -> Result<Self, InputError> {
        let cloud = limbrig_geometry::read_ply_cloud(dir.join("scan.ply"))?;
        if cloud.is_empty() {
            return Err(format_error(
                &dir.join("scan.ply"),
                "the scan has no points; register a session with at least one acquisition",
            ));
        }
        let kp = dir.join("keypoints.json");
        let keypoints = if kp.exists() {
            Some(Keypoints::read(&kp)?)
        } else {
            None
        };
        let reg = dir.join("registration.json");
        let registration = if reg.exists() {
            Some(read_json(&reg)?)
        } else {
            None
        };
        Ok(Self {
            dir: dir.to_owned(),
            cloud,
            keypoints,
            registration,
        })
    }
}

/// The simulator's truth beside a demo session (`<demo out>/truth/`).
#[derive(Debug, Clone)]
pub struct TruthDir {
    /// Where it is.
    pub dir: PathBuf,
    /// The true skin at the pose the scan shows (`surface-scan.ply`: the acquisition the merged hand came from, `truth.json`'s `scan_pose_seq`), scan frame.
    pub surface: TriangleMesh,
    /// The true keypoints in the scan frame (`keypoints_scan`).
    pub keypoints: Keypoints,
    /// `truth.json` as read.
    pub json: serde_json::Value,
}

impl TruthDir {
    /// Read `dir/truth.json` and `dir/surface-scan.ply`.
    ///
    /// # Errors
    /// [`InputError`] naming the file.
    pub fn read(dir: &Path) -> Result<Self, InputError> {
        let jpath = dir.join("truth.json");
        let json = read_json(&jpath)?;
        match json.get("format").and_then(|f| f.as_str()) {
            Some("limbrig-truth/1") => {}
            other => {
                return Err(format_error(
                    &jpath,
                    format!("format is {other:?}, expected \"limbrig-truth/1\""),
                ));
            }
        }
        let list = json
            .get("keypoints_scan")
            .and_then(|k| k.as_array())
            .filter(|k| k.len() == KEYPOINT_COUNT)
            .ok_or_else(|| format_error(&jpath, "keypoints_scan must be a list of 23 points"))?;
        let mut positions = [None; KEYPOINT_COUNT];
        for (i, p) in list.iter().enumerate() {
            positions[i] =
                json_point(p).map_err(|m| format_error(&jpath, format!("keypoint {i}: {m}")))?;
        }
        let spath = dir.join("surface-scan.ply");
        let surface = limbrig_geometry::read_ply_mesh(&spath)?;
        Ok(Self {
            dir: dir.to_owned(),
            surface,
            keypoints: Keypoints {
                positions,
                sources: vec!["truth".into(); KEYPOINT_COUNT],
            },
            json,
        })
    }

    /// Where a truth directory is found when none is given: `truth/` beside or inside the model
    /// or scan directory (the demo writes it beside its session).
    #[must_use]
    pub fn find(model_dir: &Path, scan_dir: Option<&Path>) -> Option<PathBuf> {
        let mut candidates = vec![model_dir.join("truth")];
        if let Some(p) = model_dir.parent() {
            candidates.push(p.join("truth"));
        }
        if let Some(s) = scan_dir {
            candidates.push(s.join("truth"));
            if let Some(p) = s.parent() {
                candidates.push(p.join("truth"));
            }
        }
        candidates
            .into_iter()
            .find(|c| c.join("truth.json").is_file())
    }
}
