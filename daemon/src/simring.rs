//! A simulated scanning session for the in-process demo and the tests: a virtual patient, the
//! simulated ring (by default "as built": every camera mount off its design by up to 0.5 deg and
//! 2 mm, which a calibration must find), the scripted operator's poses, the scripted technician's
//! calibration-target placements, the "perfect calibration" (the ring's true camera poses with
//! each camera's factory intrinsics, for tests that need truth) and distances of captured points
//! to the true surface.

use std::sync::Arc;

use glam::{DVec3, Vec3};
use limbrig_geometry::{Bvh, RigidTransform, TriangleMesh};
use limbrig_sim::session::{self, AcquisitionTruth};
use limbrig_sim::{
    BodySize, Patient, PatientParams, Preset, RingConfig, Scene, SessionConfig, Side, SimRing,
};

use crate::camera::sim::SimWorld;
use crate::camera::{CameraError, StreamConfig};
use crate::process::CameraModel;

/// Errors setting up the simulated session.
#[derive(Debug, thiserror::Error)]
pub enum SimSessionError {
    /// The patient could not be built.
    #[error("virtual patient: {0}")]
    Patient(#[from] limbrig_sim::PatientError),
    /// The ring could not be built.
    #[error("simulated ring: {0}")]
    Ring(#[from] limbrig_sim::ring::RingError),
    /// The scene could not be built.
    #[error("scene: {0}")]
    Scene(#[from] limbrig_sim::scene::SceneError),
    /// The truth surface index could not be built.
    #[error("truth surface: {0}")]
    Truth(String),
    /// No such acquisition in the plan.
    #[error("acquisition {0} is not in the plan")]
    NoSuchAcquisition(usize),
}

/// A scripted session on the simulated ring.
#[derive(Debug)]
pub struct SimSession {
    /// The ring and its clock.
    pub world: Arc<SimWorld>,
    /// The patient as built.
    pub patient: Patient,
    /// The operator's plan with the truth per acquisition.
    pub plan: Vec<AcquisitionTruth>,
    /// The ring's true camera models (the calibration a perfect calibration would give).
    pub cameras: Vec<CameraModel>,
    /// The cameras' design poses (the nominal poses that define the ring frame).
    pub nominal_ring_from_depth: Vec<RigidTransform>,
    /// Seed of the ring and the scripted placements.
    pub seed: u64,
    /// Streams matching the ring's depth mode.
    pub stream: StreamConfig,
}

impl crate::camera::SceneControl for SimSession {
    fn show_target(&self, target_toml: &str, placement: usize) -> Result<(), CameraError> {
        let target = limbrig_calibration::TargetGeometry::from_toml(
            target_toml,
            std::path::Path::new("<calibration target>"),
        )
        .map_err(|e| scene_error(e.to_string()))?;
        self.place_target(&target, placement)
            .map(|_| ())
            .map_err(|e| scene_error(e.to_string()))
    }

    fn show_patient(&self, capture: usize) -> Result<(), CameraError> {
        let k = capture % self.plan.len().max(1);
        self.pose(k, true)
            .map(|_| ())
            .map_err(|e| scene_error(e.to_string()))
    }
}

fn scene_error(message: String) -> CameraError {
    CameraError::Backend {
        backend: "sim",
        message: format!("setting the simulated scene: {message}"),
    }
}

impl SimSession {
    /// A session with a preset patient on the as-built ring of `seed`
    /// ([`limbrig_sim::camera::as_built_mounts`]).
    ///
    /// # Errors
    /// [`SimSessionError`].
    pub fn new(
        preset: Preset,
        side: Side,
        seed: u64,
        acquisitions: usize,
    ) -> Result<Self, SimSessionError> {
        Self::with_mounts(
            preset,
            side,
            seed,
            acquisitions,
            limbrig_sim::camera::as_built_mounts(seed),
        )
    }

    /// A session with a preset patient on a ring with these camera mounts.
    ///
    /// # Errors
    /// [`SimSessionError`].
    pub fn with_mounts(
        preset: Preset,
        side: Side,
        seed: u64,
        acquisitions: usize,
        mounts: Vec<limbrig_sim::CameraMount>,
    ) -> Result<Self, SimSessionError> {
        Self::with_params(
            PatientParams::preset(preset, BodySize::Medium, side),
            seed,
            acquisitions,
            mounts,
        )
    }

    /// A session with any patient (a preset of any size and side, or a patient file's) on a
    /// ring with these camera mounts.
    ///
    /// # Errors
    /// [`SimSessionError`].
    pub fn with_params(
        params: PatientParams,
        seed: u64,
        acquisitions: usize,
        mounts: Vec<limbrig_sim::CameraMount>,
    ) -> Result<Self, SimSessionError> {
        let patient = Patient::build(&params)?;
        let plan = session::plan(
            &SessionConfig {
                acquisitions,
                seed,
                ..SessionConfig::default()
            },
            &params,
        );
        let ring_cfg = RingConfig {
            seed,
            mounts,
            ..RingConfig::default()
        };
        let (w, h) = ring_cfg.mode.size();
        let fps = ring_cfg.timing.fps.round() as u32;
        let ring = SimRing::new(ring_cfg, &Scene::room())?;
        let cameras = ring
            .camera_infos()
            .into_iter()
            .zip(ring.ring_from_depth())
            .map(|(info, ring_from_depth)| CameraModel {
                serial: info.serial,
                depth: info.depth_intrinsics,
                color: info.color_intrinsics,
                ring_from_depth,
                depth_from_color: info.depth_from_color,
            })
            .collect();
        let nominal_ring_from_depth = limbrig_sim::camera::default_mounts()
            .iter()
            .map(limbrig_sim::CameraMount::ring_from_depth)
            .collect();
        Ok(Self {
            world: SimWorld::new(ring),
            patient,
            plan,
            cameras,
            nominal_ring_from_depth,
            seed,
            stream: StreamConfig {
                depth_width: w,
                depth_height: h,
                fps,
                ..StreamConfig::default()
            },
        })
    }

    /// The perfect calibration: the ring's true camera poses (tests of merging and delivery that
    /// must not depend on the calibration routine use it).
    ///
    /// # Errors
    /// [`crate::calib::CalibError`] (not expected: the truth is a valid calibration).
    pub fn truth_calibration(&self) -> Result<crate::calib::Stored, crate::calib::CalibError> {
        use limbrig_calibration::file::{
            Calibration, CameraCalibration, RingFrame, now_utc_string,
        };
        crate::calib::Stored::from_calibration(Calibration {
            created_utc: now_utc_string(),
            target: "sim-truth".into(),
            ring_frame: RingFrame::Nominal,
            seam_rms_mm: 0.0,
            placements: 0,
            cameras: self
                .cameras
                .iter()
                .map(|c| CameraCalibration {
                    serial: c.serial.clone(),
                    depth_intrinsics: c.depth,
                    color_intrinsics: c.color,
                    extrinsics: limbrig_calibration::Extrinsics {
                        ring_from_depth: c.ring_from_depth,
                        depth_from_color: c.depth_from_color,
                    },
                    residual_rms_mm: 0.0,
                    spheres_used: 0,
                    placements_used: 0,
                })
                .collect(),
        })
    }

    /// The scripted technician: put the calibration target in the ring for placement `index`
    /// (the room and the target, no patient), the ring still, and the clock before the scan's
    /// first press (placements are 150 ms apart from 0.2 s; the scan starts at 2 s).
    ///
    /// # Errors
    /// [`SimSessionError`] when the target or scene cannot be built.
    pub fn place_target(
        &self,
        target: &limbrig_calibration::TargetGeometry,
        index: usize,
    ) -> Result<RigidTransform, SimSessionError> {
        use limbrig_sim::scene::{Albedo, ObjectKind, SceneObject};
        let ring_from_target = scripted_ring_from_target(self.seed, index);
        let mut mesh = target
            .mesh(96)
            .map_err(|e| SimSessionError::Truth(format!("calibration target mesh: {e}")))?;
        let world_from_ring = limbrig_sim::session::ring_pose(DVec3::ZERO, 0.0);
        mesh.transform(&(world_from_ring * ring_from_target));
        let object = SceneObject::new(
            "calibration target",
            ObjectKind::Target,
            mesh,
            Albedo::Uniform([225, 225, 220]),
            0.05,
        )?;
        let mut scene = Scene::room();
        scene.add(object);
        self.world.with_ring(|r| {
            r.set_scene(&scene)?;
            r.set_pose(world_from_ring, DVec3::ZERO, DVec3::ZERO);
            Ok::<(), limbrig_sim::ring::RingError>(())
        })?;
        self.world
            .set_now_us(200_000 + 150_000 * i64::try_from(index.min(10)).unwrap_or(10));
        Ok(ring_from_target)
    }

    /// What the ring's process says about itself ([`crate::camera::simproc`]); `world` names
    /// the patient and seed for the logs.
    #[must_use]
    pub fn description(&self, world: &str) -> crate::camera::simproc::RingDescription {
        crate::camera::simproc::RingDescription {
            serials: self.serials(),
            stream: self.stream,
            nominal_ring_from_depth: self.nominal_ring_from_depth.clone(),
            world: world.to_owned(),
            scene: true,
        }
    }

    /// Calibrated serials, in ring order.
    #[must_use]
    pub fn serials(&self) -> Vec<String> {
        self.cameras.iter().map(|c| c.serial.clone()).collect()
    }

    /// Set the scene for acquisition `k` (the posed patient), pose the ring, and move the clock
    /// to the press. `moving` keeps the operator's ring motion during the exposure.
    ///
    /// # Errors
    /// [`SimSessionError`].
    pub fn pose(&self, k: usize, moving: bool) -> Result<&AcquisitionTruth, SimSessionError> {
        let acq = self
            .plan
            .get(k)
            .ok_or(SimSessionError::NoSuchAcquisition(k))?;
        let posed = session::posed_patient(&self.patient, acq)?;
        let mut scene = Scene::room();
        scene.add_patient(&posed, &acq.world_from_patient)?;
        let velocity = if moving {
            DVec3::from_array(acq.ring_velocity_mps)
        } else {
            DVec3::ZERO
        };
        self.world.with_ring(|r| {
            r.set_scene(&scene)?;
            r.set_pose(acq.world_from_ring, velocity, DVec3::ZERO);
            Ok::<(), limbrig_sim::ring::RingError>(())
        })?;
        self.world.set_now_us(acq.trigger_us);
        Ok(acq)
    }

    /// The true surface at acquisition `k`, in the ring frame of that acquisition.
    ///
    /// # Errors
    /// [`SimSessionError`].
    pub fn truth_in_ring(&self, k: usize) -> Result<TruthSurface, SimSessionError> {
        let acq = self
            .plan
            .get(k)
            .ok_or(SimSessionError::NoSuchAcquisition(k))?;
        let posed = session::posed_patient(&self.patient, acq)?;
        let ring_from_patient = acq.world_from_ring.inverse() * acq.world_from_patient;
        let mut mesh = posed.mesh.clone();
        mesh.transform(&ring_from_patient);
        TruthSurface::new(mesh)
    }

    /// The 23 true keypoints (joint centres; 0-20 the hand in MediaPipe order) at acquisition
    /// `k`, in the ring frame of that acquisition, metres.
    ///
    /// # Errors
    /// [`SimSessionError`].
    pub fn keypoints_in_ring(
        &self,
        k: usize,
    ) -> Result<[Vec3; limbrig_geometry::keypoints::KEYPOINT_COUNT], SimSessionError> {
        let acq = self
            .plan
            .get(k)
            .ok_or(SimSessionError::NoSuchAcquisition(k))?;
        let posed = session::posed_patient(&self.patient, acq)?;
        let ring_from_patient = (acq.world_from_ring.inverse() * acq.world_from_patient).to_f32();
        Ok(posed
            .keypoints
            .map(|p| ring_from_patient.transform_point(p)))
    }

    /// The ring pose of acquisition `k`.
    ///
    /// # Errors
    /// [`SimSessionError::NoSuchAcquisition`].
    pub fn world_from_ring(&self, k: usize) -> Result<RigidTransform, SimSessionError> {
        Ok(self
            .plan
            .get(k)
            .ok_or(SimSessionError::NoSuchAcquisition(k))?
            .world_from_ring)
    }
}

/// Where the scripted technician puts the calibration target for placement `index` (the same
/// placements `limbrig calibrate --sim` uses).
#[must_use]
pub fn scripted_ring_from_target(seed: u64, index: usize) -> RigidTransform {
    limbrig_sim::calibration::scripted_ring_from_target(seed, index)
}

/// Exact unsigned distances to a triangle mesh (the geometry crate's BVH closest point).
#[derive(Debug)]
pub struct TruthSurface {
    bvh: Bvh,
}

/// Summary of distances, millimetres.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DistanceStats {
    /// Points measured.
    pub points: usize,
    /// Mean, millimetres.
    pub mean_mm: f64,
    /// Median, millimetres.
    pub median_mm: f64,
    /// 95th percentile, millimetres.
    pub p95_mm: f64,
    /// Maximum, millimetres.
    pub max_mm: f64,
}

impl TruthSurface {
    /// Index a mesh.
    ///
    /// # Errors
    /// [`SimSessionError::Truth`] for an empty mesh.
    pub fn new(mesh: TriangleMesh) -> Result<Self, SimSessionError> {
        if mesh.triangle_count() == 0 {
            return Err(SimSessionError::Truth(
                "the truth mesh has no triangles".into(),
            ));
        }
        let bvh = Bvh::build(&mesh).map_err(|e| SimSessionError::Truth(e.to_string()))?;
        Ok(Self { bvh })
    }

    /// Unsigned distance from `p` to the surface, metres.
    #[must_use]
    pub fn distance(&self, p: Vec3) -> f32 {
        self.bvh
            .closest_point(p)
            .map_or(f32::INFINITY, |c| c.point.distance(p))
    }

    /// Distance statistics of many points.
    #[must_use]
    pub fn stats(&self, points: &[Vec3]) -> DistanceStats {
        // One batch query: sorted and warm-started inside the BVH.
        let mut d: Vec<f64> = self
            .bvh
            .closest_points(points)
            .iter()
            .zip(points)
            .map(|(c, p)| f64::from(c.map_or(f32::INFINITY, |c| c.point.distance(*p))) * 1e3)
            .collect();
        d.sort_by(f64::total_cmp);
        let n = d.len();
        DistanceStats {
            points: n,
            mean_mm: if n == 0 {
                0.0
            } else {
                d.iter().sum::<f64>() / n as f64
            },
            median_mm: if n == 0 { 0.0 } else { d[n / 2] },
            p95_mm: if n == 0 {
                0.0
            } else {
                d[((n as f64 * 0.95) as usize).min(n - 1)]
            },
            max_mm: d.last().copied().unwrap_or(0.0),
        }
    }
}

/// Start the daemon's service in-process on the simulated ring of `sim` (the demo and the
/// end-to-end tests): cameras through the sim backend, the given calibration (an estimated one
/// from the routine, [`SimSession::truth_calibration`] where a test needs truth, or
/// [`CalibrationState::uncalibrated`] to calibrate through the daemon), the design mounts as
/// nominal poses, the default processing, the hand landmarks when ONNX Runtime is installed
/// ([`crate::landmark_net::default_hook`]), log feedback.
///
/// # Errors
/// [`crate::capture::CaptureError`] when the rig cannot open.
pub fn start_in_process(
    sim: &SimSession,
    calibration: crate::calib::CalibrationState,
    listener: tokio::net::TcpListener,
    spool: crate::spool::Spool,
    key: limbrig_protocol::PairingKey,
    reports: Option<tokio::sync::mpsc::Sender<crate::server::CaptureReport>>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<crate::server::Running, crate::capture::CaptureError> {
    start_on_sim_cameras(
        Box::new(crate::camera::sim::SimFactory::new(sim.world.clone())),
        Box::new(crate::camera::sim::SimUsbBus::new(sim.world.clone())),
        &sim.description("in-process"),
        crate::config::Config::default(),
        calibration,
        crate::landmark_net::default_hook(),
        listener,
        spool,
        key,
        reports,
        shutdown,
    )
}

/// The daemon's service on the cameras of a simulated ring, wherever it runs (in this process,
/// or in its own through [`crate::camera::simproc`], as `limbrigd` does), with the capture,
/// processing and host-trigger settings of `config`.
///
/// # Errors
/// As [`start_in_process`].
#[allow(clippy::too_many_arguments)]
pub fn start_on_sim_cameras(
    factory: Box<dyn crate::camera::DeviceFactory>,
    usb: Box<dyn crate::usb::UsbBus>,
    description: &crate::camera::simproc::RingDescription,
    config: crate::config::Config,
    calibration: crate::calib::CalibrationState,
    landmarks: Arc<dyn crate::landmark::LandmarkHook>,
    listener: tokio::net::TcpListener,
    spool: crate::spool::Spool,
    key: limbrig_protocol::PairingKey,
    reports: Option<tokio::sync::mpsc::Sender<crate::server::CaptureReport>>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<crate::server::Running, crate::capture::CaptureError> {
    use limbrig_protocol::handshake::{CameraIdentity, DeviceIdentity};
    let (rig, calibration) =
        crate::calib::open_rig(factory, Some(usb), calibration, description.stream)?;
    let identity = DeviceIdentity {
        ring_id: "sim-ring".into(),
        software_version: env!("CARGO_PKG_VERSION").into(),
        cameras: description
            .serials
            .iter()
            .enumerate()
            .map(|(i, serial)| CameraIdentity {
                slot: u8::try_from(i).unwrap_or(u8::MAX),
                model: "Intel RealSense D415 (simulated)".into(),
                serial: serial.clone(),
                firmware: "sim".into(),
            })
            .collect(),
        calibration_id: None,
    };
    let parts = crate::server::DaemonParts {
        rig,
        calibration,
        thresholds: config.processing.verdict,
        processing: config.processing,
        nominal_ring_from_depth: Some(description.nominal_ring_from_depth.clone()),
        landmarks,
        indicator: Box::new(crate::feedback::LogIndicator),
        spool,
        key,
        identity,
        capture: config.capture,
        host_triggers: config.triggers.host,
        reports,
    };
    Ok(crate::server::start(listener, parts, shutdown))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_in_every_triangle_region() {
        let mesh = TriangleMesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::Y], vec![[0, 1, 2]])
            .expect("one triangle");
        let s = TruthSurface::new(mesh).expect("surface");
        assert!((s.distance(Vec3::new(0.2, 0.2, 0.5)) - 0.5).abs() < 1e-6);
        assert!((s.distance(Vec3::new(-1.0, 0.0, 0.0)) - 1.0).abs() < 1e-6);
        assert!((s.distance(Vec3::new(1.0, 1.0, 0.0)) - 0.5_f32.sqrt()).abs() < 1e-6);
        assert!((s.distance(Vec3::new(0.5, -2.0, 0.0)) - 2.0).abs() < 1e-6);
    }
}
