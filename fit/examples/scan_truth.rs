//! How far the scan's own points lie from the simulator's true surface, per region (hand =
//! beyond the true wrist along the forearm), against the scan-time truth and each
//! acquisition's: the floor under any fit's hand figure.
//!
//! `cargo run --release -p limbrig-fit --example scan_truth -- DEMO_DIR`

#![allow(clippy::unwrap_used, clippy::print_stdout)]

fn main() {
    let root = std::path::PathBuf::from(std::env::args().nth(1).unwrap());
    let input = limbrig_fit::input::read_scan_dir(&root.join("scan")).unwrap();
    let t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("truth/truth.json")).unwrap()).unwrap();
    let kp = |k: usize| {
        let a = t["keypoints_scan"][k].as_array().unwrap();
        glam::Vec3::new(
            a[0].as_f64().unwrap() as f32,
            a[1].as_f64().unwrap() as f32,
            a[2].as_f64().unwrap() as f32,
        )
    };
    let (w, e) = (kp(0), kp(21));
    let axis = (w - e).normalize();
    let hand: Vec<glam::Vec3> = input
        .points
        .iter()
        .filter(|p| (**p - w).dot(axis) > 0.0)
        .copied()
        .collect();
    println!(
        "{} scan points, {} on the hand",
        input.points.len(),
        hand.len()
    );
    let mut names = vec!["surface-scan.ply".to_owned()];
    for i in 1..=6 {
        names.push(format!("surface-acq-{i:04}-scan.ply"));
    }
    for n in names {
        let Ok(m) = limbrig_geometry::read_ply_mesh(root.join("truth").join(&n)) else {
            continue;
        };
        let b = limbrig_geometry::Bvh::build(&m).unwrap();
        let d: Vec<f32> = b
            .closest_points(&hand)
            .iter()
            .map(|c| c.map_or(0.0, |c| c.distance() * 1e3))
            .collect();
        let rms = (d.iter().map(|x| x * x).sum::<f32>() / d.len() as f32).sqrt();
        let mut s = d.clone();
        s.sort_by(f32::total_cmp);
        println!(
            "{n}: hand scan-to-truth RMS {rms:.2} mm, median {:.2}, 90 % {:.2}, 99 % {:.2}",
            s[s.len() / 2],
            s[s.len() * 9 / 10],
            s[s.len() * 99 / 100]
        );
    }
}
