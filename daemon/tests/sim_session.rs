//! The daemon's capture and processing on the simulated ring, checked against the truth:
//! a full session of six presses, and the camera faults of the acceptance.

use limbrig_daemon::camera::sim::{SimFactory, SimUsbBus};
use limbrig_daemon::capture::Rig;
use limbrig_daemon::config::{CaptureConfig, ProcessingConfig};
use limbrig_daemon::process::Processor;
use limbrig_daemon::simring::SimSession;
use limbrig_sim::{Preset, Side, UsbLink};

fn session(acquisitions: usize) -> SimSession {
    SimSession::new(Preset::Healthy, Side::Right, 3, acquisitions).expect("sim session")
}

fn rig(s: &SimSession) -> Rig {
    Rig::open(
        Box::new(SimFactory::new(s.world.clone())),
        Some(Box::new(SimUsbBus::new(s.world.clone()))),
        &s.serials(),
        s.stream,
    )
    .expect("rig")
}

#[test]
fn full_session_lands_on_the_truth_surface() {
    let s = session(6);
    let mut rig = rig(&s);
    let processor = Processor::new(s.cameras.clone(), ProcessingConfig::default());
    let cfg = CaptureConfig::default();
    // D415 depth RMS, z^2 * 0.08 / (fx * baseline), at the far end of the working distance: the
    // cameras sit 0.30 m from the ring axis and the arm's far flank is ~0.35 m away.
    let z = 0.35_f64;
    let sigma_mm = z * z * 0.08 / (896.0 * 0.055) * 1e3;
    for k in 0..s.plan.len() {
        s.pose(k, false).expect("pose");
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(fs.frames.len(), 3, "all cameras deliver");
        // Free-running cameras keep their phases: the best alignment of three at 30 fps is at
        // worst two thirds of a frame period; the synchroniser must find it.
        assert!(fs.skew_us <= 22_300, "skew {} us", fs.skew_us);
        let out = processor.process(&fs.frames).expect("process");
        let truth = s.truth_in_ring(k).expect("truth");
        let d = truth.stats(out.cloud.positions());
        eprintln!(
            "acq {k}: {} points (raw {}), coverage {:.2}, skew {} us, attempts {}, distance mean {:.3} p95 {:.3} max {:.3} mm (3 sigma {:.3} mm)",
            out.cloud.len(),
            out.raw_points,
            out.coverage,
            fs.skew_us,
            fs.attempts,
            d.mean_mm,
            d.p95_mm,
            d.max_mm,
            3.0 * sigma_mm
        );
        assert!(
            out.cloud.len() > 5_000,
            "acq {k}: {} points",
            out.cloud.len()
        );
        assert!(out.coverage > 0.3, "acq {k}: coverage {}", out.coverage);
        assert!(
            d.p95_mm <= 3.0 * sigma_mm,
            "acq {k}: p95 {:.3} mm",
            d.p95_mm
        );
    }
}

#[test]
fn unplugged_camera_is_reported_and_recovers_on_replug() {
    let s = session(2);
    let mut rig = rig(&s);
    let cfg = CaptureConfig::default();
    s.pose(0, false).expect("pose");
    s.world.with_ring(|r| r.unplug(1));
    let fs = rig.capture(&cfg).expect("two cameras go on");
    assert_eq!(fs.frames.len(), 2);
    assert_eq!(fs.missing[0].0, s.serials()[1]);
    assert!(!rig.status()[1].connected);
    s.world.with_ring(|r| r.replug(1));
    s.pose(1, false).expect("pose");
    let fs = rig.capture(&cfg).expect("three again");
    assert_eq!(fs.frames.len(), 3);
    assert!(rig.status().iter().all(|c| c.connected));
}

#[test]
fn usb2_link_is_warned_and_streams_slower() {
    let s = session(1);
    s.world.with_ring(|r| r.set_link(2, UsbLink::Usb2));
    let mut rig = rig(&s);
    assert_eq!(rig.slow_links(), vec![s.serials()[2].clone()]);
    s.pose(0, false).expect("pose");
    // At full rate the USB 2 camera could not stream at all; at 6 fps it delivers.
    let fs = rig.capture(&CaptureConfig::default()).expect("frameset");
    assert_eq!(fs.frames.len(), 3, "missing: {:?}", fs.missing);
}

#[test]
fn frame_timeout_is_retried() {
    let s = session(1);
    let mut rig = rig(&s);
    s.pose(0, false).expect("pose");
    s.world.with_ring(|r| r.inject_timeouts(0, 1));
    let fs = rig.capture(&CaptureConfig::default()).expect("frameset");
    assert_eq!(
        fs.frames.len(),
        3,
        "the timeout was retried: {:?}",
        fs.missing
    );
    assert_eq!(rig.status()[0].timeouts, 0);
}

/// Seed 1's as-built ring: its free-running cameras' phases put the best frameset ~14 ms apart.
fn misaligned_session() -> SimSession {
    SimSession::new(Preset::Healthy, Side::Right, 1, 2).expect("sim session")
}

#[test]
fn restarting_streams_aligns_the_frame_phases_within_the_bound() {
    let s = misaligned_session();
    let mut rig = rig(&s);
    let cfg = CaptureConfig::default();
    s.pose(0, false).expect("pose");
    let before = rig.capture(&cfg).expect("frameset");
    assert!(
        before.skew_us > cfg.skew_bound_us,
        "seed 1 starts misaligned: skew {} us",
        before.skew_us
    );
    assert!(!before.within_bound);
    assert!(
        rig.needs_alignment(),
        "a capture over the bound asks for alignment"
    );
    let a = rig.align(&cfg);
    eprintln!("alignment: {a:?}; skew before {} us", before.skew_us);
    assert!(a.aligned, "{a:?}");
    assert!(a.restarts >= 1, "the phases had to move: {a:?}");
    assert!(a.restarts <= cfg.align_max_restarts);
    assert_eq!(a.cameras, 3);
    assert!(
        a.spread_us as f64 <= cfg.skew_bound_us as f64 * limbrig_daemon::capture::ALIGN_LOOSE,
        "{a:?}"
    );
    assert!(!rig.needs_alignment());
    for k in 0..2 {
        s.pose(k, false).expect("pose");
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(fs.frames.len(), 3);
        assert!(
            fs.within_bound,
            "acq {k}: skew {} us after alignment",
            fs.skew_us
        );
        assert!(
            fs.skew_us <= cfg.skew_bound_us,
            "acq {k}: skew {} us",
            fs.skew_us
        );
        assert!(
            fs.skew_us <= a.spread_us + 1_000,
            "skew {} us vs phase spread {} us",
            fs.skew_us,
            a.spread_us
        );
    }
}

#[test]
fn alignment_gives_up_cleanly_when_the_cameras_keep_their_phases() {
    let s = misaligned_session();
    let mut rig = rig(&s);
    s.world
        .with_ring(|r| (0..3).for_each(|i| r.pin_phase(i, true)));
    let cfg = CaptureConfig {
        align_max_restarts: 5,
        ..CaptureConfig::default()
    };
    let a = rig.align(&cfg);
    assert!(!a.aligned, "{a:?}");
    assert_eq!(a.restarts, 5, "bounded: {a:?}");
    assert_eq!(a.cameras, 3, "every camera still streams");
    assert!(a.spread_us > cfg.skew_bound_us, "{a:?}");
    assert!(
        !rig.needs_alignment(),
        "no retry until a camera is reopened"
    );
    // Captures go on with all cameras, flagged by their skew.
    s.pose(0, false).expect("pose");
    let fs = rig.capture(&cfg).expect("frameset");
    assert_eq!(fs.frames.len(), 3);
    assert!(!fs.within_bound);
    assert!(
        fs.skew_us + 50 >= a.spread_us,
        "no frameset beats the phases: skew {} us, spread {} us",
        fs.skew_us,
        a.spread_us
    );
    assert!(
        rig.status().iter().all(|c| c.connected),
        "{:?}",
        rig.status()
    );
    assert!(
        !rig.needs_alignment(),
        "a known misalignment is not retried at every capture"
    );
}

#[test]
fn alignment_holds_over_a_session_as_the_crystals_drift() {
    // Six presses 8 s apart: the sensors' rate errors (tens of ppm) drift the phases; a capture
    // that misses the bound asks for a new alignment, done before the next press.
    let _ = tracing_subscriber::fmt().with_test_writer().try_init();
    let s = SimSession::new(Preset::Healthy, Side::Right, 1, 6).expect("sim session");
    let mut rig = rig(&s);
    let cfg = CaptureConfig::default();
    let a = rig.align(&cfg);
    eprintln!("start: {a:?}");
    assert!(a.aligned, "{a:?}");
    let mut over = 0;
    for k in 0..s.plan.len() {
        s.pose(k, true).expect("pose");
        let fs = rig.capture(&cfg).expect("frameset");
        eprintln!("acq {k}: skew {} us, attempts {}", fs.skew_us, fs.attempts);
        over += usize::from(!fs.within_bound);
        if rig.needs_alignment() {
            let a = rig.align(&cfg);
            eprintln!("  realigned: {a:?}");
            assert!(a.aligned, "{a:?}");
        }
    }
    assert!(over <= 1, "{over} captures over the bound");
}
