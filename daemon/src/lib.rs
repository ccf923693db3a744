//! `limbrigd`, the scanner daemon on the ring's board.
//!
//! - [`camera`]: the object-safe camera and device-factory traits, and the backends (the simulated
//!   ring; RealSense D415s under the `realsense` feature).
//! - [`capture`]: the calibrated rig and software-synchronised framesets, with fault handling.
//! - [`usb`]: D415 enumeration (serials, link speed), USB 2 warnings, resets, behind [`usb::UsbBus`].
//! - [`trigger`]: the capture button (GPIO), host requests and stdin keys into one bounded channel.
//! - [`feedback`]: the verdict of each capture and the LED/buzzer that shows it.
//! - [`process`]: a frameset to one merged, filtered, thinned cloud with normals and colours.
//! - [`landmark`]: the hand-landmark hook (`LandmarkHook`) and its all-NaN default.
//! - [`landmark_net`]: the hook on MediaPipe Hands' networks (`limbrig-landmarks`), `[landmarks]`.
//! - [`spool`]: acquisitions on disk until the host acknowledges them.
//! - [`delivery`]: spool first, send, remove on ack, resend on reconnect; transport-agnostic links.
//! - [`calib`]: the calibration file in use (load, serial check, store with `.bak`, serve) and
//!   the capture source of the on-ring calibration routine.
//! - [`config`]: the TOML configuration; [`preflight`]: what `limbrigd --check-config` checks.

pub mod calib;
pub mod camera;
pub mod capture;
pub mod config;
pub mod delivery;
pub mod feedback;
pub mod landmark;
pub mod landmark_net;
pub mod preflight;
pub mod process;
pub mod report;
pub mod server;
pub mod simring;
pub mod spool;
pub mod trigger;
pub mod usb;
pub mod wire;

pub use camera::{
    Camera, CameraBackend, CameraError, DeviceFactory, DeviceInfo, Frame, StreamConfig,
};
pub use config::{BackendKind, Config, ConfigError};
pub use feedback::{Indicator, LogIndicator, Signal, Verdict};
pub use trigger::{TriggerEvent, TriggerSender, TriggerSource};
pub use usb::{LinkSpeed, RusbBus, UsbBus, UsbCamera, UsbError};
