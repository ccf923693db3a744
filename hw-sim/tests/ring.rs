//! The simulated ring as a device: enumeration, faults, timing.

use glam::DVec3;
use limbrig_geometry::RigidTransform;
use limbrig_sim::ring::{D415_PID, INTEL_VID};
use limbrig_sim::scene::{self, Scene};
use limbrig_sim::{DepthMode, DeviceError, RingConfig, SimRing, StreamConfig, UsbLink, session};

/// A ring looking at a wall round its axis (cheap to render).
fn ring(config: RingConfig) -> SimRing {
    let mut s = Scene::empty();
    for a in 0..3 {
        let ang = f64::from(a) * 120.0_f64.to_radians();
        // Plates facing the axis at 0.3 m beyond the ring centre on each camera's far side.
        let pose = RigidTransform::from_axis_angle(DVec3::Z, ang, DVec3::ZERO).expect("unit axis")
            * RigidTransform::from_axis_angle(
                DVec3::Y,
                -90.0_f64.to_radians(),
                DVec3::new(0.05, 0.0, 0.0),
            )
            .expect("unit axis");
        s.add(scene::plate(&pose, 0.6, [180, 170, 160]));
    }
    let mut r = SimRing::new(config, &s).expect("valid ring");
    r.set_pose(
        session::ring_pose(DVec3::ZERO, 0.0),
        DVec3::ZERO,
        DVec3::ZERO,
    );
    r
}

#[test]
fn enumerates_three_d415s_and_reads_calibration() {
    let mut r = ring(RingConfig::default());
    let devs = r.enumerate();
    assert_eq!(devs.len(), 3);
    for d in &devs {
        assert_eq!((d.vid, d.pid), (INTEL_VID, D415_PID));
        assert_eq!(d.link, UsbLink::Usb3);
        assert_eq!(d.serial.len(), 12);
    }
    let serials: std::collections::HashSet<_> = devs.iter().map(|d| d.serial.clone()).collect();
    assert_eq!(serials.len(), 3, "serials must differ");
    let h = r.open(&devs[0].serial).expect("attached");
    let k = r.depth_intrinsics(&h).expect("open");
    assert_eq!((k.width, k.height), (1280, 720));
    assert!((k.fx - 896.0).abs() < 10.0);
    let c = r.color_intrinsics(&h).expect("open");
    assert_eq!((c.width, c.height), (1920, 1080));
    assert_eq!(c.model, limbrig_calibration::DistortionModel::BrownConrady);
    let e = r.depth_from_color(&h).expect("open");
    let baseline = e.translation().length();
    assert!((0.013..0.017).contains(&baseline), "{baseline}");
    assert!(r.info(&h).expect("open").firmware.starts_with("5."));
    // The 848x480 mode scales the intrinsics.
    let v = ring(RingConfig {
        mode: DepthMode::Vga,
        ..RingConfig::default()
    });
    let k = v.camera_infos()[0].depth_intrinsics;
    assert_eq!((k.width, k.height), (848, 480));
    assert!((k.fx - 896.0 * 848.0 / 1280.0).abs() < 10.0);
}

#[test]
fn faults_unplug_usb2_missing_timeouts() {
    let mut r = ring(RingConfig::default());
    let serial1 = r.enumerate()[1].serial.clone();
    let h = r.open(&serial1).expect("attached");
    let streams = StreamConfig {
        depth_width: 1280,
        depth_height: 720,
        color: true,
        fps: 30,
    };
    r.start(&h, streams).expect("USB 3 carries everything");
    assert!(r.wait_for_frame(&h, 1_000_000, 100).is_ok());
    // Unplug: the handle dies, enumeration loses it, framesets report it.
    r.unplug(1);
    assert_eq!(r.enumerate().len(), 2);
    assert!(matches!(
        r.wait_for_frame(&h, 1_100_000, 100),
        Err(DeviceError::Disconnected(_))
    ));
    let fs = r.frameset(1_200_000);
    assert!(fs[0].is_ok() && fs[2].is_ok());
    assert!(matches!(&fs[1], Err(DeviceError::NotFound(s)) if *s == serial1));
    // Replug: open again and it works.
    r.replug(1);
    assert_eq!(r.enumerate().len(), 3);
    assert!(r.frameset(1_300_000).iter().all(Result::is_ok));
    // USB 2: full-rate 1280x720 + 1080p colour does not fit; 6 fps depth-only does.
    r.set_link(2, UsbLink::Usb2);
    let d = r.enumerate();
    assert_eq!(d[2].link, UsbLink::Usb2);
    let h2 = r.open(&d[2].serial).expect("attached");
    let e = r.start(&h2, streams).expect_err("too much for USB 2");
    assert!(matches!(e, DeviceError::Bandwidth { .. }));
    assert!(e.to_string().contains("USB 3"), "{e}");
    r.start(
        &h2,
        StreamConfig {
            color: false,
            fps: 6,
            ..streams
        },
    )
    .expect("fits USB 2");
    let f = r.wait_for_frame(&h2, 1_400_000, 100).expect("streams");
    assert!(f.color.is_none());
    // Timeouts on demand.
    r.inject_timeouts(0, 2);
    let fs = r.frameset(1_500_000);
    assert!(matches!(fs[0], Err(DeviceError::Timeout { .. })));
    assert!(matches!(
        r.frameset(1_600_000)[0],
        Err(DeviceError::Timeout { .. })
    ));
    assert!(r.frameset(1_700_000)[0].is_ok());
    // Unknown serial.
    assert!(matches!(
        r.open("000000000000"),
        Err(DeviceError::NotFound(_))
    ));
}

#[test]
fn timestamps_have_offsets_jitter_and_drops() {
    let mut r = ring(RingConfig::default());
    let fs: Vec<_> = r
        .frameset(5_000_000)
        .into_iter()
        .map(|f| f.expect("attached"))
        .collect();
    let period = 1e6 / 30.0;
    for f in &fs {
        // The exposure follows the trigger within one frame period (host clock truth).
        let lag = f.truth_host_time_us - 5_000_000;
        assert!((0..=period as i64 + 1).contains(&lag), "{lag}");
        assert!(f.color_timestamp_us > f.depth_timestamp_us);
    }
    // Device clocks are offset from each other by far more than a frame.
    let offsets: Vec<i64> = fs
        .iter()
        .map(|f| f.depth_timestamp_us - f.truth_host_time_us)
        .collect();
    assert!(offsets.iter().any(|&o| o.abs() > 1000), "{offsets:?}");
    assert!(offsets[0] != offsets[1] && offsets[1] != offsets[2]);
    // With frame drops certain, the delivered frame is later than the first after the trigger.
    let mut d = ring(RingConfig {
        timing: limbrig_sim::ring::TimingModel {
            drop_probability: 1.0,
            ..Default::default()
        },
        ..RingConfig::default()
    });
    let f = d.frameset(5_000_000).remove(0).expect("attached");
    assert!(f.truth_host_time_us - 5_000_000 > period as i64 * 4);
}

#[test]
fn bad_configuration_is_rejected_with_names() {
    let mut c = RingConfig::default();
    c.mounts[0].radius_m = 5.0;
    let e = SimRing::new(c, &Scene::empty()).expect_err("radius out of range");
    assert!(e.to_string().contains("radius_m"), "{e}");
    let c = RingConfig {
        depth_units: 0.0,
        ..RingConfig::default()
    };
    assert!(SimRing::new(c, &Scene::empty()).is_err());
    let c = RingConfig {
        mounts: vec![],
        ..RingConfig::default()
    };
    assert!(SimRing::new(c, &Scene::empty()).is_err());
}

/// Spread of the three cameras' exposure times (host truth) when each takes the frame nearest
/// to the first camera's, microseconds: what software matching by timestamp can reach.
fn nearest_frame_spread(r: &mut SimRing, trigger_us: i64) -> f64 {
    let period = 1e6 / 30.0;
    let fs: Vec<_> = r
        .frameset(trigger_us)
        .into_iter()
        .map(|f| f.expect("attached").truth_host_time_us as f64)
        .collect();
    // Fold each exposure to the one nearest the first camera's (frames come every period).
    let t0 = fs[0];
    let folded: Vec<f64> = fs
        .iter()
        .map(|&t| t - ((t - t0) / period).round() * period)
        .collect();
    let lo = folded.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = folded.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    hi - lo
}

#[test]
fn free_run_phases_differ_and_hardware_sync_aligns_exposures() {
    let period = 1e6 / 30.0;
    // Free run: every camera keeps its own random phase, so across seeds the nearest-frame
    // spread is spread over (0, period), averaging well above a millisecond.
    let mut spreads = Vec::new();
    for seed in 1..=12 {
        let mut r = ring(RingConfig {
            seed,
            ..RingConfig::default()
        });
        let s = nearest_frame_spread(&mut r, 5_000_000);
        assert!(s <= period + 1.0, "{s}");
        spreads.push(s);
    }
    let mean = spreads.iter().sum::<f64>() / spreads.len() as f64;
    assert!(mean > 3_000.0 && mean < 0.7 * period, "{spreads:?}");
    // The phase is fixed per sensor: a second later the spread is nearly the same (rate errors
    // of tens of ppm drift it by tens of microseconds per second).
    let mut r = ring(RingConfig {
        seed: 3,
        ..RingConfig::default()
    });
    let a = nearest_frame_spread(&mut r, 5_000_000);
    let b = nearest_frame_spread(&mut r, 6_000_000);
    assert!((a - b).abs() < 200.0, "{a} vs {b}");
    // Hardware sync: camera 0 master, the others slaves: exposures within ~0.1 ms.
    for seed in 1..=6 {
        let mut r = ring(RingConfig {
            seed,
            ..RingConfig::default()
        });
        let serials: Vec<String> = r.enumerate().into_iter().map(|u| u.serial).collect();
        for (i, s) in serials.iter().enumerate() {
            let h = r.open(s).expect("attached");
            let role = if i == 0 {
                limbrig_sim::SyncRole::Master
            } else {
                limbrig_sim::SyncRole::Slave
            };
            r.set_sync_role(&h, role).expect("open handle");
        }
        let s = nearest_frame_spread(&mut r, 5_000_000);
        assert!(s < 1_000.0, "seed {seed}: {s} us");
        let fs: Vec<_> = r
            .frameset(7_000_000)
            .into_iter()
            .map(|f| f.expect("attached").truth_host_time_us)
            .collect();
        let spread = fs.iter().max().copied().unwrap_or(0) - fs.iter().min().copied().unwrap_or(0);
        assert!(spread < 1_000, "seed {seed}: {fs:?}");
    }
}

#[test]
fn a_stream_restart_gives_a_new_phase_unless_pinned() {
    let mut r = ring(RingConfig {
        seed: 5,
        ..RingConfig::default()
    });
    let serial = r.enumerate()[1].serial.clone();
    let h = r.open(&serial).expect("attached");
    let streams = StreamConfig {
        depth_width: 1280,
        depth_height: 720,
        color: false,
        fps: 30,
    };
    let period = 1e6 / 30.0;
    let phase = |r: &mut SimRing| {
        let t = r.next_exposure_us(&h, 3_000_000, 500).expect("streaming");
        assert!(t >= 3_000_000, "at or after the trigger: {t}");
        (t as f64).rem_euclid(period)
    };
    r.start(&h, streams).expect("start");
    let first = phase(&mut r);
    // The exposure time probed without rendering is the one a rendered frame reports.
    let frame = r.wait_for_frame(&h, 3_000_000, 500).expect("frame");
    assert!(((frame.truth_host_time_us as f64).rem_euclid(period) - first).abs() < 1.0);
    // Restarts re-roll the phase: over 12 restarts the phases cover the period.
    let mut phases = vec![first];
    for _ in 0..12 {
        r.stop(&h).expect("stop");
        r.start(&h, streams).expect("start");
        phases.push(phase(&mut r));
    }
    let distinct = phases
        .windows(2)
        .filter(|w| (w[1] - w[0]).abs() > 100.0)
        .count();
    assert!(distinct >= 11, "{phases:?}");
    let lo = phases.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = phases.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(hi - lo > 0.5 * period, "{phases:?}");
    // Pinned: restarts keep it.
    r.pin_phase(1, true);
    let before = phase(&mut r);
    r.stop(&h).expect("stop");
    r.start(&h, streams).expect("start");
    assert!((phase(&mut r) - before).abs() < 1.0);
    // Injected timeouts apply to the probe as to a frame.
    r.inject_timeouts(1, 1);
    assert!(matches!(
        r.next_exposure_us(&h, 3_000_000, 500),
        Err(DeviceError::Timeout { .. })
    ));
}
