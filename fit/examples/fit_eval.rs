//! Fit a scan directory written by `sim_scan` and score the model against its `truth/`.
//!
//! `cargo run --release -p limbrig-fit --example fit_eval -- SCAN_DIR [OUT_DIR] [shrinkwrap]`

#![allow(clippy::unwrap_used, clippy::print_stdout)]

#[path = "../tests/common/score.rs"]
mod score;

use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(&args[1]);
    let input = limbrig_fit::input::read_scan_dir(&dir).unwrap();
    let truth = limbrig_geometry::read_ply_mesh(dir.join("truth/surface-scan.ply")).unwrap();
    let mut settings = limbrig_fit::FitSettings::default();
    if args.iter().any(|a| a == "shrinkwrap") {
        settings.method = limbrig_fit::Method::Shrinkwrap;
    }
    let t = Instant::now();
    let fit = limbrig_fit::fit(&input, &settings).unwrap();
    let wall = t.elapsed().as_secs_f64() * 1e3;
    for s in &fit.stages {
        println!("{:<12} {:8.1} ms  rms {:.3} mm  matched {}", s.stage, s.ms, s.rms_mm, s.matched);
    }
    for r in &fit.rounds {
        println!("  round lambda {:5.1} gate {:4.1} mm: {} matched, rms {:.3} mm", r.smoothness, r.max_distance_mm, r.matched, r.rms_mm);
    }
    println!("fit {wall:.0} ms, {} vertices; modifiers {:?}", fit.model.positions.len(),
        fit.modifiers.iter().filter(|m| m.1 != 0.0).map(|m| format!("{}={:.2}", m.0, m.1)).collect::<Vec<_>>());
    let checks = limbrig_fit::check::check(&fit.model);
    println!("checks: {checks:?}");
    let s = score::score(&fit, &truth, &input.points, &input.keypoints);
    println!("{s}");
    if let Some(out) = args.get(2).filter(|a| *a != "shrinkwrap") {
        let w = limbrig_fit::model_dir::write(&fit, &input, &args[1], std::path::Path::new(out), true, &[]);
        match w { Ok(w) => println!("wrote {:?}", w.files), Err(e) => println!("write: {e}") }
    }
}
