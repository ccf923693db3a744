//! Acceptance tests of the simulated ring (issue 4): noise on a flat plate against the error
//! model, invalid pixels where the model says, deprojected depth on the truth surface, truth
//! keypoints inside the hand in every colour image, determinism.

use std::sync::OnceLock;

use glam::{DVec2, DVec3, Vec3};
use limbrig_geometry::{KdTree, RigidTransform};
use limbrig_sim::camera::{CameraInfo, DepthErrorModel, DepthMode};
use limbrig_sim::render::{self, Noise, RenderScratch};
use limbrig_sim::scene::{self, ObjectKind, Scene};
use limbrig_sim::{BodySize, Patient, PatientParams, Preset, RingConfig, Side, SimRing, session};

/// The default medium healthy patient (rendered from its 1 mm render mesh; the truth mesh is
/// refined to a 0.5 mm resolution).
fn patient() -> &'static Patient {
    static P: OnceLock<Patient> = OnceLock::new();
    P.get_or_init(|| {
        let params = PatientParams::preset(Preset::Healthy, BodySize::Medium, Side::Right);
        Patient::build(&params).expect("preset builds")
    })
}

fn clean_model() -> DepthErrorModel {
    DepthErrorModel {
        holes_per_image: 0.0,
        flying_probability: 0.0,
        ..DepthErrorModel::default()
    }
}

/// A plate facing the camera at depth `z` (camera at the world origin looking along +z).
fn plate_scene(z: f64, tilt_deg: f64) -> scene::PreparedScene {
    let pose =
        RigidTransform::from_axis_angle(DVec3::Y, tilt_deg.to_radians(), DVec3::new(0.0, 0.0, z))
            .expect("unit axis");
    let mut s = Scene::empty();
    s.add(scene::plate(&pose, 1.5, [200, 200, 200]));
    s.prepare().expect("small scene")
}

#[test]
fn flat_plate_noise_matches_the_model() {
    let info = CameraInfo::d415(0, DepthMode::Hd, 0.0001);
    let k = info.depth_intrinsics;
    let model = clean_model();
    let scene = plate_scene(0.3, 0.0);
    let mut scratch = RenderScratch::default();
    let (img, stats) = render::render_depth(
        &scene,
        &k,
        &RigidTransform::IDENTITY,
        &model,
        0.0001,
        Noise::new(7, 1),
        &mut scratch,
    )
    .expect("valid camera");
    let z: Vec<f64> = img
        .data()
        .iter()
        .filter(|&&v| v > 0)
        .map(|&v| f64::from(v) * 1e-4)
        .collect();
    assert!(
        z.len() > 900_000,
        "plate should fill the view, got {} valid",
        z.len()
    );
    let rms = (z.iter().map(|v| (v - 0.3).powi(2)).sum::<f64>() / z.len() as f64).sqrt();
    // Quantisation to 0.1 mm adds its own (known) variance of units^2 / 12.
    let expected = (model.rms_at(0.3, k.fx).powi(2) + 1e-8 / 12.0).sqrt();
    eprintln!(
        "plate at 0.3 m: measured RMS {:.4} mm, model {:.4} mm",
        rms * 1e3,
        expected * 1e3
    );
    assert!(
        (rms / expected - 1.0).abs() < 0.2,
        "RMS {rms} vs model {expected}"
    );
    assert_eq!(stats.grazing + stats.shadow, 0);
}

#[test]
fn invalid_pixels_follow_the_model() {
    let info = CameraInfo::d415(0, DepthMode::Hd, 0.0001);
    let k = info.depth_intrinsics;
    let model = clean_model();
    let mut scratch = RenderScratch::default();
    let render = |scene: &scene::PreparedScene, scratch: &mut RenderScratch| {
        render::render_depth(
            scene,
            &k,
            &RigidTransform::IDENTITY,
            &model,
            0.0001,
            Noise::new(3, 1),
            scratch,
        )
        .expect("valid camera")
    };
    // Outside the working range (0.218..0.493 m at 1280x720 with shift 100): nothing.
    let (min_z, max_z) = (model.min_z(k.fx), model.max_z(k.fx));
    for z in [min_z - 0.01, max_z + 0.02] {
        let (img, _) = render(&plate_scene(z, 0.0), &mut scratch);
        assert_eq!(
            img.invalid_fraction(),
            1.0,
            "plate at {z} m should be out of range"
        );
    }
    for z in [min_z + 0.01, max_z - 0.02] {
        let (img, _) = render(&plate_scene(z, 0.0), &mut scratch);
        assert!(
            img.invalid_fraction() < 0.01,
            "plate at {z} m should be in range"
        );
    }
    // Grazing: a plate turned 84 degrees from the view gives nothing near the centre; one
    // turned 30 degrees gives full coverage there.
    let centre_valid = |img: &limbrig_geometry::DepthImage| {
        (600..680)
            .flat_map(|x| (340..380).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get(x, y).is_some_and(|v| v > 0))
            .count()
    };
    let (img, _) = render(&plate_scene(0.35, 84.0), &mut scratch);
    assert_eq!(centre_valid(&img), 0);
    let (img, _) = render(&plate_scene(0.35, 30.0), &mut scratch);
    assert_eq!(centre_valid(&img), 80 * 40);
    // Stereo shadow: a bar at 0.25 m in front of a wall at 0.45 m hides a band of the wall just
    // left of the bar, fx * B * (1/z1 - 1/z2) pixels wide.
    let mut s = Scene::empty();
    let wall = RigidTransform::from_translation(DVec3::new(0.0, 0.0, 0.45));
    s.add(scene::plate(&wall, 2.0, [200, 200, 200]));
    let bar = RigidTransform::from_translation(DVec3::new(0.05 + 0.03, 0.0, 0.25));
    s.add(scene::plate(&bar, 0.06, [200, 200, 200]));
    let (img, stats) = render(&s.prepare().expect("small scene"), &mut scratch);
    let row = 360;
    let bar_left = (0..1280)
        .find(|&x| img.depth_m(x, row).is_some_and(|z| z < 0.3))
        .expect("bar visible");
    let band = (0..bar_left)
        .rev()
        .take_while(|&x| img.get(x, row) == Some(0))
        .count();
    let expected = k.fx * 0.055 * (1.0 / 0.25 - 1.0 / 0.45);
    eprintln!(
        "shadow band {band} px, model {expected:.1} px; shadow pixels {}",
        stats.shadow
    );
    assert!(
        (band as f64 - expected).abs() <= 2.0,
        "{band} vs {expected}"
    );
}

/// Closest distance from `p` to the mesh, using the nearest vertices' incident triangles.
fn mesh_distance(
    tree: &KdTree,
    incident: &[Vec<u32>],
    vertices: &[Vec3],
    triangles: &[[u32; 3]],
    p: Vec3,
) -> f32 {
    let mut best = f32::MAX;
    for n in tree.knn(p, 4) {
        for &t in &incident[n.index as usize] {
            let [a, b, c] = triangles[t as usize].map(|i| vertices[i as usize]);
            best = best.min((closest_on_triangle(p, a, b, c) - p).length());
        }
    }
    best
}

/// Closest point on a triangle (Ericson, Real-Time Collision Detection 5.1.5).
fn closest_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

fn patient_ring(units: f32) -> (SimRing, Vec<session::AcquisitionTruth>) {
    let p = patient();
    let mut s = Scene::room();
    let plan = session::plan(&session::SessionConfig::default(), &p.params);
    s.add_patient(p, &plan[0].world_from_patient)
        .expect("colours match");
    let mut ring = SimRing::new(
        RingConfig {
            depth_units: units,
            ..RingConfig::default()
        },
        &s,
    )
    .expect("default ring");
    ring.set_pose(plan[0].world_from_ring, DVec3::ZERO, DVec3::ZERO);
    (ring, plan)
}

#[test]
fn deprojected_depth_lands_on_the_truth_surface() {
    let p = patient();
    let (mut ring, plan) = patient_ring(0.0001);
    let world_from_patient = plan[0].world_from_patient;
    let vertices: Vec<Vec3> = p
        .mesh
        .vertices()
        .iter()
        .map(|v| world_from_patient.transform_point(v.as_dvec3()).as_vec3())
        .collect();
    let triangles = p.mesh.triangles();
    let mut incident = vec![Vec::new(); vertices.len()];
    for (t, tri) in triangles.iter().enumerate() {
        for &v in tri {
            incident[v as usize].push(t as u32);
        }
    }
    let tree = KdTree::build(&vertices).expect("finite mesh");
    let infos = ring.camera_infos();
    let model = ring.config().depth_model;
    for frame in ring.frameset(plan[0].trigger_us) {
        let frame = frame.expect("all cameras attached");
        let k = infos[frame.camera].depth_intrinsics;
        let mut dist = Vec::new();
        let mut sigma = Vec::new();
        for (i, q) in render::deproject(&frame.depth, &k)
            .into_iter()
            .enumerate()
            .step_by(23)
        {
            let w = frame
                .truth_world_from_depth
                .transform_point(q.as_dvec3())
                .as_vec3();
            // Points on the patient only (the room is not part of the truth surface).
            let d = mesh_distance(&tree, &incident, &vertices, triangles, w);
            if d < 0.01 {
                dist.push(d);
                sigma.push(model.rms_at(f64::from(q.z), k.fx) as f32);
            }
            let _ = i;
        }
        assert!(
            dist.len() > 2000,
            "camera {} saw only {} patient points",
            frame.camera,
            dist.len()
        );
        dist.sort_by(f32::total_cmp);
        let median = dist[dist.len() / 2];
        let p90 = dist[dist.len() * 9 / 10];
        let s = sigma.iter().sum::<f32>() / sigma.len() as f32;
        eprintln!(
            "camera {}: {} points, distance to truth median {:.3} mm, p90 {:.3} mm, noise sigma {:.3} mm",
            frame.camera,
            dist.len(),
            median * 1e3,
            p90 * 1e3,
            s * 1e3
        );
        // |N(0, s)| has median 0.67 s and p90 1.64 s; allow for the 0.1 mm quantisation and the
        // distance measured along the normal rather than the ray.
        assert!(median < 0.67 * s + 0.05e-3, "median {median} vs sigma {s}");
        assert!(p90 < 1.64 * s + 0.1e-3, "p90 {p90} vs sigma {s}");
    }
}

#[test]
fn keypoints_project_inside_the_hand_in_every_colour_image() {
    let p = patient();
    let (ring, plan) = patient_ring(0.001);
    let world_from_patient = plan[0].world_from_patient;
    let mut s = Scene::room();
    s.add_patient(p, &world_from_patient)
        .expect("colours match");
    let prepared = s.prepare().expect("scene fits");
    let mut scratch = RenderScratch::default();
    let mut checked = 0;
    for acq in &plan {
        for (i, (info, ring_from_depth)) in ring
            .camera_infos()
            .iter()
            .zip(ring.ring_from_depth())
            .enumerate()
        {
            let world_from_color = acq.world_from_ring * ring_from_depth * info.depth_from_color;
            let k = info.color_intrinsics;
            let (z, ids) =
                render::render_ideal_depth(&prepared, &k, &world_from_color, &mut scratch)
                    .expect("valid camera");
            let color_from_world = world_from_color.inverse();
            for (kp, &pt) in p.keypoints.iter().enumerate() {
                let c = color_from_world
                    .transform_point(world_from_patient.transform_point(pt.as_dvec3()));
                let Some(px) = k.project(c) else { continue };
                if !k.contains(px) {
                    continue;
                }
                let (x, y) = (px.x.round() as usize, px.y.round() as usize);
                let idx = y * k.width as usize + x;
                let kind = prepared.kind_of(ids[idx]);
                assert_eq!(
                    kind,
                    Some(ObjectKind::Patient),
                    "acquisition {} camera {i}: keypoint {kp} projects to ({x}, {y}) which shows {kind:?}",
                    acq.index
                );
                // The surface seen there is in front of the joint centre.
                assert!(
                    f64::from(z[idx]) < c.z,
                    "keypoint {kp} should lie behind the skin"
                );
                checked += 1;
            }
        }
    }
    eprintln!("{checked} keypoint projections checked");
    assert!(
        checked > 150,
        "only {checked} keypoint projections were inside the images"
    );
    let _ = DVec2::ZERO;
}

#[test]
fn same_seed_same_bytes() {
    let (mut a, plan) = patient_ring(0.001);
    let (mut b, _) = patient_ring(0.001);
    let fa = a.frameset(plan[0].trigger_us);
    let fb = b.frameset(plan[0].trigger_us);
    for (x, y) in fa.iter().zip(&fb) {
        let (x, y) = (x.as_ref().expect("attached"), y.as_ref().expect("attached"));
        assert_eq!(x.depth.data(), y.depth.data());
        assert_eq!(
            x.color.as_ref().map(|c| c.data()),
            y.color.as_ref().map(|c| c.data())
        );
        assert_eq!(x.depth_timestamp_us, y.depth_timestamp_us);
    }
    // A different seed changes the noise.
    let p = patient();
    let mut s = Scene::room();
    s.add_patient(p, &plan[0].world_from_patient)
        .expect("colours match");
    let mut c = SimRing::new(
        RingConfig {
            seed: 2,
            ..RingConfig::default()
        },
        &s,
    )
    .expect("default ring");
    c.set_pose(plan[0].world_from_ring, DVec3::ZERO, DVec3::ZERO);
    let fc = c.frameset(plan[0].trigger_us);
    let (x, z) = (
        fa[0].as_ref().expect("attached"),
        fc[0].as_ref().expect("attached"),
    );
    assert_ne!(x.depth.data(), z.depth.data());
    // Patient building is deterministic too (parallel polygonisation, ordered output).
    let again = Patient::build(&p.params).expect("preset builds");
    assert_eq!(again.mesh.vertices(), p.mesh.vertices());
    assert_eq!(again.mesh.triangles(), p.mesh.triangles());
}
