//! `limbrig bench geometry`: time the geometry kernels on one thread on the standard peer inputs.
//!
//! The inputs come from `../shared/peers/make_inputs.py --out DIR` (target.ply with normals,
//! source.ply, mesh.ply, queries.ply, big.ply, truth.json). Each row runs the same operation as
//! `../shared/peers/open3d_peer.py` on the same files: one warm-up, then `reps` timed runs
//! (median, min, max wall milliseconds), inside a rayon pool of exactly one thread.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use limbrig_geometry::icp::{IcpOptions, PointToPlane, RobustKernel, StopReason};
use limbrig_geometry::normals::{NormalOptions, Orientation, estimate_normals};
use limbrig_geometry::outlier::statistical_outlier_removal;
use limbrig_geometry::voxel::voxel_downsample;
use limbrig_geometry::{Bvh, KdTree, PointCloud, RigidTransform, TriangleMesh};
use serde::Serialize;

/// Options of the geometry benchmark.
#[derive(Debug, Clone)]
pub struct GeometryBenchOptions {
    /// Directory holding the standard inputs.
    pub inputs: PathBuf,
    /// Timed repetitions per kernel (after one warm-up); outlier removal uses half.
    pub reps: usize,
}

/// One benchmark row (the same fields as the peer's JSON rows).
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    /// Operation name, matching the peer's.
    pub op: String,
    /// Input size, human readable.
    pub size: String,
    /// Median wall time, milliseconds.
    pub median_ms: f64,
    /// Fastest run, milliseconds.
    pub min_ms: f64,
    /// Slowest run, milliseconds.
    pub max_ms: f64,
    /// Quality figures (free text, `key=value` pairs).
    pub quality: String,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// "limbrig".
    pub tool: String,
    /// Crate version.
    pub version: String,
    /// Threads used (always 1).
    pub threads: usize,
    /// Timed repetitions.
    pub reps: usize,
    /// One row per kernel.
    pub rows: Vec<BenchRow>,
    /// Operations the peer runs that limbrig does not implement.
    pub not_implemented: Vec<String>,
}

fn timed<T>(reps: usize, mut f: impl FnMut() -> Result<T>) -> Result<(f64, f64, f64, T)> {
    let mut out = f()?; // warm-up
    let mut ts = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        out = f()?;
        ts.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    ts.sort_by(f64::total_cmp);
    let n = ts.len();
    let median = if n % 2 == 1 {
        ts[n / 2]
    } else {
        0.5 * (ts[n / 2 - 1] + ts[n / 2])
    };
    Ok((median, ts[0], ts[n - 1], out))
}

fn row(op: &str, size: String, t: (f64, f64, f64), quality: String) -> BenchRow {
    let r2 = |v: f64| (v * 100.0).round() / 100.0;
    BenchRow {
        op: op.to_owned(),
        size,
        median_ms: r2(t.0),
        min_ms: r2(t.1),
        max_ms: r2(t.2),
        quality,
    }
}

#[derive(serde::Deserialize)]
struct Truth {
    source_from_target: [[f64; 4]; 4],
}

fn load_cloud(dir: &Path, name: &str) -> Result<PointCloud> {
    let p = dir.join(name);
    limbrig_geometry::read_ply_cloud(&p).with_context(|| format!("reading {}", p.display()))
}

/// Run the benchmark (on a one-thread rayon pool) and return the rows.
///
/// # Errors
/// Missing or unreadable inputs, or a kernel failing on them.
pub fn run_geometry(options: &GeometryBenchOptions) -> Result<BenchReport> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .context("building the one-thread rayon pool")?;
    pool.install(|| run_inner(options))
}

fn run_inner(o: &GeometryBenchOptions) -> Result<BenchReport> {
    let dir = &o.inputs;
    if !dir.is_dir() {
        bail!(
            "input directory {} does not exist; make it with \
             `python3 ../shared/peers/make_inputs.py --out {}`",
            dir.display(),
            dir.display()
        );
    }
    let reps = o.reps.max(1);
    let truth_path = dir.join("truth.json");
    let truth: Truth = serde_json::from_slice(
        &std::fs::read(&truth_path).with_context(|| format!("reading {}", truth_path.display()))?,
    )
    .with_context(|| format!("parsing {}", truth_path.display()))?;
    let source_from_target = RigidTransform::from_rows(truth.source_from_target)
        .with_context(|| format!("{}: source_from_target", truth_path.display()))?;
    let target = load_cloud(dir, "target.ply")?;
    let source = load_cloud(dir, "source.ply")?;
    let big = load_cloud(dir, "big.ply")?;
    let queries = load_cloud(dir, "queries.ply")?;
    let mesh_path = dir.join("mesh.ply");
    let mesh: TriangleMesh = limbrig_geometry::read_ply_mesh(&mesh_path)
        .with_context(|| format!("reading {}", mesh_path.display()))?;
    if target.normals().is_none() {
        bail!(
            "{}/target.ply has no normals; regenerate the inputs",
            dir.display()
        );
    }
    let mut rows = Vec::new();

    // Normals, k = 20, unoriented (as Open3D's estimate_normals without orientation).
    let nopt = NormalOptions {
        k: 20,
        orientation: Orientation::Unoriented,
    };
    let t = timed(reps, || Ok(estimate_normals(source.positions(), &nopt)?))?;
    rows.push(row(
        "normals_knn20",
        format!("{} pts", source.len()),
        (t.0, t.1, t.2),
        String::new(),
    ));

    // ICP point-to-plane, 30 iterations max, 5 mm, from identity; target tree built inside
    // the timing (Open3D builds its KDTreeFlann inside registration_icp too).
    let iopt = IcpOptions {
        max_correspondence_distance: 0.005,
        max_iterations: 30,
        kernel: RobustKernel::L2,
        relative_fitness: 1e-12,
        relative_rmse: 1e-12,
        ..IcpOptions::default()
    };
    let t = timed(reps, || {
        let p2p = PointToPlane::new(&target)?;
        Ok(p2p.register(source.positions(), &RigidTransform::IDENTITY, &iopt)?)
    })?;
    let r = &t.3;
    // The peer's measure: the residual of estimate * truth.
    let d = r.target_from_source * source_from_target;
    let stop = match r.stop_reason {
        StopReason::MaxIterations => "max_iterations".to_owned(),
        StopReason::SmallStep => format!(
            "step<{:.0e}rad&{:.0e}m",
            iopt.min_rotation_step, iopt.min_translation_step
        ),
        StopReason::SmallChange => "rel_change<1e-12".to_owned(),
    };
    rows.push(row(
        "icp_point_to_plane_30it",
        format!("{}->{}", source.len(), target.len()),
        (t.0, t.1, t.2),
        format!(
            "rot_err_deg={:.4} trans_err_mm={:.4} rmse_mm={:.3} iterations={} stop={} \
             fitness={:.4} condition={:.0}",
            d.rotation_angle().to_degrees(),
            d.translation().length() * 1e3,
            r.inlier_rmse * 1e3,
            r.iterations,
            stop,
            r.fitness,
            r.degeneracy().condition_number,
        ),
    ));

    // k-d tree build over the target; 1-NN of every source point.
    let t = timed(reps, || Ok(KdTree::build(target.positions())?))?;
    rows.push(row(
        "kdtree_build",
        format!("{} pts", target.len()),
        (t.0, t.1, t.2),
        String::new(),
    ));
    let tree = t.3;
    let t = timed(reps, || {
        let mut sum = 0.0f64;
        let mut found = 0usize;
        for n in tree.nearest_batch(source.positions()).into_iter().flatten() {
            sum += f64::from(n.distance_squared).sqrt();
            found += 1;
        }
        Ok((sum, found))
    })?;
    rows.push(row(
        "kdtree_1nn",
        format!("{} queries", source.len()),
        (t.0, t.1, t.2),
        format!("mean_nn_mm={:.4}", t.3.0 / t.3.1.max(1) as f64 * 1e3),
    ));

    // BVH build over the mesh; closest points of the queries.
    let t = timed(reps, || Ok(Bvh::build(&mesh)?))?;
    rows.push(row(
        "mesh_bvh_build",
        format!("{} tris", mesh.triangle_count()),
        (t.0, t.1, t.2),
        format!("nodes={}", t.3.node_count()),
    ));
    let bvh = t.3;
    let t = timed(reps, || Ok(bvh.closest_points(queries.positions())))?;
    let mean_d =
        t.3.iter()
            .flatten()
            .map(|c| f64::from(c.distance()))
            .sum::<f64>()
            / t.3.len().max(1) as f64;
    rows.push(row(
        "closest_point_on_mesh",
        format!("{} queries / {} tris", queries.len(), mesh.triangle_count()),
        (t.0, t.1, t.2),
        format!("mean_dist_mm={:.4}", mean_d * 1e3),
    ));

    // 1 mm voxel grid on the big cloud.
    let t = timed(reps, || Ok(voxel_downsample(&big, 0.001)?))?;
    rows.push(row(
        "voxel_downsample_1mm",
        format!("{} pts", big.len()),
        (t.0, t.1, t.2),
        format!("voxels={}", t.3.len()),
    ));

    // Statistical outlier removal, k = 20, 2 sigma.
    let t = timed((reps / 2).max(1), || {
        Ok(statistical_outlier_removal(big.positions(), 20, 2.0)?)
    })?;
    rows.push(row(
        "statistical_outlier_removal_k20",
        format!("{} pts", big.len()),
        (t.0, t.1, t.2),
        format!("removed={}", t.3.removed()),
    ));

    Ok(BenchReport {
        tool: "limbrig".to_owned(),
        version: env!("CARGO_PKG_VERSION").to_owned(),
        threads: 1,
        reps,
        rows,
        not_implemented: vec!["poisson_depth8 (surface reconstruction is not implemented)".into()],
    })
}

/// The report as text lines, like the peer's.
#[must_use]
pub fn format_report(r: &BenchReport) -> String {
    use std::fmt::Write as _;
    let mut s = format!(
        "limbrig {}, 1 thread, {} reps after 1 warm-up\n",
        r.version, r.reps
    );
    for row in &r.rows {
        let _ = writeln!(
            s,
            "{:34} {:34} median {:10.2} ms  (min {:.2}, max {:.2})  {}",
            row.op, row.size, row.median_ms, row.min_ms, row.max_ms, row.quality
        );
    }
    for n in &r.not_implemented {
        let _ = writeln!(s, "not implemented: {n}");
    }
    s
}

/// `limbrig bench register SESSION`: registration of a stored session, `reps` timed runs after
/// one warm-up (the session is read and decoded once, outside the timing, as the peer loads its
/// clouds before timing), with the machine's threads (rayon's default pool) or `threads`.
///
/// # Errors
/// Reading the session or registering it.
pub fn run_register(
    session: &Path,
    reps: usize,
    threads: Option<usize>,
) -> Result<serde_json::Value> {
    let s = crate::session::Session::open(session)
        .with_context(|| format!("opening session {}", session.display()))?;
    let inputs = crate::register::inputs(&s)?;
    let pool = {
        let mut b = rayon::ThreadPoolBuilder::new();
        if let Some(t) = threads {
            b = b.num_threads(t);
        }
        b.build().context("building the thread pool")?
    };
    let opts = limbrig_register::RegisterOptions::default();
    let once = || pool.install(|| limbrig_register::register(&inputs, &opts));
    let warm = once()?;
    let mut times = Vec::new();
    let mut last = warm;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        last = once()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(serde_json::json!({
        "op": "register",
        "session": session.display().to_string(),
        "acquisitions": inputs.len(),
        "points": inputs.iter().map(|a| a.cloud.len()).sum::<usize>(),
        "threads": pool.current_num_threads(),
        "median_ms": times[times.len() / 2],
        "min_ms": times[0],
        "max_ms": times[times.len() - 1],
        "stage_ms_last_run": last.timings_ms.iter().map(|(k, v)| ((*k).to_string(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
        "poses": last.acquisitions.iter().map(|a| a.scan_from_ring.to_rows()).collect::<Vec<_>>(),
    }))
}

/// `limbrig bench fit INPUT`: time the whole `limbrig fit` (register, fit, report, every file
/// written) on a stored session or scan directory, `reps` times after one warm-up, each into a
/// fresh directory under `scratch` (removed afterwards). Prints the median, min and max of the
/// whole command and the median of each stage.
///
/// # Errors
/// The pipeline's, and scratch-directory I/O.
pub fn run_fit(
    input: &Path,
    reps: usize,
    scratch: &Path,
    options: &crate::pipeline::Options,
) -> Result<serde_json::Value> {
    let detected = crate::pipeline::Input::detect(input)?;
    let base = scratch.join(format!("limbrig-bench-fit-{}", std::process::id()));
    std::fs::create_dir(&base)
        .with_context(|| format!("creating the scratch directory {}", base.display()))?;
    let result = (|| -> Result<serde_json::Value> {
        let mut totals = Vec::new();
        let mut stages: Vec<(String, Vec<f64>)> = Vec::new();
        let mut last = None;
        for k in 0..=reps.max(1) {
            let out = base.join(format!("run-{k}"));
            let t = Instant::now();
            let o = crate::pipeline::run(&detected, &out, options, &mut |_| {})?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            std::fs::remove_dir_all(&out).with_context(|| format!("removing {}", out.display()))?;
            if k == 0 {
                continue; // warm-up: page cache, allocator, thread pool
            }
            totals.push(ms);
            for (name, v) in &o.timings_ms {
                match stages.iter_mut().find(|(n, _)| n == name) {
                    Some((_, list)) => list.push(*v),
                    None => stages.push((name.clone(), vec![*v])),
                }
            }
            last = Some(o);
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let total = median(&mut totals);
        Ok(serde_json::json!({
            "op": "fit",
            "input": input.display().to_string(),
            "threads": rayon::current_num_threads(),
            "reps": totals.len(),
            "median_ms": total,
            "min_ms": totals[0],
            "max_ms": totals[totals.len() - 1],
            "stage_median_ms": stages.iter_mut().map(|(n, v)| (n.clone(), serde_json::json!(median(v)))).collect::<serde_json::Map<_, _>>(),
            "table1_scan": last.as_ref().and_then(|o| o.table1_scan.clone()),
        }))
    })();
    let _ = std::fs::remove_dir_all(&base);
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_inputs_say_how_to_make_them() {
        let o = GeometryBenchOptions {
            inputs: PathBuf::from("/nonexistent/limbrig-bench-inputs"),
            reps: 1,
        };
        let e = run_geometry(&o).unwrap_err();
        assert!(format!("{e:#}").contains("make_inputs.py"), "{e:#}");
    }

    #[test]
    fn timing_reports_median_min_max() {
        let mut n = 0;
        let (med, min, max, out) = timed(4, || {
            n += 1;
            Ok(n)
        })
        .unwrap();
        assert_eq!(out, 5, "one warm-up plus four timed runs");
        assert!(min <= med && med <= max);
    }
}
