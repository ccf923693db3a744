//! The rig: the calibrated cameras, opened through a [`DeviceFactory`], and the capture of one
//! synchronised frameset from all of them.
//!
//! Software synchronisation: take one frame from every camera, then while the spread of their
//! timestamps (the skew) exceeds the bound, take the next frame from the camera whose frame is
//! oldest. Free-running cameras at the same rate keep a near-constant phase, so a few steps find
//! the best alignment the phases allow; the best frameset seen is kept and, if even that misses
//! the bound after the configured retries, it is used and flagged. With hardware sync the first
//! frames already agree.
//!
//! Phase alignment: retrying cannot beat the phases themselves (three free-running cameras at
//! 30 fps spread their best frameset over `period - largest phase gap`, 13 ms on average). A
//! D415's frame clock starts with its stream, so [`Rig::align`] measures every camera's frame
//! phase while the ring is idle and, while the phases cannot meet the bound (with a margin for
//! jitter and crystal drift), restarts the stream of the camera whose phase is furthest from the
//! others', which gives it a new random phase, a bounded number of times. It runs when the rig
//! opens, after a camera is reopened, and after a capture missed the bound (the phases drifted);
//! if it cannot align it says so once and captures go on, flagged by their skew.
//!
//! Faults: a camera that times out is retried; after `reset_after_timeouts` consecutive timeouts
//! it is reset (through the camera, or the USB bus). A disconnected camera is dropped from the
//! frameset (the capture goes on with the others, and the verdict says so); before every capture
//! the rig tries to reopen missing cameras, so a replugged camera comes back by itself.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use crate::camera::{Camera, CameraError, DeviceFactory, Frame, HardwareSync, StreamConfig};
use crate::config::CaptureConfig;
use crate::usb::{LinkSpeed, UsbBus, warn_slow_links};

/// Errors from the rig.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// The cameras on the bus are not the ones in the calibration.
    #[error(
        "the connected cameras do not match the calibration: calibrated {calibrated:?}, connected \
         {connected:?}; unknown here: {unknown:?} (recalibrate the ring after swapping a camera, or \
         point `calibration` at this ring's file)"
    )]
    SerialMismatch {
        /// Serials in the calibration file.
        calibrated: Vec<String>,
        /// Serials on the bus.
        connected: Vec<String>,
        /// Connected serials the calibration does not know.
        unknown: Vec<String>,
    },
    /// No camera delivered a frame.
    #[error("no camera delivered a frame ({0})")]
    NoFrames(String),
    /// The backend failed to list devices.
    #[error(transparent)]
    Camera(#[from] CameraError),
}

/// State of one calibrated camera.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CameraStatus {
    /// Serial.
    pub serial: String,
    /// Open and streaming.
    pub connected: bool,
    /// USB link, if known.
    pub link: Option<LinkSpeed>,
    /// Consecutive frame timeouts.
    pub timeouts: u32,
    /// Last fault, human-readable.
    pub fault: Option<String>,
}

#[derive(Debug)]
struct Slot {
    serial: String,
    camera: Option<Box<dyn Camera>>,
    link: Option<LinkSpeed>,
    timeouts: u32,
    fault: Option<String>,
    /// The streams the camera was started with (its rate, its sync role).
    stream: Option<StreamConfig>,
}

/// The outcome of [`Rig::align`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// The spread of the cameras' frame phases at the end, microseconds (the smallest skew a
    /// frameset can have).
    pub spread_us: u64,
    /// Stream restarts it took.
    pub restarts: u32,
    /// Whether the phases are aligned: within [`ALIGN_TIGHT`] of the skew bound, or within
    /// [`ALIGN_LOOSE`] of it after [`ALIGN_TIGHT_RESTARTS`] restarts.
    pub aligned: bool,
    /// Cameras whose phase was measured.
    pub cameras: usize,
}

/// One synchronised frameset.
#[derive(Debug, Clone)]
pub struct Frameset {
    /// One frame per camera that delivered, in calibration order.
    pub frames: Vec<Frame>,
    /// Largest timestamp spread across the frames, microseconds.
    pub skew_us: u64,
    /// Framesets looked at (1 = the first one was within the bound).
    pub attempts: u32,
    /// Whether the skew is within the bound.
    pub within_bound: bool,
    /// Calibrated cameras that delivered no frame, with why.
    pub missing: Vec<(String, String)>,
}

/// The calibrated cameras.
#[derive(Debug)]
pub struct Rig {
    factory: Box<dyn DeviceFactory>,
    usb: Option<Box<dyn UsbBus>>,
    slots: Vec<Slot>,
    stream: StreamConfig,
    /// The frame phases must be (re)measured before the next capture.
    needs_alignment: bool,
    /// The last alignment gave up: do not retry it until a camera is reopened.
    alignment_failed: bool,
}

/// Alignment aims for phases within this fraction of the skew bound, so that the crystals'
/// drift (tens of ppm: ~0.2 ms between presses 8 s apart) takes many presses to use the margin.
pub const ALIGN_TIGHT: f64 = 0.5;
/// Phases within this fraction of the bound are accepted after [`ALIGN_TIGHT_RESTARTS`]
/// restarts, and a capture whose skew exceeds it asks for a new alignment before the bound is
/// reached.
pub const ALIGN_LOOSE: f64 = 0.9;
/// Restarts spent aiming for [`ALIGN_TIGHT`] before [`ALIGN_LOOSE`] is enough. Each restart
/// gives one camera a uniformly random phase, so with a 5 ms bound at 30 fps (33 ms period) a
/// restart lands in the window with a probability of roughly 10 to 25 %; over random phases
/// this rule needs a median of about 6 restarts and fails to align within 32 on about one ring
/// in a thousand (`the_restart_policy_aligns_random_rings_within_its_budget`).
pub const ALIGN_TIGHT_RESTARTS: u32 = 4;

/// The circular spread of phases in `[0, period)`: `period - largest gap` (0 for one phase).
fn phase_spread(phases: &[f64], period: f64) -> f64 {
    if phases.len() < 2 {
        return 0.0;
    }
    let mut p: Vec<f64> = phases.iter().map(|x| x.rem_euclid(period)).collect();
    p.sort_by(f64::total_cmp);
    let mut largest_gap = p[0] + period - p[p.len() - 1];
    for w in p.windows(2) {
        largest_gap = largest_gap.max(w[1] - w[0]);
    }
    period - largest_gap
}

/// The phase spread that counts as aligned after `restarts` restarts: [`ALIGN_TIGHT`] of the
/// skew bound at first, [`ALIGN_LOOSE`] of it after [`ALIGN_TIGHT_RESTARTS`].
fn alignment_target(bound_us: f64, restarts: u32) -> f64 {
    bound_us
        * if restarts < ALIGN_TIGHT_RESTARTS {
            ALIGN_TIGHT
        } else {
            ALIGN_LOOSE
        }
}

/// Which camera to restart so that the phases have the best chance to meet `target`: the one
/// whose removal leaves the others closest together (its new random phase then only has to land
/// near theirs); if even the others are too far apart, one of them. Ties keep the lower slots
/// (camera 0 is the reference).
fn restart_victim(phases: &[(usize, f64)], period: f64, target: f64, restarts: u32) -> usize {
    let spread_without = |j: usize| {
        let others: Vec<f64> = phases
            .iter()
            .enumerate()
            .filter(|&(k, _)| k != j)
            .map(|(_, &(_, p))| p)
            .collect();
        phase_spread(&others, period)
    };
    let mut best = phases.len() - 1;
    let mut best_spread = spread_without(best);
    for j in (0..phases.len() - 1).rev() {
        let s = spread_without(j);
        if s < best_spread {
            best = j;
            best_spread = s;
        }
    }
    if best_spread <= target || phases.len() < 3 {
        return phases[best].0;
    }
    // The rest is spread too: move one of them (alternating, so both get new phases).
    let others: Vec<usize> = (0..phases.len()).filter(|&k| k != best).collect();
    phases[others[others.len() - 1 - (restarts as usize % others.len())]].0
}

fn skew(frames: &[Option<Arc<Frame>>]) -> u64 {
    let ts: Vec<u64> = frames.iter().flatten().map(|f| f.timestamp_us()).collect();
    match (ts.iter().min(), ts.iter().max()) {
        (Some(a), Some(b)) => b - a,
        _ => 0,
    }
}

impl Rig {
    /// Open the calibrated cameras. Refuses when a connected camera is not in the calibration
    /// (a swapped camera would be merged with the wrong pose); a calibrated camera that is not
    /// connected is only warned about (the rig runs degraded and picks it up when plugged in).
    ///
    /// # Errors
    /// [`CaptureError::SerialMismatch`], [`CaptureError::Camera`].
    pub fn open(
        factory: Box<dyn DeviceFactory>,
        usb: Option<Box<dyn UsbBus>>,
        calibrated: &[String],
        stream: StreamConfig,
    ) -> Result<Self, CaptureError> {
        let devices = factory.list()?;
        let connected: Vec<String> = devices.iter().map(|d| d.serial.clone()).collect();
        let known: BTreeSet<&String> = calibrated.iter().collect();
        let unknown: Vec<String> = connected
            .iter()
            .filter(|s| !known.contains(s))
            .cloned()
            .collect();
        let present = calibrated.iter().filter(|s| connected.contains(s)).count();
        if !unknown.is_empty() || (present == 0 && !calibrated.is_empty()) {
            return Err(CaptureError::SerialMismatch {
                calibrated: calibrated.to_vec(),
                connected,
                unknown,
            });
        }
        if let Some(bus) = &usb {
            match bus.cameras() {
                Ok(cams) => {
                    warn_slow_links(&cams);
                }
                Err(e) => tracing::warn!("cannot read USB link speeds: {e}"),
            }
        }
        for d in &devices {
            if matches!(d.link, Some(LinkSpeed::Usb2 | LinkSpeed::Usb1)) && usb.is_none() {
                tracing::warn!(serial = %d.serial, link = ?d.link, "camera is on a USB 2 link: depth + colour at full rate need USB 3");
            }
        }
        let mut rig = Self {
            factory,
            usb,
            slots: calibrated
                .iter()
                .map(|s| Slot {
                    serial: s.clone(),
                    camera: None,
                    link: devices.iter().find(|d| &d.serial == s).and_then(|d| d.link),
                    timeouts: 0,
                    fault: None,
                    stream: None,
                })
                .collect(),
            stream,
            needs_alignment: true,
            alignment_failed: false,
        };
        rig.reconnect();
        Ok(rig)
    }

    /// Status of every calibrated camera.
    #[must_use]
    pub fn status(&self) -> Vec<CameraStatus> {
        self.slots
            .iter()
            .map(|s| CameraStatus {
                serial: s.serial.clone(),
                connected: s.camera.is_some(),
                link: s.link,
                timeouts: s.timeouts,
                fault: s.fault.clone(),
            })
            .collect()
    }

    /// The serials of the rig's slots, in slot (calibration) order.
    #[must_use]
    pub fn serials(&self) -> Vec<String> {
        self.slots.iter().map(|s| s.serial.clone()).collect()
    }

    /// The backend's scene control (the simulated ring's; `None` on real cameras).
    #[must_use]
    pub fn scene(&self) -> Option<&dyn crate::camera::SceneControl> {
        self.factory.scene()
    }

    /// The serials of the D415s the backend lists now (connected, in its order).
    ///
    /// # Errors
    /// [`CaptureError::Camera`] when the backend cannot list devices.
    pub fn connected_serials(&self) -> Result<Vec<String>, CaptureError> {
        Ok(self.factory.list()?.into_iter().map(|d| d.serial).collect())
    }

    /// Use these cameras, in this order, from now on (a new calibration). Cameras already open
    /// keep streaming; new serials are opened at the next capture; cameras no longer listed are
    /// stopped. The caller has checked the serials against the connected cameras.
    pub fn set_cameras(&mut self, serials: &[String]) {
        let mut old: Vec<Slot> = std::mem::take(&mut self.slots);
        for serial in serials {
            let slot = match old.iter().position(|s| &s.serial == serial) {
                Some(i) => old.swap_remove(i),
                None => Slot {
                    serial: serial.clone(),
                    camera: None,
                    link: None,
                    timeouts: 0,
                    fault: None,
                    stream: None,
                },
            };
            self.slots.push(slot);
        }
        for mut s in old {
            if let Some(cam) = s.camera.as_mut() {
                let _ = cam.stop();
            }
        }
        self.reconnect();
    }

    /// What the calibration routine needs to know of each slot's camera (serial, intrinsics,
    /// depth-from-colour), in slot order; `None` for a camera that is not open.
    #[must_use]
    pub fn camera_infos(
        &self,
    ) -> Vec<
        Option<(
            String,
            limbrig_calibration::Intrinsics,
            limbrig_calibration::Intrinsics,
            limbrig_geometry::RigidTransform,
        )>,
    > {
        self.slots
            .iter()
            .map(|s| {
                s.camera.as_ref().map(|c| {
                    (
                        s.serial.clone(),
                        c.depth_intrinsics(),
                        c.color_intrinsics(),
                        c.depth_from_color(),
                    )
                })
            })
            .collect()
    }

    /// Serials with a slow (USB 2 or 1) link.
    #[must_use]
    pub fn slow_links(&self) -> Vec<String> {
        self.slots
            .iter()
            .filter(|s| matches!(s.link, Some(LinkSpeed::Usb2 | LinkSpeed::Usb1)))
            .map(|s| s.serial.clone())
            .collect()
    }

    /// Try to open and start every calibrated camera that is not streaming.
    pub fn reconnect(&mut self) {
        let listed = match self.factory.list() {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!("cannot list cameras: {e}");
                return;
            }
        };
        for (index, slot) in self.slots.iter_mut().enumerate() {
            if slot.camera.is_some() {
                continue;
            }
            let Some(info) = listed.iter().find(|d| d.serial == slot.serial) else {
                continue;
            };
            slot.link = info.link.or(slot.link);
            let mut stream = self.stream;
            if matches!(slot.link, Some(LinkSpeed::Usb2 | LinkSpeed::Usb1)) && stream.fps > 6 {
                tracing::warn!(
                    serial = %slot.serial,
                    "camera is on a USB 2 link: streaming at 6 fps instead of {} (use a USB 3 port)",
                    stream.fps
                );
                stream.fps = 6;
            }
            if stream.hardware_sync != HardwareSync::Off {
                stream.hardware_sync = if index == 0 {
                    HardwareSync::Master
                } else {
                    HardwareSync::Slave
                };
            }
            match self.factory.open(&slot.serial).and_then(|mut cam| {
                cam.start(&stream)?;
                Ok(cam)
            }) {
                Ok(cam) => {
                    if slot.fault.is_some() {
                        tracing::info!(serial = %slot.serial, "camera is back");
                    }
                    slot.camera = Some(cam);
                    slot.timeouts = 0;
                    slot.fault = None;
                    slot.stream = Some(stream);
                    // A started stream has a new frame phase.
                    self.needs_alignment = true;
                    self.alignment_failed = false;
                }
                Err(e) => {
                    tracing::warn!(serial = %slot.serial, "cannot open camera: {e}");
                    slot.fault = Some(e.to_string());
                }
            }
        }
    }

    /// Read one frame from slot `i`, handling timeouts and disconnects.
    fn read(&mut self, i: usize, cfg: &CaptureConfig) -> Result<Frame, String> {
        let timeout = Duration::from_millis(cfg.frame_timeout_ms);
        let slot = &mut self.slots[i];
        let Some(cam) = slot.camera.as_mut() else {
            return Err(slot.fault.clone().unwrap_or_else(|| "not connected".into()));
        };
        // One retry after a timeout inside the same capture.
        for attempt in 0..2 {
            match cam.wait_for_frames(timeout) {
                Ok(f) => {
                    slot.timeouts = 0;
                    return Ok(f);
                }
                Err(CameraError::Timeout { .. }) => {
                    slot.timeouts += 1;
                    tracing::warn!(serial = %slot.serial, attempt, "frame timeout; retrying");
                    if slot.timeouts >= cfg.reset_after_timeouts {
                        tracing::warn!(serial = %slot.serial, "camera stopped delivering; resetting it");
                        let reset = match cam.hardware_reset() {
                            Ok(()) => Ok(()),
                            Err(CameraError::Unsupported { .. }) => match &self.usb {
                                Some(bus) => bus.reset(&slot.serial).map_err(|e| e.to_string()),
                                None => Err("no reset available".into()),
                            },
                            Err(e) => Err(e.to_string()),
                        };
                        if let Err(e) = reset {
                            tracing::error!(serial = %slot.serial, "reset failed: {e}");
                        }
                        let why = format!("{} timeouts in a row; reset", slot.timeouts);
                        slot.camera = None;
                        slot.fault = Some(why.clone());
                        return Err(why);
                    }
                }
                Err(e @ CameraError::Disconnected { .. }) => {
                    tracing::warn!(serial = %slot.serial, "{e}");
                    slot.camera = None;
                    slot.fault = Some(e.to_string());
                    return Err(e.to_string());
                }
                Err(e) => {
                    slot.fault = Some(e.to_string());
                    return Err(e.to_string());
                }
            }
        }
        Err(format!("no frame within {} ms twice", cfg.frame_timeout_ms))
    }

    /// Whether the cameras' frame phases should be measured (and aligned) before the next
    /// capture: a camera was (re)started, or a capture missed the skew bound.
    #[must_use]
    pub fn needs_alignment(&self) -> bool {
        self.needs_alignment && !self.alignment_failed
    }

    /// Each streaming camera's next frame time, microseconds, with its frame period (cameras
    /// that do not answer are left out of this measurement).
    fn frame_times(&mut self, cfg: &CaptureConfig) -> Vec<(usize, u64, f64)> {
        let timeout = Duration::from_millis(cfg.frame_timeout_ms);
        let mut times = Vec::new();
        for (i, slot) in self.slots.iter_mut().enumerate() {
            let (Some(cam), Some(stream)) = (slot.camera.as_mut(), slot.stream) else {
                continue;
            };
            match cam.next_frame_time_us(timeout) {
                Ok(t) => times.push((i, t, 1e6 / f64::from(stream.fps.max(1)))),
                Err(e) => tracing::debug!(serial = %slot.serial, "no frame time: {e}"),
            }
        }
        times
    }

    /// Measure the streaming cameras' frame phases and, until they are aligned (their spread
    /// within [`ALIGN_TIGHT`] of the skew bound, or within [`ALIGN_LOOSE`] of it after
    /// [`ALIGN_TIGHT_RESTARTS`] restarts), restart the stream of the camera furthest from the others' phases,
    /// at most `cfg.align_max_restarts` times. Blocking (run it off the async runtime, while the
    /// ring is idle). With hardware sync there is nothing to do.
    pub fn align(&mut self, cfg: &CaptureConfig) -> Alignment {
        self.needs_alignment = false;
        let bound = cfg.skew_bound_us as f64;
        let mut restarts = 0;
        loop {
            let target = alignment_target(bound, restarts);
            let times = self.frame_times(cfg);
            let cameras = times.len();
            if self.stream.hardware_sync != HardwareSync::Off || cameras < 2 {
                return Alignment {
                    spread_us: 0,
                    restarts,
                    aligned: true,
                    cameras,
                };
            }
            let period = times[0].2;
            if times.iter().any(|t| (t.2 - period).abs() > 1.0) {
                // Mixed rates (a camera on USB 2 at 6 fps): no fixed phases to align.
                tracing::warn!(
                    "cameras stream at different rates; their frame phases cannot be aligned"
                );
                self.alignment_failed = true;
                return Alignment {
                    spread_us: (period * 1e6).round() as u64,
                    restarts,
                    aligned: false,
                    cameras,
                };
            }
            let phases: Vec<(usize, f64)> = times
                .iter()
                .map(|&(i, t, _)| (i, (t as f64).rem_euclid(period)))
                .collect();
            let spread = phase_spread(&phases.iter().map(|p| p.1).collect::<Vec<_>>(), period);
            let spread_us = spread.round() as u64;
            if spread <= target {
                if restarts > 0 {
                    tracing::info!(
                        spread_us,
                        restarts,
                        "camera frame phases aligned by restarting streams"
                    );
                }
                self.alignment_failed = false;
                return Alignment {
                    spread_us,
                    restarts,
                    aligned: true,
                    cameras,
                };
            }
            if restarts >= cfg.align_max_restarts {
                tracing::warn!(
                    spread_us,
                    bound_us = cfg.skew_bound_us,
                    restarts,
                    "the cameras' frame phases cannot be brought within the skew bound by \
                     restarting their streams; captures go on and report their skew (wire the \
                     inter-camera sync cable and set capture.hardware_sync = \"master\" if this \
                     persists)"
                );
                self.alignment_failed = true;
                return Alignment {
                    spread_us,
                    restarts,
                    aligned: false,
                    cameras,
                };
            }
            let victim = restart_victim(&phases, period, bound * ALIGN_TIGHT, restarts);
            restarts += 1;
            let slot = &mut self.slots[victim];
            tracing::info!(
                serial = %slot.serial, spread_us, restarts,
                "frame phases too far apart for the skew bound; restarting this camera's stream \
                 for a new phase"
            );
            let (Some(cam), Some(stream)) = (slot.camera.as_mut(), slot.stream) else {
                continue;
            };
            if let Err(e) = cam.stop().and_then(|()| cam.start(&stream)) {
                tracing::warn!(serial = %slot.serial, "restarting the stream failed: {e}");
                slot.camera = None;
                slot.fault = Some(format!("stream restart failed: {e}"));
            }
        }
    }

    /// Capture one synchronised frameset (blocking; run it off the async runtime). It does not
    /// align the frame phases itself: the service calls [`Rig::align`] while idle when
    /// [`Rig::needs_alignment`] says so.
    ///
    /// # Errors
    /// [`CaptureError::NoFrames`] when no camera delivers.
    pub fn capture(&mut self, cfg: &CaptureConfig) -> Result<Frameset, CaptureError> {
        self.reconnect();
        let n = self.slots.len();
        // Frames are shared between the current and the best frameset (a frameset is tens of
        // megabytes: never copy one); a frame in neither is dropped at once.
        let mut current: Vec<Option<Arc<Frame>>> = vec![None; n];
        let mut missing: Vec<(String, String)> = Vec::new();
        for (i, slot_frame) in current.iter_mut().enumerate() {
            match self.read(i, cfg) {
                Ok(f) => *slot_frame = Some(Arc::new(f)),
                Err(why) => missing.push((self.slots[i].serial.clone(), why)),
            }
        }
        if current.iter().all(Option::is_none) {
            let why = missing
                .iter()
                .map(|(s, w)| format!("{s}: {w}"))
                .collect::<Vec<_>>()
                .join("; ");
            return Err(CaptureError::NoFrames(why));
        }
        let mut best = current.clone();
        let mut best_skew = skew(&current);
        let mut attempts = 1;
        while best_skew > cfg.skew_bound_us && attempts <= cfg.max_retries {
            // Advance the camera whose frame is oldest.
            let Some(oldest) = current
                .iter()
                .enumerate()
                .filter_map(|(i, f)| f.as_ref().map(|f| (i, f.timestamp_us())))
                .min_by_key(|&(_, t)| t)
                .map(|(i, _)| i)
            else {
                break;
            };
            attempts += 1;
            match self.read(oldest, cfg) {
                Ok(f) => current[oldest] = Some(Arc::new(f)),
                Err(why) => {
                    current[oldest] = None;
                    missing.push((self.slots[oldest].serial.clone(), why));
                    best[oldest] = None;
                }
            }
            let s = skew(&current);
            if s < best_skew || best.iter().flatten().count() > current.iter().flatten().count() {
                best = current.clone();
                best_skew = s;
            }
        }
        if best_skew as f64 > cfg.skew_bound_us as f64 * ALIGN_LOOSE {
            // The phases drifted (nearly) apart: measure them again while idle.
            self.needs_alignment = true;
        }
        if best_skew > cfg.skew_bound_us {
            tracing::warn!(
                skew_us = best_skew,
                bound_us = cfg.skew_bound_us,
                attempts,
                "frameset skew above the bound after retries; using the best one"
            );
        }
        drop(current);
        Ok(Frameset {
            // The best frames are the only references left: unwrapping them copies nothing.
            frames: best
                .into_iter()
                .flatten()
                .map(|f| Arc::try_unwrap(f).unwrap_or_else(|f| (*f).clone()))
                .collect(),
            skew_us: best_skew,
            attempts,
            within_bound: best_skew <= cfg.skew_bound_us,
            missing,
        })
    }

    /// Stop every stream (shutdown).
    pub fn stop(&mut self) {
        for slot in &mut self.slots {
            if let Some(cam) = slot.camera.as_mut() {
                if let Err(e) = cam.stop() {
                    tracing::warn!(serial = %slot.serial, "stopping: {e}");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use limbrig_calibration::Intrinsics;
    use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};

    use super::*;
    use crate::camera::DeviceInfo;

    /// Per-camera script shared between the test and the fake.
    #[derive(Debug, Default)]
    struct Script {
        /// Phase offset of the camera's clock, microseconds.
        phase_us: u64,
        /// Fail the next N reads with a timeout.
        timeouts: u32,
        /// Unplugged.
        unplugged: bool,
        /// Frames delivered.
        delivered: u64,
    }

    #[derive(Debug, Clone)]
    struct World(Arc<Mutex<Vec<(String, Script)>>>);

    impl World {
        fn new(serials: &[(&str, u64)]) -> Self {
            Self(Arc::new(Mutex::new(
                serials
                    .iter()
                    .map(|(s, p)| {
                        (
                            (*s).to_owned(),
                            Script {
                                phase_us: *p,
                                ..Script::default()
                            },
                        )
                    })
                    .collect(),
            )))
        }
        fn with<R>(&self, serial: &str, f: impl FnOnce(&mut Script) -> R) -> R {
            let mut w = self.0.lock().expect("lock");
            let (_, s) = w.iter_mut().find(|(n, _)| n == serial).expect("serial");
            f(s)
        }
    }

    #[derive(Debug)]
    struct FakeCamera {
        serial: String,
        world: World,
    }

    impl Camera for FakeCamera {
        fn serial(&self) -> &str {
            &self.serial
        }
        fn firmware(&self) -> &str {
            "5.16.0.1"
        }
        fn depth_intrinsics(&self) -> Intrinsics {
            Intrinsics::pinhole(8, 6, 6.0, 6.0)
        }
        fn color_intrinsics(&self) -> Intrinsics {
            Intrinsics::pinhole(8, 6, 6.0, 6.0)
        }
        fn depth_from_color(&self) -> RigidTransform {
            RigidTransform::IDENTITY
        }
        fn start(&mut self, _: &StreamConfig) -> Result<(), CameraError> {
            Ok(())
        }
        fn stop(&mut self) -> Result<(), CameraError> {
            Ok(())
        }
        fn wait_for_frames(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
            let serial = self.serial.clone();
            self.world.with(&self.serial, |s| {
                if s.unplugged {
                    return Err(CameraError::Disconnected { serial });
                }
                if s.timeouts > 0 {
                    s.timeouts -= 1;
                    return Err(CameraError::Timeout {
                        serial,
                        timeout_ms: timeout.as_millis() as u64,
                    });
                }
                s.delivered += 1;
                let ts = s.phase_us + s.delivered * 33_333;
                Ok(Frame {
                    serial,
                    depth: DepthImage::zeros(8, 6, 0.001).expect("depth"),
                    color: RgbImage::black(8, 6),
                    depth_timestamp_us: ts,
                    color_timestamp_us: ts + 100,
                    depth_frame_number: s.delivered,
                    color_frame_number: s.delivered,
                    exposure_us: Some(8_000),
                })
            })
        }
    }

    #[derive(Debug)]
    struct FakeFactory(World);

    impl DeviceFactory for FakeFactory {
        fn name(&self) -> &'static str {
            "fake"
        }
        fn list(&self) -> Result<Vec<DeviceInfo>, CameraError> {
            let w = self.0.0.lock().expect("lock");
            Ok(w.iter()
                .filter(|(_, s)| !s.unplugged)
                .map(|(n, _)| DeviceInfo {
                    serial: n.clone(),
                    name: "fake D415".into(),
                    firmware: "5.16.0.1".into(),
                    link: Some(LinkSpeed::Usb3),
                })
                .collect())
        }
        fn open(&self, serial: &str) -> Result<Box<dyn Camera>, CameraError> {
            Ok(Box::new(FakeCamera {
                serial: serial.to_owned(),
                world: self.0.clone(),
            }))
        }
    }

    fn serials() -> Vec<String> {
        vec!["A".into(), "B".into(), "C".into()]
    }

    #[test]
    fn software_sync_advances_the_laggard() {
        // B starts a whole frame late relative to the others' first frames after a read: its
        // first frame is 40 ms behind; advancing it brings the skew to ~7 ms.
        let world = World::new(&[("A", 40_000), ("B", 0), ("C", 41_000)]);
        let mut rig = Rig::open(
            Box::new(FakeFactory(world)),
            None,
            &serials(),
            StreamConfig::default(),
        )
        .expect("rig");
        let cfg = CaptureConfig {
            skew_bound_us: 8_000,
            ..CaptureConfig::default()
        };
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(fs.frames.len(), 3);
        assert!(fs.within_bound, "skew {}", fs.skew_us);
        assert!(fs.attempts > 1, "the first frameset had 41 ms of skew");
        assert_eq!(fs.skew_us, 7_667, "A at 73333, B at 66666, C at 74333");
    }

    #[test]
    fn unreachable_bound_uses_the_best_and_flags_it() {
        let world = World::new(&[("A", 0), ("B", 16_000), ("C", 0)]);
        let mut rig = Rig::open(
            Box::new(FakeFactory(world)),
            None,
            &serials(),
            StreamConfig::default(),
        )
        .expect("rig");
        let cfg = CaptureConfig {
            skew_bound_us: 1_000,
            max_retries: 3,
            ..CaptureConfig::default()
        };
        let fs = rig.capture(&cfg).expect("frameset");
        assert!(!fs.within_bound);
        assert_eq!(fs.attempts, 4);
        assert!(fs.skew_us <= 17_333, "best of the tries: {}", fs.skew_us);
    }

    #[test]
    fn timeout_is_retried_and_repeated_timeouts_reset() {
        let world = World::new(&[("A", 0), ("B", 0), ("C", 0)]);
        let mut rig = Rig::open(
            Box::new(FakeFactory(world.clone())),
            None,
            &serials(),
            StreamConfig::default(),
        )
        .expect("rig");
        let cfg = CaptureConfig::default();
        world.with("B", |s| s.timeouts = 1);
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(
            fs.frames.len(),
            3,
            "one timeout is retried within the capture"
        );
        world.with("B", |s| s.timeouts = 10);
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(
            fs.frames.len(),
            2,
            "two timeouts in one capture: B is left out"
        );
        assert_eq!(fs.missing[0].0, "B");
        assert!(rig.status()[1].connected);
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(fs.frames.len(), 2);
        assert!(fs.missing[0].1.contains("reset"), "{:?}", fs.missing);
        assert!(!rig.status()[1].connected, "B was dropped for a reset");
        world.with("B", |s| s.timeouts = 0);
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(fs.frames.len(), 3, "B is reopened at the next capture");
    }

    #[test]
    fn unplug_goes_on_with_two_and_replug_recovers() {
        let world = World::new(&[("A", 0), ("B", 0), ("C", 0)]);
        let mut rig = Rig::open(
            Box::new(FakeFactory(world.clone())),
            None,
            &serials(),
            StreamConfig::default(),
        )
        .expect("rig");
        let cfg = CaptureConfig::default();
        world.with("C", |s| s.unplugged = true);
        let fs = rig.capture(&cfg).expect("frameset");
        assert_eq!(
            fs.frames
                .iter()
                .map(|f| f.serial.as_str())
                .collect::<Vec<_>>(),
            ["A", "B"]
        );
        assert!(fs.missing[0].1.contains("disconnected"), "{:?}", fs.missing);
        let fs = rig.capture(&cfg).expect("still two");
        assert_eq!(fs.frames.len(), 2);
        world.with("C", |s| s.unplugged = false);
        let fs = rig.capture(&cfg).expect("three again");
        assert_eq!(fs.frames.len(), 3);
        assert!(rig.status().iter().all(|s| s.connected));
    }

    #[test]
    fn phase_spread_is_the_shortest_arc_holding_every_phase() {
        let p = 33_333.0;
        assert_eq!(phase_spread(&[5.0], p), 0.0);
        assert!((phase_spread(&[1_000.0, 3_000.0, 2_000.0], p) - 2_000.0).abs() < 1e-6);
        // Across the wrap: 33 000 and 500 are 833 apart.
        assert!((phase_spread(&[33_000.0, 500.0], p) - 833.0).abs() < 1e-6);
        // Evenly spread thirds: two thirds of the period.
        assert!((phase_spread(&[0.0, p / 3.0, 2.0 * p / 3.0], p) - 2.0 * p / 3.0).abs() < 1e-6);
    }

    #[test]
    fn the_restart_policy_aligns_random_rings_within_its_budget() {
        // The policy of `Rig::align` on rings whose every restart draws a uniform phase (the
        // D415's behaviour): 5 ms bound, 30 fps, three cameras, the default budget.
        use rand::{Rng as _, SeedableRng as _};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let period = 1e6 / 30.0;
        let bound = 5_000.0;
        let budget = CaptureConfig::default().align_max_restarts;
        let rings = 2_000;
        let mut failures = 0;
        let mut used = Vec::new();
        for _ in 0..rings {
            let mut phases: Vec<(usize, f64)> =
                (0..3).map(|i| (i, rng.gen_range(0.0..period))).collect();
            let mut restarts = 0;
            loop {
                let target = alignment_target(bound, restarts);
                let p: Vec<f64> = phases.iter().map(|x| x.1).collect();
                if phase_spread(&p, period) <= target {
                    used.push(restarts);
                    break;
                }
                if restarts >= budget {
                    failures += 1;
                    break;
                }
                let victim = restart_victim(&phases, period, bound * ALIGN_TIGHT, restarts);
                restarts += 1;
                phases[victim].1 = rng.gen_range(0.0..period);
            }
        }
        used.sort_unstable();
        let median = used[used.len() / 2];
        eprintln!("{failures} of {rings} rings not aligned; median {median} restarts");
        assert!(failures * 200 <= rings, "{failures} of {rings} failed");
        assert!(median <= 8, "median {median} restarts");
    }

    #[test]
    fn swapped_camera_is_refused_by_name() {
        let world = World::new(&[("A", 0), ("B", 0), ("X", 0)]);
        let err = Rig::open(
            Box::new(FakeFactory(world)),
            None,
            &serials(),
            StreamConfig::default(),
        )
        .expect_err("X is not calibrated");
        let msg = err.to_string();
        assert!(msg.contains("\"X\"") && msg.contains("\"C\""), "{msg}");
    }
}
