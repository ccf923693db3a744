//! The registration's global step must not stretch a limb along its axis.
//!
//! A synthetic forearm (a tapered, twisting elliptic tube, no hand, no landmarks, no noise) seen
//! by six acquisitions that step along it as the ring does: any error of the relative ring poses
//! along the axis is the registration's own bias, not noise. A nearly cylindrical limb constrains
//! the slide along its axis only through its taper, so a small bias of the residual across the
//! skin (e.g. samples that lie under a convex skin) turns into a large slide along it.

use glam::{DVec3, Vec3};
use limbrig_geometry::{PointCloud, RigidTransform};
use limbrig_register::{AcquisitionInput, RegisterOptions};

/// Skin radius at `u` (metres from the elbow end along +z) and angle `t`, and its outward normal.
fn surface(u: f64, t: f64) -> (DVec3, DVec3) {
    // 40 mm at the elbow end, 27 mm at 250 mm; an ellipse (+-15 %) with a third harmonic (+-6 %, so no roll is ambiguous) twisting
    // by 0.3 rad.
    let r = |u: f64, t: f64| {
        let a = t - 1.2 * u;
        (0.040 - 0.052 * u) * (1.0 + 0.15 * (2.0 * a).cos() + 0.06 * (3.0 * a).cos())
    };
    let p = |u: f64, t: f64| DVec3::new(r(u, t) * t.cos(), r(u, t) * t.sin(), u);
    let h = 1e-6;
    let du = (p(u + h, t) - p(u - h, t)) / (2.0 * h);
    let dt = (p(u, t + h) - p(u, t - h)) / (2.0 * h);
    (p(u, t), dt.cross(du).normalize())
}

/// A tiny deterministic generator (no dependency): uniform in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Acquisition `k`'s true `world_from_ring` (ring z along the limb) and its points: what three
/// cameras 120 deg apart see of the skin within 60 mm of the ring, at ~3 points per mm^2.
fn acquisition(k: usize, rng: &mut Lcg) -> (RigidTransform, AcquisitionInput) {
    let centre = 0.195 - 0.025 * k as f64;
    let roll = (k as f64 * 50.0).to_radians();
    let tilt = DVec3::new(0.004 * (k as f64 - 2.5), -0.003 * (k as f64 % 2.0), roll);
    let world_from_ring = RigidTransform::from_scaled_axis(tilt, DVec3::new(0.001, -0.002, centre));
    let ring_from_world = world_from_ring.inverse();
    let cams: Vec<DVec3> = (0..3)
        .map(|c| {
            let a = roll + f64::from(c) * 120f64.to_radians();
            DVec3::new(a.cos(), a.sin(), 0.0)
        })
        .collect();
    let (half, density) = (0.060, 3.0e6);
    let area = 2.0 * half * 2.0 * std::f64::consts::PI * 0.034;
    let (mut pos, mut nor) = (Vec::new(), Vec::new());
    for _ in 0..(area * density) as usize {
        let u = centre - half + 2.0 * half * rng.next();
        let t = 2.0 * std::f64::consts::PI * rng.next();
        let (p, n) = surface(u, t);
        // Seen by a camera that faces it (not at grazing incidence).
        if cams.iter().any(|c| n.dot(*c) > 0.3) {
            pos.push(ring_from_world.transform_point(p).as_vec3());
            nor.push(ring_from_world.transform_vector(n).as_vec3());
        }
    }
    let cloud = PointCloud::new(pos).with_normals(nor).expect("normals");
    (
        world_from_ring,
        AcquisitionInput {
            seq: k as u32 + 1,
            file: format!("acq-{k}.ply"),
            cloud,
            landmarks: [None::<Vec3>; limbrig_geometry::keypoints::HAND_LANDMARK_COUNT],
            views: Vec::new(),
        },
    )
}

fn stretch_of(truth: &[RigidTransform], est: &[RigidTransform]) -> f64 {
    let axis0 = truth[0].inverse().transform_vector(DVec3::Z);
    let mut worst: f64 = 0.0;
    for k in 0..truth.len() {
        let e_true = truth[0].inverse() * truth[k];
        let e_est = est[0].inverse() * est[k];
        let dv = e_est.translation() - e_true.translation();
        let sep = e_true.translation().dot(axis0);
        let stretch = dv.dot(axis0) * sep.signum();
        let across = (dv - dv.dot(axis0) * axis0).length();
        let (rot, _) = e_true.difference(&e_est);
        println!(
            "acq {}: separation {:.1} mm, stretch {:+.4} mm, across {:.4} mm, rotation {:.4} deg",
            k + 1,
            sep * 1e3,
            stretch * 1e3,
            across * 1e3,
            rot.to_degrees()
        );
        if stretch.abs() > worst.abs() {
            worst = stretch;
        }
    }
    worst
}

#[test]
fn the_global_step_does_not_stretch_a_tapered_limb() {
    use limbrig_geometry::KdTree;
    use limbrig_register::multiview::{SCHEDULE, View, optimise};
    let mut rng = Lcg(14);
    let (truth, inputs): (Vec<RigidTransform>, Vec<AcquisitionInput>) =
        (0..6).map(|k| acquisition(k, &mut rng)).unzip();
    let trees: Vec<KdTree> = inputs
        .iter()
        .map(|a| KdTree::build(a.cloud.positions()).expect("tree"))
        .collect();
    let voxel = RegisterOptions::default().sample_voxel_m;
    let views: Vec<View<'_>> = inputs
        .iter()
        .zip(&trees)
        .map(|(a, tree)| View {
            points: a.cloud.positions(),
            normals: a.cloud.normals().expect("normals"),
            tree,
            samples: limbrig_register::global_samples(
                a.cloud.positions(),
                a.cloud.normals().expect("normals"),
                voxel,
            )
            .expect("samples"),
        })
        .collect();
    // Start from the truth (acquisition 0 is the scan frame), each pose off by ~0.5 mm / 0.2 deg.
    let mut poses: Vec<RigidTransform> = truth
        .iter()
        .enumerate()
        .map(|(k, t)| {
            let e = truth[0].inverse() * *t;
            if k == 0 {
                e
            } else {
                let kf = k as f64;
                RigidTransform::from_scaled_axis(
                    DVec3::new(0.002, -0.003, 0.003 * kf.sin()),
                    DVec3::new(0.0003, -0.0002, 0.0004 * kf.cos()),
                ) * e
            }
        })
        .collect();
    let n = views.len();
    let pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|a| (a + 1..n).map(move |b| (a, b)))
        .collect();
    let stats = limbrig_register::multiview::pair_stats(&views, &poses, &pairs, 0.004);
    let edges: Vec<(usize, usize)> = pairs
        .iter()
        .zip(&stats)
        .filter(|(_, s)| s.overlap() >= 0.1)
        .map(|(p, _)| *p)
        .collect();
    let out = optimise(&views, &mut poses, &edges, 0, &SCHEDULE);
    assert!(!out.diverged);
    // Voxel centroids as samples stretched it by 0.73 mm over the 125 mm; the samples on the
    // skin leave 0.05 mm (the target's tangent planes lie outside a convex skin by ~1.5 um).
    let worst = stretch_of(&truth, &poses);
    assert!(worst.abs() < 0.1e-3, "stretch {:.4} mm", worst * 1e3);
}
