//! The thumb's fitted phalanx axes against the demo's true bone lines (the joint-centre lines of
//! truth.json): per phalanx the angle between them and how far the fitted axis passes from each
//! true joint centre, split into the bend plane (towards the bend +) and out of it. Starts from
//! the scan directory's keypoints (already refined: the axes come out close to the register's).
//! `cargo run --release -p limbrig-register --example thumb_axes -- SCAN_DIR TRUTH_JSON`.

use glam::DVec3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: thumb_axes SCAN_DIR TRUTH_JSON";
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
    let mut k = scan.keypoints.clone();
    let r = limbrig_register::fingers::refine(&mut k, scan.cloud.positions(), normals);
    // The thumb's bend plane at the IP (true): its normal, and per joint the bend's direction.
    let (mcp, ip, tip) = (t(2), t(3), t(4));
    let n = (ip - mcp).cross(tip - ip).normalize();
    let mut out = Vec::new();
    for (s, (a, b)) in [(1usize, (2usize, 3usize)), (2, (3, 4))] {
        let Some(ax) = r.axes[0][s] else {
            out.push(format!("phalanx {s}: none"));
            continue;
        };
        let u = (t(b) - t(a)).normalize();
        let inward = n.cross(u);
        let ang = ax.axis.direction.angle_between(u).to_degrees();
        // Signed tilt in the bend plane: + turns the axis towards the bend.
        let tilt = ax.axis.direction.dot(inward).asin().to_degrees();
        let off = |p: DVec3| {
            let q = ax.axis.at(ax.axis.along(p));
            let e = (q - p) * 1e3;
            (e.dot(inward), e.dot(n))
        };
        let (ia, oa) = off(t(a));
        let (ib, ob) = off(t(b));
        out.push(format!(
            "phalanx {s}: angle {ang:.1} deg (tilt to bend {tilt:+.1}), at proximal joint in {ia:+.2} out {oa:+.2}, at distal in {ib:+.2} out {ob:+.2} mm, radius {:.1} mm",
            ax.radius * 1e3
        ));
    }
    let ang = |p: &dyn Fn(usize) -> Option<DVec3>, a: usize, b: usize, c: usize| {
        let (a, b, c) = (p(a)?, p(b)?, p(c)?);
        Some((b - a).angle_between(c - b).to_degrees())
    };
    let pk = |i: usize| k.0[i].point();
    let pt = |i: usize| Some(t(i));
    // The MCP's with the true CMC (the register has none).
    let pkc = |i: usize| if i == 1 { Some(t(1)) } else { k.0[i].point() };
    if let (Some(m), Some(mt), Some(i), Some(it)) = (
        ang(&pkc, 1, 2, 3),
        ang(&pt, 1, 2, 3),
        ang(&pk, 2, 3, 4),
        ang(&pt, 2, 3, 4),
    ) {
        out.push(format!("angle err MCP {:+.2} IP {:+.2}", m - mt, i - it));
    }
    println!("{}", out.join(" | "));
    Ok(())
}
