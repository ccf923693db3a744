//! The simulated ring as a device SDK would present it: three D415s on USB, enumerated by
//! VID/PID/serial, opened by serial, streams started with a mode, frames waited for with a
//! timeout, intrinsics and extrinsics read back; faults on demand (unplug, replug, a USB 2 link,
//! a missing camera, frame timeouts); per-camera clocks with offset, jitter and frame drops.

use glam::DVec3;
use limbrig_calibration::Intrinsics;
use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};
use serde::{Deserialize, Serialize};

use crate::camera::{
    CameraError, CameraInfo, CameraMount, DepthErrorModel, DepthMode, default_mounts,
};
use crate::render::{self, DepthStats, Lighting, Noise, RenderError, RenderScratch};
use crate::scene::{PreparedScene, Scene, SceneError};

/// Default depth units of the simulated ring, metres per count (see [`RingConfig::depth_units`]).
pub const DEFAULT_DEPTH_UNITS: f32 = 0.0001;

/// Intel's USB vendor id.
pub const INTEL_VID: u16 = 0x8086;
/// The D415's product id.
pub const D415_PID: u16 = 0x0AD3;

/// USB link speed of a camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum UsbLink {
    /// USB 3.2 Gen 1 (5 Gb/s): every D415 mode.
    Usb3,
    /// USB 2.0 (480 Mb/s): only low-bandwidth modes.
    Usb2,
}

impl UsbLink {
    /// Usable payload bandwidth, Mb/s (conservative isochronous/bulk share).
    #[must_use]
    pub fn usable_mbps(self) -> f64 {
        match self {
            Self::Usb3 => 3200.0,
            Self::Usb2 => 320.0,
        }
    }
}

/// One enumerated USB device.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UsbDeviceInfo {
    /// Vendor id.
    pub vid: u16,
    /// Product id.
    pub pid: u16,
    /// Serial number.
    pub serial: String,
    /// Link speed.
    pub link: UsbLink,
    /// Bus number.
    pub bus: u8,
    /// Port path.
    pub port: u8,
}

/// Errors a simulated camera reports (as a device SDK would).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// No device with that serial is attached.
    #[error("no D415 with serial {0} is attached; check the cable and `enumerate()`")]
    NotFound(String),
    /// The device was unplugged while in use.
    #[error("camera {0} was disconnected; replug it and open it again")]
    Disconnected(String),
    /// The stream is not started.
    #[error("camera {0} is not streaming; call start() first")]
    NotStreaming(String),
    /// The requested streams need more bandwidth than the link offers.
    #[error(
        "camera {serial} is on a {link:?} link offering {available_mbps:.0} Mb/s but the streams need {needed_mbps:.0} Mb/s; use a USB 3 port or lower the resolution/frame rate"
    )]
    Bandwidth {
        /// Camera.
        serial: String,
        /// Link.
        link: UsbLink,
        /// What the streams need.
        needed_mbps: f64,
        /// What the link offers.
        available_mbps: f64,
    },
    /// No frame arrived in time.
    #[error("camera {serial} delivered no frame within {timeout_ms} ms")]
    Timeout {
        /// Camera.
        serial: String,
        /// Timeout used.
        timeout_ms: u32,
    },
    /// A stream configuration the D415 does not offer.
    #[error("unsupported stream configuration: {0}")]
    Unsupported(String),
    /// Rendering the frame failed.
    #[error("simulated frame could not be rendered: {0}")]
    Render(#[from] RenderError),
}

/// Errors from building the ring.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RingError {
    /// A camera parameter is out of range.
    #[error("ring configuration: {0}")]
    Camera(#[from] CameraError),
    /// The scene could not be prepared.
    #[error("scene: {0}")]
    Scene(#[from] SceneError),
    /// Depth units must be positive and at most 0.01 m.
    #[error(
        "depth units {0} m are not in (0, 0.01]; the D415 uses 0.001 by default, 0.0001 for close range"
    )]
    DepthUnits(f32),
    /// The ring needs between one and eight cameras.
    #[error("the ring has {0} cameras; give 1 to 8")]
    CameraCount(usize),
}

/// Per-camera clock behaviour.
///
/// Free-running D415s (no sync cable) each start their sensor at an arbitrary moment, so their
/// exposures keep a fixed random phase to each other (drifting slowly with the crystals' rate
/// errors, tens of ppm); the best frameset software matching can find then spreads over
/// `period - largest phase gap` (for three cameras ~0.39 of a period on average, up to 2/3).
/// With the inter-camera sync cable (one master, slaves in inter-cam sync mode) every slave
/// exposure starts on the master's pulse after a small fixed trigger delay, so the exposures
/// agree to tens of microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingModel {
    /// Frame rate, frames per second.
    pub fps: f64,
    /// Spread of the fixed device-clock offsets from the host clock, microseconds.
    pub clock_offset_spread_us: f64,
    /// Timestamp jitter RMS, microseconds.
    pub jitter_us: f64,
    /// Probability that a frame is dropped (the next one is delivered instead).
    pub drop_probability: f64,
    /// Colour exposure lag behind the depth exposure, microseconds.
    pub color_lag_us: f64,
    /// Spread of the sensors' frame-rate errors (crystal tolerance), parts per million: each
    /// camera's period is `(1 + e) / fps` with `e` uniform in `[-spread, spread]`.
    #[serde(default = "default_rate_error_ppm")]
    pub rate_error_ppm: f64,
    /// Largest delay of a slave's exposure behind the master's sync pulse, microseconds (each
    /// slave gets a fixed delay in `[0.2, 1] *` this).
    #[serde(default = "default_sync_delay_us")]
    pub sync_delay_us: f64,
}

fn default_rate_error_ppm() -> f64 {
    20.0
}

fn default_sync_delay_us() -> f64 {
    60.0
}

/// A camera's role on the inter-camera sync cable (the D4xx `inter_cam_sync_mode` option).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum SyncRole {
    /// Free-running on its own clock (mode 0).
    #[default]
    FreeRun,
    /// Drives the sync line (mode 1); its own exposures are free-running.
    Master,
    /// Starts each exposure on the master's pulse (mode 2). Without a streaming master the
    /// simulated slave free-runs.
    Slave,
}

impl Default for TimingModel {
    fn default() -> Self {
        Self {
            fps: 30.0,
            clock_offset_spread_us: 40_000.0,
            jitter_us: 120.0,
            drop_probability: 0.0,
            color_lag_us: 900.0,
            rate_error_ppm: default_rate_error_ppm(),
            sync_delay_us: default_sync_delay_us(),
        }
    }
}

/// Everything configurable about the simulated ring.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RingConfig {
    /// Camera mounts (three on the real ring).
    pub mounts: Vec<CameraMount>,
    /// Depth mode.
    pub mode: DepthMode,
    /// Depth units, metres per count. Default 0.0001 m (0.1 mm), not the D415's factory
    /// 0.001 m: at the ring's 0.2-0.35 m the depth noise RMS is 0.07-0.2 mm, so 1 mm steps
    /// (quantisation RMS 0.29 mm) would dominate the error and hide the surface's shape; the
    /// ring sets the depth sensor's `depth_units` option to 0.0001 as Intel advises for close
    /// range, which still covers 6.5 m in 16 bits. 0.001 stays selectable to test the factory
    /// setting.
    pub depth_units: f32,
    /// Depth error model.
    pub depth_model: DepthErrorModel,
    /// Clocks.
    pub timing: TimingModel,
    /// Seed for everything random.
    pub seed: u64,
}

impl Default for RingConfig {
    fn default() -> Self {
        Self {
            mounts: default_mounts().to_vec(),
            mode: DepthMode::Hd,
            depth_units: DEFAULT_DEPTH_UNITS,
            depth_model: DepthErrorModel::default(),
            timing: TimingModel::default(),
            seed: 1,
        }
    }
}

/// A stream request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamConfig {
    /// Depth width.
    pub depth_width: u32,
    /// Depth height.
    pub depth_height: u32,
    /// Whether the colour stream (1920x1080 RGB8) runs.
    pub color: bool,
    /// Frames per second.
    pub fps: u32,
}

impl StreamConfig {
    /// Bandwidth needed, Mb/s (Z16 depth + YUYV colour on the wire).
    #[must_use]
    pub fn mbps(&self) -> f64 {
        let depth = f64::from(self.depth_width * self.depth_height) * 16.0;
        let color = if self.color {
            1920.0 * 1080.0 * 16.0
        } else {
            0.0
        };
        (depth + color) * f64::from(self.fps) / 1e6
    }
}

/// One camera's frame pair.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Which camera (index on the ring).
    pub camera: usize,
    /// Its serial.
    pub serial: String,
    /// Frame counter (gaps mean dropped frames).
    pub frame_number: u64,
    /// Depth exposure time on the device clock, microseconds.
    pub depth_timestamp_us: i64,
    /// Colour exposure time on the device clock, microseconds.
    pub color_timestamp_us: i64,
    /// The depth image.
    pub depth: DepthImage,
    /// The colour image (`None` if the colour stream is off).
    pub color: Option<RgbImage>,
    /// Truth: where the depth camera was when it exposed.
    pub truth_world_from_depth: RigidTransform,
    /// Truth: host time of the depth exposure, microseconds.
    pub truth_host_time_us: i64,
    /// What the error model removed.
    pub stats: DepthStats,
}

#[derive(Debug, Clone)]
struct SimCamera {
    info: CameraInfo,
    mount: CameraMount,
    link: UsbLink,
    attached: bool,
    opened: bool,
    streaming: Option<StreamConfig>,
    pending_timeouts: u32,
    clock_offset_us: i64,
    phase_us: f64,
    /// Frame-rate error of this sensor (fraction, e.g. 2e-5).
    rate_error: f64,
    /// Fixed exposure delay behind the master's pulse when a slave, microseconds.
    sync_delay_us: f64,
    sync_role: SyncRole,
    frame_counter: u64,
    generation: u64,
    /// Stream starts so far: every start after the first gives the sensor a new phase.
    starts: u64,
    /// Fault: the phase survives stream restarts.
    phase_pinned: bool,
}

/// The simulated ring with its scene.
#[derive(Debug)]
pub struct SimRing {
    config: RingConfig,
    cameras: Vec<SimCamera>,
    scene: PreparedScene,
    world_from_ring: RigidTransform,
    /// Ring motion during an acquisition: linear (m/s) and angular (rad/s, axis-angle rate).
    ring_velocity: (DVec3, DVec3),
    lighting: Lighting,
    radiance: Vec<glam::Vec3>,
    scratch: RenderScratch,
    frames_rendered: u64,
}

/// A handle to an opened camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraHandle {
    camera: usize,
    serial: String,
    generation: u64,
}

impl CameraHandle {
    /// The camera's serial.
    #[must_use]
    pub fn serial(&self) -> &str {
        &self.serial
    }
}

impl SimRing {
    /// A ring looking at `scene`.
    ///
    /// # Errors
    /// [`RingError`] for a bad configuration.
    pub fn new(config: RingConfig, scene: &Scene) -> Result<Self, RingError> {
        if config.mounts.is_empty() || config.mounts.len() > 8 {
            return Err(RingError::CameraCount(config.mounts.len()));
        }
        for m in &config.mounts {
            m.validate()?;
        }
        config.depth_model.validate()?;
        if !(config.depth_units > 0.0 && config.depth_units <= 0.01) {
            return Err(RingError::DepthUnits(config.depth_units));
        }
        let noise = Noise::new(config.seed, 0xC10C);
        let cameras = config
            .mounts
            .iter()
            .enumerate()
            .map(|(i, &mount)| SimCamera {
                info: CameraInfo::d415(
                    i as u32 + (config.seed as u32 & 0xff) * 3,
                    config.mode,
                    config.depth_units,
                ),
                mount,
                link: UsbLink::Usb3,
                attached: true,
                opened: false,
                streaming: None,
                pending_timeouts: 0,
                clock_offset_us: ((f64::from(noise.uniform(i as u64 * 2)) - 0.5)
                    * 2.0
                    * config.timing.clock_offset_spread_us) as i64,
                phase_us: f64::from(noise.uniform(i as u64 * 2 + 1)) * 1e6 / config.timing.fps,
                rate_error: (f64::from(noise.uniform(0x100 + i as u64)) * 2.0 - 1.0)
                    * config.timing.rate_error_ppm
                    * 1e-6,
                sync_delay_us: (0.2 + 0.8 * f64::from(noise.uniform(0x200 + i as u64)))
                    * config.timing.sync_delay_us,
                sync_role: SyncRole::FreeRun,
                frame_counter: 0,
                generation: 0,
                starts: 0,
                phase_pinned: false,
            })
            .collect();
        let prepared = scene.prepare()?;
        let lighting = Lighting::default();
        Ok(Self {
            radiance: render::vertex_radiance(&prepared, &lighting),
            scene: prepared,
            config,
            cameras,
            world_from_ring: RigidTransform::IDENTITY,
            ring_velocity: (DVec3::ZERO, DVec3::ZERO),
            lighting,
            scratch: RenderScratch::default(),
            frames_rendered: 0,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &RingConfig {
        &self.config
    }

    /// Replace the scene (the patient moved, a target was put in).
    ///
    /// # Errors
    /// [`RingError::Scene`].
    pub fn set_scene(&mut self, scene: &Scene) -> Result<(), RingError> {
        self.scene = scene.prepare()?;
        self.radiance = render::vertex_radiance(&self.scene, &self.lighting);
        Ok(())
    }

    /// Place the ring in the world (truth), with its velocity during the acquisition.
    pub fn set_pose(
        &mut self,
        world_from_ring: RigidTransform,
        linear_mps: DVec3,
        angular_rps: DVec3,
    ) {
        self.world_from_ring = world_from_ring;
        self.ring_velocity = (linear_mps, angular_rps);
    }

    /// Truth: the ring's pose.
    #[must_use]
    pub fn world_from_ring(&self) -> RigidTransform {
        self.world_from_ring
    }

    /// Truth: each camera's `ring_from_depth`.
    #[must_use]
    pub fn ring_from_depth(&self) -> Vec<RigidTransform> {
        self.cameras
            .iter()
            .map(|c| c.mount.ring_from_depth())
            .collect()
    }

    /// Camera descriptions (serial, firmware, intrinsics, extrinsics) of every camera on the
    /// ring, attached or not.
    #[must_use]
    pub fn camera_infos(&self) -> Vec<CameraInfo> {
        self.cameras.iter().map(|c| c.info.clone()).collect()
    }

    /// Enumerate attached cameras as a USB host would see them.
    #[must_use]
    pub fn enumerate(&self) -> Vec<UsbDeviceInfo> {
        self.cameras
            .iter()
            .enumerate()
            .filter(|(_, c)| c.attached)
            .map(|(i, c)| UsbDeviceInfo {
                vid: INTEL_VID,
                pid: D415_PID,
                serial: c.info.serial.clone(),
                link: c.link,
                bus: if c.link == UsbLink::Usb3 { 2 } else { 1 },
                port: i as u8 + 1,
            })
            .collect()
    }

    fn index_of(&self, serial: &str) -> Option<usize> {
        self.cameras.iter().position(|c| c.info.serial == serial)
    }

    fn check_handle(&self, h: &CameraHandle) -> Result<&SimCamera, DeviceError> {
        let c = self
            .cameras
            .get(h.camera)
            .ok_or_else(|| DeviceError::NotFound(h.serial.clone()))?;
        if !c.attached || c.generation != h.generation || !c.opened {
            return Err(DeviceError::Disconnected(h.serial.clone()));
        }
        Ok(c)
    }

    /// The streams of a camera about to deliver its next frame, or why it cannot: detached,
    /// not streaming, or an injected timeout (which this call uses up).
    fn take_next_frame_slot(
        &mut self,
        h: &CameraHandle,
        timeout_ms: u32,
    ) -> Result<StreamConfig, DeviceError> {
        let c = self.check_handle(h)?;
        let Some(streams) = c.streaming else {
            return Err(DeviceError::NotStreaming(h.serial.clone()));
        };
        if c.pending_timeouts > 0 {
            self.cameras[h.camera].pending_timeouts -= 1;
            return Err(DeviceError::Timeout {
                serial: h.serial.clone(),
                timeout_ms,
            });
        }
        Ok(streams)
    }

    /// Open a camera by serial.
    ///
    /// # Errors
    /// [`DeviceError::NotFound`] if it is not attached.
    pub fn open(&mut self, serial: &str) -> Result<CameraHandle, DeviceError> {
        let i = self
            .index_of(serial)
            .filter(|&i| self.cameras[i].attached)
            .ok_or_else(|| DeviceError::NotFound(serial.to_owned()))?;
        let c = &mut self.cameras[i];
        c.opened = true;
        Ok(CameraHandle {
            camera: i,
            serial: serial.to_owned(),
            generation: c.generation,
        })
    }

    /// The camera's description (intrinsics, extrinsics, firmware).
    ///
    /// # Errors
    /// [`DeviceError::Disconnected`].
    pub fn info(&self, h: &CameraHandle) -> Result<CameraInfo, DeviceError> {
        Ok(self.check_handle(h)?.info.clone())
    }

    /// Depth intrinsics.
    ///
    /// # Errors
    /// [`DeviceError::Disconnected`].
    pub fn depth_intrinsics(&self, h: &CameraHandle) -> Result<Intrinsics, DeviceError> {
        Ok(self.check_handle(h)?.info.depth_intrinsics)
    }

    /// Colour intrinsics.
    ///
    /// # Errors
    /// [`DeviceError::Disconnected`].
    pub fn color_intrinsics(&self, h: &CameraHandle) -> Result<Intrinsics, DeviceError> {
        Ok(self.check_handle(h)?.info.color_intrinsics)
    }

    /// The depth-from-colour extrinsic.
    ///
    /// # Errors
    /// [`DeviceError::Disconnected`].
    pub fn depth_from_color(&self, h: &CameraHandle) -> Result<RigidTransform, DeviceError> {
        Ok(self.check_handle(h)?.info.depth_from_color)
    }

    /// Set a camera's role on the inter-camera sync cable (takes effect from the next frame,
    /// as the D4xx option does while streaming).
    ///
    /// # Errors
    /// [`DeviceError::Disconnected`].
    pub fn set_sync_role(&mut self, h: &CameraHandle, role: SyncRole) -> Result<(), DeviceError> {
        self.check_handle(h)?;
        self.cameras[h.camera].sync_role = role;
        Ok(())
    }

    /// Start streaming.
    ///
    /// # Errors
    /// [`DeviceError::Unsupported`] for a mode the simulated camera does not offer,
    /// [`DeviceError::Bandwidth`] on a USB 2 link, [`DeviceError::Disconnected`].
    pub fn start(&mut self, h: &CameraHandle, streams: StreamConfig) -> Result<(), DeviceError> {
        let c = self.check_handle(h)?;
        let (w, hh) = self.config.mode.size();
        if (streams.depth_width, streams.depth_height) != (w, hh) {
            return Err(DeviceError::Unsupported(format!(
                "depth {}x{} (this ring is configured for {w}x{hh})",
                streams.depth_width, streams.depth_height
            )));
        }
        if ![6, 15, 30].contains(&streams.fps) {
            return Err(DeviceError::Unsupported(format!(
                "{} fps (use 6, 15 or 30)",
                streams.fps
            )));
        }
        let needed = streams.mbps();
        if needed > c.link.usable_mbps() {
            return Err(DeviceError::Bandwidth {
                serial: h.serial.clone(),
                link: c.link,
                needed_mbps: needed,
                available_mbps: c.link.usable_mbps(),
            });
        }
        // A free-running D415 sensor starts its frame clock when the stream starts, so every
        // restart (stop + start, or a replug) lands on a new, random phase, which depends on
        // when the restart happens: the ring's frame count so far stands for that moment.
        let seed = self.config.seed;
        let moment = self.frames_rendered;
        let c = &mut self.cameras[h.camera];
        if c.starts > 0 && !c.phase_pinned {
            let noise = Noise::new(seed, 0x5747_0000 + h.camera as u64 + (moment << 8));
            c.phase_us = f64::from(noise.uniform(c.starts)) * 1e6 / f64::from(streams.fps);
        }
        c.starts += 1;
        c.streaming = Some(streams);
        Ok(())
    }

    /// Stop streaming.
    ///
    /// # Errors
    /// [`DeviceError::Disconnected`].
    pub fn stop(&mut self, h: &CameraHandle) -> Result<(), DeviceError> {
        self.check_handle(h)?;
        self.cameras[h.camera].streaming = None;
        Ok(())
    }

    /// Fault: pull the camera's cable (open handles become invalid).
    pub fn unplug(&mut self, camera: usize) {
        if let Some(c) = self.cameras.get_mut(camera) {
            c.attached = false;
            c.opened = false;
            c.streaming = None;
            c.generation += 1;
        }
    }

    /// Fault cleared: plug the camera back in (it must be opened again).
    pub fn replug(&mut self, camera: usize) {
        if let Some(c) = self.cameras.get_mut(camera) {
            c.attached = true;
        }
    }

    /// Fault: put the camera on a USB 2 (or back on a USB 3) link; takes effect on the next
    /// enumeration, like re-plugging into another port.
    pub fn set_link(&mut self, camera: usize, link: UsbLink) {
        if let Some(c) = self.cameras.get_mut(camera) {
            c.link = link;
            c.streaming = None;
            c.opened = false;
            c.generation += 1;
        }
    }

    /// Fault: this camera keeps its frame phase across stream restarts (so restarting it cannot
    /// bring it into step with the others); `false` clears it.
    pub fn pin_phase(&mut self, camera: usize, pinned: bool) {
        if let Some(c) = self.cameras.get_mut(camera) {
            c.phase_pinned = pinned;
        }
    }

    /// Fault: the next `count` frame waits of this camera time out.
    pub fn inject_timeouts(&mut self, camera: usize, count: u32) {
        if let Some(c) = self.cameras.get_mut(camera) {
            c.pending_timeouts += count;
        }
    }

    /// Wait for the first frame exposed at or after host time `trigger_us` from one camera.
    ///
    /// # Errors
    /// [`DeviceError`] for a disconnected or idle camera, a timeout, a render failure.
    pub fn wait_for_frame(
        &mut self,
        h: &CameraHandle,
        trigger_us: i64,
        timeout_ms: u32,
    ) -> Result<CameraFrame, DeviceError> {
        let streams = self.take_next_frame_slot(h, timeout_ms)?;
        self.render_camera(h.camera, trigger_us, streams.color, f64::from(streams.fps))
    }

    /// Host time of the first exposure at or after `trigger_us` from one camera, without
    /// rendering it: what the frame's timestamp would say (for measuring frame phases; it takes
    /// the frame's place in the camera's sequence, and injected timeouts apply).
    ///
    /// # Errors
    /// [`DeviceError`] for a disconnected or idle camera, a timeout.
    pub fn next_exposure_us(
        &mut self,
        h: &CameraHandle,
        trigger_us: i64,
        timeout_ms: u32,
    ) -> Result<i64, DeviceError> {
        let streams = self.take_next_frame_slot(h, timeout_ms)?;
        let frame_noise = self.frame_noise(h.camera);
        let (n, host_time) =
            self.exposure(h.camera, trigger_us, f64::from(streams.fps), &frame_noise);
        let c = &mut self.cameras[h.camera];
        c.frame_counter = c.frame_counter.max(n.max(0.0) as u64);
        Ok(host_time as i64)
    }

    /// The noise of the next frame of camera `i` (each frame, rendered or probed, gets its own).
    fn frame_noise(&mut self, i: usize) -> Noise {
        let noise = Noise::new(
            self.config.seed,
            0x7100 + i as u64 * 0x1_0000 + self.frames_rendered,
        );
        self.frames_rendered += 1;
        noise
    }

    /// Camera `i`'s first exposure at or after `trigger_us` (maybe dropped): its frame number
    /// and host time, microseconds. A free-running sensor follows its own phase and (slightly
    /// wrong) rate; a slave follows the streaming master's pulses after its fixed delay.
    fn exposure(&self, i: usize, trigger_us: i64, fps: f64, frame_noise: &Noise) -> (f64, f64) {
        let timing = self.config.timing;
        let period = 1e6 / fps;
        let cam = &self.cameras[i];
        let master = self
            .cameras
            .iter()
            .find(|c| c.sync_role == SyncRole::Master && c.attached && c.streaming.is_some());
        let (phase, cam_period, pulse_jitter) = match (cam.sync_role, master) {
            (SyncRole::Slave, Some(m)) => (
                m.phase_us + cam.sync_delay_us,
                period * (1.0 + m.rate_error),
                // Exposure start jitter behind the pulse, a few microseconds.
                f64::from(frame_noise.normal(30)) * 3.0,
            ),
            _ => (cam.phase_us, period * (1.0 + cam.rate_error), 0.0),
        };
        let since = trigger_us as f64 - phase;
        let mut n = (since / cam_period).ceil();
        let mut dropped = 0;
        while f64::from(frame_noise.uniform(10 + dropped)) < timing.drop_probability && dropped < 5
        {
            n += 1.0;
            dropped += 1;
        }
        (n, phase + n * cam_period + pulse_jitter)
    }

    /// Open, start (1280x720 or 848x480 depth + colour at 30 fps) and read one frame from every
    /// attached camera; per-camera results in ring order (a missing camera gives
    /// [`DeviceError::NotFound`]).
    pub fn frameset(&mut self, trigger_us: i64) -> Vec<Result<CameraFrame, DeviceError>> {
        let (w, h) = self.config.mode.size();
        let fps = self.config.timing.fps.round() as u32;
        (0..self.cameras.len())
            .map(|i| {
                let serial = self.cameras[i].info.serial.clone();
                let handle = self.open(&serial)?;
                if self.cameras[i].streaming.is_none() {
                    self.start(
                        &handle,
                        StreamConfig {
                            depth_width: w,
                            depth_height: h,
                            color: true,
                            fps,
                        },
                    )?;
                }
                self.wait_for_frame(&handle, trigger_us, 1000)
            })
            .collect()
    }

    fn render_camera(
        &mut self,
        i: usize,
        trigger_us: i64,
        color: bool,
        fps: f64,
    ) -> Result<CameraFrame, DeviceError> {
        let timing = self.config.timing;
        let frame_noise = self.frame_noise(i);
        // The first exposure at or after the trigger, maybe dropped.
        let (n, host_time) = self.exposure(i, trigger_us, fps, &frame_noise);
        let cam = &self.cameras[i];
        let jitter = f64::from(frame_noise.normal(20)) * timing.jitter_us;
        let device_time = (host_time + jitter) as i64 + cam.clock_offset_us;
        // Ring pose at the exposure: the operator keeps moving.
        let dt = (host_time - trigger_us as f64) * 1e-6;
        let (v, w) = self.ring_velocity;
        let world_from_ring =
            RigidTransform::from_scaled_axis(w * dt, v * dt) * self.world_from_ring;
        let world_from_depth = world_from_ring * cam.mount.ring_from_depth();
        let info = cam.info.clone();
        let (depth, stats) = render::render_depth(
            &self.scene,
            &info.depth_intrinsics,
            &world_from_depth,
            &self.config.depth_model,
            self.config.depth_units,
            Noise::new(self.config.seed, frame_noise.bits(1)),
            &mut self.scratch,
        )?;
        let color_img = if color {
            let lag = timing.color_lag_us * 1e-6;
            let world_from_ring_c =
                RigidTransform::from_scaled_axis(w * (dt + lag), v * (dt + lag))
                    * self.world_from_ring;
            let world_from_color =
                world_from_ring_c * cam.mount.ring_from_depth() * info.depth_from_color;
            Some(render::render_color(
                &self.scene,
                &self.radiance,
                &info.color_intrinsics,
                &world_from_color,
                &self.lighting,
                Noise::new(self.config.seed, frame_noise.bits(2)),
                &mut self.scratch,
            )?)
        } else {
            None
        };
        let c = &mut self.cameras[i];
        c.frame_counter = c.frame_counter.max(n.max(0.0) as u64);
        Ok(CameraFrame {
            camera: i,
            serial: info.serial,
            frame_number: n.max(0.0) as u64,
            depth_timestamp_us: device_time,
            color_timestamp_us: device_time + timing.color_lag_us as i64,
            depth,
            color: color_img,
            truth_world_from_depth: world_from_depth,
            truth_host_time_us: host_time as i64,
            stats,
        })
    }
}
