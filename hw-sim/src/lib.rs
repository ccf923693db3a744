//! The simulated limbrig ring: virtual patients with ground truth, three simulated D415 depth
//! cameras with the sensor's error model and artefacts, simulated USB enumeration and faults,
//! scripted scanning sessions, and `render_to_dir` behind `limbrig sim render`.
//!
//! Frames: the world has z up with the patient's elbow near the origin and the forearm along +x;
//! the ring frame has z along the ring axis; cameras follow RealSense (x right, y down, z
//! forward). Transforms are `target_from_source`.

pub mod calibration;
pub mod camera;
pub mod implicit;
pub mod output;
pub mod patient;
mod raster;
pub mod render;
pub mod ring;
pub mod scene;
pub mod session;
pub mod surface;
pub mod truth;

pub use camera::{CameraInfo, CameraMount, DepthErrorModel, DepthMode};
pub use output::{PatientSource, RenderOptions, Summary, render_to_dir};
pub use patient::{
    BodySize, KEYPOINT_COUNT, KEYPOINT_NAMES, Measurements, Patient, PatientError, PatientParams,
    Preset, Side,
};
pub use ring::{
    CameraFrame, CameraHandle, DeviceError, RingConfig, SimRing, StreamConfig, SyncRole,
    UsbDeviceInfo, UsbLink,
};
pub use scene::{Albedo, ObjectKind, Scene, SceneObject};
pub use session::{AcquisitionTruth, SessionConfig};
