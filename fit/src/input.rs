//! What the fit takes: the scan's points with outward normals, the 23 keypoints and the side,
//! read from a scan directory (INTERFACES.md: `scan.ply`, `keypoints.json`,
//! `registration.json`), and every check that makes bad input a named error before anything
//! is fitted or written.
//!
//! [`read_scan_dir`] reads through `limbrig_register::scandir::ScanDir::read` (the one reader
//! of the format) and names the fit's own errors (NaN, side, keypoints off the scan).

use std::path::{Path, PathBuf};

use glam::Vec3;
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT, KEYPOINT_NAMES};
use limbrig_register::scandir::{
    KEYPOINTS_JSON, KeypointSource as ScanSource, REGISTRATION_JSON, SCAN_PLY, ScanDir,
    ScanDirError, Side as ScanSide,
};
use limbrig_template::Side;

/// Fewest scan points the fit accepts (a six-acquisition scan has ~600 000 at 0.5 mm).
pub const MIN_POINTS: usize = 20_000;
/// Smallest extent (bounding-box diagonal) of a scan the fit accepts, metres.
pub const MIN_EXTENT_M: f32 = 0.2;
/// A measured keypoint farther than this from every scan point is not on the scanned limb.
pub const MAX_KEYPOINT_OFF_SCAN_M: f32 = 0.06;
/// The fingers' curl (mean distance of the PIP, DIP and tip from the palm plane, over the
/// fingers) must exceed this for the handedness test to decide, metres.
pub const MIN_CURL_M: f32 = 0.004;

/// Where a keypoint in `keypoints.json` came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeypointSource {
    /// Found by registration (landmarks or the arm's centreline).
    Measured,
    /// Set by a person.
    Override,
    /// Not found.
    Missing,
}

/// The fit's input, in the scan frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct FitInput {
    /// Scan points.
    pub points: Vec<Vec3>,
    /// Outward unit normals, one per point.
    pub normals: Vec<Vec3>,
    /// The 23 keypoints (`None` = not found).
    pub keypoints: [Option<Vec3>; KEYPOINT_COUNT],
    /// Per keypoint: measured, overridden or missing.
    pub sources: [KeypointSource; KEYPOINT_COUNT],
    /// The patient's arm side.
    pub side: Side,
    /// The forearm's axis as registration fitted it to the scan's slices (a point on it and
    /// its unit direction), when it did: the fit's search for a missing wrist runs along it.
    /// `None` falls back to the fit's own line through the forearm's points.
    pub forearm_axis: Option<(Vec3, Vec3)>,
}

/// Errors from reading or checking the input. Each names the problem and the file when there
/// is one.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The scan PLY is unreadable.
    #[error("{path}: {message}")]
    Ply {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A JSON file is malformed or has the wrong format.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// No points.
    #[error("the scan is empty; register a session whose acquisitions hold the arm")]
    Empty,
    /// Too few points.
    #[error(
        "the scan has {points} points, fewer than the {min} a fit needs; capture more of the arm"
    )]
    TooFewPoints {
        /// Points.
        points: usize,
        /// Minimum.
        min: usize,
    },
    /// Too small.
    #[error(
        "the scan spans {extent_mm:.0} mm, less than the {min_mm:.0} mm of a forearm and hand; capture the whole forearm and hand"
    )]
    TooSmall {
        /// Diagonal of its bounding box, mm.
        extent_mm: f32,
        /// Minimum, mm.
        min_mm: f32,
    },
    /// A NaN or infinite coordinate.
    #[error("{what} {index} is not finite (NaN or infinite){file}; the file is damaged")]
    NonFinite {
        /// "scan point", "scan normal" or "keypoint".
        what: &'static str,
        /// Its index.
        index: usize,
        /// ", in FILE" or empty.
        file: String,
    },
    /// Normals are missing or of the wrong count.
    #[error(
        "the scan has {normals} normals for {points} points; registration writes one outward normal per point"
    )]
    Normals {
        /// Normals.
        normals: usize,
        /// Points.
        points: usize,
    },
    /// An arm keypoint the fit needs is missing.
    #[error(
        "keypoint {index} ({name}) is missing; the fit needs the elbow and the arm start: give them as overrides in keypoints.json"
    )]
    MissingKeypoint {
        /// Index.
        index: usize,
        /// Name.
        name: &'static str,
    },
    /// A keypoint is far from every scan point.
    #[error(
        "keypoint {index} ({name}) is {distance_mm:.0} mm from the nearest scan point: it is not on the scanned arm (keypoints of the other side of the body, or another frame?)"
    )]
    KeypointOffScan {
        /// Index.
        index: usize,
        /// Name.
        name: &'static str,
        /// Distance, mm.
        distance_mm: f32,
    },
    /// The hand's keypoints are of the other hand.
    #[error(
        "the hand keypoints are a {found} hand's but the scan is of the {expected} arm: the keypoints are of the wrong side of the body (or registration.json's side is wrong)"
    )]
    WrongHand {
        /// Side of the scan.
        expected: &'static str,
        /// Side the keypoints show.
        found: &'static str,
    },
    /// A template of the other side was given.
    #[error(
        "the template is of the {template} arm but the scan is of the {scan} arm; use the {scan} template"
    )]
    TemplateSide {
        /// The template's side.
        template: &'static str,
        /// The scan's side.
        scan: &'static str,
    },
}

impl FitInput {
    /// Check everything the fit relies on (see [`InputError`]).
    ///
    /// # Errors
    /// The first problem found.
    pub fn validate(&self) -> Result<(), InputError> {
        if self.points.is_empty() {
            return Err(InputError::Empty);
        }
        if let Some(index) = self.points.iter().position(|p| !p.is_finite()) {
            return Err(InputError::NonFinite {
                what: "scan point",
                index,
                file: String::new(),
            });
        }
        if self.normals.len() != self.points.len() {
            return Err(InputError::Normals {
                normals: self.normals.len(),
                points: self.points.len(),
            });
        }
        if let Some(index) = self
            .normals
            .iter()
            .position(|n| !n.is_finite() || n.length_squared() < 0.25)
        {
            return Err(InputError::NonFinite {
                what: "scan normal",
                index,
                file: String::new(),
            });
        }
        if self.points.len() < MIN_POINTS {
            return Err(InputError::TooFewPoints {
                points: self.points.len(),
                min: MIN_POINTS,
            });
        }
        let (lo, hi) = self.points.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        let extent = lo.distance(hi);
        if extent < MIN_EXTENT_M {
            return Err(InputError::TooSmall {
                extent_mm: extent * 1e3,
                min_mm: MIN_EXTENT_M * 1e3,
            });
        }
        if let Some(index) = self
            .keypoints
            .iter()
            .position(|k| k.is_some_and(|p| !p.is_finite()))
        {
            return Err(InputError::NonFinite {
                what: "keypoint",
                index,
                file: String::new(),
            });
        }
        for index in [ELBOW, ARM_START] {
            if self.keypoints[index].is_none() {
                return Err(InputError::MissingKeypoint {
                    index,
                    name: KEYPOINT_NAMES[index],
                });
            }
        }
        self.check_keypoints_on_scan()?;
        if let Some(found) = hand_side(&self.keypoints) {
            if found != self.side {
                return Err(InputError::WrongHand {
                    expected: self.side.name(),
                    found: found.name(),
                });
            }
        }
        Ok(())
    }

    fn check_keypoints_on_scan(&self) -> Result<(), InputError> {
        // A coarse grid of the scan is enough to tell on-arm from elsewhere.
        let sample: Vec<Vec3> = self.points.iter().step_by(16).copied().collect();
        let Ok(tree) = limbrig_geometry::KdTree::build(&sample) else {
            return Ok(());
        };
        for (index, k) in self.keypoints.iter().enumerate() {
            let Some(k) = k else { continue };
            let d = tree
                .nearest(*k)
                .map_or(f32::INFINITY, |n| n.distance_squared.sqrt());
            if d > MAX_KEYPOINT_OFF_SCAN_M {
                return Err(InputError::KeypointOffScan {
                    index,
                    name: KEYPOINT_NAMES[index],
                    distance_mm: d * 1e3,
                });
            }
        }
        Ok(())
    }
}

/// Which hand the keypoints show, when they can tell: the fingers curl toward the palm, and
/// for a right hand palmar x radial (index side) = distal. `None` without the wrist, the
/// index, middle and little MCPs, or with too little curl to decide.
#[must_use]
pub fn hand_side(kp: &[Option<Vec3>; KEYPOINT_COUNT]) -> Option<Side> {
    let (w, i, m, p) = (kp[0]?, kp[5]?, kp[9]?, kp[17]?);
    let distal = (m - w).normalize_or_zero();
    let radial = i - p;
    let n0 = distal.cross(radial).normalize_or_zero();
    if n0 == Vec3::ZERO {
        return None;
    }
    let mut curl = 0.0;
    let mut count = 0;
    for f in 1..5 {
        let mcp = kp[1 + 4 * f]?;
        for j in 1..4 {
            if let Some(q) = kp[1 + 4 * f + j] {
                curl += (q - mcp).dot(n0);
                count += 1;
            }
        }
    }
    if count < 4 {
        return None;
    }
    let curl = curl / count as f32;
    if curl.abs() < MIN_CURL_M {
        return None;
    }
    // Right hand: the fingers curl along -(distal x radial).
    Some(if curl < 0.0 { Side::Right } else { Side::Left })
}

fn json_err(path: &Path, message: impl Into<String>) -> InputError {
    InputError::Json {
        path: path.to_owned(),
        message: message.into(),
    }
}

/// Parse a `keypoints.json` (format `limbrig-keypoints/1`) of any writer: a model directory's
/// (sources measured, override, scan, template) or a truth directory's. The scan directory's is
/// read by [`read_scan_dir`] through `ScanDir::read`; this one is for the fit's own output.
///
/// # Errors
/// [`InputError::Json`] naming the entry; [`InputError::NonFinite`] for a NaN position.
pub fn parse_keypoints(
    v: &serde_json::Value,
    path: &Path,
) -> Result<
    (
        [Option<Vec3>; KEYPOINT_COUNT],
        [KeypointSource; KEYPOINT_COUNT],
    ),
    InputError,
> {
    if v.get("format").and_then(|f| f.as_str()) != Some("limbrig-keypoints/1") {
        return Err(json_err(path, "format is not \"limbrig-keypoints/1\""));
    }
    let list = v
        .get("keypoints")
        .and_then(|k| k.as_array())
        .ok_or_else(|| json_err(path, "no \"keypoints\" list"))?;
    if list.len() != KEYPOINT_COUNT {
        return Err(json_err(
            path,
            format!("{} keypoints, expected {KEYPOINT_COUNT}", list.len()),
        ));
    }
    let mut kp = [None; KEYPOINT_COUNT];
    let mut src = [KeypointSource::Missing; KEYPOINT_COUNT];
    for (i, e) in list.iter().enumerate() {
        let index = e.get("index").and_then(serde_json::Value::as_u64);
        if index != Some(i as u64) {
            return Err(json_err(path, format!("entry {i} has index {index:?}")));
        }
        let pos = e.get("position").unwrap_or(&serde_json::Value::Null);
        if pos.is_null() {
            continue;
        }
        let arr = pos
            .as_array()
            .filter(|a| a.len() == 3)
            .ok_or_else(|| json_err(path, format!("keypoint {i}'s position is not [x, y, z]")))?;
        let mut c = [0.0f32; 3];
        for (k, x) in arr.iter().enumerate() {
            // serde_json reads NaN as null and refuses "NaN"; a string or null here is damage.
            c[k] = x.as_f64().ok_or_else(|| InputError::NonFinite {
                what: "keypoint",
                index: i,
                file: format!(", in {}", path.display()),
            })? as f32;
        }
        let p = Vec3::from(c);
        if !p.is_finite() {
            return Err(InputError::NonFinite {
                what: "keypoint",
                index: i,
                file: format!(", in {}", path.display()),
            });
        }
        kp[i] = Some(p);
        src[i] = match e.get("source").and_then(|s| s.as_str()) {
            Some("override") => KeypointSource::Override,
            _ => KeypointSource::Measured,
        };
    }
    Ok((kp, src))
}

/// Read a scan directory into a [`FitInput`] (checked with [`FitInput::validate`]), through
/// the one reader of the format, [`ScanDir::read`].
///
/// # Errors
/// [`InputError`] naming the file and the problem.
pub fn read_scan_dir(dir: &Path) -> Result<FitInput, InputError> {
    let scan = ScanDir::read(dir).map_err(|e| from_scan_dir_error(dir, e))?;
    let input = FitInput::from_scan_dir(scan).map_err(|e| match e {
        InputError::NonFinite {
            what: what @ ("scan point" | "scan normal"),
            index,
            ..
        } => InputError::NonFinite {
            what,
            index,
            file: format!(", in {}", dir.join(SCAN_PLY).display()),
        },
        InputError::Json { path, message } if path.is_relative() => InputError::Json {
            path: dir.join(path),
            message,
        },
        e => e,
    })?;
    input.validate()?;
    Ok(input)
}

impl FitInput {
    /// The fit's input from a scan directory in memory (not yet validated: see
    /// [`FitInput::validate`]). Registration's sources map to [`KeypointSource`]: landmarks and
    /// centreline are measured, override stays, template (a previous fit's fill) and missing are
    /// missing, so the fit finds those itself.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a NaN in the cloud (the check [`FitInput::validate`] does
    /// too, here before anything else is looked at).
    pub fn from_scan_dir(scan: ScanDir) -> Result<Self, InputError> {
        let side = match scan.side {
            ScanSide::Left => Side::Left,
            ScanSide::Right => Side::Right,
        };
        let mut keypoints = [None; KEYPOINT_COUNT];
        let mut sources = [KeypointSource::Missing; KEYPOINT_COUNT];
        for (i, k) in scan.keypoints.0.iter().enumerate() {
            let source = match k.source {
                ScanSource::Landmarks | ScanSource::Centreline => KeypointSource::Measured,
                ScanSource::Override => KeypointSource::Override,
                ScanSource::Template | ScanSource::Missing => KeypointSource::Missing,
            };
            if let (Some(p), false) = (k.point(), source == KeypointSource::Missing) {
                keypoints[i] = Some(p.as_vec3());
                sources[i] = source;
            }
        }
        let forearm_axis = scan
            .forearm_axis()
            .map_err(|message| InputError::Json {
                path: PathBuf::from(REGISTRATION_JSON),
                message,
            })?
            .map(|a| (a.origin.as_vec3(), a.direction.as_vec3()));
        let (points, normals, _, _) = scan.cloud.into_parts();
        if let Some(index) = points.iter().position(|p| !p.is_finite()) {
            return Err(InputError::NonFinite {
                what: "scan point",
                index,
                file: String::new(),
            });
        }
        Ok(Self {
            points,
            normals: normals.unwrap_or_default(),
            keypoints,
            sources,
            side,
            forearm_axis,
        })
    }
}

/// The fit's named error for a scan directory the reader refused. A keypoint whose coordinate
/// is null or a string (JSON has no NaN: a writer that tried leaves one of those) is
/// [`InputError::NonFinite`] with its index; the rest keep the reader's sentence and file.
fn from_scan_dir_error(dir: &Path, e: ScanDirError) -> InputError {
    match e {
        ScanDirError::Read { path, source } => InputError::Io { path, source },
        ScanDirError::Ply(e) => InputError::Ply {
            path: dir.join(SCAN_PLY),
            message: e.to_string(),
        },
        ScanDirError::Invalid { path, reason } => {
            if path.file_name().is_some_and(|n| n == KEYPOINTS_JSON) {
                if let Some(index) = non_numeric_keypoint(&path) {
                    return InputError::NonFinite {
                        what: "keypoint",
                        index,
                        file: format!(", in {}", path.display()),
                    };
                }
            }
            if path.extension().is_some_and(|x| x == "ply") {
                InputError::Ply {
                    path,
                    message: reason,
                }
            } else {
                InputError::Json {
                    path,
                    message: reason,
                }
            }
        }
        other => InputError::Json {
            path: dir.to_owned(),
            message: other.to_string(),
        },
    }
}

/// The first keypoint whose position holds a coordinate that is not a number (null, "NaN"),
/// when the file is JSON at all: a diagnosis of a refused file, not a second reader.
fn non_numeric_keypoint(path: &Path) -> Option<usize> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
    v.get("keypoints")?.as_array()?.iter().position(|e| {
        e.get("position")
            .and_then(serde_json::Value::as_array)
            .is_some_and(|a| a.iter().any(|x| !x.is_number()))
    })
}
