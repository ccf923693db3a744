//! The camera abstraction: a [`DeviceFactory`] lists and opens depth cameras, a [`Camera`] streams
//! framesets. Both traits are object-safe, so the daemon holds `Box<dyn Camera>` whatever the
//! backend (the simulated ring, or RealSense D415s under the `realsense` feature). Optional
//! capabilities (hardware sync, temperature, reset) default to "not supported".

use std::time::Duration;

use limbrig_calibration::Intrinsics;
use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};

#[cfg(feature = "realsense")]
pub mod realsense;
pub mod sim;
pub mod simproc;

/// Errors from a camera backend. Each says what went wrong and, where it can, how to fix it.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// No frame arrived within the timeout.
    #[error(
        "camera {serial}: no frameset within {timeout_ms} ms (check the USB cable and port; the \
         daemon resets the camera after repeated timeouts)"
    )]
    Timeout {
        /// The camera's serial number.
        serial: String,
        /// The timeout that elapsed, milliseconds.
        timeout_ms: u64,
    },
    /// The camera is no longer on the bus.
    #[error("camera {serial} is disconnected (replug it; capture goes on with the others)")]
    Disconnected {
        /// The camera's serial number.
        serial: String,
    },
    /// No device with this serial is connected.
    #[error("no camera with serial {serial} is connected (connected: {connected})")]
    NotFound {
        /// The serial asked for.
        serial: String,
        /// The serials that are connected, comma separated.
        connected: String,
    },
    /// `wait_for_frames` was called before `start`.
    #[error("camera {serial}: streams are not started (call start() first)")]
    NotStreaming {
        /// The camera's serial number.
        serial: String,
    },
    /// The backend does not offer an optional capability.
    #[error("camera {serial} does not support {capability}")]
    Unsupported {
        /// The camera's serial number.
        serial: String,
        /// What was asked for.
        capability: &'static str,
    },
    /// A frame from the device was malformed (wrong size, bad format).
    #[error("camera {serial}: bad frame: {reason}")]
    BadFrame {
        /// The camera's serial number.
        serial: String,
        /// What was wrong.
        reason: String,
    },
    /// Any other error reported by the backend library.
    #[error("camera backend {backend}: {message}")]
    Backend {
        /// Backend name.
        backend: &'static str,
        /// The library's message.
        message: String,
    },
}

/// What a factory knows about a device before opening it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DeviceInfo {
    /// Serial number (the key the calibration file uses).
    pub serial: String,
    /// Product name, e.g. "Intel RealSense D415".
    pub name: String,
    /// Firmware version string.
    pub firmware: String,
    /// USB link, if known.
    pub link: Option<crate::usb::LinkSpeed>,
}

/// Stream configuration asked of every camera.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StreamConfig {
    /// Depth width, pixels.
    pub depth_width: u32,
    /// Depth height, pixels.
    pub depth_height: u32,
    /// Colour width, pixels.
    pub color_width: u32,
    /// Colour height, pixels.
    pub color_height: u32,
    /// Frame rate, frames per second.
    pub fps: u32,
    /// Disparity shift (D4xx advanced mode); raises the near limit closer to the camera.
    pub disparity_shift: u32,
    /// Laser emitter on.
    pub emitter: bool,
    /// Use the inter-camera hardware sync line (one master, the others slaves).
    pub hardware_sync: HardwareSync,
}

/// Role of a camera on the inter-camera sync cable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HardwareSync {
    /// No hardware sync; frames are matched by timestamp in software.
    #[default]
    Off,
    /// This camera drives the sync line.
    Master,
    /// This camera follows the sync line.
    Slave,
}

impl Default for StreamConfig {
    /// The ring's configuration. The arm sits 0.2 to 0.35 m from each camera, below the D415's
    /// 0.26 m minimum at 848x480 without help, so the disparity shift brings the near limit in:
    /// with fx ~ 600 px (848 wide) and a 55 mm baseline, `z_min = fx*b/(126 + shift)` is ~0.2 m
    /// at a shift of 40 (the far limit, `fx*b/shift`, is then ~0.8 m, beyond the working volume).
    fn default() -> Self {
        Self {
            depth_width: 848,
            depth_height: 480,
            color_width: 1280,
            color_height: 720,
            fps: 30,
            disparity_shift: 40,
            emitter: true,
            hardware_sync: HardwareSync::Off,
        }
    }
}

/// One synchronised depth + colour frame from one camera.
#[derive(Debug, Clone)]
pub struct Frame {
    /// The camera's serial number.
    pub serial: String,
    /// Depth image (carries its depth units, metres per count).
    pub depth: DepthImage,
    /// Colour image, RGB8.
    pub color: RgbImage,
    /// Depth frame timestamp on the daemon's clock, microseconds.
    pub depth_timestamp_us: u64,
    /// Colour frame timestamp on the daemon's clock, microseconds.
    pub color_timestamp_us: u64,
    /// Depth frame counter as the device reports it.
    pub depth_frame_number: u64,
    /// Colour frame counter as the device reports it.
    pub color_frame_number: u64,
    /// Depth exposure, microseconds, if reported.
    pub exposure_us: Option<u32>,
}

impl Frame {
    /// The timestamp the software synchroniser uses: the depth frame's.
    #[must_use]
    pub fn timestamp_us(&self) -> u64 {
        self.depth_timestamp_us
    }
}

/// An open depth camera. Object-safe; optional capabilities default to "not supported".
pub trait Camera: Send + std::fmt::Debug {
    /// Serial number.
    fn serial(&self) -> &str;
    /// Firmware version.
    fn firmware(&self) -> &str;
    /// Depth stream intrinsics as the device reports them.
    fn depth_intrinsics(&self) -> Intrinsics;
    /// Colour stream intrinsics as the device reports them.
    fn color_intrinsics(&self) -> Intrinsics;
    /// The device's factory extrinsic: points in the colour frame to the depth frame.
    fn depth_from_color(&self) -> RigidTransform;
    /// Start depth + colour streaming.
    ///
    /// # Errors
    /// The backend's error.
    fn start(&mut self, config: &StreamConfig) -> Result<(), CameraError>;
    /// Stop streaming (idempotent).
    ///
    /// # Errors
    /// The backend's error.
    fn stop(&mut self) -> Result<(), CameraError>;
    /// Wait for the next depth + colour frame pair.
    ///
    /// # Errors
    /// [`CameraError::Timeout`], [`CameraError::Disconnected`], ...
    fn wait_for_frames(&mut self, timeout: Duration) -> Result<Frame, CameraError>;

    /// Wait for the next frame and give only its timestamp ([`Frame::timestamp_us`]), for
    /// measuring the camera's frame phase while idle. The default reads a whole frame (cheap on
    /// a streaming D415); a simulated camera answers without rendering one.
    ///
    /// # Errors
    /// As [`Camera::wait_for_frames`].
    fn next_frame_time_us(&mut self, timeout: Duration) -> Result<u64, CameraError> {
        self.wait_for_frames(timeout).map(|f| f.timestamp_us())
    }

    /// Whether this camera can use the hardware sync line.
    fn supports_hardware_sync(&self) -> bool {
        false
    }
    /// Set the hardware sync role.
    ///
    /// # Errors
    /// [`CameraError::Unsupported`] unless the backend supports it.
    fn set_hardware_sync(&mut self, _role: HardwareSync) -> Result<(), CameraError> {
        Err(CameraError::Unsupported {
            serial: self.serial().to_owned(),
            capability: "hardware sync",
        })
    }
    /// Projector / ASIC temperature, degrees Celsius.
    ///
    /// # Errors
    /// [`CameraError::Unsupported`] unless the backend supports it.
    fn temperature_c(&self) -> Result<f32, CameraError> {
        Err(CameraError::Unsupported {
            serial: self.serial().to_owned(),
            capability: "temperature",
        })
    }
    /// Hardware reset of the device (it drops off the bus and comes back).
    ///
    /// # Errors
    /// [`CameraError::Unsupported`] unless the backend supports it.
    fn hardware_reset(&mut self) -> Result<(), CameraError> {
        Err(CameraError::Unsupported {
            serial: self.serial().to_owned(),
            capability: "hardware reset",
        })
    }
}

/// Lists and opens cameras of one backend. Object-safe.
pub trait DeviceFactory: Send + Sync + std::fmt::Debug {
    /// Backend name for logs ("sim", "realsense").
    fn name(&self) -> &'static str;
    /// The cameras currently connected.
    ///
    /// # Errors
    /// The backend's error.
    fn list(&self) -> Result<Vec<DeviceInfo>, CameraError>;
    /// Open a camera by serial.
    ///
    /// # Errors
    /// [`CameraError::NotFound`] when no such camera is connected.
    fn open(&self, serial: &str) -> Result<Box<dyn Camera>, CameraError>;

    /// What the cameras look at, where this backend can set it (the simulated ring); `None`
    /// (the default, and every real backend): the scene is whatever is in front of the ring.
    fn scene(&self) -> Option<&dyn SceneControl> {
        None
    }
}

/// The scene in front of a simulated ring, set by the daemon where a person would act on the
/// real one: during the calibration routine the technician holds the target in the ring for each
/// placement; between two scan captures the operator moves the ring round the arm. On the real
/// ring these happen by hand and no backend offers this.
pub trait SceneControl: Send + Sync + std::fmt::Debug {
    /// Show the calibration target (`target_toml`, a target geometry file) where the scripted
    /// technician puts it for placement `placement` (from 0), with no patient in the ring.
    ///
    /// # Errors
    /// [`CameraError::Backend`] when the target cannot be built or the scene set.
    fn show_target(&self, target_toml: &str, placement: usize) -> Result<(), CameraError>;
    /// Show the patient as the scripted operator holds the ring for scan capture `capture`
    /// (from 0; the plan repeats when it runs out).
    ///
    /// # Errors
    /// [`CameraError::Backend`] when the scene cannot be set.
    fn show_patient(&self, capture: usize) -> Result<(), CameraError>;
}

/// The name probe-rs would give it: a backend is a device factory.
pub use DeviceFactory as CameraBackend;
