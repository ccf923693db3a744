//! Register a demo's session from its export and score it against the demo's truth, without the
//! CLI: `limbrig session export DEMO/session --out EXPORT` once, then
//! `cargo run --release -p limbrig-register --example regeval -- EXPORT DEMO/truth [--json]`.
//! Prints the registration's figures per acquisition and the keypoints' errors (the same scorer
//! as `limbrig demo`, `limbrig_sim::truth::score`), with the truth taken in the demo's scan frame.

use std::path::Path;

use glam::{DVec3, Vec3};
use limbrig_geometry::RigidTransform;
use limbrig_geometry::keypoints::HAND_LANDMARK_COUNT;
use limbrig_register::{AcquisitionInput, RegisterOptions, register};
use limbrig_sim::truth::{AcqTruth, Estimate, Registered, Truth, score};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn mat(v: &serde_json::Value) -> Res<RigidTransform> {
    let rows: Vec<[f64; 4]> = serde_json::from_value(v.clone())?;
    let r: [[f64; 4]; 4] = rows.try_into().map_err(|_| "a 4x4 matrix")?;
    Ok(RigidTransform::from_rows(r)?)
}

fn v3(v: &serde_json::Value) -> Option<Vec3> {
    let a = v.as_array()?;
    Some(Vec3::new(
        a.first()?.as_f64()? as f32,
        a.get(1)?.as_f64()? as f32,
        a.get(2)?.as_f64()? as f32,
    ))
}

/// This process's CPU time (user + system), milliseconds (Linux; 0 elsewhere): the load of the
/// shared machine inflates wall time, not this.
fn cpu_ms() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1.split_whitespace().collect::<Vec<_>>();
            let u: f64 = rest.get(11)?.parse().ok()?;
            let k: f64 = rest.get(12)?.parse().ok()?;
            Some((u + k) * 10.0)
        })
        .unwrap_or(0.0)
}

/// One acquisition's relative translation error split along the true forearm axis and across.
struct AlongSplit {
    seq: u32,
    /// The ring's true offset from the reference acquisition's along the arm, mm.
    separation_mm: f64,
    /// How much longer the estimated offset along the arm is than the true one, mm (positive:
    /// the registration stretched the arm).
    stretch_mm: f64,
    /// The error across the arm, mm.
    across_mm: f64,
}

/// The gauge-free relative translation error (truth minus estimate, in the reference
/// acquisition's true ring frame), split along the true elbow-to-wrist axis and across it.
fn along_split(
    truth: &Truth,
    reg: &limbrig_register::Registration,
    wrist: DVec3,
    elbow: DVec3,
) -> Vec<AlongSplit> {
    let Some(a0) = reg.acquisitions.first() else {
        return Vec::new();
    };
    let ring = |seq: u32| {
        truth
            .acquisitions
            .get(seq.saturating_sub(1) as usize)
            .map(|t| t.world_from_ring)
    };
    let Some(t0) = ring(a0.seq) else {
        return Vec::new();
    };
    let axis0 = t0
        .inverse()
        .transform_vector((wrist - elbow).normalize_or(DVec3::X));
    reg.acquisitions
        .iter()
        .filter_map(|a| {
            let e_true = t0.inverse() * ring(a.seq)?;
            let e_est = a0.scan_from_ring.inverse() * a.scan_from_ring;
            let dv = e_true.translation() - e_est.translation();
            let sep = e_true.translation().dot(axis0);
            let along = dv.dot(axis0);
            Some(AlongSplit {
                seq: a.seq,
                separation_mm: sep * 1e3,
                stretch_mm: -along * sep.signum() * 1e3,
                across_mm: (dv - along * axis0).length() * 1e3,
            })
        })
        .collect()
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: regeval EXPORT_DIR TRUTH_DIR [--json]";
    let export = Path::new(args.get(1).ok_or(usage)?);
    let truth_dir = Path::new(args.get(2).ok_or(usage)?);
    let json_out = args.iter().any(|a| a == "--json");
    let lm: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(export.join("landmarks.json"))?)?;
    let names = limbrig_geometry::keypoints::KEYPOINT_NAMES;
    let mut inputs = Vec::new();
    for a in lm["acquisitions"]
        .as_array()
        .ok_or("landmarks.json: acquisitions")?
    {
        let seq = a["seq"].as_u64().ok_or("seq")? as u32;
        let file = format!("acq-{seq:04}.ply");
        let cloud = limbrig_geometry::ply::read_ply_cloud(export.join(&file))?;
        let landmarks: [Option<Vec3>; HAND_LANDMARK_COUNT] =
            std::array::from_fn(|i| v3(&a["fused"][names[i]]["position_m"]));
        inputs.push(AcquisitionInput {
            seq,
            file,
            cloud,
            landmarks,
            views: Vec::new(),
        });
    }
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(truth_dir.join("truth.json"))?)?;
    let kps: [Vec3; 23] =
        std::array::from_fn(|i| v3(&t["keypoints_scan"][i]).unwrap_or(Vec3::splat(f32::NAN)));
    let mut acqs = Vec::new();
    let mut reposed = false;
    let base = limbrig_geometry::ply::read_ply_mesh(truth_dir.join("surface-scan.ply"))?;
    for a in t["acquisitions"].as_array().ok_or("truth acquisitions")? {
        let mesh = match a["surface_scan"].as_str() {
            Some(f) => {
                reposed = true;
                limbrig_geometry::ply::read_ply_mesh(truth_dir.join(f))?
            }
            None => base.clone(),
        };
        acqs.push(AcqTruth {
            world_from_ring: mat(&a["scan_from_ring"])?,
            mesh_world: mesh,
            keypoints_world: kps,
        });
    }
    let truth = Truth {
        acquisitions: acqs,
        reposed,
    };
    let t0 = std::time::Instant::now();
    let c0 = cpu_ms();
    let reg = register(&inputs, &RegisterOptions::default())?;
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let cpu = cpu_ms() - c0;
    let by_seq = |seq: u32| inputs.iter().find(|i| i.seq == seq);
    let est = Estimate {
        acquisitions: reg
            .acquisitions
            .iter()
            .filter_map(|a| {
                Some(Registered {
                    seq: a.seq,
                    scan_from_ring: a.scan_from_ring,
                    points: by_seq(a.seq)?.cloud.positions(),
                })
            })
            .collect(),
        scan: reg.scan.positions(),
        scan_acquisition: &reg.scan_acquisition,
        keypoints: reg.keypoint_points(),
        arm_start_axis: reg.arm_start_axis(),
        hand_reference: reg.hand_reference(),
    };
    let s = score(&truth, &est)?;
    let split = along_split(&truth, &reg, kps[0].as_dvec3(), kps[21].as_dvec3());
    if json_out {
        let mut j = s.json.clone();
        j["wall_ms"] = serde_json::json!(wall);
        j["cpu_ms"] = serde_json::json!(cpu);
        j["timings_ms"] = serde_json::json!(reg.timings_ms);
        j["warnings"] = serde_json::json!(reg.warnings);
        j["along_split"] = serde_json::json!(
            split
                .iter()
                .map(
                    |a| serde_json::json!({"seq": a.seq, "separation_mm": a.separation_mm,
                    "stretch_mm": a.stretch_mm, "across_mm": a.across_mm})
                )
                .collect::<Vec<_>>()
        );
        j["seeds"] = serde_json::json!(
            reg.to_json("eval", limbrig_register::scandir::Side::Right)["acquisitions"]
                .as_array()
                .map(|v| v
                    .iter()
                    .map(|a| (a["seq"].clone(), a["seeded_by"].clone(), a["hand"].clone()))
                    .collect::<Vec<_>>())
        );
        println!("{j}");
    } else {
        for a in &s.acquisitions {
            println!(
                "acq {}: {:.3} deg / {:.3} mm; median {:.3} p95 {:.3} arm p95 {:.3} mm",
                a.seq, a.rotation_deg, a.translation_mm, a.median_mm, a.p95_mm, a.arm_p95_mm
            );
        }
        for l in &s.lines {
            println!("{l}");
        }
        for a in &split {
            println!(
                "along the arm {}: separation {:.1} mm, stretch {:+.3} mm ({:+.2} %), across {:.3} mm",
                a.seq,
                a.separation_mm,
                a.stretch_mm,
                if a.separation_mm.abs() > 1.0 {
                    100.0 * a.stretch_mm / a.separation_mm.abs()
                } else {
                    f64::NAN
                },
                a.across_mm
            );
        }
        let worst = |f: &dyn Fn(&limbrig_sim::truth::AcqScore) -> f64| {
            s.acquisitions.iter().map(f).fold(0.0, f64::max)
        };
        println!(
            "summary: worst {:.3} deg / {:.3} mm; stretch {:+.3} mm, across {:.3} mm; median {:.3} p95 {:.3} arm p95 {:.3} mm; cpu {cpu:.0} ms",
            worst(&|a| a.rotation_deg),
            worst(&|a| a.translation_mm),
            split
                .iter()
                .map(|a| a.stretch_mm)
                .fold(0.0, |m: f64, v| if v.abs() > m.abs() { v } else { m }),
            split.iter().map(|a| a.across_mm).fold(0.0, f64::max),
            worst(&|a| a.median_mm),
            worst(&|a| a.p95_mm),
            worst(&|a| a.arm_p95_mm),
        );
        for w in &reg.warnings {
            println!("warning: {w}");
        }
        let j = reg.to_json("eval", limbrig_register::scandir::Side::Right);
        for a in j["acquisitions"].as_array().into_iter().flatten() {
            println!(
                "seq {} seed {} hand {} hand_res {}",
                a["seq"], a["seeded_by"], a["hand"], a["hand_residual_mm"]
            );
        }
        let k: Vec<String> = s
            .keypoint_mm
            .iter()
            .enumerate()
            .map(|(i, e)| format!("{i}:{}", e.map_or("-".into(), |v| format!("{v:.1}"))))
            .collect();
        println!("keypoints {}", k.join(" "));
        println!(
            "wall {wall:.0} ms, cpu {cpu:.0} ms; timings {:?}",
            reg.timings_ms
        );
        if let (Some(c), Some((w, how))) = (&reg.centreline, reg.wrist_along) {
            let tw = kps[0].as_dvec3();
            let te = kps[21].as_dvec3();
            println!(
                "wrist along forearm axis {:.1} mm ({how}); true wrist {:.1} mm (off axis {:.1}); true elbow along {:.1}; scan distal end {:.1}",
                w * 1e3,
                c.forearm.axis.along(tw) * 1e3,
                c.forearm.axis.distance(tw) * 1e3,
                c.forearm.axis.along(te) * 1e3,
                reg.scan
                    .positions()
                    .iter()
                    .map(|p| c.forearm.axis.along(p.as_dvec3()))
                    .fold(f64::MIN, f64::max)
                    * 1e3
            );
        }
        if std::env::var("LR_LM").is_ok() {
            let tree = limbrig_geometry::KdTree::build(reg.scan.positions())?;
            let nor = reg.scan.normals().ok_or("normals")?;
            let pos = reg.scan.positions();
            // Signed depth below the skin (positive inside), and the skin's thickness there
            // along the inward normal is not known: print the depth only.
            let depth = |q: Vec3| -> (f32, f32) {
                let nb = tree.nearest(q).map(|n| n.index as usize).unwrap_or(0);
                (
                    -(q - pos[nb]).dot(nor[nb]) * 1e3,
                    (q - pos[nb]).length() * 1e3,
                )
            };
            for i in 0..HAND_LANDMARK_COUNT {
                let k = &reg.keypoints.0[i];
                let t = kps[i];
                let (td, tn) = depth(t);
                match k.point() {
                    Some(p) => {
                        let (d, nd) = depth(p.as_vec3());
                        println!(
                            "lm {i:2} {:12} err {:5.1} depth {:5.1} (near {:4.1}) truth depth {:5.1} (near {:4.1}) agreed {}/{} spread {:.1}",
                            names[i],
                            p.distance(t.as_dvec3()) * 1e3,
                            d,
                            nd,
                            td,
                            tn,
                            k.agreed,
                            k.seen,
                            k.spread_mm.unwrap_or(f64::NAN)
                        );
                    }
                    None => println!(
                        "lm {i:2} {:12} missing (seen {}); truth depth {td:5.1}",
                        names[i], k.seen
                    ),
                }
            }
        }
        if let Ok(path) = std::env::var("LR_DUMP") {
            let per: Vec<serde_json::Value> = reg
                .acquisitions
                .iter()
                .filter_map(|a| {
                    let inp = by_seq(a.seq)?;
                    Some(serde_json::json!({"seq": a.seq, "hand": a.hand == limbrig_register::HandStatus::LeftOut,
                        "landmarks": inp.landmarks.iter().map(|l| l.map(|p| a.scan_from_ring.transform_point(p.as_dvec3()).to_array())).collect::<Vec<_>>()}))
                })
                .collect();
            let j = serde_json::json!({
                "merged": reg.keypoints.0.iter().map(|k| k.position).collect::<Vec<_>>(),
                "agreed": reg.keypoints.0.iter().map(|k| (k.agreed, k.seen)).collect::<Vec<_>>(),
                "truth": kps.iter().map(|p| p.to_array()).collect::<Vec<_>>(),
                "per_acquisition": per,
            });
            std::fs::write(path, j.to_string())?;
        }
        if std::env::var("LR_UPPER").is_ok()
            && let Some(u) = reg.centreline.as_ref().and_then(|c| c.upper_arm.as_ref())
        {
            let te = kps[21].as_dvec3();
            let ts = kps[22].as_dvec3();
            println!(
                "true arm start along upper axis {:.1} mm, elbow {:.1}",
                u.axis.along(ts) * 1e3,
                u.axis.along(te) * 1e3
            );
            for sl in &u.slices {
                println!(
                    "  slice {:6.1} r {:5.1} n {}",
                    sl.along * 1e3,
                    sl.radius * 1e3,
                    sl.points
                );
            }
        }
        let _ = DVec3::ZERO;
    }
    Ok(())
}
