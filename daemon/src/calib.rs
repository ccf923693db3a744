//! The ring's calibration inside the daemon: loaded from the configured file at start, checked
//! against the connected cameras, turned into the processor's camera models, served to the host,
//! replaced atomically (the previous file kept as `.bak`), and the capture source through which
//! the calibration routine runs on the ring's own cameras.
//!
//! # No usable calibration
//! A missing file, a file the loader refuses, or a file whose serials do not match the connected
//! cameras does not stop the daemon: it starts *uncalibrated*, so that the technician can
//! calibrate through it (`limbrig calibrate --daemon ADDR ...`). It logs the problem at start
//! (naming the path and how to make a calibration), reports fault `CALIBRATION_MISMATCH` in its
//! status, and refuses every acquisition with that message (the LED shows a failure, a host's
//! trigger is answered with `NOT_CALIBRATED`). It never merges with a calibration whose serials
//! differ from the connected cameras.
//!
//! # Where the routine runs
//! On the ring. The daemon owns the cameras; a calibration frameset is three depth images
//! (about 2.4 MB at 848x480) while a placement's analysis is a few hundred bytes, so analysing
//! where the images are made keeps the link small and the technician's feedback immediate, and
//! the ring can check a calibration against the very cameras it will merge. The host only
//! drives (target file, placements, presses) and shows the prompts and per-placement quality.
//! The sphere detection runs in parallel over the three views (rayon) and the solve from three
//! placements takes well under a second, so the ring's board is enough.

use std::path::{Path, PathBuf};
use std::sync::mpsc as std_mpsc;
use std::time::Duration;

use limbrig_calibration::file::CalibrationFileError;
use limbrig_calibration::routine::{
    self, CalibrateError, CameraInfo, CaptureError as RoutineCaptureError, CaptureSource,
    Frameset as RoutineFrameset, PlacementReport,
};
use limbrig_calibration::seam::SeamReport;
use limbrig_calibration::{Calibration, TargetGeometry};
use limbrig_geometry::{DepthImage, RigidTransform};
use limbrig_protocol::Message;
use limbrig_protocol::calibration::{
    CalibrationData, CalibrationSummary, CameraResidual, PairSeam, PlacementQuality,
    RingCalibration, SeamResidual, ViewQuality,
};

use crate::capture::Rig;
use crate::config::CaptureConfig;
use crate::process::CameraModel;

/// Errors replacing or using a calibration.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    /// The file does not load (the message names the field).
    #[error(transparent)]
    File(#[from] CalibrationFileError),
    /// The calibration's cameras are not the connected ones, or the routine failed.
    #[error(transparent)]
    Routine(#[from] CalibrateError),
    /// The id sent with the file is not the file's own.
    #[error(
        "the calibration was sent as {claimed} but its file has id {actual}; send the file unchanged"
    )]
    IdMismatch {
        /// Id claimed on the wire.
        claimed: String,
        /// Id of the file.
        actual: String,
    },
    /// Storing the file failed.
    #[error("cannot store the calibration at {path}: {source} (is the directory writable?)")]
    Store {
        /// The destination.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The cameras cannot be listed.
    #[error("cannot list the connected cameras: {0}")]
    Cameras(String),
}

/// A validated calibration and its file.
#[derive(Debug, Clone)]
pub struct Stored {
    /// The calibration.
    pub calibration: Calibration,
    /// The file's text.
    pub toml: String,
    /// Its id.
    pub id: String,
}

impl Stored {
    /// Validate a file's text (`origin` names it in errors).
    ///
    /// # Errors
    /// [`CalibError::File`].
    pub fn from_toml(toml: String, origin: &Path) -> Result<Self, CalibError> {
        let calibration = Calibration::from_toml(&toml, origin)?;
        let id = calibration.id()?;
        Ok(Self {
            calibration,
            toml,
            id,
        })
    }

    /// Wrap an in-memory calibration.
    ///
    /// # Errors
    /// [`CalibError::File`] when it does not serialise to a valid file.
    pub fn from_calibration(calibration: Calibration) -> Result<Self, CalibError> {
        let toml = calibration.to_toml()?;
        Self::from_toml(toml, Path::new("<calibration>"))
    }

    /// The serials, in camera order.
    #[must_use]
    pub fn serials(&self) -> Vec<String> {
        self.calibration
            .cameras
            .iter()
            .map(|c| c.serial.clone())
            .collect()
    }

    /// The processor's camera models.
    #[must_use]
    pub fn models(&self) -> Vec<CameraModel> {
        self.calibration
            .cameras
            .iter()
            .map(|c| CameraModel {
                serial: c.serial.clone(),
                depth: c.depth_intrinsics,
                color: c.color_intrinsics,
                ring_from_depth: c.extrinsics.ring_from_depth,
                depth_from_color: c.extrinsics.depth_from_color,
            })
            .collect()
    }

    /// On the wire.
    #[must_use]
    pub fn to_wire(&self) -> RingCalibration {
        let c = &self.calibration;
        RingCalibration {
            calibration_id: self.id.clone(),
            file_toml: self.toml.clone(),
            summary: CalibrationSummary {
                created_utc: c.created_utc.clone(),
                target: c.target.clone(),
                placements: u16::try_from(c.placements).unwrap_or(u16::MAX),
                seam_rms_mm: c.seam_rms_mm as f32,
                cameras: c
                    .cameras
                    .iter()
                    .enumerate()
                    .map(|(i, cam)| CameraResidual {
                        slot: u8::try_from(i).unwrap_or(u8::MAX),
                        serial: cam.serial.clone(),
                        residual_rms_mm: cam.residual_rms_mm as f32,
                        spheres_used: u16::try_from(cam.spheres_used).unwrap_or(u16::MAX),
                        placements_used: u16::try_from(cam.placements_used).unwrap_or(u16::MAX),
                    })
                    .collect(),
            },
        }
    }

    /// Validate a calibration received from the host: the file loads and its id is the one sent.
    ///
    /// # Errors
    /// [`CalibError::File`], [`CalibError::IdMismatch`].
    pub fn from_wire(wire: &RingCalibration) -> Result<Self, CalibError> {
        let stored = Self::from_toml(wire.file_toml.clone(), Path::new("<from the host>"))?;
        if stored.id != wire.calibration_id {
            return Err(CalibError::IdMismatch {
                claimed: wire.calibration_id.clone(),
                actual: stored.id,
            });
        }
        Ok(stored)
    }
}

/// The daemon's calibration: the stored one (if any), where it lives, and whether it is usable.
#[derive(Debug, Clone)]
pub struct CalibrationState {
    path: Option<PathBuf>,
    stored: Option<Stored>,
    problem: Option<String>,
}

fn how_to_calibrate(path: Option<&Path>) -> String {
    let store = path.map_or_else(
        || "the daemon keeps it in memory".to_owned(),
        |p| format!("the daemon stores it at {}", p.display()),
    );
    format!(
        "calibrate the ring through this daemon with `limbrig calibrate --daemon ADDR` (the \
         simulated ring shows the target itself; add --trigger to capture each placement from \
         the host), or install an existing file with `limbrig calibrate --daemon ADDR --upload \
         FILE` ({store})"
    )
}

impl CalibrationState {
    /// Load the configured file. Never fails: a missing or bad file gives an uncalibrated state
    /// whose [`problem`](Self::problem) says what is wrong and how to fix it.
    #[must_use]
    pub fn load(path: &Path) -> Self {
        let read = if path.exists() {
            Calibration::load(path)
                .map_err(CalibError::from)
                .and_then(|c| {
                    let toml =
                        std::fs::read_to_string(path).map_err(|source| CalibError::Store {
                            path: path.to_owned(),
                            source,
                        })?;
                    let id = c.id()?;
                    Ok(Stored {
                        calibration: c,
                        toml,
                        id,
                    })
                })
        } else {
            return Self {
                path: Some(path.to_owned()),
                stored: None,
                problem: Some(format!(
                    "no calibration file at {}: the ring refuses captures until it is calibrated; {}",
                    path.display(),
                    how_to_calibrate(Some(path))
                )),
            };
        };
        match read {
            Ok(stored) => Self {
                path: Some(path.to_owned()),
                stored: Some(stored),
                problem: None,
            },
            Err(e) => Self {
                path: Some(path.to_owned()),
                stored: None,
                problem: Some(format!(
                    "{e}; the ring refuses captures until it is calibrated; {}",
                    how_to_calibrate(Some(path))
                )),
            },
        }
    }

    /// A calibration given in memory, stored at `path` when it is replaced (`None`: memory only).
    #[must_use]
    pub fn with(stored: Stored, path: Option<PathBuf>) -> Self {
        Self {
            path,
            stored: Some(stored),
            problem: None,
        }
    }

    /// No calibration (stored at `path` once one is made).
    #[must_use]
    pub fn uncalibrated(path: Option<PathBuf>) -> Self {
        let problem = format!(
            "the ring has no calibration: it refuses captures until it is calibrated; {}",
            how_to_calibrate(path.as_deref())
        );
        Self {
            path,
            stored: None,
            problem: Some(problem),
        }
    }

    /// The calibration to merge with, if it is usable.
    #[must_use]
    pub fn in_use(&self) -> Option<&Stored> {
        self.stored.as_ref().filter(|_| self.problem.is_none())
    }

    /// The stored calibration, usable or not.
    #[must_use]
    pub fn stored(&self) -> Option<&Stored> {
        self.stored.as_ref()
    }

    /// Why the ring does not merge (`None`: it has a usable calibration).
    #[must_use]
    pub fn problem(&self) -> Option<&str> {
        self.problem.as_deref()
    }

    /// Where the calibration is stored.
    #[must_use]
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// Check the stored calibration against the connected cameras; on a mismatch the state
    /// becomes unusable with a message naming both lists.
    pub fn check_connected(&mut self, connected: &[String]) {
        if let Some(s) = &self.stored
            && let Err(e) = routine::check_connected(&s.calibration, connected)
        {
            self.problem = Some(format!(
                "{e}; the ring refuses captures with it; {}",
                how_to_calibrate(self.path.as_deref())
            ));
        }
    }

    /// The answer to `CalibrationGet`.
    #[must_use]
    pub fn data(&self) -> CalibrationData {
        CalibrationData {
            calibration: self.stored.as_ref().map(Stored::to_wire),
            problem: self.problem.clone(),
        }
    }

    /// Use `new` from now on: check it against the connected cameras, store it (atomically, the
    /// previous file kept as `<file>.bak`) and make it the one in use.
    ///
    /// # Errors
    /// [`CalibError::Routine`] (serial mismatch, naming both lists), [`CalibError::Store`].
    pub fn replace(&mut self, new: Stored, connected: &[String]) -> Result<(), CalibError> {
        routine::check_connected(&new.calibration, connected)?;
        if let Some(path) = &self.path {
            store(path, &new.toml)?;
        }
        self.stored = Some(new);
        self.problem = None;
        Ok(())
    }
}

/// Write `toml` to `path` atomically, first copying the file it replaces to `path.bak`
/// (atomically too), so that a crash leaves either the old or the new file in place.
///
/// # Errors
/// [`CalibError::Store`].
pub fn store(path: &Path, toml: &str) -> Result<(), CalibError> {
    let err = |source| CalibError::Store {
        path: path.to_owned(),
        source,
    };
    if let Some(dir) = path.parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    if path.exists() {
        let old = std::fs::read(path).map_err(err)?;
        let mut bak = path.as_os_str().to_owned();
        bak.push(".bak");
        limbrig_calibration::file::write_atomic(Path::new(&bak), &old).map_err(err)?;
    }
    limbrig_calibration::file::write_atomic(path, toml.as_bytes()).map_err(err)
}

/// A placement's quality on the wire.
#[must_use]
pub fn placement_to_wire(p: &PlacementReport) -> PlacementQuality {
    PlacementQuality {
        index: u16::try_from(p.index).unwrap_or(u16::MAX),
        cameras_used: u8::try_from(p.cameras_used).unwrap_or(u8::MAX),
        summary: p.summary.clone(),
        views: p
            .views
            .iter()
            .map(|v| ViewQuality {
                slot: u8::try_from(v.camera).unwrap_or(u8::MAX),
                spheres_found: u16::try_from(v.spheres_found).unwrap_or(u16::MAX),
                spheres_identified: v
                    .spheres_identified
                    .iter()
                    .map(|&s| u8::try_from(s).unwrap_or(u8::MAX))
                    .collect(),
                used: v.used,
                fit_rms_mm: v.fit_rms_mm.map(|x| x as f32),
                surface_rms_mm: v.surface_rms_mm.map(|x| x as f32),
                messages: v.messages.clone(),
            })
            .collect(),
    }
}

/// A seam report on the wire.
#[must_use]
pub fn seam_to_wire(s: &SeamReport) -> SeamResidual {
    SeamResidual {
        rms_mm: s.rms_mm as f32,
        shared_spheres: u16::try_from(s.shared_spheres).unwrap_or(u16::MAX),
        pairs: s
            .pairs
            .iter()
            .map(|p| PairSeam {
                a: u8::try_from(p.a).unwrap_or(u8::MAX),
                b: u8::try_from(p.b).unwrap_or(u8::MAX),
                spheres: u16::try_from(p.spheres).unwrap_or(u16::MAX),
                rms_mm: p.rms_mm as f32,
                worst_sphere_mm: p.worst_sphere_mm as f32,
            })
            .collect(),
    }
}

/// Parse a target geometry file sent by the host.
///
/// # Errors
/// The target loader's message.
pub fn target_from_wire(text: &str) -> Result<TargetGeometry, String> {
    TargetGeometry::from_toml(text, Path::new("<target file from the host>"))
        .map_err(|e| e.to_string())
}

/// The calibration routine's capture source on the ring's own cameras: each capture waits for
/// a press (the ring's button or the host's trigger, forwarded by the capture loop), then takes
/// one synchronised frameset and hands the depth images to the routine, in slot order.
pub struct RigSource<'a> {
    rig: &'a mut Rig,
    capture: CaptureConfig,
    cameras: Vec<CameraInfo>,
    presses: std_mpsc::Receiver<()>,
    cancelled: &'a dyn Fn() -> bool,
    sequence: u64,
    target_toml: String,
}

impl std::fmt::Debug for RigSource<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RigSource")
            .field("cameras", &self.cameras)
            .field("sequence", &self.sequence)
            .finish_non_exhaustive()
    }
}

impl<'a> RigSource<'a> {
    /// A source over every camera of the rig; `nominal` are the cameras' design poses (they
    /// define the ring frame; without them it is camera 0's frame). `cancelled` is polled while
    /// waiting for a press (the host went away, the daemon stops). On a backend that sets its own
    /// scene (the simulated ring) each placement shows `target_toml` where the scripted
    /// technician puts it, before the press is awaited.
    ///
    /// # Errors
    /// A message naming a camera that is not streaming (calibrate with all cameras plugged in).
    pub fn new(
        rig: &'a mut Rig,
        capture: CaptureConfig,
        nominal: Option<&[RigidTransform]>,
        presses: std_mpsc::Receiver<()>,
        cancelled: &'a dyn Fn() -> bool,
        target_toml: &str,
    ) -> Result<Self, String> {
        rig.reconnect();
        let infos = rig.camera_infos();
        let serials = rig.serials();
        if infos.is_empty() {
            return Err("no camera is connected to the ring".into());
        }
        let mut cameras = Vec::with_capacity(infos.len());
        for (i, info) in infos.into_iter().enumerate() {
            let Some((serial, depth, color, depth_from_color)) = info else {
                return Err(format!(
                    "camera {} (slot {i}) is not streaming; plug all cameras in before calibrating",
                    serials.get(i).map_or("?", String::as_str)
                ));
            };
            cameras.push(CameraInfo {
                serial,
                depth_intrinsics: depth,
                color_intrinsics: color,
                depth_from_color,
                nominal_ring_from_depth: nominal.and_then(|n| n.get(i).copied()),
            });
        }
        if nominal.is_some_and(|n| n.len() != cameras.len()) {
            for c in &mut cameras {
                c.nominal_ring_from_depth = None;
            }
        }
        Ok(Self {
            rig,
            capture,
            cameras,
            presses,
            cancelled,
            sequence: 0,
            target_toml: target_toml.to_owned(),
        })
    }
}

impl CaptureSource for RigSource<'_> {
    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn capture(&mut self, placement: usize) -> Result<RoutineFrameset, RoutineCaptureError> {
        if let Some(scene) = self.rig.scene() {
            scene
                .show_target(&self.target_toml, placement)
                .map_err(|e| RoutineCaptureError::Failed(e.to_string()))?;
        }
        loop {
            match self.presses.recv_timeout(Duration::from_millis(100)) {
                Ok(()) => break,
                Err(std_mpsc::RecvTimeoutError::Timeout) => {
                    if (self.cancelled)() {
                        return Err(RoutineCaptureError::Cancelled);
                    }
                }
                Err(std_mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(RoutineCaptureError::Cancelled);
                }
            }
        }
        let fs = self
            .rig
            .capture(&self.capture)
            .map_err(|e| RoutineCaptureError::Failed(e.to_string()))?;
        self.sequence += 1;
        let mut depth = Vec::with_capacity(self.cameras.len());
        for cam in &self.cameras {
            match fs.frames.iter().find(|f| f.serial == cam.serial) {
                Some(f) => depth.push(f.depth.clone()),
                // A camera that delivered nothing this time shows as an empty view: the routine
                // reports that it sees nothing and uses the others.
                None => depth.push(
                    DepthImage::zeros(
                        cam.depth_intrinsics.width,
                        cam.depth_intrinsics.height,
                        0.0001,
                    )
                    .map_err(|e| RoutineCaptureError::Failed(e.to_string()))?,
                ),
            }
        }
        Ok(RoutineFrameset {
            sequence: self.sequence,
            depth,
        })
    }
}

/// Send `m` to the host from a blocking worker (dropped when the host has gone).
pub fn send_blocking(to_host: &tokio::sync::mpsc::Sender<Message>, m: Message) {
    let _ = to_host.blocking_send(m);
}

/// Open the rig for a calibration state: check the calibration against the connected cameras
/// (an unusable state on a mismatch, naming both lists), then open the calibration's cameras in
/// its order, or every connected camera (sorted by serial) when there is no usable calibration,
/// so that the routine can run through the daemon.
///
/// # Errors
/// [`crate::capture::CaptureError`] when the backend cannot list or open cameras.
pub fn open_rig(
    factory: Box<dyn crate::camera::DeviceFactory>,
    usb: Option<Box<dyn crate::usb::UsbBus>>,
    mut state: CalibrationState,
    stream: crate::camera::StreamConfig,
) -> Result<(Rig, CalibrationState), crate::capture::CaptureError> {
    let mut connected: Vec<String> = factory.list()?.into_iter().map(|d| d.serial).collect();
    connected.sort();
    state.check_connected(&connected);
    let serials = match state.in_use() {
        Some(s) => {
            let missing: Vec<String> = s
                .serials()
                .into_iter()
                .filter(|x| !connected.contains(x))
                .collect();
            if !missing.is_empty() {
                tracing::warn!(
                    ?missing,
                    "calibrated cameras are not connected; the ring runs without them until they are plugged in"
                );
            }
            s.serials()
        }
        None => connected,
    };
    let rig = Rig::open(factory, usb, &serials, stream)?;
    Ok((rig, state))
}
