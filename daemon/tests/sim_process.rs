//! The simulated ring in its own process (`limbrigd --sim-ring-child`), as `limbrigd` runs it:
//! the same frames as in-process, the rig and its phase alignment through the pipe, and the
//! child gone when the daemon lets go.

use std::ffi::OsString;
use std::path::Path;
use std::time::Duration;

use limbrig_daemon::camera::sim::SimFactory;
use limbrig_daemon::camera::simproc::SimRingProcess;
use limbrig_daemon::capture::Rig;
use limbrig_daemon::config::CaptureConfig;
use limbrig_daemon::simring::SimSession;
use limbrig_daemon::{DeviceFactory as _, UsbBus as _};
use limbrig_sim::{Preset, Side};

const SEED: u64 = 1;

fn spawn(dir: &Path) -> SimRingProcess {
    let config = dir.join("limbrigd.toml");
    std::fs::write(
        &config,
        format!("backend = \"sim\"\n[sim]\npatient = \"healthy\"\nseed = {SEED}\n"),
    )
    .expect("config");
    SimRingProcess::spawn(
        Path::new(env!("CARGO_BIN_EXE_limbrigd")),
        &[
            OsString::from("--config"),
            config.into_os_string(),
            OsString::from("--sim-ring-child"),
        ],
    )
    .expect("the simulated ring process starts")
}

#[test]
fn the_child_delivers_the_in_process_frames_and_exits_with_the_daemon() {
    let dir = tempfile::tempdir().expect("tmp");
    let ring = spawn(dir.path());
    let local = SimSession::new(Preset::Healthy, Side::Right, SEED, 6).expect("sim");
    local.pose(0, true).expect("pose");
    let d = ring.description();
    assert_eq!(d.serials, local.serials());
    assert_eq!(d.stream, local.stream);
    assert_eq!(d.nominal_ring_from_depth, local.nominal_ring_from_depth);

    let remote_factory = ring.factory();
    let local_factory = SimFactory::new(local.world.clone());
    let listed = remote_factory.list().expect("list");
    assert_eq!(listed, local_factory.list().expect("list"));
    assert_eq!(ring.usb().cameras().expect("usb").len(), 3);
    for serial in &d.serials {
        let mut remote = remote_factory.open(serial).expect("open");
        let mut here = local_factory.open(serial).expect("open");
        assert_eq!(remote.depth_intrinsics(), here.depth_intrinsics());
        assert_eq!(remote.depth_from_color(), here.depth_from_color());
        remote.start(&d.stream).expect("start");
        here.start(&d.stream).expect("start");
        let a = remote
            .wait_for_frames(Duration::from_millis(500))
            .expect("frame");
        let b = here
            .wait_for_frames(Duration::from_millis(500))
            .expect("frame");
        assert_eq!(a.serial, b.serial);
        assert_eq!(a.depth_timestamp_us, b.depth_timestamp_us);
        assert_eq!(a.depth, b.depth, "camera {serial}: depth differs");
        assert_eq!(a.color, b.color, "camera {serial}: colour differs");
        assert_eq!(
            remote
                .next_frame_time_us(Duration::from_millis(500))
                .expect("time"),
            here.next_frame_time_us(Duration::from_millis(500))
                .expect("time")
        );
    }
    let e = remote_factory
        .open("no-such-serial")
        .expect_err("unknown serial");
    assert!(e.to_string().contains("no-such-serial"), "{e}");

    let pid = ring.pid().expect("a child");
    assert!(Path::new(&format!("/proc/{pid}")).exists());
    drop(remote_factory);
    drop(ring);
    assert!(
        !Path::new(&format!("/proc/{pid}")).exists(),
        "the ring's process ends with the link"
    );
}

#[test]
fn the_rig_captures_and_aligns_through_the_process() {
    let dir = tempfile::tempdir().expect("tmp");
    let ring = spawn(dir.path());
    let d = ring.description().clone();
    let mut rig = Rig::open(
        Box::new(ring.factory()),
        Some(Box::new(ring.usb())),
        &d.serials,
        d.stream,
    )
    .expect("rig");
    let cfg = CaptureConfig::default();
    assert!(rig.needs_alignment(), "freshly started streams");
    let a = rig.align(&cfg);
    assert!(a.aligned, "{a:?}");
    let fs = rig.capture(&cfg).expect("frameset");
    assert_eq!(fs.frames.len(), 3);
    assert!(fs.within_bound, "skew {} us", fs.skew_us);
    assert!(
        fs.frames
            .iter()
            .all(|f| f.depth.data().iter().any(|&z| z > 0))
    );
}
