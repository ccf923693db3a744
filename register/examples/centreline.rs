//! Print the centreline found in a scan directory's scan.ply (and, with the demo's truth.json,
//! how far the elbow and arm start are from the truth):
//! `cargo run --release -p limbrig-register --example centreline -- SCAN_DIR [TRUTH_JSON]`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::Path::new(
        args.get(1)
            .ok_or("usage: centreline SCAN_DIR [TRUTH_JSON]")?,
    );
    let scan = limbrig_register::scandir::ScanDir::read(dir)?;
    let pts = limbrig_register::keypoints::centreline_points(&scan.cloud)?;
    let c = limbrig_register::keypoints::centreline(&pts, glam::DVec3::Z).ok_or("no centreline")?;
    println!(
        "points {}; forearm slices {} rms {:.2} mm; upper arm {:?}; flexion {:?} deg; gap {:?} mm",
        pts.len(),
        c.forearm.slices.len(),
        c.forearm.rms * 1e3,
        c.upper_arm.as_ref().map(|u| (u.slices.len(), u.rms * 1e3)),
        c.flexion.map(f64::to_degrees),
        c.axes_gap.map(|g| g * 1e3)
    );
    if let Some(t) = args.get(2) {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(t)?)?;
        let k = |i: usize| {
            let a = &v["keypoints_scan"][i];
            glam::DVec3::new(
                a[0].as_f64().unwrap_or(f64::NAN),
                a[1].as_f64().unwrap_or(f64::NAN),
                a[2].as_f64().unwrap_or(f64::NAN),
            )
        };
        let (e, s) = (k(21), k(22));
        println!(
            "elbow error {:?} mm; arm start error {:?} mm; true elbow to forearm axis {:.1} mm",
            c.elbow.map(|p| p.distance(e) * 1e3),
            c.arm_start.map(|p| p.distance(s) * 1e3),
            c.forearm.axis.distance(e) * 1e3
        );
    }
    Ok(())
}
