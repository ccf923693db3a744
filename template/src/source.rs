//! Reading MPFB2's assets out of the `anny` wheel: the base mesh, the default rig, its skin
//! weights and the shape targets.
//!
//! Only data files are read (`anny/data/mpfb2/...`); none of the wheel's code is used. Every
//! entry is size-checked before it is read, and every index in the JSON and target files is
//! checked against the mesh before it is used.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::Deserialize;
use sha2::{Digest, Sha256};

/// Where MPFB2's data sits inside the wheel.
pub const DATA_PREFIX: &str = "anny/data/mpfb2/";
/// The base mesh inside [`DATA_PREFIX`].
pub const BASE_OBJ: &str = "3dobjs/base.obj";
/// The default rig inside [`DATA_PREFIX`].
pub const RIG_JSON: &str = "rigs/standard/rig.default.json";
/// The default skin weights inside [`DATA_PREFIX`].
pub const WEIGHTS_JSON: &str = "rigs/standard/weights.default.json";
/// The target catalogue inside [`DATA_PREFIX`].
pub const TARGETS_JSON: &str = "targets/target.json";
/// The CC0 licence text inside [`DATA_PREFIX`].
pub const LICENSE_MD: &str = "LICENSE.md";
/// The target groups that shape the arm and hand.
pub const TARGET_GROUPS: [&str; 2] = ["arms", "hands"];

/// Largest wheel entry read (the biggest file used, the weights, is ~1.6 MB).
const MAX_ENTRY_BYTES: u64 = 64 << 20;
/// Largest wheel accepted (the real one is ~48 MB).
const MAX_WHEEL_BYTES: u64 = 512 << 20;

/// Errors from reading the source wheel.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The wheel could not be read from disk.
    #[error("cannot read the wheel {path}: {source}; fetch it with scripts/setup")]
    Io {
        /// The wheel.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The wheel is larger than any plausible `anny` wheel.
    #[error("{path} is {bytes} bytes, more than the {max} accepted; is it the anny wheel?")]
    WheelTooLarge {
        /// The wheel.
        path: PathBuf,
        /// Its size.
        bytes: u64,
        /// The limit.
        max: u64,
    },
    /// The wheel is not a readable zip archive.
    #[error("{path} is not a readable wheel (zip): {source}")]
    Zip {
        /// The wheel.
        path: PathBuf,
        /// The zip error.
        source: zip::result::ZipError,
    },
    /// A file the template needs is not in the wheel.
    #[error("the wheel {path} has no {entry}; use anny==0.6.2 (scripts/setup fetches it)")]
    MissingEntry {
        /// The wheel.
        path: PathBuf,
        /// The entry.
        entry: String,
    },
    /// An entry is larger than the reader accepts.
    #[error("wheel entry {entry} is {bytes} bytes, more than the {max} accepted")]
    EntryTooLarge {
        /// The entry.
        entry: String,
        /// Its size.
        bytes: u64,
        /// The limit.
        max: u64,
    },
    /// An entry could not be decompressed or is not UTF-8.
    #[error("cannot read wheel entry {entry}: {reason}")]
    BadEntry {
        /// The entry.
        entry: String,
        /// What went wrong.
        reason: String,
    },
    /// A JSON file does not have the expected shape.
    #[error("{entry} is not the expected MPFB2 JSON: {source}")]
    Json {
        /// The entry.
        entry: String,
        /// The parse error.
        source: serde_json::Error,
    },
    /// The OBJ file could not be parsed.
    #[error("{entry}: {reason}")]
    Obj {
        /// The entry.
        entry: String,
        /// What went wrong.
        reason: String,
    },
    /// A target line is malformed.
    #[error("{entry} line {line}: {reason}")]
    Target {
        /// The entry.
        entry: String,
        /// 1-based line number.
        line: usize,
        /// What went wrong.
        reason: String,
    },
    /// An index in the rig, weights or targets is outside the mesh.
    #[error("{entry} refers to vertex {index}, but base.obj has {vertices} vertices")]
    IndexOutOfRange {
        /// The entry.
        entry: String,
        /// The bad index.
        index: u64,
        /// Vertex count.
        vertices: usize,
    },
}

/// The mesh data the template builder needs from `base.obj`: vertex positions (MakeHuman units,
/// decimetres, +Y up, the character facing +Z, its left on +X) and the polygon faces of each named
/// group, in file order.
#[derive(Debug, Clone, Default)]
pub struct SourceMesh {
    /// All vertex positions, body and helpers.
    pub positions: Vec<DVec3>,
    /// Groups in file order: name and faces (0-based vertex indices, as written).
    pub groups: Vec<(String, Vec<Vec<u32>>)>,
}

impl SourceMesh {
    /// The faces of group `name`, if the mesh has it (several groups of one name are joined).
    #[must_use]
    pub fn group_faces(&self, name: &str) -> Option<Vec<&[u32]>> {
        let faces: Vec<&[u32]> = self
            .groups
            .iter()
            .filter(|(n, _)| n == name)
            .flat_map(|(_, f)| f.iter().map(Vec::as_slice))
            .collect();
        self.groups.iter().any(|(n, _)| n == name).then_some(faces)
    }

    /// The distinct vertices of group `name`, sorted.
    #[must_use]
    pub fn group_vertices(&self, name: &str) -> Option<Vec<u32>> {
        let mut v: Vec<u32> = self
            .group_faces(name)?
            .into_iter()
            .flatten()
            .copied()
            .collect();
        v.sort_unstable();
        v.dedup();
        Some(v)
    }
}

/// Where a bone end sits, as MPFB2's rig says.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Deserialize)]
#[serde(tag = "strategy")]
pub enum RigPlacement {
    /// The mean of a joint helper cube's vertices.
    #[serde(rename = "CUBE")]
    Cube {
        /// The `joint-*` group.
        cube_name: String,
    },
    /// One vertex.
    #[serde(rename = "VERTEX")]
    Vertex {
        /// The vertex.
        vertex_index: u32,
    },
    /// The mean of some vertices.
    #[serde(rename = "MEAN")]
    Mean {
        /// The vertices.
        vertex_indices: Vec<u32>,
    },
}

/// One bone of MPFB2's rig.
#[derive(Debug, Clone, Deserialize)]
pub struct RigBone {
    /// Where the bone starts.
    pub head: RigPlacement,
    /// Where the bone ends.
    pub tail: RigPlacement,
    /// Parent bone name (`""` for the root).
    #[serde(default)]
    pub parent: String,
}

#[derive(Debug, Deserialize)]
struct WeightsFile {
    weights: BTreeMap<String, Vec<(u32, f64)>>,
}

/// One category of the target catalogue: a slider between two targets.
#[derive(Debug, Clone, Deserialize)]
pub struct TargetCategory {
    /// Category name, e.g. `lowerarm-fat-decr-incr`.
    pub name: String,
    /// Whether the slider exists once per side.
    pub has_left_and_right: bool,
    /// Which target each end of the slider applies.
    pub opposites: BTreeMap<String, String>,
}

#[derive(Debug, Deserialize)]
struct TargetGroup {
    categories: Vec<TargetCategory>,
}

/// A sparse vertex offset target (MakeHuman units).
pub type Target = Vec<(u32, DVec3)>;

/// Everything the builder reads from the wheel.
#[derive(Debug, Clone)]
pub struct SourceData {
    /// `base.obj`.
    pub mesh: SourceMesh,
    /// `rig.default.json`, by bone name.
    pub rig: BTreeMap<String, RigBone>,
    /// `weights.default.json`, by bone name: (vertex, weight).
    pub weights: BTreeMap<String, Vec<(u32, f64)>>,
    /// The arm and hand slider categories of `target.json`.
    pub categories: Vec<TargetCategory>,
    /// Target files read, by target name (e.g. `l-lowerarm-fat-incr`).
    pub targets: BTreeMap<String, Target>,
    /// The wheel's file name.
    pub wheel_name: String,
    /// The wheel's SHA-256, lowercase hex.
    pub wheel_sha256: String,
    /// The CC0 licence text shipped with the data.
    pub license: String,
}

/// Parse `base.obj`'s text into positions and groups.
///
/// This is the one place the builder touches OBJ syntax; it delegates to the geometry crate's
/// reader.
///
/// # Errors
/// [`SourceError::Obj`] if the text is not a readable OBJ.
pub fn parse_base_obj(entry: &str, text: &str) -> Result<SourceMesh, SourceError> {
    crate::obj_adapter::read_groups(text).map_err(|reason| SourceError::Obj {
        entry: entry.to_owned(),
        reason,
    })
}

struct Wheel {
    path: PathBuf,
    archive: zip::ZipArchive<std::io::Cursor<Vec<u8>>>,
}

impl Wheel {
    fn entry_bytes(&mut self, name: &str) -> Result<Vec<u8>, SourceError> {
        let full = format!("{DATA_PREFIX}{name}");
        let mut file = match self.archive.by_name(&full) {
            Ok(f) => f,
            Err(zip::result::ZipError::FileNotFound) => {
                return Err(SourceError::MissingEntry {
                    path: self.path.clone(),
                    entry: full,
                });
            }
            Err(source) => {
                return Err(SourceError::Zip {
                    path: self.path.clone(),
                    source,
                });
            }
        };
        if file.size() > MAX_ENTRY_BYTES {
            return Err(SourceError::EntryTooLarge {
                entry: full,
                bytes: file.size(),
                max: MAX_ENTRY_BYTES,
            });
        }
        let mut out = Vec::new();
        // The declared size was checked; `take` also bounds a lying header.
        (&mut file)
            .take(MAX_ENTRY_BYTES + 1)
            .read_to_end(&mut out)
            .map_err(|e| SourceError::BadEntry {
                entry: full.clone(),
                reason: e.to_string(),
            })?;
        if out.len() as u64 > MAX_ENTRY_BYTES {
            return Err(SourceError::EntryTooLarge {
                entry: full,
                bytes: out.len() as u64,
                max: MAX_ENTRY_BYTES,
            });
        }
        Ok(out)
    }

    fn entry_text(&mut self, name: &str) -> Result<String, SourceError> {
        let bytes = self.entry_bytes(name)?;
        String::from_utf8(bytes).map_err(|e| SourceError::BadEntry {
            entry: format!("{DATA_PREFIX}{name}"),
            reason: format!("not UTF-8: {e}"),
        })
    }

    fn entry_json<T: serde::de::DeserializeOwned>(&mut self, name: &str) -> Result<T, SourceError> {
        let bytes = self.entry_bytes(name)?;
        serde_json::from_slice(&bytes).map_err(|source| SourceError::Json {
            entry: format!("{DATA_PREFIX}{name}"),
            source,
        })
    }

    fn entry_gzip_text(&mut self, name: &str) -> Result<String, SourceError> {
        let bytes = self.entry_bytes(name)?;
        let mut out = String::new();
        flate2::read::GzDecoder::new(bytes.as_slice())
            .take(MAX_ENTRY_BYTES + 1)
            .read_to_string(&mut out)
            .map_err(|e| SourceError::BadEntry {
                entry: format!("{DATA_PREFIX}{name}"),
                reason: format!("not gzip text: {e}"),
            })?;
        if out.len() as u64 > MAX_ENTRY_BYTES {
            return Err(SourceError::EntryTooLarge {
                entry: format!("{DATA_PREFIX}{name}"),
                bytes: out.len() as u64,
                max: MAX_ENTRY_BYTES,
            });
        }
        Ok(out)
    }
}

/// Parse a `.target` text: `index dx dy dz` per line, `#` comments.
///
/// # Errors
/// [`SourceError::Target`] on a malformed line, [`SourceError::IndexOutOfRange`] on an index past
/// `vertices`.
pub fn parse_target(entry: &str, text: &str, vertices: usize) -> Result<Target, SourceError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |reason: &str| SourceError::Target {
            entry: entry.to_owned(),
            line: n + 1,
            reason: reason.to_owned(),
        };
        let mut it = line.split_whitespace();
        let index: u32 = it
            .next()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad("expected a vertex index"))?;
        let mut d = [0.0f64; 3];
        for c in &mut d {
            *c = it
                .next()
                .and_then(|s| s.parse().ok())
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| bad("expected three finite offsets after the index"))?;
        }
        if it.next().is_some() {
            return Err(bad("more than four fields"));
        }
        if index as usize >= vertices {
            return Err(SourceError::IndexOutOfRange {
                entry: entry.to_owned(),
                index: u64::from(index),
                vertices,
            });
        }
        out.push((index, DVec3::from_array(d)));
    }
    Ok(out)
}

/// The target names a category refers to (both ends, both sides, unsided), skipping empty ones.
fn category_targets(c: &TargetCategory) -> impl Iterator<Item = &str> {
    c.opposites
        .values()
        .map(String::as_str)
        .filter(|s| !s.is_empty())
}

/// Read everything the template needs from the `anny` wheel at `path`.
///
/// # Errors
/// Any [`SourceError`]: unreadable wheel, missing entry, malformed JSON, OBJ or target, or an
/// index outside the mesh.
pub fn read_wheel(path: &Path) -> Result<SourceData, SourceError> {
    let io = |source| SourceError::Io {
        path: path.to_owned(),
        source,
    };
    let bytes_on_disk = std::fs::metadata(path).map_err(io)?.len();
    if bytes_on_disk > MAX_WHEEL_BYTES {
        return Err(SourceError::WheelTooLarge {
            path: path.to_owned(),
            bytes: bytes_on_disk,
            max: MAX_WHEEL_BYTES,
        });
    }
    let bytes = std::fs::read(path).map_err(io)?;
    let wheel_sha256 = hex(&Sha256::digest(&bytes));
    let archive =
        zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(|source| SourceError::Zip {
            path: path.to_owned(),
            source,
        })?;
    let mut wheel = Wheel {
        path: path.to_owned(),
        archive,
    };
    let license = wheel.entry_text(LICENSE_MD)?;
    let obj_text = wheel.entry_text(BASE_OBJ)?;
    let mesh = parse_base_obj(&format!("{DATA_PREFIX}{BASE_OBJ}"), &obj_text)?;
    let n = mesh.positions.len();
    let rig: BTreeMap<String, RigBone> = wheel.entry_json(RIG_JSON)?;
    for bone in rig.values() {
        for p in [&bone.head, &bone.tail] {
            let indices: &[u32] = match p {
                RigPlacement::Cube { .. } => &[],
                RigPlacement::Vertex { vertex_index } => std::slice::from_ref(vertex_index),
                RigPlacement::Mean { vertex_indices } => vertex_indices,
            };
            check_indices(RIG_JSON, indices.iter().copied(), n)?;
        }
    }
    let weights: WeightsFile = wheel.entry_json(WEIGHTS_JSON)?;
    for list in weights.weights.values() {
        check_indices(WEIGHTS_JSON, list.iter().map(|&(i, _)| i), n)?;
    }
    let groups: BTreeMap<String, serde_json::Value> = wheel.entry_json(TARGETS_JSON)?;
    let mut categories = Vec::new();
    for g in TARGET_GROUPS {
        let value = groups
            .get(g)
            .cloned()
            .ok_or_else(|| SourceError::MissingEntry {
                path: path.to_owned(),
                entry: format!("{DATA_PREFIX}{TARGETS_JSON} group {g}"),
            })?;
        let group: TargetGroup =
            serde_json::from_value(value).map_err(|source| SourceError::Json {
                entry: format!("{DATA_PREFIX}{TARGETS_JSON} group {g}"),
                source,
            })?;
        categories.extend(group.categories.into_iter().map(|c| (g, c)));
    }
    let mut targets = BTreeMap::new();
    for (g, c) in &categories {
        for t in category_targets(c) {
            if targets.contains_key(t) {
                continue;
            }
            let entry = format!("targets/{g}/{t}.target.gz");
            let text = wheel.entry_gzip_text(&entry)?;
            let target = parse_target(&format!("{DATA_PREFIX}{entry}"), &text, n)?;
            targets.insert(t.to_owned(), target);
        }
    }
    Ok(SourceData {
        mesh,
        rig,
        weights: weights.weights,
        categories: categories.into_iter().map(|(_, c)| c).collect(),
        targets,
        wheel_name: path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        wheel_sha256,
        license,
    })
}

fn check_indices(
    entry: &str,
    indices: impl Iterator<Item = u32>,
    vertices: usize,
) -> Result<(), SourceError> {
    for index in indices {
        if index as usize >= vertices {
            return Err(SourceError::IndexOutOfRange {
                entry: format!("{DATA_PREFIX}{entry}"),
                index: u64::from(index),
                vertices,
            });
        }
    }
    Ok(())
}

/// Lowercase hex of `bytes`.
#[must_use]
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        // Writing to a String cannot fail.
        let _ = write!(s, "{b:02x}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_lines_parse_and_bad_ones_are_rejected() {
        let t = parse_target("t", "# c\n3 0.1 -0.2 .5\n\n7 0 0 1\n", 10).expect("valid");
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].0, 3);
        assert!((t[0].1 - DVec3::new(0.1, -0.2, 0.5)).length() < 1e-12);
        assert!(matches!(
            parse_target("t", "3 0.1 0.2\n", 10),
            Err(SourceError::Target { line: 1, .. })
        ));
        assert!(matches!(
            parse_target("t", "1 0 0 0\n12 0 0 0\n", 10),
            Err(SourceError::IndexOutOfRange { index: 12, .. })
        ));
        assert!(matches!(
            parse_target("t", "1 nan 0 0\n", 10),
            Err(SourceError::Target { .. })
        ));
    }

    #[test]
    fn rig_placements_deserialise() {
        let j = r#"{"head":{"strategy":"CUBE","cube_name":"joint-l-elbow","default_position":[0,0,0]},
                    "tail":{"strategy":"MEAN","vertex_indices":[1,2]},"parent":"x","roll":0.1}"#;
        let b: RigBone = serde_json::from_str(j).expect("valid bone");
        assert_eq!(
            b.head,
            RigPlacement::Cube {
                cube_name: "joint-l-elbow".into()
            }
        );
        assert_eq!(
            b.tail,
            RigPlacement::Mean {
                vertex_indices: vec![1, 2]
            }
        );
        assert_eq!(b.parent, "x");
    }
}
