//! `limbrig register SESSION --out DIR`: read a stored session through [`Session::acquisition`]
//! (never writing into it), register its acquisitions ([`limbrig_register`]) and write the scan
//! directory ([`limbrig_register::scandir`]).

use std::path::{Path, PathBuf};

use glam::{DVec3, Vec3};
use limbrig_geometry::PointCloud;
use limbrig_geometry::keypoints::{ARM_START, ELBOW, HAND_LANDMARK_COUNT};
use limbrig_register::scandir::{ScanDir, Side};
use limbrig_register::{AcquisitionInput, RegisterOptions, Registration};

use crate::preview::digit_colour;
use crate::session::{Session, SessionError};

/// Errors of the register command.
#[derive(Debug, thiserror::Error)]
pub enum RegisterCmdError {
    /// The session could not be read.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// A cloud could not be decoded.
    #[error("acquisition {seq}: its cloud does not decode: {reason}")]
    Cloud {
        /// Its sequence number.
        seq: u32,
        /// Why.
        reason: String,
    },
    /// The manifest's side is not left or right.
    #[error("the session's manifest gives the arm side {0:?}; expected left or right")]
    Side(String),
    /// A `--keypoint` is malformed.
    #[error(
        "--keypoint {given:?}: {reason}; write NAME=X,Y,Z with NAME one of the 23 keypoint names \
         (e.g. elbow, arm_start, wrist, index_tip) and X,Y,Z in metres in the scan frame"
    )]
    Override {
        /// What was given.
        given: String,
        /// What is wrong.
        reason: String,
    },
    /// The output lies inside the session.
    #[error(
        "{0} lies inside the session; registration never writes into a session (choose --out elsewhere)"
    )]
    InsideSession(PathBuf),
    /// Registration failed.
    #[error(transparent)]
    Register(#[from] limbrig_register::RegisterError),
    /// Writing the scan directory failed.
    #[error(transparent)]
    Write(#[from] limbrig_register::scandir::ScanDirError),
}

/// Parse `NAME=X,Y,Z` (metres, scan frame).
///
/// # Errors
/// [`RegisterCmdError::Override`].
pub fn parse_override(s: &str) -> Result<(usize, DVec3), RegisterCmdError> {
    let bad = |reason: &str| RegisterCmdError::Override {
        given: s.to_owned(),
        reason: reason.to_owned(),
    };
    let (name, xyz) = s.split_once('=').ok_or_else(|| bad("no '='"))?;
    let index = limbrig_register::scandir::Keypoints::index_of(name.trim())
        .ok_or_else(|| bad("unknown keypoint name"))?;
    let v: Vec<f64> = xyz
        .split(',')
        .map(|c| c.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad("the coordinates are not numbers"))?;
    if v.len() != 3 || !v.iter().all(|c| c.is_finite()) {
        return Err(bad("three finite coordinates are needed"));
    }
    if v.iter().any(|c| c.abs() > 10.0) {
        return Err(bad(
            "a coordinate is over 10 m away: give metres, not millimetres",
        ));
    }
    Ok((index, DVec3::new(v[0], v[1], v[2])))
}

/// The session's acquisitions as registration takes them.
///
/// # Errors
/// [`RegisterCmdError::Session`], [`RegisterCmdError::Cloud`].
pub fn inputs(session: &Session) -> Result<Vec<AcquisitionInput>, RegisterCmdError> {
    session
        .manifest
        .acquisitions
        .iter()
        .map(|entry| input_of(session, entry))
        .collect()
}

/// An acquisition the registration left out because its file is missing, damaged or does not
/// decode.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Skipped {
    /// Its sequence number.
    pub seq: u32,
    /// Its file in the session.
    pub file: String,
    /// What is wrong with it.
    pub reason: String,
}

impl Skipped {
    /// The warning line.
    #[must_use]
    pub fn warning(&self) -> String {
        format!(
            "acquisition {} ({}) left out: {}; the scan is made of the others",
            self.seq, self.file, self.reason
        )
    }
}

/// The acquisitions of a leniently opened session ([`Session::open_lenient`]) that decode, and
/// those that do not, with why.
#[must_use]
pub fn inputs_lenient(session: &Session) -> (Vec<AcquisitionInput>, Vec<Skipped>) {
    let mut good = Vec::new();
    let mut bad = Vec::new();
    for entry in &session.manifest.acquisitions {
        match input_of(session, entry) {
            Ok(a) => good.push(a),
            Err(e) => bad.push(Skipped {
                seq: entry.seq,
                file: entry.file.clone(),
                reason: error_chain(&e),
            }),
        }
    }
    (good, bad)
}

/// The error's text with its causes.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let t = c.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        cause = c.source();
    }
    s
}

fn input_of(
    session: &Session,
    entry: &crate::session::AcquisitionEntry,
) -> Result<AcquisitionInput, RegisterCmdError> {
    let a = session.acquisition(entry)?;
    let seq = a.id.seq;
    let bad = |reason: String| RegisterCmdError::Cloud { seq, reason };
    let d = a.cloud.decode().map_err(|e| bad(e.to_string()))?;
    let mut cloud = PointCloud::new(d.positions.iter().map(|p| Vec3::from(*p)).collect());
    if let Some(n) = d.normals {
        cloud = cloud
            .with_normals(n.into_iter().map(Vec3::from).collect())
            .map_err(|e| bad(e.to_string()))?;
    }
    if let Some(c) = d.colours {
        cloud = cloud.with_colors(c).map_err(|e| bad(e.to_string()))?;
    }
    let landmarks: [Option<Vec3>; HAND_LANDMARK_COUNT] = std::array::from_fn(|i| {
        let l = &a.fused_landmarks.points[i];
        l.is_found().then(|| Vec3::new(l.x, l.y, l.z))
    });
    let views = a
        .cameras
        .iter()
        .map(|c| limbrig_register::CameraView {
            eye: colour_eye_in_ring(c),
            landmarks: std::array::from_fn(|i| {
                let l = &c.landmarks.points[i];
                l.is_found().then(|| Vec3::new(l.x, l.y, l.z))
            }),
        })
        .collect();
    Ok(AcquisitionInput {
        seq,
        file: entry.file.clone(),
        cloud,
        landmarks,
        views,
    })
}

/// The colour camera's centre in the ring frame (its landmarks were found in the colour image):
/// `ring_from_depth * depth_from_colour * 0`.
fn colour_eye_in_ring(c: &limbrig_protocol::acquisition::CameraFrameMeta) -> Vec3 {
    let rot = |p: &limbrig_protocol::calibration::Pose| {
        let [w, x, y, z] = p.rotation_wxyz;
        glam::DQuat::from_xyzw(x, y, z, w).normalize()
    };
    let cd = &c.colour_from_depth;
    let eye_depth = -(rot(cd).inverse() * glam::DVec3::from(cd.translation_m));
    let rd = &c.ring_from_depth;
    (rot(rd) * eye_depth + glam::DVec3::from(rd.translation_m)).as_vec3()
}

/// The session's arm side.
///
/// # Errors
/// [`RegisterCmdError::Side`].
pub fn side(session: &Session) -> Result<Side, RegisterCmdError> {
    Side::parse(&session.manifest.side)
        .map_err(|_| RegisterCmdError::Side(session.manifest.side.clone()))
}

/// Markers for the scan's picture: hand landmarks by digit, elbow and arm start in white.
#[must_use]
pub fn keypoint_markers(r: &Registration) -> Vec<(Vec3, [u8; 3])> {
    r.keypoints
        .0
        .iter()
        .enumerate()
        .filter_map(|(i, k)| {
            let c = if i == ELBOW || i == ARM_START {
                [255, 255, 255]
            } else {
                digit_colour(i)
            };
            Some((k.point()?.as_vec3(), c))
        })
        .collect()
}

/// Register the session at `session_dir` and write the scan directory `out` (new). An
/// acquisition whose file is missing, damaged or undecodable is left out with a warning (first in
/// `warnings`, and under `skipped` in registration.json); the rest are registered.
///
/// # Errors
/// [`RegisterCmdError`].
pub fn register_session(
    session_dir: &Path,
    out: &Path,
    opts: &RegisterOptions,
) -> Result<(Registration, ScanDir), RegisterCmdError> {
    if let (Ok(s), Some(parent)) = (session_dir.canonicalize(), out.parent()) {
        let parent = if parent.as_os_str().is_empty() {
            Path::new(".")
        } else {
            parent
        };
        if let Ok(p) = parent.canonicalize()
            && p.starts_with(&s)
        {
            return Err(RegisterCmdError::InsideSession(out.to_owned()));
        }
    }
    let (session, damaged) = Session::open_lenient(session_dir)?;
    let side = side(&session)?;
    let (inputs, mut skipped) = inputs_lenient(&session);
    skipped.extend(damaged.into_iter().map(|(entry, e)| Skipped {
        seq: entry.seq,
        file: entry.file,
        reason: error_chain(&e),
    }));
    skipped.sort_by_key(|s| s.seq);
    let opts = limbrig_register::RegisterOptions {
        side: Some(side),
        ..opts.clone()
    };
    let mut reg = limbrig_register::register(&inputs, &opts)?;
    for s in skipped.iter().rev() {
        reg.warnings.insert(0, s.warning());
    }
    let mut dir = reg.scan_dir(&session.manifest.session, side);
    if let Some(o) = dir.registration.as_object_mut() {
        o.insert("skipped".into(), serde_json::json!(skipped));
    }
    dir.write(out, &keypoint_markers(&reg))?;
    Ok((reg, dir))
}

/// A human summary of a registration.
#[must_use]
pub fn summary_text(r: &Registration) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    for a in &r.acquisitions {
        let seed = match a.seed {
            limbrig_register::Seed::Reference => "reference".to_owned(),
            limbrig_register::Seed::Pair { from, fit } => format!(
                "{} from {}",
                match fit.seed {
                    limbrig_register::coarse::SeedKind::Landmarks { .. } => "landmarks",
                    limbrig_register::coarse::SeedKind::Geometry { .. } => "geometry",
                },
                r.acquisitions.get(from).map_or(0, |x| x.seq)
            ),
        };
        let _ = writeln!(
            s,
            "acquisition {}: seeded by {seed}; overlap residual {:.3} mm; hand {}; {} of {} points merged",
            a.seq,
            a.overlap_residual * 1e3,
            match a.hand {
                limbrig_register::HandStatus::Registered => "registered",
                limbrig_register::HandStatus::LeftOut => "left out (it moved)",
                limbrig_register::HandStatus::NoHand => "not checked",
            },
            a.points.1,
            a.points.0
        );
    }
    let found = r
        .keypoints
        .0
        .iter()
        .filter(|k| k.position.is_some())
        .count();
    let _ = writeln!(
        s,
        "scan: {} points; keypoints: {found} of 23 found",
        r.scan.len()
    );
    for w in &r.warnings {
        let _ = writeln!(s, "warning: {w}");
    }
    s
}
