//! The exact tests the issue names: sphere in sphere and offset plane (known deviations and
//! signs), a cylinder section's circumference, a bent cylinder's angle.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use glam::{DVec3, Vec3};
use limbrig_geometry::TriangleMesh;
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT};
use limbrig_geometry::synthetic;
use limbrig_report::deviation::{ModelSurface, SignMethod};
use limbrig_report::inputs::Keypoints;
use limbrig_report::measure;
use limbrig_report::stats::Stats;
use limbrig_template::Side;

fn sphere_mesh(r: f32) -> TriangleMesh {
    let (v, t) = synthetic::uv_sphere(Vec3::ZERO, r, 256, 512);
    TriangleMesh::new(v, t).unwrap()
}

fn deviations_mm(model: &TriangleMesh, points: &[Vec3]) -> Vec<f64> {
    let s = ModelSurface::new(model).unwrap();
    assert_eq!(s.sign_method, SignMethod::PseudoNormal);
    s.deviations(points)
        .into_iter()
        .map(|d| f64::from(d.unwrap().deviation_m) * 1e3)
        .collect()
}

/// The uv sphere's chords lie inside the true sphere by at most r (1 - cos(pi / 256)).
const CHORD_MM: f64 = 50.0 * (1.0 - 0.999_924_7);

#[test]
fn sphere_inside_a_sphere_gives_the_radius_difference_with_the_papers_sign() {
    let (dirs, _) = synthetic::sphere(5000, Vec3::ZERO, 1.0, 3);
    // The model (r = 50 mm) outside a scan of r = 47 mm: the model surface is outside the
    // scan, so every deviation is +3 mm (red).
    let model = sphere_mesh(0.050);
    let inner: Vec<Vec3> = dirs.iter().map(|d| *d * 0.047).collect();
    let st = Stats::of(&deviations_mm(&model, &inner));
    assert_eq!(st.positive_count, 5000);
    assert!((st.mean_mm - 3.0).abs() < CHORD_MM + 1e-3, "{}", st.mean_mm);
    assert!(st.std_mm < 0.005);
    assert!((st.mean_positive_mm - 3.0).abs() < CHORD_MM + 1e-3);
    assert_eq!(st.mean_negative_mm, 0.0);
    // The model (r = 50 mm) inside a scan of r = 52 mm: -2 mm everywhere (blue).
    let outer: Vec<Vec3> = dirs.iter().map(|d| *d * 0.052).collect();
    let st = Stats::of(&deviations_mm(&model, &outer));
    assert_eq!(st.negative_count, 5000);
    assert!((st.mean_mm + 2.0).abs() < CHORD_MM + 1e-3, "{}", st.mean_mm);
    assert!((st.rms_mm - 2.0).abs() < CHORD_MM + 1e-3);
    // Half and half: mean 0.5, positive mean +3, negative mean -2, |d| 2.5, std 2.5.
    let mixed: Vec<Vec3> = dirs
        .iter()
        .enumerate()
        .map(|(i, d)| *d * if i % 2 == 0 { 0.047 } else { 0.052 })
        .collect();
    let st = Stats::of(&deviations_mm(&model, &mixed));
    assert!((st.mean_mm - 0.5).abs() < 2e-3);
    assert!((st.mean_abs_mm - 2.5).abs() < 2e-3);
    assert!((st.std_mm - 2.5).abs() < 2e-3);
    assert!((st.p95_abs_mm - 3.0).abs() < 2e-3);
    assert_eq!(st.histogram.counts.iter().sum::<u64>(), 5000);
    // +3 mm falls in bin 32 ([3.0, 3.25)) or just under it, -2 in bin 12.
    assert_eq!(st.histogram.counts[12] + st.histogram.counts[11], 2500);
}

/// A closed slab 400 x 400 mm, 40 mm thick, its top face at z = 0, 4 x 4 triangles per face.
fn slab() -> TriangleMesh {
    let (v, t) =
        limbrig_geometry::synthetic::cuboid(Vec3::new(-0.2, -0.2, -0.04), Vec3::new(0.2, 0.2, 0.0));
    TriangleMesh::new(v, t).unwrap()
}

#[test]
fn offset_plane_gives_the_offset_exactly_with_the_papers_sign() {
    let model = slab();
    let mut rng = synthetic::SplitMix64::new(9);
    let grid = |z: f32, rng: &mut synthetic::SplitMix64| -> Vec<Vec3> {
        (0..2000)
            .map(|_| {
                Vec3::new(
                    rng.range(-0.15, 0.15) as f32,
                    rng.range(-0.15, 0.15) as f32,
                    z,
                )
            })
            .collect()
    };
    // A scan 1.5 mm above the model's top: the model lies inside the scan, -1.5 mm.
    let above = deviations_mm(&model, &grid(0.0015, &mut rng));
    assert!(
        above.iter().all(|d| (d + 1.5).abs() < 1e-4),
        "{:?}",
        &above[..3]
    );
    // A scan 0.7 mm below the top (inside the model): the model is outside, +0.7 mm.
    let below = deviations_mm(&model, &grid(-0.0007, &mut rng));
    assert!(below.iter().all(|d| (d - 0.7).abs() < 1e-4));
    let st = Stats::of(&[above, below].concat());
    assert!((st.mean_mm - (-1.5 + 0.7) / 2.0).abs() < 1e-4);
    assert!((st.mean_positive_mm - 0.7).abs() < 1e-4);
    assert!((st.mean_negative_mm + 1.5).abs() < 1e-4);
    assert!((st.std_mm - 1.1).abs() < 1e-4);
}

/// A closed tube of radius `r` along the polyline `path` (at least two points), `seg` sides,
/// mitred at each inner point (the ring there lies in the bisecting plane), capped.
fn tube(path: &[DVec3], r: f64, seg: usize, per_segment: usize) -> TriangleMesh {
    let n = path.len();
    let dir = |i: usize| (path[i + 1] - path[i]).normalize();
    // A frame carried along the path (rotated at each bend by the bend's rotation).
    let mut u = dir(0).any_orthonormal_vector();
    let mut rings: Vec<Vec<DVec3>> = Vec::new();
    for i in 0..n - 1 {
        let d = dir(i);
        for j in 0..per_segment {
            let t = j as f64 / per_segment as f64;
            if i > 0 && j == 0 {
                // Mitre ring at path[i]: the bisecting plane of the two directions.
                let (d0, d1) = (dir(i - 1), d);
                let bis = (d0 + d1).normalize();
                let pts: Vec<DVec3> = (0..seg)
                    .map(|k| {
                        // The previous cylinder's generator at angle a, followed along d0 onto
                        // the bisecting plane (where it meets the next cylinder's).
                        let a = std::f64::consts::TAU * k as f64 / seg as f64;
                        let p = path[i] + (u * a.cos() + d0.cross(u) * a.sin()) * r;
                        p + d0 * (-(p - path[i]).dot(bis) / d0.dot(bis))
                    })
                    .collect();
                rings.push(pts);
                // Carry the frame round the bend.
                let rot = glam::DQuat::from_rotation_arc(d0, d1);
                u = rot * u;
                continue;
            }
            let c = path[i] + (path[i + 1] - path[i]) * t;
            let v = d.cross(u);
            rings.push(
                (0..seg)
                    .map(|k| {
                        let a = std::f64::consts::TAU * k as f64 / seg as f64;
                        c + (u * a.cos() + v * a.sin()) * r
                    })
                    .collect(),
            );
        }
    }
    let d = dir(n - 2);
    let v = d.cross(u);
    rings.push(
        (0..seg)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / seg as f64;
                path[n - 1] + (u * a.cos() + v * a.sin()) * r
            })
            .collect(),
    );
    let mut verts: Vec<Vec3> = rings.iter().flatten().map(|p| p.as_vec3()).collect();
    let mut tris = Vec::new();
    let s = seg as u32;
    for j in 0..rings.len() as u32 - 1 {
        for k in 0..s {
            let (a, b) = (j * s + k, j * s + (k + 1) % s);
            let (c, d) = (a + s, b + s);
            tris.push([a, b, d]);
            tris.push([a, d, c]);
        }
    }
    let last = rings.len() as u32 - 1;
    let start = verts.len() as u32;
    verts.push(path[0].as_vec3());
    let end = verts.len() as u32;
    verts.push(path[n - 1].as_vec3());
    for k in 0..s {
        tris.push([start, (k + 1) % s, k]);
        tris.push([end, last * s + k, last * s + (k + 1) % s]);
    }
    let mesh = TriangleMesh::new(verts, tris).unwrap();
    // Face outward whichever way the frame turned.
    if mesh.signed_volume() < 0.0 {
        let (v, t) = mesh.into_parts();
        TriangleMesh::new(v, t.into_iter().map(|[a, b, c]| [a, c, b]).collect()).unwrap()
    } else {
        mesh
    }
}

fn arm_keypoints(arm_start: DVec3, elbow: DVec3, wrist: DVec3) -> Keypoints {
    let mut p = [None; KEYPOINT_COUNT];
    p[ARM_START] = Some(arm_start.as_vec3());
    p[ELBOW] = Some(elbow.as_vec3());
    p[0] = Some(wrist.as_vec3());
    Keypoints {
        positions: p,
        sources: vec![String::new(); KEYPOINT_COUNT],
    }
}

fn value(ms: &[measure::Measure], name: &str) -> f64 {
    ms.iter()
        .find(|m| m.name == name)
        .and_then(|m| m.value)
        .unwrap_or_else(|| panic!("{name} not measured"))
}

#[test]
fn a_cylinder_section_gives_its_exact_circumference() {
    let (r, seg) = (0.035, 1440);
    let (a, e, w) = (
        DVec3::ZERO,
        DVec3::new(0.25, 0.0, 0.0),
        DVec3::new(0.5, 0.0, 0.0),
    );
    let mesh = tube(&[a, w], r, seg, 20);
    let k = arm_keypoints(a, e, w);
    let s = ModelSurface::new(&mesh).unwrap();
    let ms = measure::measure(&mesh, s.bvh(), &k, Side::Right);
    // The section of a prism is its regular polygon: perimeter 2 n r sin(pi / n), which is
    // 2 pi r within 0.0004 mm at 1440 sides.
    let polygon = 2.0 * seg as f64 * r * (std::f64::consts::PI / seg as f64).sin() * 1e3;
    let circle = std::f64::consts::TAU * r * 1e3;
    for name in [
        "upper_arm_circumference",
        "wrist_circumference",
        "forearm_circumference",
    ] {
        let c = value(&ms, name);
        assert!((c - polygon).abs() < 1e-3, "{name}: {c} vs {polygon}");
        assert!((c - circle).abs() < 2e-3, "{name}: {c} vs {circle}");
    }
    assert!((value(&ms, "forearm_length") - 250.0).abs() < 1e-3);
    assert!((value(&ms, "elbow_flexion")).abs() < 0.01);
}

#[test]
fn a_bent_cylinder_gives_its_angle_from_the_surface_even_with_keypoints_off_axis() {
    for bend_deg in [25.0f64, 60.0, 95.0] {
        let b = bend_deg.to_radians();
        let e = DVec3::new(0.28, 0.0, 0.0);
        let w = e + DVec3::new(b.cos(), b.sin(), 0.0) * 0.26;
        let mesh = tube(&[DVec3::ZERO, e, w], 0.035, 360, 30);
        let s = ModelSurface::new(&mesh).unwrap();
        assert_eq!(s.sign_method, SignMethod::PseudoNormal);
        // Keypoints 6 mm off the axes (as a fit's joint centres may be): the joint-centre angle
        // is off, the limb axes are not.
        let off = DVec3::new(0.0, -0.006, 0.004);
        let k = arm_keypoints(DVec3::ZERO, e + off, w);
        let ms = measure::measure(&mesh, s.bvh(), &k, Side::Right);
        let surface = value(&ms, "elbow_flexion");
        assert!(
            (surface - bend_deg).abs() < 0.5,
            "bend {bend_deg}: {surface}"
        );
        let joints = value(&ms, "elbow_flexion_joints");
        assert!(
            (joints - bend_deg).abs() > 0.5,
            "bend {bend_deg}: joints {joints}"
        );
        // With the keypoints on the axes both agree.
        let k = arm_keypoints(DVec3::ZERO, e, w);
        let ms = measure::measure(&mesh, s.bvh(), &k, Side::Right);
        assert!((value(&ms, "elbow_flexion_joints") - bend_deg).abs() < 1e-3);
        assert!((value(&ms, "elbow_flexion") - bend_deg).abs() < 0.5);
    }
}
