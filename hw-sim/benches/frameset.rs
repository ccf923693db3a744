//! One frameset of the simulated ring: 3 depth 1280x720 + 3 colour 1920x1080 of a medium
//! healthy patient (render mesh ~0.4 M triangles) in the room, on one thread. Goal: <= 150 ms.
//!
//! Run: `cargo bench -p limbrig-sim --bench frameset`

use criterion::{Criterion, criterion_group, criterion_main};
use glam::DVec3;
use limbrig_geometry::RigidTransform;
use limbrig_sim::{
    BodySize, Patient, PatientParams, Preset, RingConfig, Scene, Side, SimRing, session,
};

fn bench(c: &mut Criterion) {
    let params = PatientParams::preset(Preset::Healthy, BodySize::Medium, Side::Right);
    let patient = Patient::build(&params).expect("preset patients build");
    let mut scene = Scene::room();
    scene
        .add_patient(&patient, &RigidTransform::IDENTITY)
        .expect("patient colours match");
    let plan = session::plan(&session::SessionConfig::default(), &params);
    let mut ring = SimRing::new(RingConfig::default(), &scene).expect("default ring is valid");
    ring.set_pose(plan[0].world_from_ring, DVec3::ZERO, DVec3::ZERO);
    let triangles = scene
        .objects
        .iter()
        .map(|o| o.mesh.triangle_count())
        .sum::<usize>();
    eprintln!("scene: {triangles} triangles");
    // One thread: the renderer itself is single-threaded; nothing here uses rayon.
    let mut g = c.benchmark_group("sim");
    g.sample_size(10);
    g.bench_function("frameset_3x(depth1280x720+color1920x1080)", |b| {
        b.iter(|| {
            let frames = ring.frameset(plan[0].trigger_us);
            assert!(frames.iter().all(Result::is_ok));
            frames
        });
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
