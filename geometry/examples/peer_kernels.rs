//! Time one of the peer-benchmark kernels on the standard inputs, one thread, for profiling
//! (`perf record`) and quick iteration; the full comparison is `scripts/bench-peer`.
//!
//!     cargo run --release -p limbrig-geometry --example peer_kernels -- DIR KERNEL [REPS]
//!
//! KERNEL: `normals` (source.ply, k = 20), `bvh` (mesh.ply build + 20k closest points),
//! `sor` (big.ply, k = 20, 2 sigma), `icp` (source.ply -> target.ply, 30 iterations at most,
//! 5 mm, from identity, target tree built inside the timing), `nn` (target.ply tree build + 1-NN
//! of every source point).

use std::process::ExitCode;
use std::time::Instant;

use limbrig_geometry::icp::{IcpOptions, PointToPlane};
use limbrig_geometry::normals::{NormalOptions, estimate_normals};
use limbrig_geometry::outlier::statistical_outlier_removal;
use limbrig_geometry::{Bvh, KdTree, RigidTransform, read_ply_cloud, read_ply_mesh};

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

/// `source_from_target` from truth.json: its first 16 numbers (a crude read, enough for the
/// file make_inputs.py writes; the benchmark proper parses it with serde).
fn truth(dir: &std::path::Path) -> Option<RigidTransform> {
    let text = std::fs::read_to_string(dir.join("truth.json")).ok()?;
    let body = text.split("source_from_target").nth(1)?;
    let nums: Vec<f64> = body
        .split(|c: char| !(c.is_ascii_digit() || "+-.eE".contains(c)))
        .filter_map(|t| t.parse().ok())
        .take(16)
        .collect();
    (nums.len() == 16).then_some(())?;
    let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| nums[4 * r + c]));
    RigidTransform::from_rows(rows).ok()
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(dir), Some(kernel)) = (args.get(1), args.get(2)) else {
        return Err("usage: peer_kernels DIR normals|bvh|sor|icp|nn [REPS]".into());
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
            "icp" => {
                let t = read_ply_cloud(dir.join("target.ply")).map_err(|e| e.to_string())?;
                let s = read_ply_cloud(dir.join("source.ply")).map_err(|e| e.to_string())?;
                // The benchmark's options: Open3D's relative criteria of 1e-12.
                let o = IcpOptions {
                    relative_fitness: 1e-12,
                    relative_rmse: 1e-12,
                    ..IcpOptions::default()
                };
                let (ms, r) = time(reps, || {
                    PointToPlane::new(&t)
                        .and_then(|p| p.register(s.positions(), &RigidTransform::IDENTITY, &o))
                });
                let r = r.map_err(|e| e.to_string())?;
                println!(
                    "icp {}->{}: median {ms:.2} ms, {} iterations, fitness {:.4}, rmse {:.4} mm",
                    s.len(),
                    t.len(),
                    r.iterations,
                    r.fitness,
                    r.inlier_rmse * 1e3
                );
                if let Some(truth) = truth(dir) {
                    let d = r.target_from_source * truth;
                    println!(
                        "  against truth.json: {:.5} deg, {:.5} mm",
                        d.rotation_angle().to_degrees(),
                        d.translation().length() * 1e3
                    );
                }
            }
            "nn" => {
                let t = read_ply_cloud(dir.join("target.ply")).map_err(|e| e.to_string())?;
                let s = read_ply_cloud(dir.join("source.ply")).map_err(|e| e.to_string())?;
                let (ms, tree) = time(reps, || KdTree::build(t.positions()));
                let tree = tree.map_err(|e| e.to_string())?;
                println!("kd build {}: median {ms:.2} ms", t.len());
                let (ms, nn) = time(reps, || tree.nearest_batch(s.positions()));
                let mean = nn
                    .iter()
                    .flatten()
                    .map(|n| f64::from(n.distance_squared).sqrt())
                    .sum::<f64>()
                    / nn.len().max(1) as f64;
                println!(
                    "1-NN {} queries: median {ms:.2} ms, mean {:.4} mm",
                    s.len(),
                    mean * 1e3
                );
            }
            other => {
                return Err(format!(
                    "unknown kernel {other}; use normals, bvh, sor, icp or nn"
                ));
            }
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
