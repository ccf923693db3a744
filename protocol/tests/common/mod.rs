//! Shared test helpers: a realistic arm-like acquisition and one sample of every message.
#![allow(dead_code, clippy::unwrap_used)]

pub mod arm;

use limbrig_protocol::Message;
use limbrig_protocol::acquisition::{
    Acquisition, CameraFrameMeta, HandLandmarks, Landmark, PixelLandmark, QualitySummary,
    QualityWarning, Thumbnail,
};
use limbrig_protocol::calibration::{
    CalibrationCheck, CalibrationCheckResult, CalibrationData, CalibrationGet,
    CalibrationPlacement, CalibrationPrompt, CalibrationResult, CalibrationRun, CalibrationSet,
    CalibrationSummary, CameraResidual, DistortionModel, PairSeam, PlacementQuality, Pose,
    RingCalibration, SeamResidual, StreamIntrinsics, ViewQuality,
};
use limbrig_protocol::capture::{ButtonPressed, CaptureTrigger, TriggerSource};
use limbrig_protocol::control::{Ack, ErrorCode, ErrorMessage, Ping, Pong};
use limbrig_protocol::points::{CompactCloud, DEFAULT_STEP_UM};
use limbrig_protocol::session::{
    AcquisitionId, AcquisitionSummary, ArmSide, ListUnacknowledged, Resend, SessionEnd,
    SessionEnded, SessionId, SessionStart, SessionStarted, UnacknowledgedList,
};
use limbrig_protocol::status::{
    ButtonState, CameraStatus, Fault, FaultCode, Status, StatusRequest, UsbLinkSpeed,
};

pub const SESSION: SessionId = SessionId(0x0123_4567_89ab_cdef_fedc_ba98_7654_3210);

pub fn depth_intrinsics() -> StreamIntrinsics {
    StreamIntrinsics {
        width: 1280,
        height: 720,
        fx: 896.2,
        fy: 896.2,
        ppx: 641.5,
        ppy: 359.25,
        model: DistortionModel::None,
        coeffs: [0.0; 5],
    }
}

pub fn colour_intrinsics() -> StreamIntrinsics {
    StreamIntrinsics {
        width: 1920,
        height: 1080,
        fx: 1386.0,
        fy: 1385.5,
        ppx: 960.3,
        ppy: 539.8,
        model: DistortionModel::InverseBrownConrady,
        coeffs: [0.1, -0.2, 0.001, -0.002, 0.05],
    }
}

/// Camera `slot`'s pose on a ring of radius 0.3 m, looking inwards.
pub fn ring_from_depth(slot: u8) -> Pose {
    let a = f64::from(slot) * 2.0 * std::f64::consts::PI / 3.0;
    let half = a / 2.0;
    Pose {
        rotation_wxyz: [half.cos(), 0.0, 0.0, half.sin()],
        translation_m: [0.3 * a.cos(), 0.3 * a.sin(), 0.02],
    }
}

/// Landmarks along a hand-like fan; the ones in `missing` are NaN.
pub fn landmarks(offset: f32, missing: &[usize]) -> HandLandmarks {
    let mut l = HandLandmarks::not_found();
    for (i, p) in l.points.iter_mut().enumerate() {
        if missing.contains(&i) {
            continue;
        }
        let f = i as f32;
        *p = Landmark {
            x: 0.01 * (f % 5.0) - 0.02 + offset,
            y: 0.004 * f - 0.04,
            z: 0.36 + 0.003 * f,
            score: 0.5 + 0.02 * f,
        };
    }
    l
}

pub fn camera_meta(slot: u8, points: u32, thumbnail: bool) -> CameraFrameMeta {
    let lm = landmarks(
        0.001 * f32::from(slot),
        &[4, 8][..usize::from(slot % 2) + 1],
    );
    let landmarks_px = std::array::from_fn(|i| {
        if lm.points[i].is_found() {
            PixelLandmark {
                u: 900.0 + 5.0 * i as f32,
                v: 500.0 - 3.0 * i as f32,
                score: 0.8,
            }
        } else {
            PixelLandmark {
                u: f32::NAN,
                v: f32::NAN,
                score: 0.0,
            }
        }
    });
    CameraFrameMeta {
        slot,
        serial: format!("82312207{slot}"),
        depth_frame_number: 1000 + u64::from(slot),
        colour_frame_number: 2000 + u64::from(slot),
        depth_timestamp_us: 5_000_000 + 120 * u64::from(slot),
        colour_timestamp_us: 5_000_400 + 110 * u64::from(slot),
        depth_exposure_us: 8500,
        colour_exposure_us: 10000,
        depth_unit_m: 0.001,
        depth_intrinsics: depth_intrinsics(),
        colour_intrinsics: colour_intrinsics(),
        colour_from_depth: Pose {
            rotation_wxyz: [0.999_999, 0.001, -0.0005, 0.0002],
            translation_m: [0.0148, 0.0001, 0.0003],
        },
        ring_from_depth: ring_from_depth(slot),
        points,
        landmarks_px,
        landmarks: lm,
        thumbnail: thumbnail.then(|| Thumbnail {
            width: 16,
            height: 9,
            rgb: (0..16 * 9 * 3).map(|i| (i * 7 % 251) as u8).collect(),
        }),
    }
}

pub fn acquisition(cloud: CompactCloud, thumbnails: bool) -> Acquisition {
    let n = cloud.count;
    Acquisition {
        id: AcquisitionId {
            session: SESSION,
            seq: 3,
        },
        trigger: TriggerSource::Button,
        monotonic_ns: 5_000_123_456,
        wall_time_unix_us: 1_797_000_000_000_000,
        skew_us: 240,
        calibration_id: "cal-2026-12-01-a".into(),
        cameras: (0..3).map(|s| camera_meta(s, n / 3, thumbnails)).collect(),
        cloud,
        fused_landmarks: landmarks(0.0, &[20]),
        quality: QualitySummary {
            points: n,
            coverage: 0.94,
            landmarks_found: 20,
            cameras_used: 3,
            overlap_rms_m: 0.00031,
            good: true,
            warnings: vec![QualityWarning::HIGH_SKEW],
        },
    }
}

/// A small cloud (for fixtures and quick tests).
pub fn small_cloud() -> CompactCloud {
    CompactCloud::encode(&arm::arm_cloud(6.0e-3, 7), DEFAULT_STEP_UM).unwrap()
}

pub fn calibration() -> RingCalibration {
    RingCalibration {
        calibration_id: "9c1f0e2ab3d4c5e6".into(),
        file_toml: "version = 1\ncalibration_id = \"9c1f0e2ab3d4c5e6\"\n".into(),
        summary: CalibrationSummary {
            created_utc: "2026-12-14T18:00:00Z".into(),
            target: "limbrig-sphere-tree-7".into(),
            placements: 3,
            seam_rms_mm: 0.04,
            cameras: (0..3)
                .map(|s| CameraResidual {
                    slot: s,
                    serial: format!("82312207{s}"),
                    residual_rms_mm: 0.03,
                    spheres_used: 15,
                    placements_used: 3,
                })
                .collect(),
        },
    }
}

pub fn seam() -> SeamResidual {
    SeamResidual {
        rms_mm: 0.045,
        shared_spheres: 9,
        pairs: vec![
            PairSeam {
                a: 0,
                b: 1,
                spheres: 5,
                rms_mm: 0.04,
                worst_sphere_mm: 0.07,
            },
            PairSeam {
                a: 1,
                b: 2,
                spheres: 4,
                rms_mm: 0.05,
                worst_sphere_mm: 0.08,
            },
        ],
    }
}

pub fn placement() -> PlacementQuality {
    PlacementQuality {
        index: 1,
        cameras_used: 2,
        summary: "placement 2: partly usable, 2 of 3 cameras see the target".into(),
        views: (0..3)
            .map(|s| ViewQuality {
                slot: s,
                spheres_found: if s == 2 { 1 } else { 6 },
                spheres_identified: if s == 2 { vec![] } else { vec![0, 1, 2, 4, 5] },
                used: s != 2,
                fit_rms_mm: (s != 2).then_some(0.05),
                surface_rms_mm: (s != 2).then_some(0.21),
                messages: if s == 2 {
                    vec!["camera 2 sees too little".into()]
                } else {
                    vec![]
                },
            })
            .collect(),
    }
}

/// One sample of every message type, in `MessageKind::ALL` order.
pub fn every_message() -> Vec<Message> {
    let id = AcquisitionId {
        session: SESSION,
        seq: 3,
    };
    vec![
        Message::Ping(Ping { nonce: 0xdead_beef }),
        Message::Pong(Pong { nonce: 0xdead_beef }),
        Message::Ack(Ack { id }),
        Message::Error(ErrorMessage {
            code: ErrorCode::NO_SUCH_ACQUISITION,
            message: "acquisition 3 is not in the spool".into(),
            in_reply_to: Some(0x0107),
        }),
        Message::SessionStart(SessionStart {
            session: SESSION,
            arm_side: ArmSide::Right,
            expected_captures: 6,
        }),
        Message::SessionStarted(SessionStarted { session: SESSION }),
        Message::SessionEnd(SessionEnd { session: SESSION }),
        Message::SessionEnded(SessionEnded {
            session: SESSION,
            acquisitions: 6,
            unacknowledged: 1,
        }),
        Message::ListUnacknowledged(ListUnacknowledged {
            session: Some(SESSION),
        }),
        Message::UnacknowledgedList(UnacknowledgedList {
            items: vec![AcquisitionSummary {
                id,
                wall_time_unix_us: 1_797_000_000_000_000,
                points: 151_000,
                encoded_bytes: 1_100_000,
            }],
        }),
        Message::Resend(Resend {
            ids: vec![
                id,
                AcquisitionId {
                    session: SESSION,
                    seq: 4,
                },
            ],
        }),
        Message::CaptureTrigger(CaptureTrigger {
            session: SESSION,
            request_id: 17,
        }),
        Message::ButtonPressed(ButtonPressed {
            session: Some(SESSION),
            monotonic_ns: 5_000_000_000,
            wall_time_unix_us: 1_797_000_000_000_000,
        }),
        Message::Acquisition(acquisition(small_cloud(), true)),
        Message::CalibrationGet(CalibrationGet {}),
        Message::CalibrationData(CalibrationData {
            calibration: Some(calibration()),
            problem: None,
        }),
        Message::CalibrationSet(CalibrationSet {
            calibration: calibration(),
        }),
        Message::CalibrationRun(CalibrationRun {
            target_toml: "name = \"limbrig-sphere-tree-7\"\n".into(),
            placements: 3,
            apply: true,
        }),
        Message::CalibrationResult(CalibrationResult {
            calibration: calibration(),
            seam: Some(seam()),
            placements: vec![placement()],
            applied: true,
        }),
        Message::CalibrationPrompt(CalibrationPrompt {
            placement: 1,
            wanted: 3,
        }),
        Message::CalibrationPlacement(CalibrationPlacement {
            quality: placement(),
        }),
        Message::CalibrationCheck(CalibrationCheck {
            target_toml: "name = \"limbrig-sphere-tree-7\"\n".into(),
            placements: 1,
        }),
        Message::CalibrationCheckResult(CalibrationCheckResult {
            calibration_id: "9c1f0e2ab3d4c5e6".into(),
            seam: Some(seam()),
            threshold_mm: 0.3,
            recalibrate: false,
            verdict: "seam 0.045 mm RMS is within 0.3 mm: the calibration is good".into(),
            placements: vec![placement()],
        }),
        Message::StatusRequest(StatusRequest {}),
        Message::Status(Status {
            uptime_s: 3600,
            cameras: (0..3)
                .map(|s| CameraStatus {
                    slot: s,
                    serial: format!("82312207{s}"),
                    connected: s != 2,
                    usb: if s == 1 {
                        UsbLinkSpeed::Usb2
                    } else {
                        UsbLinkSpeed::Usb3Gen1
                    },
                    streaming: s == 0,
                    temperature_c: (s == 0).then_some(41.5),
                })
                .collect(),
            spool_depth: 2,
            spool_bytes: 2_300_000,
            button: ButtonState::Released,
            session: Some(SESSION),
            faults: vec![Fault {
                code: FaultCode::CAMERA_MISSING,
                camera_slot: Some(2),
                message: "camera 2 is not on USB; check its cable".into(),
            }],
        }),
    ]
}
