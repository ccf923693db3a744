//! `limbrig session show` and `limbrig session export`: what a stored session holds, and its
//! clouds and landmarks as files a person can open (MeshLab, CloudCompare, Blender).
//!
//! Both read through [`Session::open`] (every checksum verified) and [`Session::acquisition`]
//! (every file decoded), so they double as a check that a session is intact. Nothing here
//! writes into the session: an export goes to a new directory of its own, built as
//! `OUT.partial/` and renamed to `OUT` when complete; an existing `OUT` is never touched.

use std::fs;
use std::path::{Path, PathBuf};

use glam::Vec3;
use limbrig_geometry::PointCloud;
use limbrig_geometry::keypoints::HAND_LANDMARK_NAMES;
use limbrig_geometry::ply::{PlyError, PlyFormat, write_ply_cloud};
use limbrig_protocol::acquisition::{Acquisition, HandLandmarks, QualityWarning};
use limbrig_protocol::points::CloudError;
use serde::Serialize;

use crate::preview::{self, digit_colour};
use crate::session::{Session, SessionError};

/// Errors from showing or exporting a session.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// The session could not be opened or one of its files read.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// An acquisition's cloud does not decode.
    #[error("acquisition {seq}: its cloud does not decode: {source}")]
    Cloud {
        /// Sequence number.
        seq: u32,
        /// What was wrong.
        source: CloudError,
    },
    /// A decoded cloud's attributes do not line up with its points.
    #[error("acquisition {seq}: {source}")]
    Attributes {
        /// Sequence number.
        seq: u32,
        /// What was wrong.
        source: limbrig_geometry::CloudError,
    },
    /// An interrupted export left its temporary directory.
    #[error("{0} was left by an interrupted export; delete it and run the export again")]
    Leftover(PathBuf),
    /// `--out` cannot be the export's directory.
    #[error("--out {out}: {reason}; give a new directory outside the session, e.g. exports/s1")]
    BadOut {
        /// The path given.
        out: PathBuf,
        /// Why not.
        reason: &'static str,
    },
    /// The session holds no acquisition.
    #[error("session {0} holds no acquisitions; there is nothing to export")]
    NothingToExport(PathBuf),
    /// The export's destination exists.
    #[error("{0} already exists; choose another --out (an export never replaces a directory)")]
    Exists(PathBuf),
    /// A file operation failed.
    #[error("{path}: {action}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// Drawing or writing a preview picture failed.
    #[error(transparent)]
    Preview(#[from] preview::PreviewError),
    /// Writing a PLY file failed.
    #[error(transparent)]
    Ply(#[from] PlyError),
}

/// One camera's part in an acquisition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraSummary {
    /// Position on the ring.
    pub slot: u8,
    /// Serial number.
    pub serial: String,
    /// Points it contributed.
    pub points: u32,
    /// Landmarks it lifted to 3D on its own.
    pub landmarks_found: usize,
}

/// One acquisition, as the ring judged it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AcquisitionSummary {
    /// Sequence number.
    pub seq: u32,
    /// File size, bytes.
    pub bytes: u64,
    /// Points in the merged cloud.
    pub points: u32,
    /// Fraction of the way round the ring axis holding points.
    pub coverage: f32,
    /// Spread of the cameras' timestamps, microseconds.
    pub skew_us: u32,
    /// Fused hand landmarks found (of 21).
    pub landmarks_found: usize,
    /// Names of the fused landmarks found.
    pub landmarks: Vec<&'static str>,
    /// The ring's verdict.
    pub good: bool,
    /// Its warnings, by name.
    pub warnings: Vec<String>,
    /// Ring calibration used to merge the cameras.
    pub calibration_id: String,
    /// Per camera.
    pub cameras: Vec<CameraSummary>,
}

/// A whole session.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionSummary {
    /// Directory.
    pub dir: PathBuf,
    /// Session id.
    pub session: String,
    /// Arm side.
    pub side: String,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// The device as it introduced itself.
    pub device: serde_json::Value,
    /// The acquisitions, by sequence number.
    pub acquisitions: Vec<AcquisitionSummary>,
    /// Hand landmarks found in at least one acquisition (of 21).
    pub landmarks_found_in_any: usize,
}

fn warning_name(w: QualityWarning) -> String {
    match w {
        QualityWarning::FEW_POINTS => "few points".into(),
        QualityWarning::HIGH_SKEW => "high skew".into(),
        QualityWarning::HAND_NOT_FOUND => "hand not found".into(),
        QualityWarning::CAMERA_MISSING => "camera missing".into(),
        QualityWarning::LOW_COVERAGE => "low coverage".into(),
        QualityWarning::CAMERAS_DISAGREE => "cameras disagree".into(),
        QualityWarning(code) => format!("warning {code}"),
    }
}

fn found_names(h: &HandLandmarks) -> Vec<&'static str> {
    h.points
        .iter()
        .zip(HAND_LANDMARK_NAMES)
        .filter(|(l, _)| l.is_found())
        .map(|(_, n)| n)
        .collect()
}

fn summarise_acquisition(a: &Acquisition, bytes: u64) -> AcquisitionSummary {
    AcquisitionSummary {
        seq: a.id.seq,
        bytes,
        points: a.quality.points,
        coverage: a.quality.coverage,
        skew_us: a.skew_us,
        landmarks_found: a.fused_landmarks.found(),
        landmarks: found_names(&a.fused_landmarks),
        good: a.quality.good,
        warnings: a
            .quality
            .warnings
            .iter()
            .map(|w| warning_name(*w))
            .collect(),
        calibration_id: a.calibration_id.clone(),
        cameras: a
            .cameras
            .iter()
            .map(|c| CameraSummary {
                slot: c.slot,
                serial: c.serial.clone(),
                points: c.points,
                landmarks_found: c.landmarks.found(),
            })
            .collect(),
    }
}

/// Open `dir` and summarise every acquisition (each file verified and decoded).
///
/// # Errors
/// [`InspectError::Session`] when the session does not open or a file does not decode.
pub fn summarise(dir: &Path) -> Result<SessionSummary, InspectError> {
    let session = Session::open(dir)?;
    let mut acquisitions = Vec::with_capacity(session.manifest.acquisitions.len());
    let mut any = [false; HAND_LANDMARK_NAMES.len()];
    for entry in &session.manifest.acquisitions {
        let a = session.acquisition(entry)?;
        for (seen, l) in any.iter_mut().zip(&a.fused_landmarks.points) {
            *seen |= l.is_found();
        }
        acquisitions.push(summarise_acquisition(&a, entry.bytes));
    }
    Ok(SessionSummary {
        dir: dir.to_owned(),
        session: session.manifest.session.clone(),
        side: session.manifest.side.clone(),
        created_unix_s: session.manifest.created_unix_s,
        device: session.manifest.device.clone(),
        acquisitions,
        landmarks_found_in_any: any.iter().filter(|&&f| f).count(),
    })
}

impl SessionSummary {
    /// The summary as lines of text for a person.
    #[must_use]
    pub fn text(&self) -> String {
        let mut out = format!(
            "session {} ({} arm), {} acquisitions, in {}\n",
            self.session,
            self.side,
            self.acquisitions.len(),
            self.dir.display()
        );
        let good = self.acquisitions.iter().filter(|a| a.good).count();
        for a in &self.acquisitions {
            let cams: Vec<String> = a
                .cameras
                .iter()
                .map(|c| format!("{} {} pts/{} lm", c.serial, c.points, c.landmarks_found))
                .collect();
            out.push_str(&format!(
                "  {:>3}: {} {:>7} points, coverage {:>3.0} %, skew {:>5} us, {:>2} of 21 landmarks; cameras: {}{}\n",
                a.seq,
                if a.good { "good" } else { "POOR" },
                a.points,
                a.coverage * 100.0,
                a.skew_us,
                a.landmarks_found,
                cams.join(", "),
                if a.warnings.is_empty() {
                    String::new()
                } else {
                    format!("; {}", a.warnings.join(", "))
                }
            ));
        }
        out.push_str(&format!(
            "{good} of {} acquisitions good; {} of 21 hand landmarks found in at least one\n",
            self.acquisitions.len(),
            self.landmarks_found_in_any
        ));
        out
    }
}

/// What [`export`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExportReport {
    /// The export directory.
    pub dir: PathBuf,
    /// The files in it, by name.
    pub files: Vec<String>,
    /// Points written over all clouds.
    pub points: usize,
}

fn io_err<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> InspectError + 'a {
    move |source| InspectError::Io {
        path: path.to_owned(),
        action,
        source,
    }
}

/// The found landmarks of `h`, each with its digit's colour.
#[must_use]
pub fn landmark_markers(h: &HandLandmarks) -> Vec<(Vec3, [u8; 3])> {
    h.points
        .iter()
        .enumerate()
        .filter(|(_, l)| l.is_found())
        .map(|(i, l)| (Vec3::new(l.x, l.y, l.z), digit_colour(i)))
        .collect()
}

fn landmark_cloud(h: &HandLandmarks) -> Result<PointCloud, limbrig_geometry::CloudError> {
    let (positions, colours): (Vec<Vec3>, Vec<[u8; 3]>) = landmark_markers(h).into_iter().unzip();
    PointCloud::new(positions).with_colors(colours)
}

fn landmarks_json(h: &HandLandmarks) -> serde_json::Value {
    let map: serde_json::Map<String, serde_json::Value> = h
        .points
        .iter()
        .zip(HAND_LANDMARK_NAMES)
        .map(|(l, name)| {
            let v = if l.is_found() {
                serde_json::json!({ "position_m": [l.x, l.y, l.z], "score": l.score })
            } else {
                serde_json::Value::Null
            };
            (name.to_owned(), v)
        })
        .collect();
    serde_json::Value::Object(map)
}

/// Write each acquisition's cloud (`acq-NNNN.ply`: positions, normals and colours in that
/// acquisition's ring frame, metres), a picture of it with its landmarks from three sides
/// (`acq-NNNN.png`, [`preview`]), its fused hand landmarks (`acq-NNNN-landmarks.ply`, one
/// vertex per landmark found, coloured by digit; none when no landmark was found), and
/// `landmarks.json` (fused and per-camera landmarks of every acquisition, ring frame, metres;
/// null where not found) into the new directory `out`. Each acquisition is in its own ring
/// frame: placing them in one scan is registration's job.
///
/// # Errors
/// [`InspectError::Exists`] when `out` exists, [`InspectError::Leftover`] when an interrupted
/// export left `out.partial`, [`InspectError::BadOut`] for an `--out` that names no new
/// directory or lies inside the session, [`InspectError::NothingToExport`] for a session
/// without acquisitions; session, decode and write errors (after which nothing is left behind).
pub fn export(dir: &Path, out: &Path) -> Result<ExportReport, InspectError> {
    let Some(name) = out.file_name() else {
        return Err(InspectError::BadOut {
            out: out.to_owned(),
            reason: "it names no directory",
        });
    };
    if out.symlink_metadata().is_ok() {
        return Err(InspectError::Exists(out.to_owned()));
    }
    let mut partial_name = name.to_os_string();
    partial_name.push(".partial");
    let partial = out.with_file_name(partial_name);
    if partial.symlink_metadata().is_ok() {
        return Err(InspectError::Leftover(partial));
    }
    let session = Session::open(dir)?;
    let inside = dir
        .canonicalize()
        .ok()
        .zip(nearest_existing(out))
        .is_some_and(|(d, o)| o.starts_with(d));
    if inside {
        return Err(InspectError::BadOut {
            out: out.to_owned(),
            reason: "it lies inside the session, which an export never writes into",
        });
    }
    if session.manifest.acquisitions.is_empty() {
        return Err(InspectError::NothingToExport(dir.to_owned()));
    }
    fs::create_dir_all(&partial).map_err(io_err(&partial, "creating the export directory"))?;
    let written = write_export(&session, &partial).and_then(|report| {
        match limbrig_geometry::fsio::rename_dir_new(&partial, out) {
            Ok(()) => Ok(report),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                Err(InspectError::Exists(out.to_owned()))
            }
            Err(e) => Err(io_err(out, "renaming the finished export into place")(e)),
        }
    });
    match written {
        Ok((files, points)) => Ok(ExportReport {
            dir: out.to_owned(),
            files,
            points,
        }),
        Err(e) => {
            // Ours alone (it did not exist before), so removing it loses nothing.
            let _ = fs::remove_dir_all(&partial);
            Err(e)
        }
    }
}

/// The nearest ancestor of `p` (itself included) that exists, canonicalised; relative paths
/// start from the working directory.
fn nearest_existing(p: &Path) -> Option<PathBuf> {
    let absolute = if p.is_absolute() {
        p.to_owned()
    } else {
        std::env::current_dir().ok()?.join(p)
    };
    absolute
        .ancestors()
        .find(|a| a.exists())
        .and_then(|a| a.canonicalize().ok())
}

/// Write the export's files into `partial`; returns their names and the points written.
fn write_export(session: &Session, partial: &Path) -> Result<(Vec<String>, usize), InspectError> {
    let mut files = Vec::new();
    let mut points = 0;
    let mut landmarks = Vec::new();
    for entry in &session.manifest.acquisitions {
        let a = session.acquisition(entry)?;
        let seq = a.id.seq;
        let decoded = a
            .cloud
            .decode()
            .map_err(|source| InspectError::Cloud { seq, source })?;
        let n = decoded.positions.len();
        let shape = |source| InspectError::Attributes { seq, source };
        let mut cloud = PointCloud::new(decoded.positions.iter().map(|p| Vec3::from(*p)).collect());
        if let Some(normals) = decoded.normals {
            cloud = cloud
                .with_normals(normals.into_iter().map(Vec3::from).collect())
                .map_err(shape)?;
        }
        if let Some(colours) = decoded.colours {
            cloud = cloud.with_colors(colours).map_err(shape)?;
        }
        let name = format!("acq-{seq:04}.ply");
        write_ply_cloud(partial.join(&name), &cloud, PlyFormat::BinaryLittleEndian)?;
        files.push(name);
        points += n;
        let markers = landmark_markers(&a.fused_landmarks);
        if !cloud.is_empty() {
            let picture = preview::render(
                &preview::Scene {
                    points: cloud.positions(),
                    colours: cloud.colors(),
                    normals: cloud.normals(),
                    markers: &markers,
                },
                preview::DEFAULT_TILE,
            )?;
            let name = format!("acq-{seq:04}.png");
            preview::write_png(&partial.join(&name), &picture)?;
            files.push(name);
        }
        if !markers.is_empty() {
            let name = format!("acq-{seq:04}-landmarks.ply");
            write_ply_cloud(
                partial.join(&name),
                &landmark_cloud(&a.fused_landmarks).map_err(shape)?,
                PlyFormat::Ascii,
            )?;
            files.push(name);
        }
        landmarks.push(serde_json::json!({
            "seq": seq,
            "frame": "ring",
            "fused": landmarks_json(&a.fused_landmarks),
            "cameras": a.cameras.iter().map(|c| serde_json::json!({
                "slot": c.slot,
                "serial": c.serial,
                "landmarks": landmarks_json(&c.landmarks),
            })).collect::<Vec<_>>(),
        }));
    }
    let json = serde_json::json!({
        "session": session.manifest.session,
        "side": session.manifest.side,
        "acquisitions": landmarks,
    });
    let path = partial.join("landmarks.json");
    let text = serde_json::to_vec_pretty(&json).map_err(|e| InspectError::Io {
        path: path.clone(),
        action: "encoding",
        source: std::io::Error::other(e),
    })?;
    limbrig_geometry::fsio::write_atomic(&path, &text).map_err(io_err(&path, "writing"))?;
    files.push("landmarks.json".into());
    limbrig_geometry::fsio::sync_dir(partial).map_err(io_err(partial, "syncing"))?;
    Ok((files, points))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::SessionWriter;

    fn session(root: &Path, files: &[&[u8]]) -> PathBuf {
        let mut w = SessionWriter::create(
            &root.join("session"),
            "ef56",
            "right",
            serde_json::Value::Null,
        )
        .expect("create");
        for (k, f) in files.iter().enumerate() {
            w.store(k as u32 + 1, f, serde_json::Value::Null)
                .expect("store");
        }
        w.finish().expect("finish")
    }

    fn listing(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .expect("list")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn exports_that_cannot_be_made_are_refused_before_writing() {
        let root = tempfile::tempdir().expect("tempdir");
        let empty = session(root.path(), &[]);
        let before = listing(root.path());
        let e = export(&empty, &root.path().join("out")).expect_err("empty");
        assert!(matches!(e, InspectError::NothingToExport(_)), "{e}");
        let e = export(&empty, &empty.join("sub")).expect_err("inside");
        assert!(e.to_string().contains("inside the session"), "{e}");
        let e = export(&empty, &empty.join("new").join("deeper")).expect_err("inside");
        assert!(matches!(e, InspectError::BadOut { .. }), "{e}");
        let e = export(&empty, &root.path().join("x").join("..")).expect_err("no name");
        assert!(e.to_string().contains("names no directory"), "{e}");
        fs::create_dir(root.path().join("taken")).expect("mkdir");
        let e = export(&empty, &root.path().join("taken")).expect_err("exists");
        assert!(matches!(e, InspectError::Exists(_)), "{e}");
        fs::create_dir(root.path().join("left.partial")).expect("mkdir");
        let e = export(&empty, &root.path().join("left")).expect_err("leftover");
        assert!(
            e.to_string().contains("interrupted export; delete it"),
            "{e}"
        );
        let mut after = listing(root.path());
        after.retain(|n| n != "taken" && n != "left.partial");
        assert_eq!(after, before, "nothing written");
        assert_eq!(listing(&empty), vec!["manifest.json".to_owned()]);
    }

    #[test]
    fn a_failed_export_leaves_nothing_behind_and_can_be_run_again() {
        let root = tempfile::tempdir().expect("tempdir");
        let bad = session(root.path(), &[b"not a frame"]);
        let out = root.path().join("out");
        let e = export(&bad, &out).expect_err("undecodable");
        assert!(e.to_string().contains("not a readable acquisition"), "{e}");
        assert!(!out.exists());
        assert!(!root.path().join("out.partial").exists(), "cleaned up");
        // The same call fails the same way, not on a leftover.
        let again = export(&bad, &out).expect_err("undecodable");
        assert!(matches!(again, InspectError::Session(_)), "{again}");
        let e = summarise(&bad).expect_err("show decodes too");
        assert!(e.to_string().contains("acq-0001.lbr"), "{e}");
    }

    #[test]
    fn warnings_have_names_and_unknown_codes_stay_readable() {
        assert_eq!(warning_name(QualityWarning::LOW_COVERAGE), "low coverage");
        assert_eq!(warning_name(QualityWarning(99)), "warning 99");
    }
}
