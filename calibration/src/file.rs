//! The versioned calibration file (TOML): what the daemon loads to merge the three views, what
//! the host's registration reads, and whose id the protocol handshake carries.
//!
//! ```toml
//! version = 1
//! calibration_id = "9c1f0e2ab3d4c5e6"   # first 16 hex digits of SHA-256 over the content
//! created_utc = "2026-12-14T18:00:00Z"
//! target = "limbrig-sphere-tree-7"
//! ring_frame = "nominal"                 # or "camera0"; see `RingFrame`
//! seam_rms_mm = 0.04
//! placements = 3
//!
//! [[cameras]]
//! index = 0
//! serial = "817612070001"
//! residual_rms_mm = 0.03
//! spheres_used = 15
//! placements_used = 3
//! depth_intrinsics = { width = 848, height = 480, fx = 593.6, ... }
//! color_intrinsics = { ... }
//! ring_from_depth = { rotation = [[1,0,0],[0,1,0],[0,0,1]], translation_m = [0,0,0] }
//! depth_from_color = { ... }
//! ```
//!
//! Loading validates everything and names the bad field; saving is atomic (temporary file in the
//! same directory, flushed, then renamed over the destination).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use limbrig_geometry::{RigidTransform, TransformError};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::extrinsics::{Extrinsics, TransformRecord};
use crate::intrinsics::{Intrinsics, IntrinsicsError};

/// The file format version this build reads and writes.
pub const CALIBRATION_VERSION: u32 = 1;

/// Largest calibration file accepted, bytes (a real one is a few kilobytes).
pub const MAX_FILE_BYTES: u64 = 1 << 20;

/// Largest number of cameras a file may describe.
pub const MAX_CAMERAS: usize = 16;

/// Errors from reading, validating or writing a calibration file.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    /// The file could not be read.
    #[error("cannot read calibration file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is larger than any calibration file.
    #[error(
        "calibration file {path} is {bytes} bytes; at most {max} are accepted (is it the right file?)"
    )]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size.
        bytes: u64,
        /// The limit.
        max: u64,
    },
    /// Not TOML, or a field is missing, misspelt or of the wrong type (the message names it).
    #[error("calibration file {path} is malformed: {message}")]
    Parse {
        /// The file (or `<memory>`).
        path: PathBuf,
        /// The TOML/serde message, naming the field and line.
        message: String,
    },
    /// A required top-level field is missing.
    #[error(
        "calibration file {path} has no `{field}` field; it is required (re-run `limbrig calibrate`)"
    )]
    MissingField {
        /// The file.
        path: PathBuf,
        /// The field.
        field: &'static str,
    },
    /// The file was written by another format version.
    #[error(
        "calibration file {path} has version {found}; this build reads version {supported} \
         (re-run `limbrig calibrate` to write a current file)"
    )]
    Version {
        /// The file.
        path: PathBuf,
        /// Version in the file.
        found: i64,
        /// Version supported.
        supported: u32,
    },
    /// A transform in the file is not rigid.
    #[error(
        "calibration file {path}: cameras[{camera}].{field} is not a rigid transform: {source}"
    )]
    Transform {
        /// The file.
        path: PathBuf,
        /// Camera position in the file.
        camera: usize,
        /// `ring_from_depth` or `depth_from_color`.
        field: &'static str,
        /// What is wrong.
        source: TransformError,
    },
    /// Intrinsics in the file are unusable.
    #[error("calibration file {path}: cameras[{camera}].{field} is invalid: {source}")]
    Intrinsics {
        /// The file.
        path: PathBuf,
        /// Camera position in the file.
        camera: usize,
        /// `depth_intrinsics` or `color_intrinsics`.
        field: &'static str,
        /// What is wrong.
        source: IntrinsicsError,
    },
    /// Two cameras have the same serial number.
    #[error(
        "calibration file {path}: cameras[{first}] and cameras[{second}] both have serial {serial}; \
         each camera must appear once"
    )]
    DuplicateSerial {
        /// The file.
        path: PathBuf,
        /// The serial.
        serial: String,
        /// First camera position.
        first: usize,
        /// Second camera position.
        second: usize,
    },
    /// A field holds a value outside its range.
    #[error("calibration file {path}: `{field}` is invalid: {reason}")]
    BadValue {
        /// The file.
        path: PathBuf,
        /// The field (with camera index where it applies).
        field: String,
        /// Why.
        reason: String,
    },
    /// The stored id does not match the content (the file was edited or corrupted).
    #[error(
        "calibration file {path}: calibration_id {stored} does not match its content (computed {computed}); \
         the file was edited or corrupted; re-run `limbrig calibrate`"
    )]
    IdMismatch {
        /// The file.
        path: PathBuf,
        /// Id in the file.
        stored: String,
        /// Id computed from the content.
        computed: String,
    },
    /// Writing failed.
    #[error("cannot write calibration file {path}: {source}")]
    Write {
        /// The destination.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Serialising failed (cannot happen for validated content; reported rather than panicking).
    #[error("cannot serialise the calibration: {0}")]
    Serialise(String),
}

/// How the ring frame is defined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RingFrame {
    /// The ring frame is camera 0's depth frame.
    Camera0,
    /// The ring frame is the ring's design frame (origin on the ring axis, z along it): the
    /// calibrated rig is placed by the rigid fit that best matches the cameras' nominal
    /// (design) poses, so the ring frame stays where the mechanical design puts it.
    Nominal,
}

/// One camera's calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    /// Camera serial number (as the camera reports it).
    pub serial: String,
    /// Depth stream intrinsics.
    pub depth_intrinsics: Intrinsics,
    /// Colour stream intrinsics.
    pub color_intrinsics: Intrinsics,
    /// Where the camera sits.
    pub extrinsics: Extrinsics,
    /// RMS of the sphere-centre residuals of this camera in the joint solve, millimetres.
    pub residual_rms_mm: f64,
    /// Number of sphere observations of this camera the solve used.
    pub spheres_used: u32,
    /// Number of placements in which this camera saw the target.
    pub placements_used: u32,
}

/// A whole-ring calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// When the calibration was made, ISO-8601 UTC (`YYYY-MM-DDTHH:MM:SSZ`).
    pub created_utc: String,
    /// Name of the calibration target used.
    pub target: String,
    /// How the ring frame is defined.
    pub ring_frame: RingFrame,
    /// Seam error between the cameras on the target, RMS millimetres.
    pub seam_rms_mm: f64,
    /// Number of target placements in the solve.
    pub placements: u32,
    /// Per camera, in camera-index order.
    pub cameras: Vec<CameraCalibration>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileRecord {
    version: u32,
    calibration_id: String,
    created_utc: String,
    target: String,
    ring_frame: RingFrame,
    seam_rms_mm: f64,
    placements: u32,
    cameras: Vec<CameraRecord>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraRecord {
    index: u32,
    serial: String,
    residual_rms_mm: f64,
    spheres_used: u32,
    placements_used: u32,
    depth_intrinsics: Intrinsics,
    color_intrinsics: Intrinsics,
    ring_from_depth: TransformRecord,
    depth_from_color: TransformRecord,
}

const TIME_FORMAT: &[time::format_description::FormatItem<'static>] =
    time::macros::format_description!("[year]-[month]-[day]T[hour]:[minute]:[second]Z");

/// The current time as the file stores it (`YYYY-MM-DDTHH:MM:SSZ`, UTC).
#[must_use]
pub fn now_utc_string() -> String {
    time::OffsetDateTime::now_utc()
        .format(TIME_FORMAT)
        .unwrap_or_else(|_| "1970-01-01T00:00:00Z".to_owned())
}

impl Calibration {
    /// The camera with the given serial, if any.
    #[must_use]
    pub fn camera_by_serial(&self, serial: &str) -> Option<&CameraCalibration> {
        self.cameras.iter().find(|c| c.serial == serial)
    }

    /// `ring_from_depth` of every camera, in order.
    #[must_use]
    pub fn ring_from_depth(&self) -> Vec<RigidTransform> {
        self.cameras
            .iter()
            .map(|c| c.extrinsics.ring_from_depth)
            .collect()
    }

    fn record(&self, id: String) -> FileRecord {
        FileRecord {
            version: CALIBRATION_VERSION,
            calibration_id: id,
            created_utc: self.created_utc.clone(),
            target: self.target.clone(),
            ring_frame: self.ring_frame,
            seam_rms_mm: self.seam_rms_mm,
            placements: self.placements,
            cameras: self
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| CameraRecord {
                    index: i as u32,
                    serial: c.serial.clone(),
                    residual_rms_mm: c.residual_rms_mm,
                    spheres_used: c.spheres_used,
                    placements_used: c.placements_used,
                    depth_intrinsics: c.depth_intrinsics,
                    color_intrinsics: c.color_intrinsics,
                    ring_from_depth: TransformRecord::from(&c.extrinsics.ring_from_depth),
                    depth_from_color: TransformRecord::from(&c.extrinsics.depth_from_color),
                })
                .collect(),
        }
    }

    /// The calibration id: the first 16 hex digits of SHA-256 over the file's content (everything
    /// but the id itself). Equal calibrations have equal ids; any change gives a new one. The
    /// daemon announces it in the protocol handshake so a session records which calibration
    /// merged it.
    ///
    /// # Errors
    /// [`CalibrationFileError::Serialise`] (not expected for any in-memory calibration).
    pub fn id(&self) -> Result<String, CalibrationFileError> {
        id_of(&self.record(String::new()))
    }

    /// Serialise to TOML text (with the id filled in).
    ///
    /// # Errors
    /// [`CalibrationFileError::Serialise`].
    pub fn to_toml(&self) -> Result<String, CalibrationFileError> {
        let id = self.id()?;
        toml::to_string(&self.record(id))
            .map_err(|e| CalibrationFileError::Serialise(e.to_string()))
    }

    /// Parse and validate TOML text. `path` is only used in messages.
    ///
    /// # Errors
    /// Any [`CalibrationFileError`] naming the bad field.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, CalibrationFileError> {
        let p = || path.to_path_buf();
        // Version first, so an old or future file says so instead of failing on some field.
        let table: toml::Table =
            text.parse()
                .map_err(|e: toml::de::Error| CalibrationFileError::Parse {
                    path: p(),
                    message: e.to_string(),
                })?;
        match table.get("version") {
            None => {
                return Err(CalibrationFileError::MissingField {
                    path: p(),
                    field: "version",
                });
            }
            Some(toml::Value::Integer(v)) if *v == i64::from(CALIBRATION_VERSION) => {}
            Some(toml::Value::Integer(v)) => {
                return Err(CalibrationFileError::Version {
                    path: p(),
                    found: *v,
                    supported: CALIBRATION_VERSION,
                });
            }
            Some(other) => {
                return Err(CalibrationFileError::BadValue {
                    path: p(),
                    field: "version".into(),
                    reason: format!("must be an integer, found {}", other.type_str()),
                });
            }
        }
        let rec: FileRecord = toml::from_str(text).map_err(|e| CalibrationFileError::Parse {
            path: p(),
            message: e.to_string(),
        })?;
        let cal = validate(&rec, path)?;
        let computed = id_of(&FileRecord {
            calibration_id: String::new(),
            ..rec.clone()
        })?;
        if computed != rec.calibration_id {
            return Err(CalibrationFileError::IdMismatch {
                path: p(),
                stored: rec.calibration_id,
                computed,
            });
        }
        Ok(cal)
    }

    /// Load and validate a calibration file.
    ///
    /// # Errors
    /// Any [`CalibrationFileError`] naming the file and the bad field.
    pub fn load(path: &Path) -> Result<Self, CalibrationFileError> {
        let read = |source| CalibrationFileError::Read {
            path: path.to_path_buf(),
            source,
        };
        let bytes = std::fs::metadata(path).map_err(read)?.len();
        if bytes > MAX_FILE_BYTES {
            return Err(CalibrationFileError::TooLarge {
                path: path.to_path_buf(),
                bytes,
                max: MAX_FILE_BYTES,
            });
        }
        let text = std::fs::read_to_string(path).map_err(read)?;
        Self::from_toml(&text, path)
    }

    /// Validate, then write atomically: a temporary file in the destination's directory is
    /// written, flushed to disk and renamed over `path`, so a reader never sees half a file.
    ///
    /// # Errors
    /// [`CalibrationFileError::Write`], or a validation error if the calibration is unusable.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        let text = self.to_toml()?;
        // Refuse to write what we would refuse to read.
        Self::from_toml(&text, path)?;
        write_atomic(path, text.as_bytes()).map_err(|source| CalibrationFileError::Write {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Write `bytes` to `path` atomically and durably ([`limbrig_geometry::fsio::write_atomic`]).
///
/// # Errors
/// The I/O error.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    limbrig_geometry::fsio::write_atomic(path, bytes)
}

/// Round every float to 12 significant digits, so the id does not depend on the last bits of a
/// rotation that went through a quaternion and back.
fn canonical(v: &mut toml::Value) {
    match v {
        toml::Value::Float(f) => {
            if let Ok(r) = format!("{f:.11e}").parse::<f64>() {
                *f = if r == 0.0 { 0.0 } else { r };
            }
        }
        toml::Value::Array(a) => a.iter_mut().for_each(canonical),
        toml::Value::Table(t) => t.iter_mut().for_each(|(_, x)| canonical(x)),
        _ => {}
    }
}

fn id_of(rec: &FileRecord) -> Result<String, CalibrationFileError> {
    let ser = |e: toml::ser::Error| CalibrationFileError::Serialise(e.to_string());
    let mut value = toml::Value::try_from(rec).map_err(ser)?;
    canonical(&mut value);
    let text = toml::to_string(&value).map_err(ser)?;
    let digest = Sha256::digest(text.as_bytes());
    Ok(digest[..8].iter().map(|b| format!("{b:02x}")).collect())
}

fn validate(rec: &FileRecord, path: &Path) -> Result<Calibration, CalibrationFileError> {
    let p = || path.to_path_buf();
    let bad = |field: String, reason: String| CalibrationFileError::BadValue {
        path: p(),
        field,
        reason,
    };
    if time::PrimitiveDateTime::parse(&rec.created_utc, TIME_FORMAT).is_err() {
        return Err(bad(
            "created_utc".into(),
            format!(
                "{:?} is not an ISO-8601 UTC time like 2026-12-14T18:00:00Z",
                rec.created_utc
            ),
        ));
    }
    if rec.cameras.is_empty() {
        return Err(bad(
            "cameras".into(),
            "no cameras; a ring calibration lists each camera".into(),
        ));
    }
    if rec.cameras.len() > MAX_CAMERAS {
        return Err(bad(
            "cameras".into(),
            format!("{} cameras; at most {MAX_CAMERAS}", rec.cameras.len()),
        ));
    }
    if !(rec.seam_rms_mm.is_finite() && rec.seam_rms_mm >= 0.0) {
        return Err(bad(
            "seam_rms_mm".into(),
            format!("{} must be finite and >= 0", rec.seam_rms_mm),
        ));
    }
    let mut seen: HashMap<&str, usize> = HashMap::new();
    let mut cameras = Vec::with_capacity(rec.cameras.len());
    for (i, c) in rec.cameras.iter().enumerate() {
        if c.index as usize != i {
            return Err(bad(
                format!("cameras[{i}].index"),
                format!(
                    "is {} but the cameras must be listed in index order 0, 1, 2, ...",
                    c.index
                ),
            ));
        }
        if c.serial.trim().is_empty() {
            return Err(bad(format!("cameras[{i}].serial"), "is empty".into()));
        }
        if let Some(&first) = seen.get(c.serial.as_str()) {
            return Err(CalibrationFileError::DuplicateSerial {
                path: p(),
                serial: c.serial.clone(),
                first,
                second: i,
            });
        }
        seen.insert(&c.serial, i);
        if !(c.residual_rms_mm.is_finite() && c.residual_rms_mm >= 0.0) {
            return Err(bad(
                format!("cameras[{i}].residual_rms_mm"),
                format!("{} must be finite and >= 0", c.residual_rms_mm),
            ));
        }
        for (field, k) in [
            ("depth_intrinsics", &c.depth_intrinsics),
            ("color_intrinsics", &c.color_intrinsics),
        ] {
            k.validate()
                .map_err(|source| CalibrationFileError::Intrinsics {
                    path: p(),
                    camera: i,
                    field,
                    source,
                })?;
        }
        let tf = |field: &'static str, r: &TransformRecord| {
            RigidTransform::try_from(r).map_err(|source| CalibrationFileError::Transform {
                path: p(),
                camera: i,
                field,
                source,
            })
        };
        let ring_from_depth = tf("ring_from_depth", &c.ring_from_depth)?;
        let depth_from_color = tf("depth_from_color", &c.depth_from_color)?;
        cameras.push(CameraCalibration {
            serial: c.serial.clone(),
            depth_intrinsics: c.depth_intrinsics,
            color_intrinsics: c.color_intrinsics,
            extrinsics: Extrinsics {
                ring_from_depth,
                depth_from_color,
            },
            residual_rms_mm: c.residual_rms_mm,
            spheres_used: c.spheres_used,
            placements_used: c.placements_used,
        });
    }
    Ok(Calibration {
        created_utc: rec.created_utc.clone(),
        target: rec.target.clone(),
        ring_frame: rec.ring_frame,
        seam_rms_mm: rec.seam_rms_mm,
        placements: rec.placements,
        cameras,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    fn sample() -> Calibration {
        let cameras = (0..3)
            .map(|i| CameraCalibration {
                serial: format!("81761207000{i}"),
                depth_intrinsics: Intrinsics::pinhole(848, 480, 593.6, 593.6),
                color_intrinsics: Intrinsics::pinhole(1920, 1080, 1380.0, 1380.0),
                extrinsics: Extrinsics {
                    ring_from_depth: RigidTransform::from_axis_angle(
                        DVec3::Z,
                        2.0 * std::f64::consts::PI * f64::from(i) / 3.0,
                        DVec3::new(0.1 * f64::from(i), -0.3, 0.05),
                    )
                    .unwrap(),
                    depth_from_color: RigidTransform::from_translation(DVec3::new(0.015, 0.0, 0.0)),
                },
                residual_rms_mm: 0.031 + f64::from(i) * 0.01,
                spheres_used: 14,
                placements_used: 3,
            })
            .collect();
        Calibration {
            created_utc: "2026-12-14T18:00:00Z".into(),
            target: "limbrig-sphere-tree-7".into(),
            ring_frame: RingFrame::Nominal,
            seam_rms_mm: 0.042,
            placements: 3,
            cameras,
        }
    }

    /// Equal up to the last bits of the rotations (matrix <-> quaternion).
    fn assert_same(a: &Calibration, b: &Calibration) {
        assert_eq!(a.cameras.len(), b.cameras.len());
        for (x, y) in a.cameras.iter().zip(&b.cameras) {
            assert!(x.extrinsics.ring_from_depth.approx_eq(
                &y.extrinsics.ring_from_depth,
                1e-14,
                1e-15
            ));
            assert!(x.extrinsics.depth_from_color.approx_eq(
                &y.extrinsics.depth_from_color,
                1e-14,
                1e-15
            ));
            let mut x = x.clone();
            x.extrinsics = y.extrinsics;
            assert_eq!(&x, y);
        }
        let mut a = a.clone();
        a.cameras.clone_from(&b.cameras);
        assert_eq!(&a, b);
    }

    /// Re-stamp the id after editing the text so only the edit under test is wrong.
    fn restamp(text: &str) -> String {
        let mut rec: FileRecord = toml::from_str(text).unwrap();
        rec.calibration_id = String::new();
        rec.calibration_id = id_of(&rec).unwrap();
        toml::to_string(&rec).unwrap()
    }

    fn load_err(text: &str) -> String {
        Calibration::from_toml(text, Path::new("cal.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn save_load_round_trip_is_exact_and_id_is_stable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("calibration.toml");
        let cal = sample();
        cal.save(&path).unwrap();
        let back = Calibration::load(&path).unwrap();
        assert_same(&back, &cal);
        assert_eq!(back.id().unwrap(), cal.id().unwrap());
        // Saving what was loaded gives the same file content id.
        back.save(&path).unwrap();
        assert_eq!(
            Calibration::load(&path).unwrap().id().unwrap(),
            cal.id().unwrap()
        );
        assert_eq!(cal.id().unwrap().len(), 16);
        // Any change changes the id.
        let mut moved = cal.clone();
        moved.cameras[1].residual_rms_mm += 1e-6;
        assert_ne!(moved.id().unwrap(), cal.id().unwrap());
        // Saving again replaces the file atomically and leaves no temporary behind.
        moved.save(&path).unwrap();
        assert_same(&Calibration::load(&path).unwrap(), &moved);
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        assert!(now_utc_string().ends_with('Z'));
        assert!(time::PrimitiveDateTime::parse(&now_utc_string(), TIME_FORMAT).is_ok());
    }

    #[test]
    fn refuses_missing_field_naming_it() {
        let text = sample().to_toml().unwrap();
        let without: String = text
            .lines()
            .filter(|l| !l.starts_with("serial ="))
            .map(|l| format!("{l}\n"))
            .collect();
        let e = load_err(&without);
        assert!(e.contains("missing field `serial`"), "{e}");
        let no_version: String = text
            .lines()
            .filter(|l| !l.starts_with("version ="))
            .map(|l| format!("{l}\n"))
            .collect();
        assert!(load_err(&no_version).contains("no `version` field"));
    }

    #[test]
    fn refuses_wrong_version() {
        let text = sample()
            .to_toml()
            .unwrap()
            .replace("version = 1\n", "version = 2\n");
        let e = load_err(&text);
        assert!(
            e.contains("version 2") && e.contains("reads version 1"),
            "{e}"
        );
    }

    #[test]
    fn refuses_non_orthonormal_rotation() {
        let mut cal = sample();
        let mut rec = cal.record(String::new());
        rec.cameras[2].ring_from_depth.rotation[1][1] *= 1.01;
        rec.calibration_id = id_of(&rec).unwrap();
        let text = toml::to_string(&rec).unwrap();
        let e = load_err(&text);
        assert!(
            e.contains("cameras[2].ring_from_depth is not a rigid transform"),
            "{e}"
        );
        // A reflection is refused too.
        cal.cameras.truncate(1);
        let mut rec = cal.record(String::new());
        rec.cameras[0].depth_from_color.rotation[2][2] = -1.0;
        rec.calibration_id = id_of(&rec).unwrap();
        let e = load_err(&toml::to_string(&rec).unwrap());
        assert!(e.contains("cameras[0].depth_from_color"), "{e}");
    }

    #[test]
    fn refuses_bad_intrinsics_and_duplicate_serials() {
        let mut cal = sample();
        cal.cameras[1].depth_intrinsics.fx = 0.0;
        let mut rec = cal.record(String::new());
        rec.calibration_id = id_of(&rec).unwrap();
        let e = load_err(&toml::to_string(&rec).unwrap());
        assert!(
            e.contains("cameras[1].depth_intrinsics is invalid") && e.contains("fx"),
            "{e}"
        );

        let mut cal = sample();
        cal.cameras[2].serial = cal.cameras[0].serial.clone();
        let dir = tempfile::tempdir().unwrap();
        let e = cal
            .save(&dir.path().join("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras[0] and cameras[2] both have serial 817612070000"),
            "{e}"
        );
        assert!(
            !dir.path().join("c.toml").exists(),
            "an invalid calibration is never written"
        );
    }

    #[test]
    fn refuses_edited_content_bad_date_and_garbage() {
        let text = sample().to_toml().unwrap();
        let edited = text.replace("seam_rms_mm = 0.042", "seam_rms_mm = 0.01");
        assert!(load_err(&edited).contains("does not match its content"));
        let bad_date = restamp(&text.replace("2026-12-14T18:00:00Z", "yesterday"));
        assert!(load_err(&bad_date).contains("created_utc"));
        assert!(load_err("this is not toml [").contains("malformed"));
        let unknown = restamp(&text).replace("placements = 3\n", "placements = 3\nbogus = 1\n");
        assert!(load_err(&unknown).contains("bogus"));
        let e = Calibration::load(Path::new("/nonexistent/cal.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/cal.toml"), "{e}");
    }
}
