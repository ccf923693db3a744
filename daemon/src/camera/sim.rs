//! The simulated-ring backend: the [`DeviceFactory`] / [`Camera`] / [`UsbBus`] traits over
//! `limbrig-sim`'s [`SimRing`], so the daemon runs unchanged without hardware.
//!
//! [`SimWorld`] owns the ring and a virtual host clock. Whoever plays the operator (the demo,
//! the tests) poses the ring and the patient, sets the clock to the moment of the press and fires
//! a trigger; each camera then delivers its next free-running frame at or after that time, and
//! consecutive reads give consecutive frames. Timestamps are reported on the host clock, as
//! librealsense's global time domain does on hardware (it maps device timestamps to the host
//! clock); the cameras' free-running phases stay in them, so the synchroniser sees real spreads. Faults (unplug, replug, USB 2, timeouts) are injected through [`SimWorld::with_ring`].

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use limbrig_calibration::Intrinsics;
use limbrig_geometry::{RgbImage, RigidTransform};
use limbrig_sim::{CameraHandle, DeviceError, SimRing, UsbLink};

use super::{
    Camera, CameraError, DeviceFactory, DeviceInfo, Frame, HardwareSync, SceneControl, StreamConfig,
};
use crate::usb::{LinkSpeed, UsbBus, UsbCamera, UsbError};

const BACKEND: &str = "sim";

/// The simulated ring and its clock, shared by the factory, the cameras and the operator.
#[derive(Debug)]
pub struct SimWorld {
    ring: Mutex<SimRing>,
    now_us: AtomicI64,
}

impl SimWorld {
    /// Wrap a ring.
    #[must_use]
    pub fn new(ring: SimRing) -> Arc<Self> {
        Arc::new(Self {
            ring: Mutex::new(ring),
            now_us: AtomicI64::new(0),
        })
    }

    /// Lock the ring (recovering from a poisoned lock: the ring holds no invariant a panic in a
    /// test closure could break halfway).
    fn lock(&self) -> MutexGuard<'_, SimRing> {
        self.ring
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Run `f` on the ring (pose it, change the scene, inject faults).
    pub fn with_ring<R>(&self, f: impl FnOnce(&mut SimRing) -> R) -> R {
        f(&mut self.lock())
    }

    /// Set the host clock, microseconds (the moment of the next press).
    pub fn set_now_us(&self, t: i64) {
        self.now_us.store(t, Ordering::SeqCst);
    }

    /// The host clock, microseconds.
    #[must_use]
    pub fn now_us(&self) -> i64 {
        self.now_us.load(Ordering::SeqCst)
    }

    fn index_of(&self, serial: &str) -> Option<usize> {
        self.lock()
            .camera_infos()
            .iter()
            .position(|c| c.serial == serial)
    }
}

fn map_err(e: DeviceError) -> CameraError {
    match e {
        DeviceError::Timeout { serial, timeout_ms } => CameraError::Timeout {
            serial,
            timeout_ms: u64::from(timeout_ms),
        },
        DeviceError::Disconnected(serial) => CameraError::Disconnected { serial },
        DeviceError::NotFound(serial) => CameraError::NotFound {
            serial,
            connected: String::new(),
        },
        DeviceError::NotStreaming(serial) => CameraError::NotStreaming { serial },
        other => CameraError::Backend {
            backend: BACKEND,
            message: other.to_string(),
        },
    }
}

fn link(l: UsbLink) -> LinkSpeed {
    match l {
        UsbLink::Usb3 => LinkSpeed::Usb3,
        UsbLink::Usb2 => LinkSpeed::Usb2,
    }
}

/// The factory over a simulated ring.
#[derive(Debug, Clone)]
pub struct SimFactory {
    world: Arc<SimWorld>,
    scene: Option<Arc<dyn SceneControl>>,
}

impl SimFactory {
    /// A factory for the cameras of `world`; whoever plays the operator sets the scene.
    #[must_use]
    pub fn new(world: Arc<SimWorld>) -> Self {
        Self { world, scene: None }
    }

    /// A factory whose scene the daemon sets itself ([`DeviceFactory::scene`]): the calibration
    /// routine shows the target, each scan capture the patient (the simulated ring's process).
    #[must_use]
    pub fn with_scene(world: Arc<SimWorld>, scene: Arc<dyn SceneControl>) -> Self {
        Self {
            world,
            scene: Some(scene),
        }
    }
}

impl DeviceFactory for SimFactory {
    fn name(&self) -> &'static str {
        BACKEND
    }

    fn scene(&self) -> Option<&dyn SceneControl> {
        self.scene.as_deref()
    }

    fn list(&self) -> Result<Vec<DeviceInfo>, CameraError> {
        let ring = self.world.lock();
        let infos = ring.camera_infos();
        Ok(ring
            .enumerate()
            .into_iter()
            .map(|u| {
                let info = infos.iter().find(|c| c.serial == u.serial);
                DeviceInfo {
                    name: info.map(|c| c.name.clone()).unwrap_or_default(),
                    firmware: info.map(|c| c.firmware.clone()).unwrap_or_default(),
                    serial: u.serial,
                    link: Some(link(u.link)),
                }
            })
            .collect())
    }

    fn open(&self, serial: &str) -> Result<Box<dyn Camera>, CameraError> {
        let mut ring = self.world.lock();
        let handle = ring.open(serial).map_err(|e| match e {
            DeviceError::NotFound(serial) => CameraError::NotFound {
                serial,
                connected: ring
                    .enumerate()
                    .iter()
                    .map(|u| u.serial.clone())
                    .collect::<Vec<_>>()
                    .join(", "),
            },
            other => map_err(other),
        })?;
        let info = ring.info(&handle).map_err(map_err)?;
        drop(ring);
        Ok(Box::new(SimCamera {
            world: Arc::clone(&self.world),
            handle,
            firmware: info.firmware,
            depth: info.depth_intrinsics,
            color: info.color_intrinsics,
            depth_from_color: info.depth_from_color,
            cursor_us: i64::MIN,
            streaming: false,
        }))
    }
}

/// One simulated D415.
#[derive(Debug)]
pub struct SimCamera {
    world: Arc<SimWorld>,
    handle: CameraHandle,
    firmware: String,
    depth: Intrinsics,
    color: Intrinsics,
    depth_from_color: RigidTransform,
    /// Host time after the last delivered frame: the next read gives a later frame.
    cursor_us: i64,
    streaming: bool,
}

impl Camera for SimCamera {
    fn serial(&self) -> &str {
        self.handle.serial()
    }

    fn firmware(&self) -> &str {
        &self.firmware
    }

    fn depth_intrinsics(&self) -> Intrinsics {
        self.depth
    }

    fn color_intrinsics(&self) -> Intrinsics {
        self.color
    }

    fn depth_from_color(&self) -> RigidTransform {
        self.depth_from_color
    }

    fn start(&mut self, config: &StreamConfig) -> Result<(), CameraError> {
        self.world
            .lock()
            .start(
                &self.handle,
                limbrig_sim::StreamConfig {
                    depth_width: config.depth_width,
                    depth_height: config.depth_height,
                    color: true,
                    fps: config.fps,
                },
            )
            .map_err(map_err)?;
        self.set_hardware_sync(config.hardware_sync)?;
        self.streaming = true;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CameraError> {
        if self.streaming {
            self.streaming = false;
            self.world.lock().stop(&self.handle).map_err(map_err)?;
        }
        Ok(())
    }

    fn wait_for_frames(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        let at = self.cursor_us.max(self.world.now_us());
        let timeout_ms = u32::try_from(timeout.as_millis()).unwrap_or(u32::MAX);
        let f = self
            .world
            .lock()
            .wait_for_frame(&self.handle, at, timeout_ms)
            .map_err(map_err)?;
        self.cursor_us = f.truth_host_time_us + 1;
        // Host-clock timestamps: the exposure's host time (what librealsense's global-time
        // translation gives on hardware), colour keeping its lag behind depth.
        let depth_ts = f.truth_host_time_us.max(0) as u64;
        let color_ts =
            (f.truth_host_time_us + (f.color_timestamp_us - f.depth_timestamp_us)).max(0) as u64;
        let serial = f.serial.clone();
        let color = f
            .color
            .unwrap_or_else(|| RgbImage::black(self.color.width, self.color.height));
        Ok(Frame {
            serial,
            depth_timestamp_us: depth_ts,
            color_timestamp_us: color_ts,
            depth: f.depth,
            color,
            depth_frame_number: f.frame_number,
            color_frame_number: f.frame_number,
            exposure_us: Some(8_000),
        })
    }

    /// The next frame's time without rendering it, and without taking it: the virtual clock
    /// only moves when the operator sets it or frames are read, so a probe that consumed frames
    /// would walk this camera's cursor ahead of the others' at every phase measurement (on a
    /// streaming D415 real time moves every camera on together).
    fn next_frame_time_us(&mut self, timeout: Duration) -> Result<u64, CameraError> {
        let at = self.cursor_us.max(self.world.now_us());
        let timeout_ms = u32::try_from(timeout.as_millis()).unwrap_or(u32::MAX);
        let t = self
            .world
            .lock()
            .next_exposure_us(&self.handle, at, timeout_ms)
            .map_err(map_err)?;
        Ok(t.max(0) as u64)
    }

    fn supports_hardware_sync(&self) -> bool {
        true
    }

    fn set_hardware_sync(&mut self, role: HardwareSync) -> Result<(), CameraError> {
        let role = match role {
            HardwareSync::Off => limbrig_sim::SyncRole::FreeRun,
            HardwareSync::Master => limbrig_sim::SyncRole::Master,
            HardwareSync::Slave => limbrig_sim::SyncRole::Slave,
        };
        self.world
            .lock()
            .set_sync_role(&self.handle, role)
            .map_err(map_err)
    }

    fn hardware_reset(&mut self) -> Result<(), CameraError> {
        let serial = self.handle.serial().to_owned();
        let index = self
            .world
            .index_of(&serial)
            .ok_or(CameraError::Disconnected { serial })?;
        self.world.with_ring(|r| {
            r.unplug(index);
            r.replug(index);
        });
        self.streaming = false;
        Ok(())
    }
}

/// The simulated USB bus of the ring.
#[derive(Debug, Clone)]
pub struct SimUsbBus {
    world: Arc<SimWorld>,
}

impl SimUsbBus {
    /// The bus of `world`.
    #[must_use]
    pub fn new(world: Arc<SimWorld>) -> Self {
        Self { world }
    }
}

impl UsbBus for SimUsbBus {
    fn cameras(&self) -> Result<Vec<UsbCamera>, UsbError> {
        Ok(self
            .world
            .lock()
            .enumerate()
            .into_iter()
            .filter(|u| u.vid == crate::usb::INTEL_VID && u.pid == crate::usb::D415_PID)
            .map(|u| UsbCamera {
                serial: u.serial,
                bus: u.bus,
                address: u.port,
                link: link(u.link),
            })
            .collect())
    }

    fn reset(&self, serial: &str) -> Result<(), UsbError> {
        let index = self
            .world
            .index_of(serial)
            .ok_or_else(|| UsbError::NotFound {
                serial: serial.to_owned(),
            })?;
        self.world.with_ring(|r| {
            r.unplug(index);
            r.replug(index);
        });
        Ok(())
    }
}
