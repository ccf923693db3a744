//! Property tests: every message type survives encode -> frame -> decode bit for bit, in any
//! chunking; the compact cloud is lossless on the quantised grid and within its stated error.

mod common;

use limbrig_protocol::acquisition::{
    Acquisition, CameraFrameMeta, HAND_LANDMARKS, HandLandmarks, Landmark, PixelLandmark,
    QualitySummary, QualityWarning, Thumbnail,
};
use limbrig_protocol::calibration::{
    CalibrationCheck, CalibrationCheckResult, CalibrationData, CalibrationGet,
    CalibrationPlacement, CalibrationPrompt, CalibrationResult, CalibrationRun, CalibrationSet,
    CalibrationSummary, CameraResidual, DistortionModel, PairSeam, PlacementQuality, Pose,
    RingCalibration, SeamResidual, StreamIntrinsics, ViewQuality,
};
use limbrig_protocol::capture::{ButtonPressed, CaptureTrigger, TriggerSource};
use limbrig_protocol::control::{Ack, ErrorCode, ErrorMessage, Ping, Pong};
use limbrig_protocol::handshake::{
    CameraIdentity, DeviceIdentity, DeviceWelcome, HandshakeReply, HostHello, HostIdentity,
    decode_hello, decode_reply, encode_hello, encode_reply,
};
use limbrig_protocol::message::{MessageDecoder, decode_messages};
use limbrig_protocol::points::{
    CloudPoints, CompactCloud, MAX_NORMAL_ERROR_DEG, max_axis_error_m, oct_decode,
};
use limbrig_protocol::session::{
    AcquisitionId, AcquisitionSummary, ArmSide, ListUnacknowledged, Resend, SessionEnd,
    SessionEnded, SessionId, SessionStart, SessionStarted, UnacknowledgedList,
};
use limbrig_protocol::status::{
    ButtonState, CameraStatus, Fault, FaultCode, Status, StatusRequest, UsbLinkSpeed,
};
use limbrig_protocol::{Message, PROTOCOL_VERSION, encode_message};
use proptest::collection::vec;
use proptest::option;
use proptest::prelude::*;

fn text() -> impl Strategy<Value = String> {
    ".{0,12}"
}

/// Any f32 including NaN, infinities and subnormals (bit patterns must survive).
fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        any::<f32>(),
        Just(f32::NAN),
        Just(-0.0f32),
        any::<u32>().prop_map(f32::from_bits)
    ]
}

fn session_id() -> impl Strategy<Value = SessionId> {
    any::<u128>().prop_map(SessionId)
}

fn acq_id() -> impl Strategy<Value = AcquisitionId> {
    (session_id(), any::<u32>()).prop_map(|(session, seq)| AcquisitionId { session, seq })
}

fn intrinsics() -> impl Strategy<Value = StreamIntrinsics> {
    (
        any::<(u32, u32, f64, f64, f64, f64)>(),
        prop_oneof![
            Just(DistortionModel::None),
            Just(DistortionModel::BrownConrady),
            Just(DistortionModel::InverseBrownConrady)
        ],
        any::<[f64; 5]>(),
    )
        .prop_map(
            |((width, height, fx, fy, ppx, ppy), model, coeffs)| StreamIntrinsics {
                width,
                height,
                fx,
                fy,
                ppx,
                ppy,
                model,
                coeffs,
            },
        )
}

fn pose() -> impl Strategy<Value = Pose> {
    any::<([f64; 4], [f64; 3])>().prop_map(|(rotation_wxyz, translation_m)| Pose {
        rotation_wxyz,
        translation_m,
    })
}

fn landmarks() -> impl Strategy<Value = HandLandmarks> {
    vec((float(), float(), float(), float()), HAND_LANDMARKS).prop_map(|v| HandLandmarks {
        points: std::array::from_fn(|i| {
            let (x, y, z, score) = v[i];
            Landmark { x, y, z, score }
        }),
    })
}

fn pixel_landmarks() -> impl Strategy<Value = [PixelLandmark; HAND_LANDMARKS]> {
    vec((float(), float(), float()), HAND_LANDMARKS).prop_map(|v| {
        std::array::from_fn(|i| PixelLandmark {
            u: v[i].0,
            v: v[i].1,
            score: v[i].2,
        })
    })
}

fn thumbnail() -> impl Strategy<Value = Thumbnail> {
    (1u16..12, 1u16..12).prop_flat_map(|(w, h)| {
        vec(any::<u8>(), usize::from(w) * usize::from(h) * 3).prop_map(move |rgb| Thumbnail {
            width: w,
            height: h,
            rgb,
        })
    })
}

fn camera_meta() -> impl Strategy<Value = CameraFrameMeta> {
    (
        (
            any::<u8>(),
            text(),
            any::<(u64, u64, u64, u64, u32, u32)>(),
            float(),
        ),
        (intrinsics(), intrinsics(), pose(), pose()),
        (
            any::<u32>(),
            pixel_landmarks(),
            landmarks(),
            option::of(thumbnail()),
        ),
    )
        .prop_map(
            |((slot, serial, n, depth_unit_m), (di, ci, cfd, rfd), (points, px, lm, th))| {
                CameraFrameMeta {
                    slot,
                    serial,
                    depth_frame_number: n.0,
                    colour_frame_number: n.1,
                    depth_timestamp_us: n.2,
                    colour_timestamp_us: n.3,
                    depth_exposure_us: n.4,
                    colour_exposure_us: n.5,
                    depth_unit_m,
                    depth_intrinsics: di,
                    colour_intrinsics: ci,
                    colour_from_depth: cfd,
                    ring_from_depth: rfd,
                    points,
                    landmarks_px: px,
                    landmarks: lm,
                    thumbnail: th,
                }
            },
        )
}

/// A random valid cloud: random points in a 0.5 m box at a random step.
fn cloud_points(max: usize) -> impl Strategy<Value = CloudPoints> {
    (0..max, any::<bool>(), any::<bool>()).prop_flat_map(|(n, with_normals, with_colours)| {
        (
            vec([-0.25f32..0.25, -0.25f32..0.25, 0.1f32..0.6], n),
            vec([-1f32..1.0, -1f32..1.0, -1f32..1.0], n),
            vec(any::<[u8; 3]>(), n),
        )
            .prop_map(move |(positions, mut normals, colours)| {
                for v in &mut normals {
                    if v.iter().all(|c| c.abs() < 1e-3) {
                        *v = [0.0, 0.0, 1.0];
                    }
                }
                CloudPoints {
                    positions,
                    normals: with_normals.then_some(normals),
                    colours: with_colours.then_some(colours),
                }
            })
    })
}

fn compact_cloud() -> impl Strategy<Value = CompactCloud> {
    (cloud_points(64), 1u16..=100)
        .prop_map(|(p, step)| CompactCloud::encode(&p, step).expect("valid random cloud"))
}

fn quality() -> impl Strategy<Value = QualitySummary> {
    (
        any::<(u32, u8, u8, bool)>(),
        float(),
        float(),
        vec(any::<u16>().prop_map(QualityWarning), 0..4),
    )
        .prop_map(
            |((points, landmarks_found, cameras_used, good), coverage, overlap, warnings)| {
                QualitySummary {
                    points,
                    coverage,
                    landmarks_found,
                    cameras_used,
                    overlap_rms_m: overlap,
                    good,
                    warnings,
                }
            },
        )
}

fn trigger() -> impl Strategy<Value = TriggerSource> {
    prop_oneof![
        any::<u32>().prop_map(|request_id| TriggerSource::Host { request_id }),
        Just(TriggerSource::Button)
    ]
}

fn acquisition() -> impl Strategy<Value = Acquisition> {
    (
        (acq_id(), trigger(), any::<(u64, i64, u32)>(), text()),
        vec(camera_meta(), 0..4),
        compact_cloud(),
        landmarks(),
        quality(),
    )
        .prop_map(
            |((id, trigger, (mono, wall, skew), cal), cameras, cloud, fused, quality)| {
                Acquisition {
                    id,
                    trigger,
                    monotonic_ns: mono,
                    wall_time_unix_us: wall,
                    skew_us: skew,
                    calibration_id: cal,
                    cameras,
                    cloud,
                    fused_landmarks: fused,
                    quality,
                }
            },
        )
}

fn seam() -> impl Strategy<Value = SeamResidual> {
    (
        float(),
        any::<u16>(),
        vec(
            (any::<(u8, u8, u16)>(), float(), float()).prop_map(
                |((a, b, spheres), rms_mm, worst_sphere_mm)| PairSeam {
                    a,
                    b,
                    spheres,
                    rms_mm,
                    worst_sphere_mm,
                },
            ),
            0..4,
        ),
    )
        .prop_map(|(rms_mm, shared_spheres, pairs)| SeamResidual {
            rms_mm,
            shared_spheres,
            pairs,
        })
}

fn placement() -> impl Strategy<Value = PlacementQuality> {
    let view = (
        any::<(u8, u16, bool)>(),
        vec(any::<u8>(), 0..8),
        option::of(float()),
        option::of(float()),
        vec(text(), 0..3),
    )
        .prop_map(
            |(
                (slot, spheres_found, used),
                spheres_identified,
                fit_rms_mm,
                surface_rms_mm,
                messages,
            )| {
                ViewQuality {
                    slot,
                    spheres_found,
                    spheres_identified,
                    used,
                    fit_rms_mm,
                    surface_rms_mm,
                    messages,
                }
            },
        );
    (any::<(u16, u8)>(), text(), vec(view, 0..4)).prop_map(
        |((index, cameras_used), summary, views)| PlacementQuality {
            index,
            cameras_used,
            summary,
            views,
        },
    )
}

fn ring_calibration() -> impl Strategy<Value = RingCalibration> {
    let camera = (text(), any::<(u8, u16, u16)>(), float()).prop_map(
        |(serial, (slot, spheres_used, placements_used), residual_rms_mm)| CameraResidual {
            slot,
            serial,
            residual_rms_mm,
            spheres_used,
            placements_used,
        },
    );
    (
        (text(), text()),
        (text(), text()),
        any::<u16>(),
        float(),
        vec(camera, 0..4),
    )
        .prop_map(
            |(
                (calibration_id, file_toml),
                (created_utc, target),
                placements,
                seam_rms_mm,
                cameras,
            )| {
                RingCalibration {
                    calibration_id,
                    file_toml,
                    summary: CalibrationSummary {
                        created_utc,
                        target,
                        placements,
                        seam_rms_mm,
                        cameras,
                    },
                }
            },
        )
}

fn status() -> impl Strategy<Value = Status> {
    let usb = prop_oneof![
        Just(UsbLinkSpeed::Unknown),
        Just(UsbLinkSpeed::Usb2),
        Just(UsbLinkSpeed::Usb3Gen1),
        Just(UsbLinkSpeed::Usb3Gen2)
    ];
    let camera = (
        any::<u8>(),
        text(),
        any::<(bool, bool)>(),
        usb,
        option::of(float()),
    )
        .prop_map(
            |(slot, serial, (connected, streaming), usb, temperature_c)| CameraStatus {
                slot,
                serial,
                connected,
                usb,
                streaming,
                temperature_c,
            },
        );
    let fault =
        (any::<u16>(), option::of(any::<u8>()), text()).prop_map(|(c, camera_slot, message)| {
            Fault {
                code: FaultCode(c),
                camera_slot,
                message,
            }
        });
    let button = prop_oneof![
        Just(ButtonState::Unknown),
        Just(ButtonState::Released),
        Just(ButtonState::Pressed)
    ];
    (
        any::<(u64, u32, u64)>(),
        vec(camera, 0..4),
        button,
        option::of(session_id()),
        vec(fault, 0..3),
    )
        .prop_map(
            |((uptime_s, spool_depth, spool_bytes), cameras, button, session, faults)| Status {
                uptime_s,
                cameras,
                spool_depth,
                spool_bytes,
                button,
                session,
                faults,
            },
        )
}

/// Encode, decode whole and one byte at a time; the decoded message must re-encode to the same
/// bytes (this compares floats bit for bit, NaN included) and, for NaN-free messages, compare
/// equal.
fn check(message: Message) -> Result<(), TestCaseError> {
    let bytes = encode_message(&message).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let decoded = decode_messages(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(decoded.len(), 1);
    let again = encode_message(&decoded[0]).map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(&again, &bytes);
    prop_assert_eq!(decoded[0].kind(), message.kind());
    if format!("{message:?}").contains("NaN") {
        // PartialEq says NaN != NaN; the byte comparison above covers these.
    } else {
        prop_assert_eq!(&decoded[0], &message);
    }
    let mut d = MessageDecoder::new();
    let mut got = None;
    for b in &bytes {
        let mut input = std::slice::from_ref(b);
        if let Some(m) = d
            .decode(&mut input)
            .map_err(|e| TestCaseError::fail(e.to_string()))?
        {
            got = Some(m);
        }
    }
    d.finish().map_err(|e| TestCaseError::fail(e.to_string()))?;
    let got = got.ok_or_else(|| TestCaseError::fail("no message from byte-wise decoding"))?;
    prop_assert_eq!(
        encode_message(&got).map_err(|e| TestCaseError::fail(e.to_string()))?,
        bytes
    );
    Ok(())
}

macro_rules! round_trip {
    ($($test:ident: $strategy:expr => $variant:ident;)*) => {
        proptest! {
            #![proptest_config(ProptestConfig::with_cases(64))]
            $(
                #[test]
                fn $test(m in $strategy) {
                    check(Message::$variant(m))?;
                }
            )*
        }
    };
}

round_trip! {
    ping: any::<u64>().prop_map(|nonce| Ping { nonce }) => Ping;
    pong: any::<u64>().prop_map(|nonce| Pong { nonce }) => Pong;
    ack: acq_id().prop_map(|id| Ack { id }) => Ack;
    error: (any::<u16>(), text(), option::of(any::<u16>())).prop_map(|(c, message, in_reply_to)| ErrorMessage { code: ErrorCode(c), message, in_reply_to }) => Error;
    session_start: (session_id(), any::<bool>(), any::<u16>()).prop_map(|(session, left, expected_captures)| SessionStart { session, arm_side: if left { ArmSide::Left } else { ArmSide::Right }, expected_captures }) => SessionStart;
    session_started: session_id().prop_map(|session| SessionStarted { session }) => SessionStarted;
    session_end: session_id().prop_map(|session| SessionEnd { session }) => SessionEnd;
    session_ended: (session_id(), any::<(u32, u32)>()).prop_map(|(session, (acquisitions, unacknowledged))| SessionEnded { session, acquisitions, unacknowledged }) => SessionEnded;
    list_unacknowledged: option::of(session_id()).prop_map(|session| ListUnacknowledged { session }) => ListUnacknowledged;
    unacknowledged_list: vec((acq_id(), any::<(i64, u32, u32)>()).prop_map(|(id, (wall_time_unix_us, points, encoded_bytes))| AcquisitionSummary { id, wall_time_unix_us, points, encoded_bytes }), 0..5).prop_map(|items| UnacknowledgedList { items }) => UnacknowledgedList;
    resend: vec(acq_id(), 0..5).prop_map(|ids| Resend { ids }) => Resend;
    capture_trigger: (session_id(), any::<u32>()).prop_map(|(session, request_id)| CaptureTrigger { session, request_id }) => CaptureTrigger;
    button_pressed: (option::of(session_id()), any::<(u64, i64)>()).prop_map(|(session, (monotonic_ns, wall_time_unix_us))| ButtonPressed { session, monotonic_ns, wall_time_unix_us }) => ButtonPressed;
    acquisition_message: acquisition() => Acquisition;
    calibration_get: Just(CalibrationGet {}) => CalibrationGet;
    calibration_data: (option::of(ring_calibration()), option::of(text())).prop_map(|(calibration, problem)| CalibrationData { calibration, problem }) => CalibrationData;
    calibration_set: ring_calibration().prop_map(|calibration| CalibrationSet { calibration }) => CalibrationSet;
    calibration_run: (text(), any::<u16>(), any::<bool>()).prop_map(|(target_toml, placements, apply)| CalibrationRun { target_toml, placements, apply }) => CalibrationRun;
    calibration_result: (ring_calibration(), option::of(seam()), vec(placement(), 0..3), any::<bool>()).prop_map(|(calibration, seam, placements, applied)| CalibrationResult { calibration, seam, placements, applied }) => CalibrationResult;
    calibration_prompt: any::<(u16, u16)>().prop_map(|(placement, wanted)| CalibrationPrompt { placement, wanted }) => CalibrationPrompt;
    calibration_placement: placement().prop_map(|quality| CalibrationPlacement { quality }) => CalibrationPlacement;
    calibration_check: (text(), any::<u16>()).prop_map(|(target_toml, placements)| CalibrationCheck { target_toml, placements }) => CalibrationCheck;
    calibration_check_result: (text(), option::of(seam()), float(), any::<bool>(), text(), vec(placement(), 0..3)).prop_map(|(calibration_id, seam, threshold_mm, recalibrate, verdict, placements)| CalibrationCheckResult { calibration_id, seam, threshold_mm, recalibrate, verdict, placements }) => CalibrationCheckResult;
    status_request: Just(StatusRequest {}) => StatusRequest;
    status_message: status() => Status;
}

#[test]
fn every_kind_has_a_round_trip_property() {
    // The macro above lists one property per type; this catches a type added without one.
    assert_eq!(limbrig_protocol::MessageKind::ALL.len(), 25);
    assert_eq!(common::every_message().len(), 25);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn handshake_payloads_round_trip(
        host_name in text(), sw in text(), ring_id in text(),
        cams in vec((any::<u8>(), text(), text(), text()), 0..4), cal in option::of(text()),
    ) {
        let hello = HostHello { host: HostIdentity { host_name, software_version: sw.clone() } };
        let bytes = encode_hello(&hello).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(decode_hello(&bytes), Ok((PROTOCOL_VERSION, hello)));
        let welcome = DeviceWelcome { device: DeviceIdentity {
            ring_id,
            software_version: sw,
            cameras: cams.into_iter().map(|(slot, model, serial, firmware)| CameraIdentity { slot, model, serial, firmware }).collect(),
            calibration_id: cal,
        }};
        let bytes = encode_reply(&HandshakeReply::Welcome(welcome.clone())).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(decode_reply(&bytes), Ok((PROTOCOL_VERSION, welcome)));
    }

    #[test]
    fn cloud_is_lossless_on_the_grid_and_within_the_error_bound(points in cloud_points(400), step in 1u16..=100) {
        let (cloud, order) = CompactCloud::encode_with_order(&points, step).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let back = cloud.decode().map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(back.positions.len(), points.positions.len());
        let step_m = f64::from(step) * 1e-6;
        let bound = max_axis_error_m(step);
        let grid = cloud.decode_grid().map_err(|e| TestCaseError::fail(e.to_string()))?;
        for (i, &src) in order.iter().enumerate() {
            let p = points.positions[src as usize];
            let q = back.positions[i];
            for a in 0..3 {
                // Lossless on the quantised value...
                let expect_q = (f64::from(p[a]) / step_m).round() as i64;
                prop_assert_eq!(i64::from(cloud.origin[a]) + i64::from(grid[i][a]), expect_q);
                // ...and within step / 2 (+ f32 rounding) of the input.
                let err = (f64::from(q[a]) - f64::from(p[a])).abs();
                prop_assert!(err <= bound + 1e-7, "axis {} error {} > {}", a, err, bound);
            }
            if let (Some(n0), Some(n1)) = (&points.normals, &back.normals) {
                let v = n0[src as usize];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                let w = n1[i];
                let dot = f64::from((v[0] * w[0] + v[1] * w[1] + v[2] * w[2]) / l).clamp(-1.0, 1.0);
                prop_assert!(dot.acos().to_degrees() <= MAX_NORMAL_ERROR_DEG + 1e-3);
            }
            if let (Some(c0), Some(c1)) = (&points.colours, &back.colours) {
                prop_assert_eq!(c0[src as usize], c1[i]);
            }
        }
        prop_assert_eq!(back.normals.is_some(), points.normals.is_some());
        prop_assert_eq!(back.colours.is_some(), points.colours.is_some());
        // Re-encoding the decoded cloud reproduces the same bytes (idempotent on the grid).
        let again = CompactCloud::encode(&back, step).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(&again.positions, &cloud.positions);
        prop_assert_eq!(again.origin, cloud.origin);
    }
}

#[test]
fn octahedral_decode_is_unit_length() {
    for a in 0..=255u8 {
        for b in 0..=255u8 {
            let n = oct_decode([a, b]);
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            assert!((l - 1.0).abs() < 1e-5, "{a} {b} -> {n:?}");
        }
    }
}

#[test]
fn arm_cloud_error_bound_holds_at_scale() {
    let points = common::arm::arm_cloud(1.5e-3, 3);
    assert!(
        points.positions.len() > 30_000,
        "{}",
        points.positions.len()
    );
    let (cloud, order) = CompactCloud::encode_with_order(&points, 100).expect("valid arm");
    let back = cloud.decode().expect("decodes");
    let mut worst = 0f64;
    for (i, &src) in order.iter().enumerate() {
        let p = points.positions[src as usize];
        let q = back.positions[i];
        let d = ((0..3)
            .map(|a| (f64::from(q[a]) - f64::from(p[a])).powi(2))
            .sum::<f64>())
        .sqrt();
        worst = worst.max(d);
    }
    let bound = limbrig_protocol::points::max_position_error_m(100);
    assert!(worst <= bound + 1e-7, "worst {worst} m above {bound} m");
    // The quantisation really happened (the error is not trivially zero).
    assert!(worst > 0.02e-3, "worst {worst}");
}
