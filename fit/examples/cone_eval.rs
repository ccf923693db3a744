//! The upper arm's cone against the simulator's truth, for cone-fit variants: per band along
//! the arm, the truth's mean signed distance to the cone (+ = the truth outside) and RMS, on
//! the side the scan saw (a scan point within 3 mm) and on the hidden side; and the cone's
//! perimeter halfway up against the report's true upper-arm circumference.
//!
//! `cargo run --release -p limbrig-fit --example cone_eval -- DEMO_DIR... -- VARIANT...`
//! VARIANT: knobs joined by `+` on round 4's tied cone: `free`, `default` (this round's), `asp=M/SD`, `hinge=SD`
//! (radians), `taper=M/SD` (m/m), `str=METRES`.

#![allow(clippy::unwrap_used, clippy::print_stdout)]

use glam::Vec3;
use limbrig_fit::prior::{self, ConeShape};

fn parse(v: &str) -> ConeShape {
    let mut s = ConeShape::TIED;
    for k in v.split('+') {
        let two = |x: &str| {
            let (a, b) = x.split_once('/').unwrap();
            (a.parse().unwrap(), b.parse().unwrap())
        };
        if k == "free" {
            s = ConeShape::FREE;
        } else if k == "default" {
            s = ConeShape::default();
        } else if k == "tied" {
            s.tied = true;
        } else if let Some(x) = k.strip_prefix("asp=") {
            s.aspect = Some(two(x));
        } else if let Some(x) = k.strip_prefix("hinge=") {
            s.hinge_sigma = Some(x.parse().unwrap());
        } else if let Some(x) = k.strip_prefix("taper=") {
            s.taper = Some(two(x));
        } else if let Some(x) = k.strip_prefix("centre=") {
            s.centre_sigma = (x != "none").then(|| x.parse().unwrap());
        } else if let Some(x) = k.strip_prefix("str=") {
            s.strength_m = x.parse().unwrap();
        }
    }
    s
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let split = args.iter().position(|a| a == "--").unwrap_or(args.len());
    let dirs = &args[..split];
    let variants: Vec<String> = if split < args.len() {
        args[split + 1..].to_vec()
    } else {
        vec!["tied".into()]
    };
    let mut total = vec![(0.0f64, 0usize, 0.0f64); variants.len()];
    for d in dirs {
        let root = std::path::PathBuf::from(d);
        let input = limbrig_fit::input::read_scan_dir(&root.join("scan")).unwrap();
        let truth = limbrig_geometry::read_ply_mesh(root.join("truth/surface-scan.ply")).unwrap();
        let true_circ = std::fs::read(root.join("report/report.json"))
            .ok()
            .and_then(|r| serde_json::from_slice::<serde_json::Value>(&r).ok())
            .and_then(|r| {
                r["truth"]["measurements"]
                    .as_array()?
                    .iter()
                    .find(|m| m["name"] == "upper_arm_circumference")?["truth"]
                    .as_f64()
            })
            .unwrap_or(f64::NAN);
        let kp = input.keypoints;
        // A wrist the registration missed: the model's (the fit's search found it; only the
        // forearm's direction counts).
        let w = kp[0].unwrap_or_else(|| {
            let t: serde_json::Value =
                serde_json::from_slice(&std::fs::read(root.join("model/keypoints.json")).unwrap())
                    .unwrap();
            let v = t["keypoints"][0]["position"].as_array().unwrap();
            Vec3::new(
                v[0].as_f64().unwrap() as f32,
                v[1].as_f64().unwrap() as f32,
                v[2].as_f64().unwrap() as f32,
            )
        });
        let (e, a) = (kp[21].unwrap(), kp[22].unwrap());
        let st = limbrig_geometry::KdTree::build(&input.points).unwrap();
        let len = e.distance(a);
        let axis = (a - e) / len;
        let fore = (w - e).normalize();
        // Truth vertices on the upper arm from START to the arm start, their band and seen flag.
        let tv: Vec<(Vec3, usize, bool)> = truth
            .vertices()
            .iter()
            .filter_map(|&q| {
                let d = q - e;
                let t = d.dot(axis);
                if t < prior::START * len || t > len {
                    return None;
                }
                let du = (d - axis * t).length();
                let tf = d.dot(fore).max(0.0);
                if du > (d - fore * tf).length() {
                    return None;
                }
                let f = t / len;
                let b = if f < 0.55 {
                    0
                } else if f < 0.8 {
                    1
                } else {
                    2
                };
                Some((q, b, st.nearest_within(q, 0.003).is_some()))
            })
            .collect();
        let name = root.file_name().unwrap().to_string_lossy().to_string();
        if std::env::var_os("TIME").is_some() {
            // CPU per cone fit (the forearm's cone given, as `prior::apply_with` has it).
            let cpu = || -> f64 {
                let s = std::fs::read_to_string("/proc/self/stat").unwrap();
                let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
                (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) * 10.0
            };
            let fore = prior::Elbow::fit(&input.points, e, w, a);
            for v in &variants {
                let shape = parse(v);
                let c0 = cpu();
                let reps = 50;
                for _ in 0..reps {
                    std::hint::black_box(prior::fit_upper_cone_with(
                        &input.points,
                        e,
                        a,
                        w,
                        &shape,
                        fore.as_ref().map(|f| &f.fore),
                    ));
                }
                println!(
                    "{name:32} {v:28} cpu {:.1} ms per fit",
                    (cpu() - c0) / f64::from(reps)
                );
            }
        }
        for (vi, v) in variants.iter().enumerate() {
            let shape = parse(v);
            let Some((c, rms, _, n)) = prior::fit_upper_cone(&input.points, e, a, w, &shape) else {
                println!("{name:32} {v:28} no cone");
                continue;
            };
            // [band][seen] = (sum d, sum d^2, n)
            let mut acc = [[(0.0f64, 0.0f64, 0usize); 2]; 3];
            for &(q, b, seen) in &tv {
                let m = c.project(q);
                let s = if c.rho(q) > 1.0 { 1.0 } else { -1.0 };
                let dd = f64::from(s * m.distance(q)) * 1e3;
                let x = &mut acc[b][usize::from(!seen)];
                x.0 += dd;
                x.1 += dd * dd;
                x.2 += 1;
            }
            let cell = |x: (f64, f64, usize)| {
                if x.2 == 0 {
                    "   -   ".to_string()
                } else {
                    format!("{:+.1}/{:.1}", x.0 / x.2 as f64, (x.1 / x.2 as f64).sqrt())
                }
            };
            let hid = acc.iter().fold((0.0, 0.0, 0usize), |s, b| {
                (s.0 + b[1].0, s.1 + b[1].1, s.2 + b[1].2)
            });
            let seen = acc.iter().fold((0.0, 0.0, 0usize), |s, b| {
                (s.0 + b[0].0, s.1 + b[0].1, s.2 + b[0].2)
            });
            // The cone's perimeter halfway (Ramanujan).
            let t = f64::from(len) * 0.5;
            let (ax, bx) = (c.p[4] + c.p[5] * t, c.p[6] + c.p[7] * t);
            let h = ((ax - bx) / (ax + bx)).powi(2);
            let per = std::f64::consts::PI
                * (ax + bx)
                * (1.0 + 3.0 * h / (10.0 + (4.0 - 3.0 * h).sqrt()))
                * 1e3;
            let hr = (hid.1 / hid.2.max(1) as f64).sqrt();
            total[vi].0 += hr * hr;
            total[vi].1 += 1;
            total[vi].2 += (per - true_circ).powi(2);
            println!(
                "{name:32} {v:28} n {n:4} rms {:.2} | hidden {} [{} {} {}] seen {} | mid perimeter {per:.1} truth {true_circ:.1} ({:+.1}) asp {:.3}",
                rms * 1e3,
                cell(hid),
                cell(acc[0][1]),
                cell(acc[1][1]),
                cell(acc[2][1]),
                cell(seen),
                per - true_circ,
                bx.min(ax) / bx.max(ax),
            );
        }
    }
    for (v, t) in variants.iter().zip(&total) {
        println!(
            "TOTAL {v:28} hidden rms over cases {:.2} mm, perimeter rms {:.1} mm ({} cases)",
            (t.0 / t.1.max(1) as f64).sqrt(),
            (t.2 / t.1.max(1) as f64).sqrt(),
            t.1
        );
    }
}
