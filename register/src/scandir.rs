//! The scan directory `limbrig register` writes and `limbrig fit` and `limbrig report` read.
//!
//! Everything is in the scan frame (registration's own, described by `registration.json`'s
//! `scan_frame`), metres:
//! - `scan.ply`: binary PLY, `x y z nx ny nz red green blue` and a float `acquisition` (0-based
//!   index into `registration.json`'s `acquisitions`); outward normals;
//! - `keypoints.json`: the 23 keypoints ([`Keypoints`], format [`KEYPOINTS_FORMAT`]);
//! - `registration.json`: per acquisition its `scan_from_ring` and how it was found
//!   (format [`REGISTRATION_FORMAT`]);
//! - `scan.png`: the scan from three sides coloured by acquisition, with the keypoints.
//!
//! A directory is written into `NAME.partial` and renamed into place, so a reader never sees half
//! of one, and an existing directory is never replaced.

use std::path::{Path, PathBuf};

use glam::{DVec3, Vec3};
use limbrig_geometry::PointCloud;
use limbrig_geometry::keypoints::{KEYPOINT_COUNT, KEYPOINT_NAMES};
use limbrig_geometry::ply::{PlyFormat, PlyVertices};
use serde::{Deserialize, Serialize};

/// `keypoints.json`'s format tag.
pub const KEYPOINTS_FORMAT: &str = "limbrig-keypoints/1";
/// `registration.json`'s format tag.
pub const REGISTRATION_FORMAT: &str = "limbrig-registration/1";
/// The PLY vertex property holding each point's acquisition index.
pub const ACQUISITION_PROPERTY: &str = "acquisition";

/// The files of a scan directory.
pub const SCAN_PLY: &str = "scan.ply";
/// See [`SCAN_PLY`].
pub const KEYPOINTS_JSON: &str = "keypoints.json";
/// See [`SCAN_PLY`].
pub const REGISTRATION_JSON: &str = "registration.json";
/// See [`SCAN_PLY`].
pub const SCAN_PNG: &str = "scan.png";

/// Errors reading or writing a scan directory.
#[derive(Debug, thiserror::Error)]
pub enum ScanDirError {
    /// A file is missing or unreadable.
    #[error("cannot read {path}: {source}; is this a directory written by `limbrig register`?")]
    Read {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The scan's PLY is unreadable.
    #[error(transparent)]
    Ply(#[from] limbrig_geometry::PlyError),
    /// A file's content is wrong.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, and what to do.
        reason: String,
    },
    /// The output exists.
    #[error(
        "{0} exists; limbrig never replaces a result directory (choose another --out or remove it)"
    )]
    Exists(PathBuf),
    /// Writing failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The picture failed.
    #[error(transparent)]
    Preview(#[from] limbrig_preview::PreviewError),
}

/// The patient's arm side, as the session manifest gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The left arm.
    Left,
    /// The right arm.
    Right,
}

impl Side {
    /// `left` or `right`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    /// Parse `left`/`right` (any case; `l`/`r` too).
    ///
    /// # Errors
    /// A sentence naming the accepted values.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "left" | "l" => Ok(Side::Left),
            "right" | "r" => Ok(Side::Right),
            other => Err(format!("unknown arm side {other:?}; use left or right")),
        }
    }
}

/// Where a keypoint came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KeypointSource {
    /// Hand landmarks merged across acquisitions.
    Landmarks,
    /// The scanned arm's centreline (elbow, arm start).
    Centreline,
    /// Given by the user (`--keypoint NAME=X,Y,Z`).
    Override,
    /// Filled from the template by the fit (never by registration).
    Template,
    /// Not found.
    Missing,
}

/// One keypoint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    /// Index in [`KEYPOINT_NAMES`] order.
    pub index: usize,
    /// Its name.
    pub name: &'static str,
    /// Position, metres, scan frame; `None` when not found.
    pub position: Option<[f64; 3]>,
    /// Where it came from.
    pub source: KeypointSource,
    /// RMS distance of the agreeing estimates from the position, millimetres.
    pub spread_mm: Option<f64>,
    /// Estimates that agreed (acquisitions for landmarks).
    pub agreed: usize,
    /// Estimates seen (before outliers were rejected).
    pub seen: usize,
    /// What a consistency check did to it, if anything (e.g. the wrist moved onto the forearm's
    /// centreline, or nulled for lying off it); `None`: taken as merged.
    #[serde(default)]
    pub note: Option<&'static str>,
    /// The distance behind `note`, millimetres (how far it was moved, or how far off it lay).
    #[serde(default)]
    pub note_mm: Option<f64>,
}

impl Keypoint {
    /// A keypoint that was not found.
    #[must_use]
    pub fn missing(index: usize) -> Self {
        Self {
            index,
            name: KEYPOINT_NAMES[index],
            position: None,
            source: KeypointSource::Missing,
            spread_mm: None,
            agreed: 0,
            seen: 0,
            note: None,
            note_mm: None,
        }
    }

    /// A landmark at `p` that `agreed` acquisitions found (test fixtures).
    #[cfg(test)]
    pub(crate) fn landmark(index: usize, p: DVec3, agreed: usize) -> Self {
        Self {
            position: Some(p.to_array()),
            source: KeypointSource::Landmarks,
            agreed,
            seen: agreed,
            ..Self::missing(index)
        }
    }

    /// The position as a vector, if found.
    #[must_use]
    pub fn point(&self) -> Option<DVec3> {
        self.position.map(DVec3::from_array)
    }
}

/// The 23 keypoints.
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints(pub [Keypoint; KEYPOINT_COUNT]);

impl Default for Keypoints {
    fn default() -> Self {
        Self(std::array::from_fn(Keypoint::missing))
    }
}

impl Keypoints {
    /// Positions (NaN where missing), f32, as the rest of limbrig indexes keypoints.
    #[must_use]
    pub fn positions(&self) -> [Vec3; KEYPOINT_COUNT] {
        std::array::from_fn(|i| self.0[i].point().map_or(Vec3::NAN, |p| p.as_vec3()))
    }

    /// Look a keypoint index up by name.
    #[must_use]
    pub fn index_of(name: &str) -> Option<usize> {
        KEYPOINT_NAMES.iter().position(|n| *n == name)
    }

    /// The JSON document of `keypoints.json`.
    #[must_use]
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "format": KEYPOINTS_FORMAT,
            "frame": "scan",
            "units": "m",
            "keypoints": self.0.iter().map(|k| serde_json::json!({
                "index": k.index,
                "name": k.name,
                "position": k.position,
                "source": k.source,
                "spread_mm": k.spread_mm.map(round3),
                "agreed": k.agreed,
                "seen": k.seen,
                "note": k.note,
                "note_mm": k.note_mm.map(round3),
            })).collect::<Vec<_>>(),
        })
    }

    /// Parse `keypoints.json` (`path` names the file in errors).
    ///
    /// # Errors
    /// [`ScanDirError::Invalid`] naming what is wrong.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, ScanDirError> {
        let bad = |reason: String| ScanDirError::Invalid {
            path: path.to_owned(),
            reason,
        };
        #[derive(Deserialize)]
        struct Doc {
            format: String,
            keypoints: Vec<Entry>,
        }
        #[derive(Deserialize)]
        struct Entry {
            index: usize,
            name: String,
            position: Option<[f64; 3]>,
            source: KeypointSource,
            spread_mm: Option<f64>,
            #[serde(default)]
            agreed: usize,
            #[serde(default)]
            seen: usize,
            #[serde(default)]
            note: Option<String>,
            #[serde(default)]
            note_mm: Option<f64>,
        }
        let doc: Doc =
            serde_json::from_str(text).map_err(|e| bad(format!("not keypoints JSON: {e}")))?;
        if doc.format != KEYPOINTS_FORMAT {
            return Err(bad(format!(
                "format {:?}, this build reads {KEYPOINTS_FORMAT:?}",
                doc.format
            )));
        }
        if doc.keypoints.len() != KEYPOINT_COUNT {
            return Err(bad(format!(
                "{} keypoints, expected {KEYPOINT_COUNT}",
                doc.keypoints.len()
            )));
        }
        let mut out = Keypoints::default();
        for (i, e) in doc.keypoints.into_iter().enumerate() {
            if e.index != i || e.name != KEYPOINT_NAMES[i] {
                return Err(bad(format!(
                    "entry {i} is {:?} (index {}); expected {:?} at index {i}",
                    e.name, e.index, KEYPOINT_NAMES[i]
                )));
            }
            if let Some(p) = e.position
                && !p.iter().all(|v| v.is_finite())
            {
                return Err(bad(format!("{} has a non-finite position", e.name)));
            }
            if e.position.is_none() != matches!(e.source, KeypointSource::Missing) {
                return Err(bad(format!(
                    "{} is {:?} but its position is {}",
                    e.name,
                    e.source,
                    if e.position.is_some() {
                        "given"
                    } else {
                        "null"
                    }
                )));
            }
            out.0[i] = Keypoint {
                index: i,
                name: KEYPOINT_NAMES[i],
                position: e.position,
                source: e.source,
                spread_mm: e.spread_mm,
                agreed: e.agreed,
                seen: e.seen,
                note: e.note.as_deref().and_then(known_note),
                note_mm: e.note_mm,
            };
        }
        Ok(out)
    }
}

/// The notes a consistency check writes (`keypoints.json` stores them as text; reading one
/// back gives the same `&'static str`, an unknown one is dropped).
pub const KEYPOINT_NOTES: [&str; 6] = [
    crate::keypoints::WRIST_MOVED_ONTO_CENTRELINE,
    crate::keypoints::WRIST_FUSED_WITH_PRIOR,
    crate::keypoints::WRIST_PRIOR_DISAGREES,
    crate::keypoints::WRIST_FROM_PALM_VIEWS,
    crate::keypoints::WRIST_OFF_CENTRELINE,
    crate::keypoints::WRIST_SPAN_IMPLAUSIBLE,
];

fn known_note(text: &str) -> Option<&'static str> {
    KEYPOINT_NOTES
        .iter()
        .chain(crate::fingers::NOTES.iter())
        .copied()
        .find(|n| *n == text)
}

/// Round to 0.001.
#[must_use]
pub fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

/// A scan directory in memory.
#[derive(Debug, Clone)]
pub struct ScanDir {
    /// The merged scan (normals and colours), scan frame, metres.
    pub cloud: PointCloud,
    /// Each point's acquisition index (into `registration["acquisitions"]`).
    pub acquisition: Vec<u16>,
    /// The 23 keypoints.
    pub keypoints: Keypoints,
    /// The patient's arm side.
    pub side: Side,
    /// `registration.json` as read.
    pub registration: serde_json::Value,
}

impl ScanDir {
    /// Read a scan directory.
    ///
    /// # Errors
    /// [`ScanDirError`] naming the file and the problem.
    pub fn read(dir: &Path) -> Result<Self, ScanDirError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read_to_string(&path).map_err(|source| ScanDirError::Read { path, source })
        };
        let reg_path = dir.join(REGISTRATION_JSON);
        let registration: serde_json::Value = serde_json::from_str(&read(REGISTRATION_JSON)?)
            .map_err(|e| ScanDirError::Invalid {
                path: reg_path.clone(),
                reason: format!("not JSON: {e}"),
            })?;
        let invalid = |reason: String| ScanDirError::Invalid {
            path: reg_path.clone(),
            reason,
        };
        if registration["format"] != REGISTRATION_FORMAT {
            return Err(invalid(format!(
                "format {}, this build reads {REGISTRATION_FORMAT:?}",
                registration["format"]
            )));
        }
        let side = registration["side"]
            .as_str()
            .ok_or_else(|| invalid("no \"side\"".into()))
            .and_then(|s| Side::parse(s).map_err(invalid))?;
        let acquisitions = registration["acquisitions"].as_array().map_or(0, Vec::len);
        let kp_path = dir.join(KEYPOINTS_JSON);
        let keypoints = Keypoints::from_json(&read(KEYPOINTS_JSON)?, &kp_path)?;
        let ply_path = dir.join(SCAN_PLY);
        let data = limbrig_geometry::ply::read_ply(&ply_path)?;
        let bad_ply = |reason: String| ScanDirError::Invalid {
            path: ply_path.clone(),
            reason,
        };
        if data.cloud.normals().is_none() {
            return Err(bad_ply("the scan has no normals (nx ny nz)".into()));
        }
        let n = data.cloud.len();
        let acquisition = match data.scalar(ACQUISITION_PROPERTY) {
            Some(a) => a
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    if v >= 0.0 && v.fract() == 0.0 && (v as usize) < acquisitions.max(1) {
                        Ok(v as u16)
                    } else {
                        Err(bad_ply(format!(
                            "point {i} has acquisition {v}, registration.json lists {acquisitions}"
                        )))
                    }
                })
                .collect::<Result<Vec<_>, _>>()?,
            None => vec![0; n],
        };
        Ok(Self {
            cloud: data.cloud,
            acquisition,
            keypoints,
            side,
            registration,
        })
    }

    /// The forearm's axis registration fitted to the scan's slices (`registration.json`'s
    /// `centreline.forearm_axis`), as registration wrote it: a point on it and its unit
    /// direction, scan frame, metres.
    /// `Ok(None)` when registration found no centreline (the entry is absent or null).
    ///
    /// # Errors
    /// The reason, when the entry is there but is not an origin and a direction of three finite
    /// numbers each, the direction nonzero.
    pub fn forearm_axis(&self) -> Result<Option<crate::axis::Axis>, String> {
        let axis = &self.registration["centreline"]["forearm_axis"];
        if axis.is_null() {
            return Ok(None);
        }
        let vec3 = |key: &str| -> Result<DVec3, String> {
            let bad = || format!("centreline.forearm_axis.{key} is not three finite numbers");
            let a = axis[key].as_array().ok_or_else(bad)?;
            let v: Vec<f64> = a.iter().filter_map(serde_json::Value::as_f64).collect();
            match v[..] {
                [x, y, z] if a.len() == 3 && v.iter().all(|c| c.is_finite()) => {
                    Ok(DVec3::new(x, y, z))
                }
                _ => Err(bad()),
            }
        };
        let origin = vec3("origin")?;
        let direction = vec3("direction")?
            .try_normalize()
            .ok_or_else(|| "centreline.forearm_axis.direction is zero".to_owned())?;
        Ok(Some(crate::axis::Axis { origin, direction }))
    }

    /// Write into a new directory `dir` (built in `dir.partial`, then renamed; never replaces).
    ///
    /// # Errors
    /// [`ScanDirError::Exists`] when `dir` or its `.partial` exists; write errors.
    pub fn write(&self, dir: &Path, markers: &[(Vec3, [u8; 3])]) -> Result<(), ScanDirError> {
        let partial = partial_path(dir);
        for p in [dir, partial.as_path()] {
            if p.symlink_metadata().is_ok() {
                return Err(ScanDirError::Exists(p.to_owned()));
            }
        }
        let werr = |path: &Path| {
            let path = path.to_owned();
            move |source| ScanDirError::Write { path, source }
        };
        std::fs::create_dir_all(&partial).map_err(werr(&partial))?;
        let result = self.write_files(&partial, markers).and_then(|()| {
            limbrig_geometry::fsio::rename_dir_new(&partial, dir).map_err(werr(dir))
        });
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&partial);
        }
        result
    }

    fn write_files(&self, dir: &Path, markers: &[(Vec3, [u8; 3])]) -> Result<(), ScanDirError> {
        let acq: Vec<f32> = self.acquisition.iter().map(|&a| f32::from(a)).collect();
        let scalars = [(ACQUISITION_PROPERTY, &acq[..])];
        limbrig_geometry::ply::write_ply(
            dir.join(SCAN_PLY),
            PlyVertices {
                scalars: &scalars,
                ..PlyVertices::from_cloud(&self.cloud)
            },
            &[],
            PlyFormat::BinaryLittleEndian,
        )?;
        let json = |name: &str, v: &serde_json::Value| {
            let path = dir.join(name);
            let text = serde_json::to_string_pretty(v).unwrap_or_default() + "\n";
            limbrig_geometry::fsio::write_atomic(&path, text.as_bytes())
                .map_err(|source| ScanDirError::Write { path, source })
        };
        json(REGISTRATION_JSON, &self.registration)?;
        json(KEYPOINTS_JSON, &self.keypoints.to_json())?;
        let colours: Vec<[u8; 3]> = self
            .acquisition
            .iter()
            .map(|&a| acquisition_colour(usize::from(a)))
            .collect();
        let image = limbrig_preview::render(
            &limbrig_preview::Scene {
                points: self.cloud.positions(),
                colours: Some(&colours),
                normals: self.cloud.normals(),
                markers,
            },
            limbrig_preview::DEFAULT_TILE,
        )?;
        limbrig_preview::write_png(&dir.join(SCAN_PNG), &image)?;
        Ok(())
    }
}

/// `dir` with `.partial` appended to its name.
#[must_use]
pub fn partial_path(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    dir.with_file_name(name)
}

/// A distinct colour per acquisition (pictures colour points by the acquisition they came from).
#[must_use]
pub fn acquisition_colour(i: usize) -> [u8; 3] {
    const PALETTE: [[u8; 3]; 8] = [
        [230, 159, 0],
        [86, 180, 233],
        [0, 158, 115],
        [240, 228, 66],
        [0, 114, 178],
        [213, 94, 0],
        [204, 121, 167],
        [160, 160, 160],
    ];
    PALETTE[i % PALETTE.len()]
}
