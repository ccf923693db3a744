//! Time the phases of one frameset (single thread), CPU time per phase and the median over
//! `ROUNDS` (default 10) rounds:
//! `taskset -c 0 cargo run -p limbrig-sim --release --example frame_timing`.
use std::time::Instant;

use limbrig_geometry::RigidTransform;
use limbrig_sim::render::{self, Lighting, Noise, RenderScratch};
use limbrig_sim::{
    BodySize, CameraInfo, DepthErrorModel, DepthMode, Patient, PatientParams, Preset, Scene, Side,
    session,
};

/// CPU time this thread has run, seconds (from the scheduler's own accounting, so a loaded
/// machine does not inflate it).
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(0.0, |ns| ns * 1e-9)
}

fn main() {
    let mut params = PatientParams::preset(Preset::Healthy, BodySize::Medium, Side::Right);
    // RENDER_CELL_MM overrides the polygonisation cell of the render mesh (default 1.5 mm) and
    // CELL_MM the truth's (default 1 mm, refined to half of it), to weigh resolution against
    // build and render time.
    let cell = |name: &str| std::env::var(name).ok().and_then(|v| v.parse().ok());
    if let Some(c) = cell("CELL_MM") {
        params.cell_mm = c;
    }
    if let Some(c) = cell("RENDER_CELL_MM") {
        params.render_cell_mm = c;
    }
    let t = Instant::now();
    let patient = Patient::build(&params).expect("preset builds");
    println!(
        "patient build {:?} (truth {} triangles, {} defect edges; render mesh {} triangles, cell {} mm)",
        t.elapsed(),
        patient.mesh.triangle_count(),
        patient.defect_edges,
        patient.render_mesh.triangle_count(),
        params.render_cell_mm.max(params.cell_mm)
    );
    let mut scene = Scene::room();
    scene
        .add_patient(&patient, &RigidTransform::IDENTITY)
        .expect("colours match");
    let prepared = scene.prepare().expect("scene fits");
    let plan = session::plan(&session::SessionConfig::default(), &params);
    let mounts = limbrig_sim::camera::default_mounts();
    let units = limbrig_sim::ring::DEFAULT_DEPTH_UNITS;
    let info = CameraInfo::d415(0, DepthMode::Hd, units);
    let mut scratch = RenderScratch::default();
    let radiance = render::vertex_radiance(&prepared, &Lighting::default());
    let rounds: usize = std::env::var("ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let mut totals = Vec::new();
    // Wall-clock time per stage and round, milliseconds: depth raster, depth model, colour
    // objects, colour room, colour finish.
    let mut stages: [Vec<f64>; 5] = Default::default();
    for round in 0..rounds {
        let (mut td, mut tc) = (0.0, 0.0);
        let mut st = [0.0_f64; 5];
        for m in &mounts {
            let wfd = plan[0].world_from_ring * m.ring_from_depth();
            let t = thread_cpu_s();
            let _ = render::render_depth(
                &prepared,
                &info.depth_intrinsics,
                &wfd,
                &DepthErrorModel::default(),
                units,
                Noise::new(1, 2),
                &mut scratch,
            );
            td += thread_cpu_s() - t;
            let t = thread_cpu_s();
            let _ = render::render_color(
                &prepared,
                &radiance,
                &info.color_intrinsics,
                &(wfd * info.depth_from_color),
                &Lighting::default(),
                Noise::new(1, 3),
                &mut scratch,
            );
            tc += thread_cpu_s() - t;
            let times = scratch.stage_times();
            for (acc, d) in st.iter_mut().zip([
                times.depth_raster,
                times.depth_model,
                times.color_objects,
                times.color_room,
                times.color_finish,
            ]) {
                *acc += d.as_secs_f64() * 1e3;
            }
        }
        for (s, v) in stages.iter_mut().zip(st) {
            s.push(v);
        }
        println!(
            "round {round}: CPU time depth x3 {:.1} ms, colour x3 {:.1} ms, total {:.1} ms",
            td * 1e3,
            tc * 1e3,
            (td + tc) * 1e3
        );
        totals.push((td + tc) * 1e3);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    let names = [
        "depth raster",
        "depth model",
        "colour objects",
        "colour room",
        "colour finish",
    ];
    let medians: Vec<String> = names
        .iter()
        .zip(stages.iter_mut())
        .map(|(n, v)| format!("{n} {:.1}", median(v)))
        .collect();
    println!(
        "stage wall-clock medians x3 cameras, ms: {}",
        medians.join(", ")
    );
    totals.sort_by(f64::total_cmp);
    if let (Some(min), Some(med)) = (totals.first(), totals.get(totals.len() / 2)) {
        println!(
            "frameset CPU time over {rounds} rounds: median {med:.1} ms, min {min:.1} ms (goal 150 ms)"
        );
    }
}
