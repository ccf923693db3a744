//! Conversion of a processed frameset into the protocol's `Acquisition` message (the boundary
//! between the daemon's domain types and the wire types).

use limbrig_calibration::{DistortionModel, Intrinsics};
use limbrig_geometry::RigidTransform;
use limbrig_protocol::acquisition::{
    Acquisition, CameraFrameMeta, HAND_LANDMARKS, HandLandmarks, Landmark as WireLandmark,
    PixelLandmark, QualitySummary, QualityWarning,
};
use limbrig_protocol::calibration::{self as wcal, Pose, StreamIntrinsics};
use limbrig_protocol::capture::TriggerSource as WireTrigger;
use limbrig_protocol::points::{CloudPoints, CompactCloud, DEFAULT_STEP_UM};
use limbrig_protocol::session::{AcquisitionId, SessionId};
use limbrig_protocol::{Message, encode_message};

use crate::capture::Frameset;
use crate::feedback::Verdict;
use crate::landmark::{Landmark, Landmarks};
use crate::process::{CameraModel, Processed};
use crate::spool::EntryId;
use crate::trigger::TriggerSource;

/// Errors building the message.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    /// The cloud could not be encoded.
    #[error("encoding the cloud: {0}")]
    Cloud(#[from] limbrig_protocol::points::CloudError),
    /// The message could not be encoded.
    #[error("encoding the acquisition: {0}")]
    Message(#[from] limbrig_protocol::MessageError),
}

/// Wire intrinsics.
#[must_use]
pub fn intrinsics(k: &Intrinsics) -> StreamIntrinsics {
    StreamIntrinsics {
        width: k.width,
        height: k.height,
        fx: k.fx,
        fy: k.fy,
        ppx: k.ppx,
        ppy: k.ppy,
        model: match k.model {
            DistortionModel::None => wcal::DistortionModel::None,
            DistortionModel::BrownConrady => wcal::DistortionModel::BrownConrady,
            DistortionModel::InverseBrownConrady => wcal::DistortionModel::InverseBrownConrady,
        },
        coeffs: k.coeffs,
    }
}

/// Wire pose.
#[must_use]
pub fn pose(t: &RigidTransform) -> Pose {
    let q = t.rotation();
    Pose {
        rotation_wxyz: [q.w, q.x, q.y, q.z],
        translation_m: t.translation().to_array(),
    }
}

fn landmark(l: &Landmark) -> WireLandmark {
    WireLandmark {
        x: l.position[0],
        y: l.position[1],
        z: l.position[2],
        score: if l.score.is_finite() { l.score } else { 0.0 },
    }
}

fn hand(ls: &[Landmark; HAND_LANDMARKS]) -> HandLandmarks {
    HandLandmarks {
        points: std::array::from_fn(|i| landmark(&ls[i])),
    }
}

/// Everything that goes into one acquisition message.
#[derive(Debug)]
pub struct AcquisitionParts<'a> {
    /// Its spool id.
    pub id: EntryId,
    /// Trigger source.
    pub trigger: TriggerSource,
    /// Monotonic time of the trigger, nanoseconds.
    pub monotonic_ns: u64,
    /// Wall-clock time of the trigger.
    pub wall_time_unix_us: i64,
    /// Calibration id.
    pub calibration_id: &'a str,
    /// The cameras.
    pub cameras: &'a [CameraModel],
    /// The frameset.
    pub frameset: &'a Frameset,
    /// The processed cloud.
    pub processed: &'a Processed,
    /// Landmarks.
    pub landmarks: &'a Landmarks,
    /// Verdict.
    pub verdict: &'a Verdict,
}

/// Build the protocol message.
///
/// # Errors
/// [`WireError`].
pub fn acquisition(parts: &AcquisitionParts<'_>) -> Result<Acquisition, WireError> {
    let cloud = &parts.processed.cloud;
    let points = CloudPoints {
        positions: cloud.positions().iter().map(|p| p.to_array()).collect(),
        normals: cloud
            .normals()
            .map(|n| n.iter().map(|v| v.to_array()).collect()),
        colours: cloud.colors().map(<[[u8; 3]]>::to_vec),
    };
    let compact = CompactCloud::encode(&points, DEFAULT_STEP_UM)?;
    let cameras = parts
        .frameset
        .frames
        .iter()
        .filter_map(|f| {
            let (slot, cam) = parts
                .cameras
                .iter()
                .enumerate()
                .find(|(_, c)| c.serial == f.serial)?;
            let seen = parts
                .landmarks
                .per_camera
                .iter()
                .find(|c| c.serial == f.serial);
            let lm = seen.map_or_else(HandLandmarks::not_found, |c| hand(&c.landmarks));
            Some(CameraFrameMeta {
                slot: slot as u8,
                serial: f.serial.clone(),
                depth_frame_number: f.depth_frame_number,
                colour_frame_number: f.color_frame_number,
                depth_timestamp_us: f.depth_timestamp_us,
                colour_timestamp_us: f.color_timestamp_us,
                depth_exposure_us: f.exposure_us.unwrap_or(0),
                colour_exposure_us: 0,
                depth_unit_m: f.depth.depth_units(),
                depth_intrinsics: intrinsics(&cam.depth),
                colour_intrinsics: intrinsics(&cam.color),
                colour_from_depth: pose(&cam.depth_from_color.inverse()),
                ring_from_depth: pose(&cam.ring_from_depth),
                points: parts
                    .processed
                    .points_per_camera
                    .iter()
                    .find(|(s, _)| *s == f.serial)
                    .map_or(0, |(_, n)| *n as u32),
                landmarks_px: std::array::from_fn(|i| match seen.map(|c| c.pixels[i]) {
                    Some(p) if p.is_found() => PixelLandmark {
                        u: p.u,
                        v: p.v,
                        score: p.score,
                    },
                    _ => PixelLandmark {
                        u: f32::NAN,
                        v: f32::NAN,
                        score: 0.0,
                    },
                }),
                landmarks: lm,
                thumbnail: None,
            })
        })
        .collect();
    let v = parts.verdict;
    let mut warnings = Vec::new();
    if v.points < 5_000 {
        warnings.push(QualityWarning::FEW_POINTS);
    }
    if !parts.frameset.within_bound {
        warnings.push(QualityWarning::HIGH_SKEW);
    }
    if v.cameras_used < v.cameras_expected {
        warnings.push(QualityWarning::CAMERA_MISSING);
    }
    if parts.landmarks.found() == 0 {
        warnings.push(QualityWarning::HAND_NOT_FOUND);
    }
    if !v.good && v.reasons.iter().any(|r| r.contains("coverage")) {
        warnings.push(QualityWarning::LOW_COVERAGE);
    }
    Ok(Acquisition {
        id: AcquisitionId {
            session: SessionId(parts.id.session),
            seq: parts.id.seq,
        },
        trigger: match parts.trigger {
            TriggerSource::Host => WireTrigger::Host { request_id: 0 },
            _ => WireTrigger::Button,
        },
        monotonic_ns: parts.monotonic_ns,
        wall_time_unix_us: parts.wall_time_unix_us,
        skew_us: u32::try_from(parts.frameset.skew_us).unwrap_or(u32::MAX),
        calibration_id: parts.calibration_id.to_owned(),
        cameras,
        cloud: compact,
        fused_landmarks: hand(&parts.landmarks.fused),
        quality: QualitySummary {
            points: v.points as u32,
            coverage: v.coverage,
            landmarks_found: parts.landmarks.found() as u8,
            cameras_used: v.cameras_used as u8,
            overlap_rms_m: f32::NAN,
            good: v.good,
            warnings,
        },
    })
}

/// Encode the acquisition as a complete protocol frame.
///
/// # Errors
/// [`WireError`].
pub fn encode(parts: &AcquisitionParts<'_>) -> Result<Vec<u8>, WireError> {
    Ok(encode_message(&Message::Acquisition(acquisition(parts)?))?)
}
