//! `limbrig calibrate --sim`: the simulated ring of `limbrig-sim` as a calibration capture
//! source. Only the `limbrig` binary compiles this (the host library never uses the simulator).
//! The scene, the as-built mounts and the scripted placements are
//! [`limbrig_sim::calibration::CalibrationRing`]; the CLI runs its clean scenario (no clutter, no
//! faults).

use limbrig_calibration::TargetGeometry;
use limbrig_calibration::routine::{CameraInfo, CaptureError, CaptureSource, Frameset};
use limbrig_geometry::RigidTransform;
use limbrig_host::calibrate::SimulatedRing;
use limbrig_sim::calibration::{CalibrationRing, CalibrationScenario};

/// The simulated ring with the target in it.
struct SimCalibrationRing(CalibrationRing);

/// Build the simulated ring for `seed` (a [`limbrig_host::calibrate::SimFactory`]).
pub fn ring(seed: u64, target: &TargetGeometry) -> anyhow::Result<Box<dyn SimulatedRing>> {
    Ok(Box::new(SimCalibrationRing(CalibrationRing::new(
        seed,
        target,
        CalibrationScenario::default(),
    )?)))
}

impl CaptureSource for SimCalibrationRing {
    fn cameras(&self) -> &[CameraInfo] {
        self.0.cameras()
    }

    fn capture(&mut self, placement: usize) -> Result<Frameset, CaptureError> {
        self.0.capture(placement)
    }
}

impl SimulatedRing for SimCalibrationRing {
    fn true_ring_from_depth(&self) -> Vec<RigidTransform> {
        self.0.true_ring_from_depth()
    }

    fn describe(&self) -> String {
        self.0.describe()
    }
}
