//! Refine a scan directory's finger landmarks from its scan.ply and score them against the
//! demo's truth.json (before and after, split along / across each phalanx):
//! `cargo run --release -p limbrig-register --example fingers -- SCAN_DIR TRUTH_JSON [--json]`.

use glam::DVec3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: fingers SCAN_DIR TRUTH_JSON [--json]";
    let dir = std::path::Path::new(args.get(1).ok_or(usage)?);
    let truth = args.get(2).ok_or(usage)?;
    let scan = limbrig_register::scandir::ScanDir::read(dir)?;
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(truth)?)?;
    let t = |i: usize| {
        let a = &v["keypoints_scan"][i];
        DVec3::new(
            a[0].as_f64().unwrap_or(f64::NAN),
            a[1].as_f64().unwrap_or(f64::NAN),
            a[2].as_f64().unwrap_or(f64::NAN),
        )
    };
    let normals = scan.cloud.normals().ok_or("scan without normals")?;
    // KEYPOINTS=FILE: start from these keypoints (e.g. the register's before its refinement).
    let mut k = match std::env::var_os("KEYPOINTS") {
        Some(f) => limbrig_register::scandir::Keypoints::from_json(
            &std::fs::read_to_string(&f)?,
            std::path::Path::new(&f),
        )?,
        None => scan.keypoints.clone(),
    };
    let before = k.clone();
    // Once to warm the thread pool, then timed; FINGERS_REPS=N runs it N more times (for the
    // CPU time, which the shared machine's load does not inflate: `time` it against N=0).
    let _ = limbrig_register::fingers::refine(&mut k.clone(), scan.cloud.positions(), normals);
    let reps: usize = std::env::var("FINGERS_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    for _ in 0..reps {
        let _ = limbrig_register::fingers::refine(&mut k.clone(), scan.cloud.positions(), normals);
    }
    let start = std::time::Instant::now();
    let r = limbrig_register::fingers::refine(&mut k, scan.cloud.positions(), normals);
    let ms = start.elapsed().as_secs_f64() * 1e3;
    // KEYPOINTS_OUT=FILE: write the refined keypoints there.
    if let Some(f) = std::env::var_os("KEYPOINTS_OUT") {
        std::fs::write(f, k.to_json().to_string())?;
    }
    // The phalanx each landmark is scored along (true directions).
    let dir_of = |i: usize| {
        let f = (i - 1) / 4;
        let j = (i - 1) % 4;
        let base = 1 + 4 * f;
        let (a, b) = if j < 3 {
            (base + j, base + j + 1)
        } else {
            (base + 2, base + 3)
        };
        let (a, b) = if f == 0 && j == 0 { (1, 2) } else { (a, b) };
        (t(b) - t(a)).normalize()
    };
    let split = |p: DVec3, i: usize| {
        let e = (p - t(i)) * 1e3;
        let u = dir_of(i);
        let al = e.dot(u);
        (e.length(), al, (e - u * al).length())
    };
    let mut rows = Vec::new();
    let mut found = Vec::new();
    for i in 1..21 {
        if before.0[i].point().is_none()
            && let Some(p) = k.0[i].point()
        {
            found.push((i, split(p, i)));
        }
        let (Some(p0), Some(p1)) = (before.0[i].point(), k.0[i].point()) else {
            continue;
        };
        let (e0, a0, c0) = split(p0, i);
        let (e1, a1, c1) = split(p1, i);
        rows.push((i, e0, a0, c0, e1, a1, c1));
    }
    // Angles between successive segments, model vs truth.
    let ang = |p: &dyn Fn(usize) -> Option<DVec3>, a: usize, b: usize, c: usize| {
        let (a, b, c) = (p(a)?, p(b)?, p(c)?);
        Some((b - a).angle_between(c - b).to_degrees())
    };
    let p0 = |i: usize| before.0[i].point();
    let p1 = |i: usize| k.0[i].point();
    let pt = |i: usize| Some(t(i));
    let mut angles = Vec::new();
    for d in 0..5 {
        let b = 1 + 4 * d;
        let names = if d == 0 {
            ["mcp", "ip"]
        } else {
            ["pip", "dip"]
        };
        for (name, a, m, c) in [(names[0], b, b + 1, b + 2), (names[1], b + 1, b + 2, b + 3)] {
            if let (Some(x0), Some(x1), Some(xt)) =
                (ang(&p0, a, m, c), ang(&p1, a, m, c), ang(&pt, a, m, c))
            {
                angles.push((d, name, x0 - xt, x1 - xt));
            }
        }
    }
    if args.iter().any(|a| a == "--json") {
        let j = serde_json::json!({
            "ms": ms,
            "moved": r.count(),
            "rows": rows.iter().map(|r| serde_json::json!([r.0, r.1, r.2, r.3, r.4, r.5, r.6])).collect::<Vec<_>>(),
            "found": found.iter().map(|(i, e)| serde_json::json!([i, e.0, e.1, e.2])).collect::<Vec<_>>(),
            "angles": angles.iter().map(|a| serde_json::json!([a.0, a.1, a.2, a.3])).collect::<Vec<_>>(),
        });
        println!("{j}");
        return Ok(());
    }
    println!("refined {} landmarks in {ms:.1} ms", r.count());
    for (d, axes) in r.axes.iter().enumerate() {
        for (s, a) in axes.iter().enumerate() {
            if let Some(a) = a {
                println!(
                    "  digit {d} phalanx {s}: {} centres, rms {:.2} mm, radius {:.1} mm",
                    a.points,
                    a.rms * 1e3,
                    a.radius * 1e3
                );
            }
        }
    }
    for (i, e0, a0, c0, e1, a1, c1) in &rows {
        println!(
            "  {:12} {e0:4.1} ({a0:+4.1} | {c0:3.1})  ->  {e1:4.1} ({a1:+4.1} | {c1:3.1}) mm",
            limbrig_geometry::keypoints::KEYPOINT_NAMES[*i]
        );
    }
    for (i, (e, a, c)) in &found {
        println!(
            "  {:12} found: {e:4.1} ({a:+4.1} | {c:3.1}) mm",
            limbrig_geometry::keypoints::KEYPOINT_NAMES[*i]
        );
    }
    for (d, name, x0, x1) in &angles {
        println!("  digit {d} {name}: angle error {x0:+5.1} -> {x1:+5.1} deg");
    }
    Ok(())
}
