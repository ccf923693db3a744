//! The template asset: a watertight rigged arm with sparse linear shape modifiers, and its file
//! format.
//!
//! # File format (version [`FORMAT_VERSION`])
//! ```text
//! offset  size  what
//! 0       8     magic "LBTPLARM"
//! 8       4     format version, u32 little-endian
//! 12      8     payload length in bytes, u64 little-endian (at most 64 MiB)
//! 20      n     payload: postcard encoding of `TemplateArm`
//! 20+n    4     CRC-32 (IEEE) of the payload, u32 little-endian
//! ```
//! postcard writes fields in declaration order with no maps, so the same template always gives
//! the same bytes. Positions are f32 metres in glTF's frame (+Y up, right-handed, the body facing
//! +Z, its left on +X): MakeHuman's OBJ frame scaled by 0.1 (decimetres to metres).

use std::path::{Path, PathBuf};

use glam::Vec3;
use limbrig_geometry::{MeshError, TriangleMesh};
use serde::{Deserialize, Serialize};

/// The current asset format version. Bump on any change to [`TemplateArm`]'s layout.
pub const FORMAT_VERSION: u32 = 1;
/// The first eight bytes of every template asset.
pub const MAGIC: [u8; 8] = *b"LBTPLARM";
/// Largest payload accepted.
pub const MAX_PAYLOAD_BYTES: u64 = 64 << 20;
const HEADER_BYTES: usize = 20;

pub use limbrig_geometry::keypoints::{KEYPOINT_COUNT, KEYPOINT_NAMES};

/// Which arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Side {
    /// The patient's left arm (MakeHuman's `.L` bones, `joint-l-*`, on +X).
    Left,
    /// The patient's right arm (MakeHuman's `.R` bones, `joint-r-*`, on -X).
    Right,
}

impl Side {
    /// `l` or `r`, as in `joint-l-elbow`.
    #[must_use]
    pub fn letter(self) -> &'static str {
        match self {
            Side::Left => "l",
            Side::Right => "r",
        }
    }

    /// `.L` or `.R`, as in `lowerarm01.L`.
    #[must_use]
    pub fn bone_suffix(self) -> &'static str {
        match self {
            Side::Left => ".L",
            Side::Right => ".R",
        }
    }

    /// `left` or `right`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

impl std::str::FromStr for Side {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "left" | "l" => Ok(Side::Left),
            "right" | "r" => Ok(Side::Right),
            _ => Err(format!("side must be left or right, not {s:?}")),
        }
    }
}

/// Where the template came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    /// The source wheel's file name.
    pub wheel: String,
    /// The source wheel's SHA-256, lowercase hex.
    pub wheel_sha256: String,
    /// The rig and weights used, e.g. `rigs/standard/rig.default.json`.
    pub rig: String,
    /// The weights used.
    pub weights: String,
}

/// A named point the skeleton hangs on: a joint helper cube's centre, or a vertex or mean of
/// vertices, as the rig places it. Modifiers move points with the mesh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedPoint {
    /// `joint-l-elbow`, or `<bone>-head` / `<bone>-tail` for non-cube placements.
    pub name: String,
    /// Default position, metres.
    pub position: [f32; 3],
}

/// One bone: from `head` to `tail` (indices into the points).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Bone {
    /// MakeHuman's bone name, e.g. `lowerarm01.L`.
    pub name: String,
    /// Parent bone index (always smaller than this bone's), `None` for the root.
    pub parent: Option<u16>,
    /// Point index of the head.
    pub head: u16,
    /// Point index of the tail.
    pub tail: u16,
}

/// A sparse set of offsets (metres) on vertices and points.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Offsets {
    /// Vertex indices, ascending.
    pub vertices: Vec<u32>,
    /// One offset per entry of `vertices`.
    pub vertex_offsets: Vec<[f32; 3]>,
    /// Point indices, ascending.
    pub points: Vec<u16>,
    /// One offset per entry of `points`.
    pub point_offsets: Vec<[f32; 3]>,
}

impl Offsets {
    /// Number of vertices moved.
    #[must_use]
    pub fn vertex_count(&self) -> usize {
        self.vertices.len()
    }
}

/// A shape modifier: value `v` in `[min, max]` (`min < 0 < max`) adds `v/max * positive` for
/// `v > 0` and `v/min * negative` for `v < 0` (MakeHuman's slider between two targets). Each side
/// is linear, so a solver can treat the two halves as two non-negative coefficients.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Modifier {
    /// Name, e.g. `lowerarm-fat`.
    pub name: String,
    /// Smallest value (the negative target at full strength).
    pub min: f32,
    /// Largest value (the positive target at full strength).
    pub max: f32,
    /// The source target at `min` (empty if none).
    pub negative_target: String,
    /// The source target at `max`.
    pub positive_target: String,
    /// Offsets at `min`.
    pub negative: Offsets,
    /// Offsets at `max`.
    pub positive: Offsets,
}

/// The plane the arm was cut at: points `p` with `dot(p - origin, normal) > 0` are kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CutPlane {
    /// A point on the plane, metres.
    pub origin: [f32; 3],
    /// Unit normal pointing into the arm.
    pub normal: [f32; 3],
}

/// The template arm: mesh, skin, skeleton, keypoints and shape modifiers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TemplateArm {
    pub(crate) side: Side,
    pub(crate) provenance: Provenance,
    pub(crate) positions: Vec<[f32; 3]>,
    pub(crate) triangles: Vec<[u32; 3]>,
    pub(crate) joints: Vec<[u8; 4]>,
    pub(crate) weights: Vec<[f32; 4]>,
    pub(crate) points: Vec<NamedPoint>,
    pub(crate) bones: Vec<Bone>,
    pub(crate) keypoints: Vec<u16>,
    pub(crate) modifiers: Vec<Modifier>,
    pub(crate) cut: CutPlane,
}

/// Errors from reading or writing a template asset. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum AssetError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file does not start with the template magic.
    #[error(
        "{path} is not a limbrig template asset (bad magic); build one with `limbrig template build`"
    )]
    NotATemplate {
        /// The file.
        path: PathBuf,
    },
    /// The file was written by another format version.
    #[error(
        "{path} is template format version {found}, this limbrig reads version {expected}; rebuild it with `limbrig template build`"
    )]
    VersionMismatch {
        /// The file.
        path: PathBuf,
        /// Version in the file.
        found: u32,
        /// Version this build reads.
        expected: u32,
    },
    /// The file is truncated, fails its checksum, or does not decode to a valid template.
    #[error("{path} is corrupt: {reason}; rebuild it with `limbrig template build`")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The template could not be encoded.
    #[error("cannot encode the template for {path}: {reason}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}

/// Errors from shaping the template with modifier values.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShapeError {
    /// No modifier has this name.
    #[error("the template has no modifier {0:?}; `limbrig template info` lists them")]
    UnknownModifier(String),
    /// The value is outside the modifier's range.
    #[error("modifier {name} = {value} is outside its range [{min}, {max}]")]
    OutOfRange {
        /// Modifier name.
        name: String,
        /// The value given.
        value: f32,
        /// Range.
        min: f32,
        /// Range.
        max: f32,
    },
    /// A `NAME=VALUE` setting could not be parsed.
    #[error("cannot read modifier setting {0:?}: write NAME=VALUE, e.g. lowerarm-fat=0.5")]
    BadSetting(String),
}

/// The template under some modifier values: vertex and point positions, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Point positions (same order as [`TemplateArm::points`]).
    pub points: Vec<Vec3>,
}

impl TemplateArm {
    /// Which arm this is.
    #[must_use]
    pub fn side(&self) -> Side {
        self.side
    }

    /// Where it came from.
    #[must_use]
    pub fn provenance(&self) -> &Provenance {
        &self.provenance
    }

    /// Default vertex positions, metres.
    #[must_use]
    pub fn positions(&self) -> &[[f32; 3]] {
        &self.positions
    }

    /// Triangles, counter-clockwise seen from outside.
    #[must_use]
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// Up to four bone indices per vertex (unused slots have weight 0).
    #[must_use]
    pub fn joints(&self) -> &[[u8; 4]] {
        &self.joints
    }

    /// Skin weights per vertex, summing to 1.
    #[must_use]
    pub fn weights(&self) -> &[[f32; 4]] {
        &self.weights
    }

    /// The named points the bones and keypoints sit on.
    #[must_use]
    pub fn points(&self) -> &[NamedPoint] {
        &self.points
    }

    /// Bones, parents before children.
    #[must_use]
    pub fn bones(&self) -> &[Bone] {
        &self.bones
    }

    /// Point index of each of the 23 keypoints, in MediaPipe order + elbow + arm start.
    #[must_use]
    pub fn keypoints(&self) -> &[u16] {
        &self.keypoints
    }

    /// Shape modifiers.
    #[must_use]
    pub fn modifiers(&self) -> &[Modifier] {
        &self.modifiers
    }

    /// The shoulder cut plane.
    #[must_use]
    pub fn cut(&self) -> CutPlane {
        self.cut
    }

    /// Index of the modifier called `name`.
    #[must_use]
    pub fn modifier_index(&self, name: &str) -> Option<usize> {
        self.modifiers.iter().position(|m| m.name == name)
    }

    /// Index of the bone called `name`.
    #[must_use]
    pub fn bone_index(&self, name: &str) -> Option<usize> {
        self.bones.iter().position(|b| b.name == name)
    }

    /// Parse `NAME=VALUE` settings into (modifier index, value), checking names and ranges.
    ///
    /// # Errors
    /// [`ShapeError`] for a malformed setting, an unknown name or a value out of range.
    pub fn parse_settings<S: AsRef<str>>(
        &self,
        settings: &[S],
    ) -> Result<Vec<(usize, f32)>, ShapeError> {
        settings
            .iter()
            .map(|s| {
                let s = s.as_ref();
                let (name, value) = s
                    .split_once('=')
                    .ok_or_else(|| ShapeError::BadSetting(s.to_owned()))?;
                let value: f32 = value
                    .trim()
                    .parse()
                    .map_err(|_| ShapeError::BadSetting(s.to_owned()))?;
                let name = name.trim();
                let index = self
                    .modifier_index(name)
                    .ok_or_else(|| ShapeError::UnknownModifier(name.to_owned()))?;
                Ok((index, value))
            })
            .collect()
    }

    /// The mesh of `shape` (this template's triangles on the shape's positions).
    ///
    /// # Errors
    /// [`limbrig_geometry::MeshError`] if the shape has the wrong vertex count for the triangles
    /// or a non-finite position.
    pub fn mesh(&self, shape: &Shape) -> Result<TriangleMesh, MeshError> {
        TriangleMesh::new(shape.positions.clone(), self.triangles.clone())
    }

    /// The template with no modifier applied.
    #[must_use]
    pub fn default_shape(&self) -> Shape {
        Shape {
            positions: self.positions.iter().map(|&p| Vec3::from(p)).collect(),
            points: self.points.iter().map(|p| Vec3::from(p.position)).collect(),
        }
    }

    /// The template with modifier `index` set to `value` for each pair (later pairs add to
    /// earlier ones for the same modifier).
    ///
    /// # Errors
    /// [`ShapeError::UnknownModifier`] for an index past the list, [`ShapeError::OutOfRange`] for a
    /// value outside the modifier's range (or not finite).
    pub fn shape(&self, values: &[(usize, f32)]) -> Result<Shape, ShapeError> {
        let mut shape = self.default_shape();
        for &(index, value) in values {
            let m = self
                .modifiers
                .get(index)
                .ok_or_else(|| ShapeError::UnknownModifier(format!("#{index}")))?;
            if !(value.is_finite() && value >= m.min && value <= m.max) {
                return Err(ShapeError::OutOfRange {
                    name: m.name.clone(),
                    value,
                    min: m.min,
                    max: m.max,
                });
            }
            let (offsets, scale) = if value >= 0.0 {
                (&m.positive, value / m.max)
            } else {
                (&m.negative, value / m.min)
            };
            for (&v, d) in offsets.vertices.iter().zip(&offsets.vertex_offsets) {
                shape.positions[v as usize] += scale * Vec3::from(*d);
            }
            for (&p, d) in offsets.points.iter().zip(&offsets.point_offsets) {
                shape.points[p as usize] += scale * Vec3::from(*d);
            }
        }
        Ok(shape)
    }

    /// Encode as the asset file's bytes (deterministic).
    ///
    /// # Errors
    /// [`AssetError::Encode`] if postcard fails (it does not for a valid template).
    pub fn to_bytes(&self) -> Result<Vec<u8>, AssetError> {
        let payload = postcard::to_stdvec(self).map_err(|e| AssetError::Encode {
            path: PathBuf::new(),
            reason: e.to_string(),
        })?;
        let mut out = Vec::with_capacity(HEADER_BYTES + payload.len() + 4);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        out.extend_from_slice(&payload);
        out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        Ok(out)
    }

    /// Decode asset bytes read from `path` (used only in error messages), checking magic,
    /// version, length, checksum and every index.
    ///
    /// # Errors
    /// [`AssetError::NotATemplate`], [`AssetError::VersionMismatch`], [`AssetError::Corrupt`].
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, AssetError> {
        let corrupt = |reason: String| AssetError::Corrupt {
            path: path.to_owned(),
            reason,
        };
        if bytes.len() < MAGIC.len() || bytes[..MAGIC.len()] != MAGIC {
            return Err(AssetError::NotATemplate {
                path: path.to_owned(),
            });
        }
        if bytes.len() < HEADER_BYTES {
            return Err(corrupt(format!(
                "{} bytes is shorter than the {HEADER_BYTES}-byte header",
                bytes.len()
            )));
        }
        let found = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        if found != FORMAT_VERSION {
            return Err(AssetError::VersionMismatch {
                path: path.to_owned(),
                found,
                expected: FORMAT_VERSION,
            });
        }
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&bytes[12..20]);
        let len = u64::from_le_bytes(len8);
        if len > MAX_PAYLOAD_BYTES {
            return Err(corrupt(format!(
                "payload length {len} exceeds the {MAX_PAYLOAD_BYTES}-byte maximum"
            )));
        }
        let expected_total = HEADER_BYTES as u64 + len + 4;
        if bytes.len() as u64 != expected_total {
            return Err(corrupt(format!(
                "file is {} bytes but its header says {expected_total}",
                bytes.len()
            )));
        }
        // Both bounds were just checked against the real length.
        let payload = &bytes[HEADER_BYTES..HEADER_BYTES + len as usize];
        let tail = &bytes[HEADER_BYTES + len as usize..];
        let crc = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
        if crc != crc32fast::hash(payload) {
            return Err(corrupt("checksum mismatch".to_owned()));
        }
        let arm: TemplateArm =
            postcard::from_bytes(payload).map_err(|e| corrupt(format!("cannot decode: {e}")))?;
        arm.validate().map_err(corrupt)?;
        Ok(arm)
    }

    /// Read and check the asset at `path`.
    ///
    /// # Errors
    /// [`AssetError::Io`] if the file cannot be read, else as [`TemplateArm::from_bytes`].
    pub fn load(path: &Path) -> Result<Self, AssetError> {
        let io = |source| AssetError::Io {
            path: path.to_owned(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_PAYLOAD_BYTES + HEADER_BYTES as u64 + 4 {
            return Err(AssetError::Corrupt {
                path: path.to_owned(),
                reason: format!("{len} bytes is larger than any template"),
            });
        }
        let bytes = std::fs::read(path).map_err(io)?;
        Self::from_bytes(&bytes, path)
    }

    /// Write the asset to `path` atomically (temporary file + rename).
    ///
    /// # Errors
    /// [`AssetError::Io`] or [`AssetError::Encode`].
    pub fn save(&self, path: &Path) -> Result<(), AssetError> {
        let bytes = self.to_bytes().map_err(|e| match e {
            AssetError::Encode { reason, .. } => AssetError::Encode {
                path: path.to_owned(),
                reason,
            },
            other => other,
        })?;
        crate::write_atomically(path, &bytes).map_err(|source| AssetError::Io {
            path: path.to_owned(),
            source,
        })
    }

    /// Check every invariant a decoded template must hold.
    pub(crate) fn validate(&self) -> Result<(), String> {
        let n = self.positions.len();
        if n == 0 || self.triangles.is_empty() {
            return Err("the mesh is empty".into());
        }
        if self.positions.iter().flatten().any(|c| !c.is_finite()) {
            return Err("a vertex position is not finite".into());
        }
        if let Some(t) = self
            .triangles
            .iter()
            .position(|t| t.iter().any(|&i| i as usize >= n))
        {
            return Err(format!("triangle {t} indexes past the {n} vertices"));
        }
        if self.joints.len() != n || self.weights.len() != n {
            return Err(format!(
                "{} joint and {} weight sets for {n} vertices",
                self.joints.len(),
                self.weights.len()
            ));
        }
        let nb = self.bones.len();
        if nb == 0 || nb > usize::from(u8::MAX) {
            return Err(format!("{nb} bones; expected 1 to 255"));
        }
        for (v, (j, w)) in self.joints.iter().zip(&self.weights).enumerate() {
            if j.iter().any(|&b| usize::from(b) >= nb) {
                return Err(format!(
                    "vertex {v} is weighted to a bone past the {nb} bones"
                ));
            }
            let sum: f32 = w.iter().sum();
            if w.iter().any(|x| !(x.is_finite() && *x >= 0.0)) || (sum - 1.0).abs() > 1e-3 {
                return Err(format!("vertex {v} has weights {w:?}, not summing to 1"));
            }
        }
        let np = self.points.len();
        if self
            .points
            .iter()
            .any(|p| p.position.iter().any(|c| !c.is_finite()))
        {
            return Err("a point position is not finite".into());
        }
        for (i, b) in self.bones.iter().enumerate() {
            if usize::from(b.head) >= np || usize::from(b.tail) >= np {
                return Err(format!(
                    "bone {} refers to a point past the {np} points",
                    b.name
                ));
            }
            if b.parent.is_some_and(|p| usize::from(p) >= i) {
                return Err(format!("bone {} has a parent listed after it", b.name));
            }
            if (i == 0) != b.parent.is_none() {
                return Err("exactly the first bone must be the root".into());
            }
        }
        if self.keypoints.len() != KEYPOINT_COUNT
            || self.keypoints.iter().any(|&k| usize::from(k) >= np)
        {
            return Err(format!(
                "expected {KEYPOINT_COUNT} keypoints indexing the {np} points"
            ));
        }
        for m in &self.modifiers {
            if !(m.min < 0.0 && m.max > 0.0) {
                return Err(format!(
                    "modifier {} has range [{}, {}]",
                    m.name, m.min, m.max
                ));
            }
            for o in [&m.negative, &m.positive] {
                if o.vertices.len() != o.vertex_offsets.len()
                    || o.points.len() != o.point_offsets.len()
                    || o.vertices.iter().any(|&v| v as usize >= n)
                    || o.points.iter().any(|&p| usize::from(p) >= np)
                    || o.vertex_offsets
                        .iter()
                        .chain(&o.point_offsets)
                        .flatten()
                        .any(|c| !c.is_finite())
                {
                    return Err(format!("modifier {} has bad offsets", m.name));
                }
            }
        }
        Ok(())
    }
}

/// Default keypoint positions of `shape` (metres), in keypoint order.
#[must_use]
pub fn keypoint_positions(arm: &TemplateArm, shape: &Shape) -> Vec<Vec3> {
    arm.keypoints
        .iter()
        .map(|&k| shape.points[usize::from(k)])
        .collect()
}
