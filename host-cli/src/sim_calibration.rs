//! `limbrig calibrate --sim`: the simulated ring of `limbrig-sim` as a calibration capture
//! source. Only the `limbrig` binary compiles this (the host library never uses the simulator).
//!
//! Per seed the ring is "as built": every camera mount differs from the design by up to 0.5 deg
//! in each angle and 2 mm in each position, which the calibration must find; the design mounts
//! are reported as the nominal poses (they define the ring frame). The scripted technician puts
//! the target near the ring's centre at a new spin (about 125 deg apart) and tilt (up to 12 deg)
//! for each placement. Depth only (the routine does not use colour), default D415 error model.

use glam::DVec3;
use limbrig_calibration::TargetGeometry;
use limbrig_calibration::routine::{CameraInfo, CaptureError, CaptureSource, Frameset};
use limbrig_geometry::{RigidTransform, TriangleMesh};
use limbrig_host::calibrate::SimulatedRing;
use limbrig_sim::camera::{as_built_mounts, default_mounts};
use limbrig_sim::ring::CameraHandle;
use limbrig_sim::scene::{Albedo, ObjectKind, Scene, SceneObject};
use limbrig_sim::{RingConfig, SimRing, StreamConfig, session};

/// The simulated ring with the target in it.
struct SimCalibrationRing {
    ring: SimRing,
    cameras: Vec<CameraInfo>,
    handles: Vec<CameraHandle>,
    target_mesh: TriangleMesh,
    seed: u64,
    trigger_us: i64,
}

/// Build the simulated ring for `seed` (a [`limbrig_host::calibrate::SimFactory`]).
pub fn ring(seed: u64, target: &TargetGeometry) -> anyhow::Result<Box<dyn SimulatedRing>> {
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
    Ok(Box::new(SimCalibrationRing {
        ring,
        cameras,
        handles,
        target_mesh: target.mesh(96)?,
        seed,
        trigger_us: 1_000_000,
    }))
}

impl SimCalibrationRing {
    /// Where the scripted technician puts the target for placement `index`.
    fn ring_from_target(&self, index: usize) -> RigidTransform {
        limbrig_daemon::simring::scripted_ring_from_target(self.seed, index)
    }
}

impl CaptureSource for SimCalibrationRing {
    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn capture(&mut self, placement: usize) -> Result<Frameset, CaptureError> {
        let fail = |e: &dyn std::fmt::Display| CaptureError::Failed(e.to_string());
        let mut mesh = self.target_mesh.clone();
        mesh.transform(&(self.ring.world_from_ring() * self.ring_from_target(placement)));
        let target = SceneObject::new(
            "calibration target",
            ObjectKind::Target,
            mesh,
            Albedo::Uniform([225, 225, 220]),
            0.05,
        )
        .map_err(|e| fail(&e))?;
        let mut scene = Scene::room();
        scene.add(target);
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

impl SimulatedRing for SimCalibrationRing {
    fn true_ring_from_depth(&self) -> Vec<RigidTransform> {
        self.ring.ring_from_depth()
    }

    fn describe(&self) -> String {
        let (w, h) = self.ring.config().mode.size();
        format!(
            "simulated ring (limbrig-sim, {w}x{h}, depth units {} m, default D415 error model, as-built mounts)",
            self.ring.config().depth_units
        )
    }
}
