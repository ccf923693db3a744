//! What the hand landmarks add to one capture on the daemon: the landmark hook on a simulated
//! frameset (3 x 1920x1080 colour + 3 x 1280x720 depth): per camera the palm detector, the
//! landmark network (ONNX Runtime, one intra-op thread) and the lift with the depth, then the
//! fusion. Goal (issue 7): <= 150 ms on one core. Run pinned to one core, after scripts/setup:
//! `taskset -c 0 cargo bench -p limbrig-daemon --bench landmarks`.

use criterion::{Criterion, criterion_group, criterion_main};
use limbrig_daemon::camera::sim::{SimFactory, SimUsbBus};
use limbrig_daemon::capture::Rig;
use limbrig_daemon::config::CaptureConfig;
use limbrig_daemon::landmark::LandmarkHook as _;
use limbrig_daemon::landmark_net::{LandmarksConfig, NetLandmarks};
use limbrig_daemon::simring::SimSession;
use limbrig_sim::{Preset, Side};

fn bench(c: &mut Criterion) {
    let sim = SimSession::new(Preset::Healthy, Side::Right, 1, 6).expect("sim");
    let mut rig = Rig::open(
        Box::new(SimFactory::new(sim.world.clone())),
        Some(Box::new(SimUsbBus::new(sim.world.clone()))),
        &sim.serials(),
        sim.stream,
    )
    .expect("rig");
    sim.pose(0, false).expect("pose");
    let fs = rig.capture(&CaptureConfig::default()).expect("frameset");
    let hook = NetLandmarks::new(&LandmarksConfig::default())
        .unwrap_or_else(|e| panic!("{e}\nrun scripts/setup first (it fetches ONNX Runtime)"));
    let cams = sim.cameras.clone();
    let per_camera: Vec<usize> = hook
        .landmarks(&fs.frames, &cams)
        .per_camera
        .iter()
        .map(|c| c.landmarks.iter().filter(|p| p.is_found()).count())
        .collect();
    eprintln!("landmarks found per camera on the benchmark frameset: {per_camera:?}");
    assert!(
        per_camera.iter().filter(|&&n| n > 0).count() >= 2,
        "the benchmark frameset must show the hand to at least two cameras"
    );
    let mut group = c.benchmark_group("landmarks");
    group.sample_size(20);
    group.bench_function("hook_3_cameras_1_worker", |b| {
        b.iter(|| hook.landmarks(&fs.frames, &cams));
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
