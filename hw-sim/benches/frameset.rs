//! One frameset of the simulated ring: 3 depth 1280x720 + 3 colour 1920x1080 of a medium
//! healthy patient (render mesh ~0.4 M triangles) in the room, on one thread (nothing here
//! uses rayon). Goal: <= 150 ms. Besides the whole frameset through `SimRing::frameset`, the
//! three depth and the three colour renders on their own.
//!
//! Run: `taskset -c 0 cargo bench -p limbrig-sim --bench frameset`

use criterion::{Criterion, criterion_group, criterion_main};
use glam::DVec3;
use limbrig_geometry::RigidTransform;
use limbrig_sim::render::{self, Lighting, Noise, RenderScratch};
use limbrig_sim::{
    BodySize, CameraInfo, DepthErrorModel, DepthMode, Patient, PatientParams, Preset, RingConfig,
    Scene, Side, SimRing, session,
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
    let mut g = c.benchmark_group("sim");
    g.sample_size(10);
    g.bench_function("frameset_3x(depth1280x720+color1920x1080)", |b| {
        b.iter(|| {
            let frames = ring.frameset(plan[0].trigger_us);
            assert!(frames.iter().all(Result::is_ok));
            frames
        });
    });

    // The stages on their own, as `examples/frame_timing.rs` renders them.
    let prepared = scene.prepare().expect("scene fits");
    let units = limbrig_sim::ring::DEFAULT_DEPTH_UNITS;
    let info = CameraInfo::d415(0, DepthMode::Hd, units);
    let poses: Vec<RigidTransform> = limbrig_sim::camera::default_mounts()
        .iter()
        .map(|m| plan[0].world_from_ring * m.ring_from_depth())
        .collect();
    let radiance = render::vertex_radiance(&prepared, &Lighting::default());
    let model = DepthErrorModel::default();
    let mut scratch = RenderScratch::default();
    g.bench_function("depth_3x1280x720", |b| {
        b.iter(|| {
            for world_from_depth in &poses {
                let frame = render::render_depth(
                    &prepared,
                    &info.depth_intrinsics,
                    world_from_depth,
                    &model,
                    units,
                    Noise::new(1, 2),
                    &mut scratch,
                );
                assert!(frame.is_ok());
            }
        });
    });
    g.bench_function("color_3x1920x1080", |b| {
        b.iter(|| {
            for world_from_depth in &poses {
                let frame = render::render_color(
                    &prepared,
                    &radiance,
                    &info.color_intrinsics,
                    &(*world_from_depth * info.depth_from_color),
                    &Lighting::default(),
                    Noise::new(1, 3),
                    &mut scratch,
                );
                assert!(frame.is_ok());
            }
        });
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
