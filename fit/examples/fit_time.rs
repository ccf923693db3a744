//! Time the fit alone (no scoring) on a scan directory, for profiling and quick wall-time
//! figures: `cargo run --release -p limbrig-fit --example fit_time -- DIR [RUNS]` (DIR a scan
//! directory or a `limbrig demo` directory; `-- DIR RUNS noelbow` without the elbow's prior). Prints each run's wall and CPU time and the stages.

#![allow(clippy::unwrap_used, clippy::print_stdout)]

use std::time::Instant;

fn cpu_ms() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap();
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) * 10.0
}

fn main() {
    // RUST_LOG=limbrig_fit=debug prints each surface round's forward/reverse/solve times.
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().collect();
    let root = std::path::PathBuf::from(&args[1]);
    let dir = if root.join("scan/scan.ply").exists() {
        root.join("scan")
    } else {
        root
    };
    let runs: usize = args.get(2).map_or(3, |r| r.parse().unwrap());
    let t = Instant::now();
    let input = limbrig_fit::input::read_scan_dir(&dir).unwrap();
    println!("read {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
    // A third argument `noelbow`: without the elbow's prior (for a before/after figure).
    let settings = limbrig_fit::FitSettings {
        elbow_prior: args.get(3).is_none_or(|a| a != "noelbow"),
        ..Default::default()
    };
    for _ in 0..runs {
        let c0 = cpu_ms();
        let t = Instant::now();
        let fit = limbrig_fit::fit(&input, &settings).unwrap();
        let wall = t.elapsed().as_secs_f64() * 1e3;
        let stages: Vec<String> = fit
            .stages
            .iter()
            .map(|s| format!("{} {:.0}", s.stage, s.ms))
            .collect();
        let t = Instant::now();
        let pairs =
            limbrig_fit::check::self_intersecting_pairs(&fit.model.positions, &fit.model.triangles);
        println!(
            "self-intersection check: {} pairs, {:.0} ms",
            pairs.len(),
            t.elapsed().as_secs_f64() * 1e3
        );
        let t = Instant::now();
        let checks = limbrig_fit::check::check(&fit.model);
        println!(
            "all checks: {:.0} ms ({checks:?})",
            t.elapsed().as_secs_f64() * 1e3
        );
        println!(
            "fit wall {wall:.0} ms cpu {:.0} ms; {}",
            cpu_ms() - c0,
            stages.join(", ")
        );
    }
}
