//! Write a simulated scan directory (the format of INTERFACES.md: `scan.ply`, `keypoints.json`,
//! `registration.json`) with its truth (`truth/surface-scan.ply`, `truth/keypoints.json`), for
//! running `limbrig fit` and the benches on the simulator's patients without a registration.
//!
//! `cargo run --release -p limbrig-fit --example sim_scan -- healthy right 1 OUT_DIR`

#![allow(clippy::unwrap_used, clippy::print_stdout)]

#[path = "../tests/common/simscan.rs"]
mod simscan;

use limbrig_sim::patient::{Preset, Side};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 5 {
        eprintln!("usage: sim_scan PRESET left|right SEED OUT_DIR");
        std::process::exit(2);
    }
    let preset: Preset = args[1].parse().unwrap();
    let side = match args[2].as_str() {
        "left" => Side::Left,
        _ => Side::Right,
    };
    let seed: u64 = args[3].parse().unwrap();
    let out = std::path::PathBuf::from(&args[4]);
    let scan = simscan::sim_scan(preset, side, seed, simscan::keypoint_model(preset));
    simscan::write_scan_dir(&scan, &out).unwrap();
    println!("{} points -> {}", scan.cloud.len(), out.display());
}
