//! The calibration scene on the simulated ring: the sphere-tree target placed by a scripted
//! technician, optional clutter, and per-placement faults (the target half out of a camera's
//! view, a camera's lens blocked, a camera seeing only one or two spheres, a loose sphere of the
//! target's own diameter next to the tree). It is a
//! [`limbrig_calibration::routine::CaptureSource`] for the calibration routine
//! and knows the truth (the cameras' true `ring_from_depth`, where the target was).
//!
//! Per seed the ring is "as built": every camera mount differs from the design by up to 0.5 deg
//! in each angle and 2 mm in each position, which the calibration must find; the design mounts
//! are reported as the nominal poses (they define the ring frame). The technician puts the
//! target near the ring's centre at a new spin (about 125 deg apart) and tilt (up to 12 deg) for
//! each placement. Depth only (the routine does not use colour), default D415 error model.
//!
//! Ring frame: origin on the ring axis, z along the axis; the ring sits at the world origin with
//! its axis along world x and ring y up (world z), so camera 0 (at 90 deg) looks down and
//! cameras 1 and 2 look up from either side.

use glam::{DVec3, Vec3};
use limbrig_calibration::routine::{CameraInfo, CaptureError, CaptureSource, Frameset};
use limbrig_calibration::{TargetError, TargetGeometry};
use limbrig_geometry::{MeshError, RigidTransform, TriangleMesh};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{as_built_mounts, default_mounts};
use crate::ring::{CameraHandle, DeviceError, RingError};
use crate::scene::{Albedo, ObjectKind, Scene, SceneError, SceneObject};
use crate::{RingConfig, SimRing, StreamConfig, session};

/// Errors building the calibration scene.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationSceneError {
    /// The simulated ring could not be built.
    #[error("simulated ring: {0}")]
    Ring(#[from] RingError),
    /// A simulated camera refused to open or stream.
    #[error("simulated camera: {0}")]
    Device(#[from] DeviceError),
    /// The target could not be meshed.
    #[error("calibration target: {0}")]
    Target(#[from] TargetError),
    /// A scene object was malformed.
    #[error("scene: {0}")]
    Scene(#[from] SceneError),
    /// A clutter mesh was malformed (a bug in this module's mesh builders).
    #[error("clutter mesh: {0}")]
    Mesh(#[from] MeshError),
    /// A fault names a camera the ring does not have.
    #[error(
        "placement fault for camera {camera}, but the ring has {cameras} cameras (0-based); fix the scenario"
    )]
    NoSuchCamera {
        /// Camera named.
        camera: usize,
        /// Cameras on the ring.
        cameras: usize,
    },
}

/// Something that goes wrong in one placement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlacementFault {
    /// The technician puts the target off-centre so that its middle sits on the border of this
    /// camera's image (across the short side): about half the spheres fall outside its view.
    HalfOutOfView {
        /// Camera (0-based).
        camera: usize,
    },
    /// A card (or a thumb) held 5 cm in front of this camera's lens: it sees nothing in range.
    LensBlocked {
        /// Camera (0-based).
        camera: usize,
    },
    /// A card 12 cm in front of this camera with a window that shows only `visible` (1 or 2)
    /// of the target's spheres, those nearest the camera.
    MostlyHidden {
        /// Camera (0-based).
        camera: usize,
        /// Spheres left visible (clamped to 1..=2).
        visible: usize,
    },
    /// A loose sphere of the target's own diameter, 45 mm from one of the tree's spheres (15 mm
    /// gap), moving with the target.
    TwinSphere,
}

/// What the scripted technician does.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CalibrationScenario {
    /// Clutter in every placement: a bench top under the ring, loose spheres of 25, 28 and 40 mm,
    /// a box and a bottle on the bench, and the technician's hand and forearm holding the post.
    pub clutter: bool,
    /// Faults by placement index (0-based); a placement may have several.
    pub faults: Vec<(usize, PlacementFault)>,
}

impl CalibrationScenario {
    /// Faults of placement `index`.
    pub fn faults_at(&self, index: usize) -> impl Iterator<Item = PlacementFault> + '_ {
        self.faults
            .iter()
            .filter(move |(i, _)| *i == index)
            .map(|(_, f)| *f)
    }
}

/// Target-frame centre of the loose sphere of [`PlacementFault::TwinSphere`]: 45 mm from tree
/// sphere 0 (at 49, 6, -17.5 mm in the default tree), outward, level with it.
fn twin_sphere_centre(target: &TargetGeometry) -> DVec3 {
    let centres = target.centres();
    let gap = target.sphere_radius() * 3.0;
    // The sphere farthest from the post axis, pushed outward along its radial direction.
    let far = centres
        .iter()
        .copied()
        .max_by(|a, b| a.truncate().length().total_cmp(&b.truncate().length()))
        .unwrap_or(DVec3::X * 0.05);
    let radial = far.truncate().extend(0.0).normalize_or(DVec3::X);
    far + radial * gap
}

/// The simulated ring with the calibration target in it.
pub struct CalibrationRing {
    ring: SimRing,
    cameras: Vec<CameraInfo>,
    handles: Vec<CameraHandle>,
    target: TargetGeometry,
    target_mesh: TriangleMesh,
    clutter: Vec<SceneObject>,
    scenario: CalibrationScenario,
    seed: u64,
    trigger_us: i64,
}

impl std::fmt::Debug for CalibrationRing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CalibrationRing")
            .field("seed", &self.seed)
            .field("cameras", &self.cameras.len())
            .field("scenario", &self.scenario)
            .finish_non_exhaustive()
    }
}

impl CalibrationRing {
    /// Build the as-built ring for `seed` with `target` and the technician's `scenario`.
    ///
    /// # Errors
    /// [`CalibrationSceneError`] when the ring, target or scenario is unusable.
    pub fn new(
        seed: u64,
        target: &TargetGeometry,
        scenario: CalibrationScenario,
    ) -> Result<Self, CalibrationSceneError> {
        let design = default_mounts();
        let mounts = as_built_mounts(seed);
        let config = RingConfig {
            mounts,
            seed,
            ..RingConfig::default()
        };
        let mut ring = SimRing::new(config, &Scene::room())?;
        ring.set_pose(
            session::ring_pose(DVec3::ZERO, 0.0),
            DVec3::ZERO,
            DVec3::ZERO,
        );
        let (w, h) = ring.config().mode.size();
        let mut handles = Vec::new();
        let mut cameras = Vec::new();
        for (info, mount) in ring.camera_infos().into_iter().zip(design) {
            let handle = ring.open(&info.serial)?;
            ring.start(
                &handle,
                StreamConfig {
                    depth_width: w,
                    depth_height: h,
                    color: false,
                    fps: 30,
                },
            )?;
            cameras.push(CameraInfo {
                serial: info.serial,
                depth_intrinsics: info.depth_intrinsics,
                color_intrinsics: info.color_intrinsics,
                depth_from_color: info.depth_from_color,
                nominal_ring_from_depth: Some(mount.ring_from_depth()),
            });
            handles.push(handle);
        }
        for (_, f) in &scenario.faults {
            if let PlacementFault::HalfOutOfView { camera }
            | PlacementFault::LensBlocked { camera }
            | PlacementFault::MostlyHidden { camera, .. } = *f
                && camera >= cameras.len()
            {
                return Err(CalibrationSceneError::NoSuchCamera {
                    camera,
                    cameras: cameras.len(),
                });
            }
        }
        let world_from_ring = ring.world_from_ring();
        let clutter = if scenario.clutter {
            clutter_objects(&world_from_ring)?
        } else {
            Vec::new()
        };
        Ok(Self {
            ring,
            cameras,
            handles,
            target: target.clone(),
            target_mesh: target.mesh(96)?,
            clutter,
            scenario,
            seed,
            trigger_us: 1_000_000,
        })
    }

    /// The true `ring_from_depth` of each camera.
    #[must_use]
    pub fn true_ring_from_depth(&self) -> Vec<RigidTransform> {
        self.ring.ring_from_depth()
    }

    /// The scenario.
    #[must_use]
    pub fn scenario(&self) -> &CalibrationScenario {
        &self.scenario
    }

    /// What the simulation is (for reports).
    #[must_use]
    pub fn describe(&self) -> String {
        let (w, h) = self.ring.config().mode.size();
        let mut s = format!(
            "simulated ring (limbrig-sim, {w}x{h}, depth units {} m, default D415 error model, as-built mounts",
            self.ring.config().depth_units
        );
        if self.scenario.clutter {
            s.push_str(", clutter");
        }
        if !self.scenario.faults.is_empty() {
            s.push_str(&format!(
                ", {} scripted fault(s)",
                self.scenario.faults.len()
            ));
        }
        s.push(')');
        s
    }

    /// Where the technician puts the target for placement `index` (the truth, including any
    /// [`PlacementFault::HalfOutOfView`] shift).
    #[must_use]
    pub fn ring_from_target(&self, index: usize) -> RigidTransform {
        let placed = scripted_ring_from_target(self.seed, index);
        let mut shift = DVec3::ZERO;
        for f in self.scenario.faults_at(index) {
            if let PlacementFault::HalfOutOfView { camera } = f {
                shift += self.half_out_shift(camera, &placed);
            }
        }
        RigidTransform::from_translation(shift) * placed
    }

    /// The ring-frame shift that puts the target's origin on the border of `camera`'s image
    /// (across the short side), so about half its spheres fall outside that view. Of the points
    /// on the two border planes near the intended placement (the nearest point, and points
    /// up to 8 cm along the border ray) it takes the one that leaves the most spheres in view
    /// of the other cameras, then the smallest move: the technician misplaced it for one camera.
    fn half_out_shift(&self, camera: usize, ring_from_target: &RigidTransform) -> DVec3 {
        let truth = self.true_ring_from_depth();
        let (Some(ring_from_depth), Some(info)) = (truth.get(camera), self.cameras.get(camera))
        else {
            return DVec3::ZERO;
        };
        let k = &info.depth_intrinsics;
        let p = ring_from_depth
            .inverse()
            .transform_point(ring_from_target.translation());
        let r = self.target.sphere_radius();
        let mut best: Option<(usize, f64, DVec3)> = None;
        for e in [-k.ppy / k.fy, (f64::from(k.height) - k.ppy) / k.fy] {
            // The border plane y = e z through the camera centre: normal and in-plane ray.
            let n = DVec3::new(0.0, 1.0, -e).normalize();
            let ray = DVec3::new(0.0, e, 1.0).normalize();
            let nearest = p - n * n.dot(p);
            for step in -4..=4 {
                let moved = nearest + ray * (f64::from(step) * 0.02);
                let shift = ring_from_depth.transform_vector(moved - p);
                let placed = RigidTransform::from_translation(shift) * *ring_from_target;
                let mut in_view = usize::MAX;
                let mut too_close = moved.z < 0.22;
                for (c, t) in truth.iter().enumerate().filter(|(c, _)| *c != camera) {
                    let kc = &self.cameras[c].depth_intrinsics;
                    let depth_from_target = t.inverse() * placed;
                    too_close |= depth_from_target.translation().z < 0.22;
                    let seen = self
                        .target
                        .centres()
                        .iter()
                        .filter(|m| {
                            let q = depth_from_target.transform_point(**m);
                            let rad = kc.fx * r / q.z.max(0.05);
                            kc.project(q).is_some_and(|px| {
                                px.x > rad
                                    && px.y > rad
                                    && px.x < f64::from(kc.width) - rad
                                    && px.y < f64::from(kc.height) - rad
                            })
                        })
                        .count();
                    in_view = in_view.min(seen);
                }
                if too_close {
                    continue;
                }
                let better = best.is_none_or(|(bn, bd, _)| {
                    in_view > bn || (in_view == bn && shift.length() < bd)
                });
                if better {
                    best = Some((in_view, shift.length(), shift));
                }
            }
        }
        best.map_or(DVec3::ZERO, |b| b.2)
    }

    /// The scene of placement `index`, in the world frame.
    ///
    /// # Errors
    /// [`CalibrationSceneError`] for a malformed object (not expected).
    pub fn scene(&self, index: usize) -> Result<Scene, CalibrationSceneError> {
        let world_from_ring = self.ring.world_from_ring();
        let world_from_target = world_from_ring * self.ring_from_target(index);
        let mut mesh = self.target_mesh.clone();
        mesh.transform(&world_from_target);
        let mut scene = Scene::room();
        scene.add(SceneObject::new(
            "calibration target",
            ObjectKind::Target,
            mesh,
            Albedo::Uniform([225, 225, 220]),
            0.05,
        )?);
        for o in &self.clutter {
            scene.add(o.clone());
        }
        let truth = self.true_ring_from_depth();
        for f in self.scenario.faults_at(index) {
            match f {
                PlacementFault::HalfOutOfView { .. } => {}
                PlacementFault::TwinSphere => {
                    let c = world_from_target.transform_point(twin_sphere_centre(&self.target));
                    let r = self.target.sphere_radius() as f32;
                    scene.add(SceneObject::new(
                        "loose sphere of the target's diameter",
                        ObjectKind::Clutter,
                        sphere_mesh(c.as_vec3(), r)?,
                        Albedo::Uniform([225, 225, 220]),
                        0.05,
                    )?);
                }
                PlacementFault::LensBlocked { camera } => {
                    let world_from_depth = world_from_ring * truth[camera];
                    scene.add(card("card over the lens", &world_from_depth, 0.05, None)?);
                }
                PlacementFault::MostlyHidden { camera, visible } => {
                    let depth_from_target = truth[camera].inverse() * self.ring_from_target(index);
                    let window = self.window(&depth_from_target, visible.clamp(1, 2));
                    let world_from_depth = world_from_ring * truth[camera];
                    scene.add(card(
                        "card hiding most of the target",
                        &world_from_depth,
                        0.12,
                        Some(window),
                    )?);
                }
            }
        }
        Ok(scene)
    }

    /// The normalised-image window (`x/z`, `y/z` bounds) that shows only the `visible` spheres
    /// nearest the camera.
    fn window(&self, depth_from_target: &RigidTransform, visible: usize) -> [f64; 4] {
        let r = self.target.sphere_radius();
        let mut centres: Vec<DVec3> = self
            .target
            .centres()
            .iter()
            .map(|c| depth_from_target.transform_point(*c))
            .collect();
        centres.sort_by(|a, b| a.z.total_cmp(&b.z));
        let mut w = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for c in centres.iter().take(visible) {
            let half = 1.1 * r / c.z;
            let (x, y) = (c.x / c.z, c.y / c.z);
            w = [
                w[0].min(x - half),
                w[1].max(x + half),
                w[2].min(y - half),
                w[3].max(y + half),
            ];
        }
        w
    }
}

impl CaptureSource for CalibrationRing {
    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn capture(&mut self, placement: usize) -> Result<Frameset, CaptureError> {
        let fail = |e: &dyn std::fmt::Display| CaptureError::Failed(e.to_string());
        let scene = self.scene(placement).map_err(|e| fail(&e))?;
        self.ring.set_scene(&scene).map_err(|e| fail(&e))?;
        self.trigger_us += 500_000;
        let mut depth = Vec::new();
        for h in &self.handles {
            let frame = self
                .ring
                .wait_for_frame(h, self.trigger_us, 1000)
                .map_err(|e| fail(&e))?;
            depth.push(frame.depth);
        }
        Ok(Frameset {
            sequence: placement as u64,
            depth,
        })
    }
}

/// The clutter of [`CalibrationScenario::clutter`], in the world frame.
fn clutter_objects(
    world_from_ring: &RigidTransform,
) -> Result<Vec<SceneObject>, CalibrationSceneError> {
    let w = |x: f64, y: f64, z: f64| {
        world_from_ring
            .transform_point(DVec3::new(x, y, z))
            .as_vec3()
    };
    let wv = |x: f64, y: f64, z: f64| {
        world_from_ring
            .transform_vector(DVec3::new(x, y, z))
            .as_vec3()
    };
    let mut out = Vec::new();
    let mut add = |name: &str, mesh: TriangleMesh, rgb: [u8; 3], spec: f32| {
        SceneObject::new(name, ObjectKind::Clutter, mesh, Albedo::Uniform(rgb), spec)
            .map(|o| out.push(o))
    };
    // A bench top 20 cm below the ring axis, between the two lower cameras (ring y is up).
    let bench_y = -0.20;
    add(
        "bench top",
        grid_quad(
            w(-0.20, bench_y, -0.30),
            wv(0.0, 0.0, 0.60),
            wv(0.40, 0.0, 0.0),
            0.02,
        )?,
        [150, 150, 140],
        0.1,
    )?;
    // Loose balls past the top of the post: other diameters, one close to the target's.
    add(
        "25 mm ball",
        sphere_mesh(w(0.035, 0.01, 0.125), 0.0125)?,
        [230, 230, 225],
        0.05,
    )?;
    add(
        "40 mm ball",
        sphere_mesh(w(-0.045, -0.02, 0.135), 0.020)?,
        [210, 200, 190],
        0.05,
    )?;
    add(
        "28 mm ball",
        sphere_mesh(w(0.0, 0.05, 0.15), 0.014)?,
        [225, 225, 220],
        0.05,
    )?;
    // A box and a bottle standing on the bench.
    add(
        "box",
        box_mesh(
            w(0.09, bench_y + 0.0201, 0.05),
            [wv(1.0, 0.0, 0.0), wv(0.0, 1.0, 0.0), wv(0.0, 0.0, 1.0)],
            [0.03, 0.02, 0.045],
        )?,
        [180, 170, 120],
        0.05,
    )?;
    add(
        "bottle",
        cylinder_mesh(
            w(-0.10, bench_y, -0.06),
            w(-0.10, bench_y + 0.07, -0.06),
            0.018,
            32,
        )?,
        [120, 150, 180],
        0.2,
    )?;
    // The technician's hand round the foot of the post, the forearm reaching in along the axis.
    let hand = ellipsoid_mesh(
        w(0.0, 0.0, -0.165),
        [wv(1.0, 0.0, 0.0), wv(0.0, 1.0, 0.0), wv(0.0, 0.0, 1.0)],
        [0.045, 0.03, 0.05],
    )?;
    add("technician's hand", hand, [200, 150, 125], 0.08)?;
    add(
        "technician's forearm",
        cylinder_mesh(w(0.0, -0.02, -0.20), w(0.0, -0.08, -0.50), 0.035, 32)?,
        [200, 150, 125],
        0.08,
    )?;
    Ok(out)
}

/// A card facing the camera `distance` metres in front of it, covering its whole view except an
/// optional window (bounds in normalised image coordinates `x/z`, `y/z`: `[x0, x1, y0, y1]`).
fn card(
    name: &str,
    world_from_depth: &RigidTransform,
    distance: f64,
    window: Option<[f64; 4]>,
) -> Result<SceneObject, CalibrationSceneError> {
    // Just beyond the D415's field of view (about +-0.72 by +-0.41 in x/z, y/z at 1280x720),
    // and inside the range where the lens model projects (r^2 < 2.25), so no triangle is lost.
    let (xl, xh, yl, yh) = (-0.95, 0.95, -0.65, 0.65);
    let rects: Vec<[f64; 4]> = match window {
        None => vec![[xl, xh, yl, yh]],
        Some([x0, x1, y0, y1]) => {
            let (x0, x1) = (x0.clamp(xl, xh), x1.clamp(xl, xh));
            let (y0, y1) = (y0.clamp(yl, yh), y1.clamp(yl, yh));
            vec![
                [xl, xh, yl, y0],
                [xl, xh, y1, yh],
                [xl, x0, y0, y1],
                [x1, xh, y0, y1],
            ]
        }
    };
    let mut v = Vec::new();
    let mut t = Vec::new();
    for [x0, x1, y0, y1] in rects {
        if x1 - x0 < 1e-6 || y1 - y0 < 1e-6 {
            continue;
        }
        // Small cells, so the lens distortion bends the card's edges as it bends the scene.
        let nx = ((x1 - x0) / 0.05).ceil().max(1.0) as u32;
        let ny = ((y1 - y0) / 0.05).ceil().max(1.0) as u32;
        let base = v.len() as u32;
        for j in 0..=ny {
            for i in 0..=nx {
                let x = x0 + (x1 - x0) * f64::from(i) / f64::from(nx);
                let y = y0 + (y1 - y0) * f64::from(j) / f64::from(ny);
                v.push(
                    world_from_depth
                        .transform_point(DVec3::new(x * distance, y * distance, distance))
                        .as_vec3(),
                );
            }
        }
        // Facing the camera (-z of the depth frame); drawn two-sided anyway.
        for j in 0..ny {
            for i in 0..nx {
                let a = base + j * (nx + 1) + i;
                let (b, c, d) = (a + 1, a + nx + 2, a + nx + 1);
                t.push([a, c, b]);
                t.push([a, d, c]);
            }
        }
    }
    let mut o = SceneObject::new(
        name,
        ObjectKind::Clutter,
        TriangleMesh::new(v, t)?,
        Albedo::Uniform([60, 60, 60]),
        0.0,
    )?;
    o.two_sided = true;
    Ok(o)
}

/// A closed UV sphere.
fn sphere_mesh(centre: Vec3, r: f32) -> Result<TriangleMesh, MeshError> {
    let (v, t) = limbrig_geometry::synthetic::uv_sphere(centre, r, 32, 64);
    TriangleMesh::new(v, t)
}

/// A closed ellipsoid with semi-axes `radii` along `axes` (orthonormal, right-handed).
fn ellipsoid_mesh(
    centre: Vec3,
    axes: [Vec3; 3],
    radii: [f32; 3],
) -> Result<TriangleMesh, MeshError> {
    let (v, t) = limbrig_geometry::synthetic::uv_sphere(Vec3::ZERO, 1.0, 32, 64);
    let v = v
        .into_iter()
        .map(|p| {
            centre
                + axes[0] * (p.x * radii[0])
                + axes[1] * (p.y * radii[1])
                + axes[2] * (p.z * radii[2])
        })
        .collect();
    TriangleMesh::new(v, t)
}

/// A closed cylinder from `a` to `b`.
fn cylinder_mesh(a: Vec3, b: Vec3, r: f32, segments: u32) -> Result<TriangleMesh, MeshError> {
    let u = (b - a).normalize_or_zero();
    let e1 = u.any_orthonormal_vector();
    let e2 = u.cross(e1);
    let n = segments.max(8);
    let mut v = vec![a, b];
    for j in 0..n {
        let th = std::f32::consts::TAU * j as f32 / n as f32;
        let d = (e1 * th.cos() + e2 * th.sin()) * r;
        v.push(a + d);
        v.push(b + d);
    }
    let (ai, bi) = (|j: u32| 2 + 2 * (j % n), |j: u32| 3 + 2 * (j % n));
    let mut t = Vec::new();
    for j in 0..n {
        t.push([ai(j), ai(j + 1), bi(j + 1)]);
        t.push([ai(j), bi(j + 1), bi(j)]);
        t.push([1, bi(j), bi(j + 1)]);
        t.push([0, ai(j + 1), ai(j)]);
    }
    TriangleMesh::new(v, t)
}

/// A closed box with half-extents `half` along `axes` (orthonormal, right-handed), flat faces.
fn box_mesh(centre: Vec3, axes: [Vec3; 3], half: [f32; 3]) -> Result<TriangleMesh, MeshError> {
    let mut v = Vec::new();
    let mut t = Vec::new();
    // Each face: outward axis n, in-face axes (p, q) with p x q = n.
    for (n, p, q) in [(0, 1, 2), (1, 2, 0), (2, 0, 1)] {
        for s in [1.0_f32, -1.0] {
            let nn = axes[n] * s * half[n];
            let (pp, qq) = if s > 0.0 {
                (axes[p] * half[p], axes[q] * half[q])
            } else {
                (axes[q] * half[q], axes[p] * half[p])
            };
            let base = v.len() as u32;
            let c = centre + nn;
            v.extend([c - pp - qq, c + pp - qq, c + pp + qq, c - pp + qq]);
            t.push([base, base + 1, base + 2]);
            t.push([base, base + 2, base + 3]);
        }
    }
    TriangleMesh::new(v, t)
}

/// A flat rectangle `origin + s u + t v` (s, t in [0, 1]) facing `u x v`, tessellated at `cell`.
fn grid_quad(origin: Vec3, u: Vec3, v: Vec3, cell: f32) -> Result<TriangleMesh, MeshError> {
    let nu = ((u.length() / cell).ceil() as u32).max(1);
    let nv = ((v.length() / cell).ceil() as u32).max(1);
    let mut verts = Vec::new();
    for j in 0..=nv {
        for i in 0..=nu {
            verts.push(origin + u * (i as f32 / nu as f32) + v * (j as f32 / nv as f32));
        }
    }
    let mut tris = Vec::new();
    for j in 0..nv {
        for i in 0..nu {
            let a = j * (nu + 1) + i;
            tris.push([a, a + 1, a + nu + 2]);
            tris.push([a, a + nu + 2, a + nu + 1]);
        }
    }
    TriangleMesh::new(verts, tris)
}

/// Where the scripted technician puts the calibration target for placement `index` of a ring
/// seeded with `seed`: near the ring's centre, a new spin (about 125 deg apart) and a tilt of up
/// to 12 deg each time, within 1 cm of the centre.
#[must_use]
pub fn scripted_ring_from_target(seed: u64, index: usize) -> RigidTransform {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(7_919) ^ (index as u64 + 101));
    let spin = index as f64 * 2.2 + rng.gen_range(-0.4..0.4);
    let tilt_axis =
        DVec3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.0).normalize_or_zero();
    let tilt = rng.gen_range(0.0_f64..12.0).to_radians();
    let t = DVec3::new(
        rng.gen_range(-0.01..0.01),
        rng.gen_range(-0.01..0.01),
        rng.gen_range(-0.01..0.01),
    );
    RigidTransform::from_translation(t)
        * RigidTransform::from_scaled_axis(tilt_axis * tilt, DVec3::ZERO)
        * RigidTransform::from_scaled_axis(DVec3::Z * spin, DVec3::ZERO)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn volume(m: &TriangleMesh) -> f64 {
        m.signed_volume()
    }

    #[test]
    fn clutter_meshes_are_closed_and_face_outward() {
        // A closed, outward mesh encloses its solid's volume (positive); tessellation loses a
        // fraction of a percent on curved surfaces.
        let pi = std::f64::consts::PI;
        let rel = |m: &TriangleMesh, expected: f64| (volume(m) / expected - 1.0).abs();
        let s = sphere_mesh(Vec3::ZERO, 0.02).expect("sphere");
        assert!(rel(&s, 4.0 / 3.0 * pi * 0.02_f64.powi(3)) < 0.01);
        let axes = [Vec3::X, Vec3::Y, Vec3::Z];
        let b = box_mesh(Vec3::ONE, axes, [0.01, 0.02, 0.03]).expect("box");
        assert!(rel(&b, 8.0 * 0.01 * 0.02 * 0.03) < 1e-4);
        let c = cylinder_mesh(Vec3::ZERO, Vec3::new(0.0, 0.0, 0.1), 0.01, 64).expect("cyl");
        assert!(rel(&c, pi * 1e-4 * 0.1) < 0.01);
        let e = ellipsoid_mesh(Vec3::ZERO, axes, [0.01, 0.02, 0.03]).expect("ellipsoid");
        assert!(rel(&e, 4.0 / 3.0 * pi * 0.01 * 0.02 * 0.03) < 0.01);
        // Turned inside out, the volume goes negative (the test can fail).
        let (v, t) = e.clone().into_parts();
        let flipped =
            TriangleMesh::new(v, t.into_iter().map(|[a, b, c]| [a, c, b]).collect()).expect("mesh");
        assert!(volume(&flipped) < 0.0);
    }

    #[test]
    fn a_fault_naming_a_missing_camera_is_refused() {
        let target = TargetGeometry::default_tree().expect("built-in target");
        let scenario = CalibrationScenario {
            clutter: false,
            faults: vec![(0, PlacementFault::LensBlocked { camera: 3 })],
        };
        let err = CalibrationRing::new(1, &target, scenario).expect_err("camera 3 does not exist");
        assert!(err.to_string().contains("camera 3"), "{err}");
    }

    #[test]
    fn half_out_of_view_puts_the_target_centre_on_the_image_border() {
        let target = TargetGeometry::default_tree().expect("built-in target");
        let scenario = CalibrationScenario {
            clutter: false,
            faults: vec![(1, PlacementFault::HalfOutOfView { camera: 2 })],
        };
        let ring = CalibrationRing::new(4, &target, scenario).expect("ring");
        let truth = ring.true_ring_from_depth();
        let k = ring.cameras()[2].depth_intrinsics;
        let o = truth[2]
            .inverse()
            .transform_point(ring.ring_from_target(1).translation());
        let v = k.ppy + k.fy * o.y / o.z;
        assert!(
            v.abs() < 1.0 || (v - f64::from(k.height)).abs() < 1.0,
            "row {v}"
        );
        // Other placements are untouched.
        let o0 = truth[2]
            .inverse()
            .transform_point(ring.ring_from_target(0).translation());
        let v0 = k.ppy + k.fy * o0.y / o0.z;
        assert!(v0 > 100.0 && v0 < f64::from(k.height) - 100.0, "row {v0}");
    }
}
