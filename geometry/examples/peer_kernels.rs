//! Time one of the peer-benchmark kernels on the standard inputs, one thread, for profiling
//! (`perf record`) and quick iteration; the full comparison is `scripts/bench-peer`.
//!
//!     cargo run --release -p limbrig-geometry --example peer_kernels -- DIR KERNEL [REPS]
//!
//! KERNEL: `normals` (source.ply, k = 20), `bvh` (mesh.ply build + 20k closest points),
//! `sor` (big.ply, k = 20, 2 sigma).

use std::process::ExitCode;
use std::time::Instant;

use limbrig_geometry::normals::{NormalOptions, estimate_normals};
use limbrig_geometry::outlier::statistical_outlier_removal;
use limbrig_geometry::{Bvh, read_ply_cloud, read_ply_mesh};

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// This thread's CPU time so far, ms (Linux `schedstat`; 0 elsewhere). On a loaded machine
/// the wall time includes waiting for the core; this does not.
fn cpu_ms() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |ns| ns * 1e-6)
}

/// Median wall ms (and median CPU ms, printed) of `reps` runs after a warm-up.
fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut out = f();
    let mut ts = Vec::new();
    let mut cs = Vec::new();
    for _ in 0..reps {
        let c = cpu_ms();
        let t = Instant::now();
        out = f();
        ts.push(t.elapsed().as_secs_f64() * 1e3);
        cs.push(cpu_ms() - c);
    }
    let min = cs.iter().copied().fold(f64::INFINITY, f64::min);
    println!("  (cpu median {:.2} ms, min {min:.2} ms)", median(cs));
    (median(ts), out)
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(dir), Some(kernel)) = (args.get(1), args.get(2)) else {
        return Err("usage: peer_kernels DIR normals|bvh|sor [REPS]".into());
    };
    let reps: usize = args.get(3).and_then(|r| r.parse().ok()).unwrap_or(5).max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| e.to_string())?;
    let dir = std::path::Path::new(dir);
    pool.install(|| -> Result<(), String> {
        match kernel.as_str() {
            "normals" => {
                let c = read_ply_cloud(dir.join("source.ply")).map_err(|e| e.to_string())?;
                let o = NormalOptions::default();
                let (ms, n) = time(reps, || estimate_normals(c.positions(), &o));
                let n = n.map_err(|e| e.to_string())?;
                println!("normals k=20 on {}: median {ms:.2} ms", n.len());
            }
            "bvh" => {
                let m = read_ply_mesh(dir.join("mesh.ply")).map_err(|e| e.to_string())?;
                let q = read_ply_cloud(dir.join("queries.ply")).map_err(|e| e.to_string())?;
                let (ms, b) = time(reps, || Bvh::build(&m));
                let b = b.map_err(|e| e.to_string())?;
                println!(
                    "bvh build {} tris: median {ms:.2} ms, {} nodes",
                    m.triangle_count(),
                    b.node_count()
                );
                let (ms, c) = time(reps, || b.closest_points(q.positions()));
                let mean = c
                    .iter()
                    .flatten()
                    .map(|c| f64::from(c.distance()))
                    .sum::<f64>()
                    / c.len().max(1) as f64;
                println!(
                    "closest {} queries: median {ms:.2} ms, mean {:.4} mm",
                    q.len(),
                    mean * 1e3
                );
            }
            "sor" => {
                let c = read_ply_cloud(dir.join("big.ply")).map_err(|e| e.to_string())?;
                let (ms, r) = time(reps, || statistical_outlier_removal(c.positions(), 20, 2.0));
                let r = r.map_err(|e| e.to_string())?;
                println!(
                    "sor k=20 on {}: median {ms:.2} ms, removed {}",
                    c.len(),
                    r.removed()
                );
            }
            other => return Err(format!("unknown kernel {other}; use normals, bvh or sor")),
        }
        Ok(())
    })
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("peer_kernels: {e}");
            ExitCode::FAILURE
        }
    }
}
