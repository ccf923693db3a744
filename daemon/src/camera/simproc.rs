//! The simulated ring in a process of its own: the hardware boundary of the real ring (three
//! cameras that are separate devices) kept for the simulator, so that `limbrigd`'s memory and
//! CPU are the daemon's own, not the virtual patient's and the renderer's.
//!
//! `limbrigd` (sim backend) starts itself again with `--sim-ring-child`; that child builds the
//! simulated world and answers [`Request`]s on its stdin with [`Reply`]s on its stdout, one at a
//! time. The daemon side is [`SimRingProcess`], whose [`ProcFactory`], [`ProcCamera`] and
//! [`ProcUsbBus`] implement the same traits as every other backend.
//!
//! Framing: each message is a little-endian `u32` length and that many bytes of postcard; a
//! control message may not exceed [`MAX_MESSAGE_BYTES`]. A frame reply is followed by its two
//! images as raw bytes (depth `u16` in native byte order, both ends being the same binary on the
//! same machine; colour RGB8), whose sizes follow from the header's dimensions, each checked
//! against [`MAX_IMAGE_SIDE`] before anything is allocated. A malformed or oversized message
//! breaks the link: every later call fails with the reason, and the rig treats the cameras as
//! lost, exactly as if their cables had been pulled.

use std::collections::HashMap;
use std::ffi::OsString;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use limbrig_calibration::Intrinsics;
use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::{
    Camera, CameraError, DeviceFactory, DeviceInfo, Frame, HardwareSync, SceneControl, StreamConfig,
};
use crate::usb::{UsbBus, UsbCamera, UsbError};

const BACKEND: &str = "sim-ring process";

/// Largest control message, bytes (a frame's images travel outside this limit, checked by size).
pub const MAX_MESSAGE_BYTES: u32 = 64 * 1024;

/// Largest image width or height accepted from the simulated ring, pixels.
pub const MAX_IMAGE_SIDE: u32 = 4096;

/// Errors of the link to the simulated-ring process.
#[derive(Debug, thiserror::Error)]
pub enum SimProcError {
    /// The child process could not be started.
    #[error("cannot start the simulated ring process {program}: {source}")]
    Spawn {
        /// The program.
        program: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Reading or writing the pipe failed (the process died, or closed it).
    #[error("the simulated ring process is gone ({0}); restart limbrigd")]
    Io(#[from] std::io::Error),
    /// The other side ended the stream between messages.
    #[error("the simulated ring process closed its pipe; restart limbrigd")]
    Closed,
    /// A length prefix above the limit.
    #[error("a message of {len} bytes from the simulated ring exceeds the {max}-byte limit")]
    TooLarge {
        /// Announced length.
        len: u32,
        /// The limit.
        max: u32,
    },
    /// A message that does not decode.
    #[error("a malformed message on the simulated ring link: {0}")]
    Decode(#[from] postcard::Error),
    /// A frame header with impossible dimensions.
    #[error("a bad frame from the simulated ring: {0}")]
    BadFrame(String),
    /// The other side answered something that does not fit the request.
    #[error("the simulated ring answered {got} to {asked}")]
    Unexpected {
        /// The request.
        asked: &'static str,
        /// The reply.
        got: &'static str,
    },
    /// An earlier call broke the link; nothing more goes over it.
    #[error("the simulated ring link broke earlier ({0}); restart limbrigd")]
    Broken(String),
    /// Setting up the simulated world in the child failed.
    #[error("building the simulated ring: {0}")]
    World(String),
}

/// What the simulated ring says about itself when the daemon connects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RingDescription {
    /// The cameras' serials, in ring order.
    pub serials: Vec<String>,
    /// Streams matching the ring's depth mode.
    pub stream: StreamConfig,
    /// The cameras' design poses (the nominal poses that define the ring frame).
    pub nominal_ring_from_depth: Vec<RigidTransform>,
    /// The patient preset and seed the world was built from, for the logs.
    pub world: String,
    /// Whether the daemon sets the scene ([`SceneControl`]: the calibration target during the
    /// routine, the scripted operator's poses between scan captures).
    pub scene: bool,
}

/// One request from the daemon to the simulated ring.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// The ring's description.
    Describe,
    /// [`DeviceFactory::list`].
    List,
    /// [`DeviceFactory::open`].
    Open(String),
    /// Forget an opened camera (its handle is dropped on the daemon side).
    Close(u32),
    /// [`Camera::start`].
    Start(u32, StreamConfig),
    /// [`Camera::stop`].
    Stop(u32),
    /// [`Camera::wait_for_frames`], timeout in milliseconds.
    Wait(u32, u64),
    /// [`Camera::next_frame_time_us`], timeout in milliseconds.
    NextFrameTime(u32, u64),
    /// [`Camera::set_hardware_sync`].
    SetSync(u32, HardwareSync),
    /// [`Camera::hardware_reset`].
    HardwareReset(u32),
    /// [`UsbBus::cameras`].
    UsbCameras,
    /// [`UsbBus::reset`].
    UsbReset(String),
    /// [`SceneControl::show_target`]: the target file's text and the placement.
    ShowTarget(String, u32),
    /// [`SceneControl::show_patient`]: the scan capture.
    ShowPatient(u32),
}

impl Request {
    fn name(&self) -> &'static str {
        match self {
            Self::Describe => "describe",
            Self::List => "list",
            Self::Open(_) => "open",
            Self::Close(_) => "close",
            Self::Start(..) => "start",
            Self::Stop(_) => "stop",
            Self::Wait(..) => "wait",
            Self::NextFrameTime(..) => "next frame time",
            Self::SetSync(..) => "set sync",
            Self::HardwareReset(_) => "hardware reset",
            Self::UsbCameras => "usb cameras",
            Self::UsbReset(_) => "usb reset",
            Self::ShowTarget(..) => "show target",
            Self::ShowPatient(_) => "show patient",
        }
    }
}

/// An opened camera's description.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Opened {
    /// The handle for later requests.
    pub id: u32,
    /// Serial.
    pub serial: String,
    /// Firmware.
    pub firmware: String,
    /// Depth intrinsics.
    pub depth: Intrinsics,
    /// Colour intrinsics.
    pub color: Intrinsics,
    /// Colour to depth.
    pub depth_from_color: RigidTransform,
}

/// A frame's header; the depth and colour bytes follow it on the pipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameHeader {
    /// Serial.
    pub serial: String,
    /// Depth width, pixels.
    pub depth_width: u32,
    /// Depth height, pixels.
    pub depth_height: u32,
    /// Metres per depth count.
    pub depth_units: f32,
    /// Colour width, pixels.
    pub color_width: u32,
    /// Colour height, pixels.
    pub color_height: u32,
    /// Depth timestamp, microseconds.
    pub depth_timestamp_us: u64,
    /// Colour timestamp, microseconds.
    pub color_timestamp_us: u64,
    /// Depth frame number.
    pub depth_frame_number: u64,
    /// Colour frame number.
    pub color_frame_number: u64,
    /// Exposure, microseconds.
    pub exposure_us: Option<u32>,
}

/// A camera error as it crosses the pipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum WireCameraError {
    /// [`CameraError::Timeout`].
    Timeout(String, u64),
    /// [`CameraError::Disconnected`].
    Disconnected(String),
    /// [`CameraError::NotFound`].
    NotFound(String, String),
    /// [`CameraError::NotStreaming`].
    NotStreaming(String),
    /// [`CameraError::Unsupported`].
    Unsupported(String, String),
    /// [`CameraError::BadFrame`].
    BadFrame(String, String),
    /// Anything else, as text.
    Other(String),
}

impl From<CameraError> for WireCameraError {
    fn from(e: CameraError) -> Self {
        match e {
            CameraError::Timeout { serial, timeout_ms } => Self::Timeout(serial, timeout_ms),
            CameraError::Disconnected { serial } => Self::Disconnected(serial),
            CameraError::NotFound { serial, connected } => Self::NotFound(serial, connected),
            CameraError::NotStreaming { serial } => Self::NotStreaming(serial),
            CameraError::Unsupported { serial, capability } => {
                Self::Unsupported(serial, capability.to_owned())
            }
            CameraError::BadFrame { serial, reason } => Self::BadFrame(serial, reason),
            CameraError::Backend { message, .. } => Self::Other(message),
        }
    }
}

fn capability(name: &str) -> &'static str {
    match name {
        "hardware sync" => "hardware sync",
        "temperature" => "temperature",
        "hardware reset" => "hardware reset",
        _ => "this capability",
    }
}

impl From<WireCameraError> for CameraError {
    fn from(e: WireCameraError) -> Self {
        match e {
            WireCameraError::Timeout(serial, timeout_ms) => Self::Timeout { serial, timeout_ms },
            WireCameraError::Disconnected(serial) => Self::Disconnected { serial },
            WireCameraError::NotFound(serial, connected) => Self::NotFound { serial, connected },
            WireCameraError::NotStreaming(serial) => Self::NotStreaming { serial },
            WireCameraError::Unsupported(serial, c) => Self::Unsupported {
                serial,
                capability: capability(&c),
            },
            WireCameraError::BadFrame(serial, reason) => Self::BadFrame { serial, reason },
            WireCameraError::Other(message) => Self::Backend {
                backend: BACKEND,
                message,
            },
        }
    }
}

/// One reply of the simulated ring.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Reply {
    /// To [`Request::Describe`].
    Described(RingDescription),
    /// To [`Request::List`].
    Listed(Vec<DeviceInfo>),
    /// To [`Request::Open`].
    Opened(Opened),
    /// Done (start, stop, close, set sync, resets).
    Done,
    /// A frame; its images follow.
    Frame(FrameHeader),
    /// A frame time, microseconds.
    Time(u64),
    /// To [`Request::UsbCameras`].
    UsbCameras(Vec<UsbCamera>),
    /// A camera request failed.
    CameraError(WireCameraError),
    /// A USB request failed.
    UsbError(String),
}

impl Reply {
    fn name(&self) -> &'static str {
        match self {
            Self::Described(_) => "a description",
            Self::Listed(_) => "a device list",
            Self::Opened(_) => "an opened camera",
            Self::Done => "done",
            Self::Frame(_) => "a frame",
            Self::Time(_) => "a frame time",
            Self::UsbCameras(_) => "a USB list",
            Self::CameraError(_) => "a camera error",
            Self::UsbError(_) => "a USB error",
        }
    }
}

/// Write one length-prefixed postcard message.
///
/// # Errors
/// [`SimProcError::TooLarge`] for a message above [`MAX_MESSAGE_BYTES`], I/O errors.
pub fn write_message<W: Write, T: Serialize>(w: &mut W, message: &T) -> Result<(), SimProcError> {
    let bytes = postcard::to_stdvec(message)?;
    let len = u32::try_from(bytes.len()).unwrap_or(u32::MAX);
    if len > MAX_MESSAGE_BYTES {
        return Err(SimProcError::TooLarge {
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    w.write_all(&len.to_le_bytes())?;
    w.write_all(&bytes)?;
    Ok(())
}

/// Read one length-prefixed postcard message; `Ok(None)` on a clean end of stream before it.
///
/// # Errors
/// [`SimProcError::TooLarge`] before allocating for an oversized length, [`SimProcError::Decode`],
/// I/O errors (a stream that ends inside a message is one).
pub fn read_message<R: Read, T: DeserializeOwned>(r: &mut R) -> Result<Option<T>, SimProcError> {
    let mut len = [0u8; 4];
    let mut got = 0;
    while got < len.len() {
        match r.read(&mut len[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => return Err(std::io::Error::from(std::io::ErrorKind::UnexpectedEof).into()),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
    let len = u32::from_le_bytes(len);
    if len > MAX_MESSAGE_BYTES {
        return Err(SimProcError::TooLarge {
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    let mut body = vec![0u8; len as usize];
    r.read_exact(&mut body)?;
    Ok(Some(postcard::from_bytes(&body)?))
}

fn check_side(what: &str, width: u32, height: u32) -> Result<(), SimProcError> {
    if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(SimProcError::BadFrame(format!(
            "{what} image {width}x{height} (each side must be 1 to {MAX_IMAGE_SIDE} pixels)"
        )));
    }
    Ok(())
}

/// Write a frame reply: header, depth bytes, colour bytes.
///
/// # Errors
/// I/O errors.
pub fn write_frame<W: Write>(w: &mut W, frame: &Frame) -> Result<(), SimProcError> {
    let header = FrameHeader {
        serial: frame.serial.clone(),
        depth_width: frame.depth.width(),
        depth_height: frame.depth.height(),
        depth_units: frame.depth.depth_units(),
        color_width: frame.color.width(),
        color_height: frame.color.height(),
        depth_timestamp_us: frame.depth_timestamp_us,
        color_timestamp_us: frame.color_timestamp_us,
        depth_frame_number: frame.depth_frame_number,
        color_frame_number: frame.color_frame_number,
        exposure_us: frame.exposure_us,
    };
    write_message(w, &Reply::Frame(header))?;
    w.write_all(bytemuck::cast_slice(frame.depth.data()))?;
    w.write_all(frame.color.data())?;
    Ok(())
}

/// Read the images that follow a frame header, into buffers sized from the checked header.
///
/// # Errors
/// [`SimProcError::BadFrame`] for impossible dimensions or depth units, I/O errors.
pub fn read_frame_images<R: Read>(r: &mut R, h: FrameHeader) -> Result<Frame, SimProcError> {
    check_side("depth", h.depth_width, h.depth_height)?;
    check_side("colour", h.color_width, h.color_height)?;
    let mut depth = vec![0u16; h.depth_width as usize * h.depth_height as usize];
    r.read_exact(bytemuck::cast_slice_mut(&mut depth))?;
    let mut color = vec![0u8; h.color_width as usize * h.color_height as usize * 3];
    r.read_exact(&mut color)?;
    let depth = DepthImage::new(h.depth_width, h.depth_height, h.depth_units, depth)
        .map_err(|e| SimProcError::BadFrame(e.to_string()))?;
    let color = RgbImage::new(h.color_width, h.color_height, color)
        .map_err(|e| SimProcError::BadFrame(e.to_string()))?;
    Ok(Frame {
        serial: h.serial,
        depth,
        color,
        depth_timestamp_us: h.depth_timestamp_us,
        color_timestamp_us: h.color_timestamp_us,
        depth_frame_number: h.depth_frame_number,
        color_frame_number: h.color_frame_number,
        exposure_us: h.exposure_us,
    })
}

/// Answer requests from `input` on `output` with the cameras of `factory` and `usb` until the
/// input ends (the daemon stopped or closed the pipe): the child's side of the link.
///
/// # Errors
/// [`SimProcError`] when the link breaks or carries a malformed request.
pub fn serve<R: Read, W: Write>(
    description: &RingDescription,
    factory: &dyn DeviceFactory,
    usb: &dyn UsbBus,
    input: R,
    output: W,
) -> Result<(), SimProcError> {
    let mut input = BufReader::new(input);
    let mut output = BufWriter::with_capacity(1 << 20, output);
    let mut cameras: HashMap<u32, Box<dyn Camera>> = HashMap::new();
    let mut next_id = 1u32;
    let timeout = |ms: u64| Duration::from_millis(ms);
    let not_open = |id: u32| {
        Reply::CameraError(WireCameraError::Other(format!(
            "no open camera with handle {id} (open it first)"
        )))
    };
    while let Some(request) = read_message::<_, Request>(&mut input)? {
        let reply = match request {
            Request::Describe => Reply::Described(description.clone()),
            Request::List => match factory.list() {
                Ok(l) => Reply::Listed(l),
                Err(e) => Reply::CameraError(e.into()),
            },
            Request::Open(serial) => match factory.open(&serial) {
                Ok(cam) => {
                    let id = next_id;
                    next_id = next_id.wrapping_add(1).max(1);
                    let opened = Opened {
                        id,
                        serial: cam.serial().to_owned(),
                        firmware: cam.firmware().to_owned(),
                        depth: cam.depth_intrinsics(),
                        color: cam.color_intrinsics(),
                        depth_from_color: cam.depth_from_color(),
                    };
                    cameras.insert(id, cam);
                    Reply::Opened(opened)
                }
                Err(e) => Reply::CameraError(e.into()),
            },
            Request::Close(id) => {
                cameras.remove(&id);
                Reply::Done
            }
            Request::Wait(id, ms) => match cameras.get_mut(&id) {
                None => not_open(id),
                Some(cam) => match cam.wait_for_frames(timeout(ms)) {
                    Ok(frame) => {
                        write_frame(&mut output, &frame)?;
                        output.flush()?;
                        continue;
                    }
                    Err(e) => Reply::CameraError(e.into()),
                },
            },
            Request::NextFrameTime(id, ms) => match cameras.get_mut(&id) {
                None => not_open(id),
                Some(cam) => match cam.next_frame_time_us(timeout(ms)) {
                    Ok(t) => Reply::Time(t),
                    Err(e) => Reply::CameraError(e.into()),
                },
            },
            Request::Start(id, config) => camera_call(&mut cameras, id, |c| c.start(&config)),
            Request::Stop(id) => camera_call(&mut cameras, id, |c| c.stop()),
            Request::SetSync(id, role) => {
                camera_call(&mut cameras, id, |c| c.set_hardware_sync(role))
            }
            Request::HardwareReset(id) => camera_call(&mut cameras, id, |c| c.hardware_reset()),
            Request::UsbCameras => match usb.cameras() {
                Ok(c) => Reply::UsbCameras(c),
                Err(e) => Reply::UsbError(e.to_string()),
            },
            Request::UsbReset(serial) => match usb.reset(&serial) {
                Ok(()) => Reply::Done,
                Err(e) => Reply::UsbError(e.to_string()),
            },
            Request::ShowTarget(target, placement) => {
                scene_call(factory, |s| s.show_target(&target, placement as usize))
            }
            Request::ShowPatient(capture) => {
                scene_call(factory, |s| s.show_patient(capture as usize))
            }
        };
        write_message(&mut output, &reply)?;
        output.flush()?;
    }
    Ok(())
}

fn scene_call(
    factory: &dyn DeviceFactory,
    f: impl FnOnce(&dyn SceneControl) -> Result<(), CameraError>,
) -> Reply {
    match factory.scene() {
        None => Reply::CameraError(WireCameraError::Other(
            "this simulated ring does not set its own scene".into(),
        )),
        Some(scene) => match f(scene) {
            Ok(()) => Reply::Done,
            Err(e) => Reply::CameraError(e.into()),
        },
    }
}

fn camera_call(
    cameras: &mut HashMap<u32, Box<dyn Camera>>,
    id: u32,
    f: impl FnOnce(&mut dyn Camera) -> Result<(), CameraError>,
) -> Reply {
    match cameras.get_mut(&id) {
        None => Reply::CameraError(WireCameraError::Other(format!(
            "no open camera with handle {id} (open it first)"
        ))),
        Some(cam) => match f(cam.as_mut()) {
            Ok(()) => Reply::Done,
            Err(e) => Reply::CameraError(e.into()),
        },
    }
}

/// The daemon's end of the pipe: one request, one reply, under a lock.
struct Link {
    child: Option<Child>,
    to_ring: Option<BufWriter<Box<dyn Write + Send>>>,
    from_ring: BufReader<Box<dyn Read + Send>>,
    /// Why the link broke; every later call fails with it.
    broken: Option<String>,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("pid", &self.child.as_ref().map(Child::id))
            .field("broken", &self.broken)
            .finish_non_exhaustive()
    }
}

impl Link {
    fn send(&mut self, request: &Request) -> Result<(), SimProcError> {
        let w = self.to_ring.as_mut().ok_or(SimProcError::Closed)?;
        write_message(w, request)?;
        w.flush()?;
        Ok(())
    }

    /// One round trip; a frame reply also reads its images.
    fn call(&mut self, request: &Request) -> Result<(Reply, Option<Frame>), SimProcError> {
        if let Some(why) = &self.broken {
            return Err(SimProcError::Broken(why.clone()));
        }
        let result = self.send(request).and_then(|()| {
            let reply =
                read_message::<_, Reply>(&mut self.from_ring)?.ok_or(SimProcError::Closed)?;
            match reply {
                Reply::Frame(h) => {
                    let frame = read_frame_images(&mut self.from_ring, h)?;
                    Ok((Reply::Done, Some(frame)))
                }
                other => Ok((other, None)),
            }
        });
        if let Err(e) = &result {
            tracing::error!("simulated ring link: {e}");
            self.broken = Some(e.to_string());
        }
        result
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        // End of input tells the child to exit; give it a moment, then make sure.
        self.to_ring = None;
        if let Some(mut child) = self.child.take() {
            let deadline = Instant::now() + Duration::from_secs(2);
            loop {
                match child.try_wait() {
                    Ok(Some(_)) => return,
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    _ => break,
                }
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn lock(link: &Mutex<Link>) -> MutexGuard<'_, Link> {
    // A panic while holding the lock leaves at worst a broken link, which says so.
    link.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn camera_error(e: SimProcError) -> CameraError {
    CameraError::Backend {
        backend: BACKEND,
        message: e.to_string(),
    }
}

fn unexpected(asked: &Request, got: &Reply) -> CameraError {
    camera_error(SimProcError::Unexpected {
        asked: asked.name(),
        got: got.name(),
    })
}

/// The simulated ring running in a child process (or at the other end of any byte pipe).
#[derive(Debug, Clone)]
pub struct SimRingProcess {
    link: Arc<Mutex<Link>>,
    description: RingDescription,
    pid: Option<u32>,
}

impl SimRingProcess {
    /// Start `program` with `args` as the simulated ring (its stdin and stdout become the link,
    /// its stderr stays the daemon's, for its logs) and ask for its description.
    ///
    /// # Errors
    /// [`SimProcError::Spawn`], or the link's error when the child fails to describe itself.
    pub fn spawn(program: &Path, args: &[OsString]) -> Result<Self, SimProcError> {
        use std::os::unix::process::CommandExt as _;
        let mut child = Command::new(program)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            // Its own process group: a Ctrl-C on the terminal reaches the daemon, which finishes
            // the capture in progress and then closes the pipe, not the ring under it.
            .process_group(0)
            .spawn()
            .map_err(|source| SimProcError::Spawn {
                program: program.display().to_string(),
                source,
            })?;
        let pid = child.id();
        let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
            let _ = child.kill();
            let _ = child.wait();
            return Err(SimProcError::Closed);
        };
        Self::over(Box::new(stdout), Box::new(stdin), Some(child), Some(pid))
    }

    /// Talk to a simulated ring over an existing pipe (tests: a socket pair to a thread).
    ///
    /// # Errors
    /// The link's error when the other side fails to describe itself.
    pub fn over_pipe(
        from_ring: Box<dyn Read + Send>,
        to_ring: Box<dyn Write + Send>,
    ) -> Result<Self, SimProcError> {
        Self::over(from_ring, to_ring, None, None)
    }

    fn over(
        from_ring: Box<dyn Read + Send>,
        to_ring: Box<dyn Write + Send>,
        child: Option<Child>,
        pid: Option<u32>,
    ) -> Result<Self, SimProcError> {
        let mut link = Link {
            child,
            to_ring: Some(BufWriter::new(to_ring)),
            from_ring: BufReader::with_capacity(1 << 20, from_ring),
            broken: None,
        };
        let description = match link.call(&Request::Describe)? {
            (Reply::Described(d), _) => d,
            (other, _) => {
                return Err(SimProcError::Unexpected {
                    asked: "describe",
                    got: other.name(),
                });
            }
        };
        Ok(Self {
            link: Arc::new(Mutex::new(link)),
            description,
            pid,
        })
    }

    /// The ring's description.
    #[must_use]
    pub fn description(&self) -> &RingDescription {
        &self.description
    }

    /// The child's process id (none over a plain pipe).
    #[must_use]
    pub fn pid(&self) -> Option<u32> {
        self.pid
    }

    /// The cameras of the ring.
    #[must_use]
    pub fn factory(&self) -> ProcFactory {
        ProcFactory {
            link: Arc::clone(&self.link),
            scene: self.description.scene,
        }
    }

    /// The ring's USB bus.
    #[must_use]
    pub fn usb(&self) -> ProcUsbBus {
        ProcUsbBus {
            link: Arc::clone(&self.link),
        }
    }
}

/// [`DeviceFactory`] over the link (and [`SceneControl`] when the ring's process sets its scene).
#[derive(Debug, Clone)]
pub struct ProcFactory {
    link: Arc<Mutex<Link>>,
    scene: bool,
}

impl ProcFactory {
    fn done(&self, request: &Request) -> Result<(), CameraError> {
        match lock(&self.link).call(request).map_err(camera_error)? {
            (Reply::Done, _) => Ok(()),
            (Reply::CameraError(e), _) => Err(e.into()),
            (other, _) => Err(unexpected(request, &other)),
        }
    }
}

impl SceneControl for ProcFactory {
    fn show_target(&self, target_toml: &str, placement: usize) -> Result<(), CameraError> {
        // Refused here, not by the link's size check, which would break the link for good.
        let limit = MAX_MESSAGE_BYTES as usize - 64;
        if target_toml.len() > limit {
            return Err(camera_error(SimProcError::World(format!(
                "the target file of {} bytes is too large to show on the simulated ring (at most \
                 {limit} bytes; strip its comments)",
                target_toml.len()
            ))));
        }
        self.done(&Request::ShowTarget(
            target_toml.to_owned(),
            u32::try_from(placement).unwrap_or(u32::MAX),
        ))
    }

    fn show_patient(&self, capture: usize) -> Result<(), CameraError> {
        self.done(&Request::ShowPatient(
            u32::try_from(capture).unwrap_or(u32::MAX),
        ))
    }
}

impl DeviceFactory for ProcFactory {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn scene(&self) -> Option<&dyn SceneControl> {
        self.scene.then_some(self as &dyn SceneControl)
    }

    fn list(&self) -> Result<Vec<DeviceInfo>, CameraError> {
        let request = Request::List;
        match lock(&self.link).call(&request).map_err(camera_error)? {
            (Reply::Listed(l), _) => Ok(l),
            (Reply::CameraError(e), _) => Err(e.into()),
            (other, _) => Err(unexpected(&request, &other)),
        }
    }

    fn open(&self, serial: &str) -> Result<Box<dyn Camera>, CameraError> {
        let request = Request::Open(serial.to_owned());
        match lock(&self.link).call(&request).map_err(camera_error)? {
            (Reply::Opened(o), _) => Ok(Box::new(ProcCamera {
                link: Arc::clone(&self.link),
                opened: o,
            })),
            (Reply::CameraError(e), _) => Err(e.into()),
            (other, _) => Err(unexpected(&request, &other)),
        }
    }
}

/// One simulated camera over the link.
#[derive(Debug)]
pub struct ProcCamera {
    link: Arc<Mutex<Link>>,
    opened: Opened,
}

impl ProcCamera {
    fn done(&self, request: &Request) -> Result<(), CameraError> {
        match lock(&self.link).call(request).map_err(camera_error)? {
            (Reply::Done, _) => Ok(()),
            (Reply::CameraError(e), _) => Err(e.into()),
            (other, _) => Err(unexpected(request, &other)),
        }
    }
}

impl Drop for ProcCamera {
    fn drop(&mut self) {
        let mut link = lock(&self.link);
        if link.broken.is_none() {
            let _ = link.call(&Request::Close(self.opened.id));
        }
    }
}

impl Camera for ProcCamera {
    fn serial(&self) -> &str {
        &self.opened.serial
    }

    fn firmware(&self) -> &str {
        &self.opened.firmware
    }

    fn depth_intrinsics(&self) -> Intrinsics {
        self.opened.depth
    }

    fn color_intrinsics(&self) -> Intrinsics {
        self.opened.color
    }

    fn depth_from_color(&self) -> RigidTransform {
        self.opened.depth_from_color
    }

    fn start(&mut self, config: &StreamConfig) -> Result<(), CameraError> {
        self.done(&Request::Start(self.opened.id, *config))
    }

    fn stop(&mut self) -> Result<(), CameraError> {
        self.done(&Request::Stop(self.opened.id))
    }

    fn wait_for_frames(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        let request = Request::Wait(
            self.opened.id,
            u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
        );
        match lock(&self.link).call(&request).map_err(camera_error)? {
            (_, Some(frame)) => Ok(frame),
            (Reply::CameraError(e), _) => Err(e.into()),
            (other, _) => Err(unexpected(&request, &other)),
        }
    }

    fn next_frame_time_us(&mut self, timeout: Duration) -> Result<u64, CameraError> {
        let request = Request::NextFrameTime(
            self.opened.id,
            u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
        );
        match lock(&self.link).call(&request).map_err(camera_error)? {
            (Reply::Time(t), _) => Ok(t),
            (Reply::CameraError(e), _) => Err(e.into()),
            (other, _) => Err(unexpected(&request, &other)),
        }
    }

    fn supports_hardware_sync(&self) -> bool {
        true
    }

    fn set_hardware_sync(&mut self, role: HardwareSync) -> Result<(), CameraError> {
        self.done(&Request::SetSync(self.opened.id, role))
    }

    fn hardware_reset(&mut self) -> Result<(), CameraError> {
        self.done(&Request::HardwareReset(self.opened.id))
    }
}

/// [`UsbBus`] over the link.
#[derive(Debug, Clone)]
pub struct ProcUsbBus {
    link: Arc<Mutex<Link>>,
}

impl UsbBus for ProcUsbBus {
    fn cameras(&self) -> Result<Vec<UsbCamera>, UsbError> {
        match lock(&self.link).call(&Request::UsbCameras) {
            Ok((Reply::UsbCameras(c), _)) => Ok(c),
            Ok((Reply::UsbError(e), _)) => Err(UsbError::List(e)),
            Ok((other, _)) => Err(UsbError::List(format!(
                "the simulated ring answered {}",
                other.name()
            ))),
            Err(e) => Err(UsbError::List(e.to_string())),
        }
    }

    fn reset(&self, serial: &str) -> Result<(), UsbError> {
        match lock(&self.link).call(&Request::UsbReset(serial.to_owned())) {
            Ok((Reply::Done, _)) => Ok(()),
            Ok((Reply::UsbError(reason), _)) => Err(UsbError::Reset {
                serial: serial.to_owned(),
                reason,
            }),
            Ok((other, _)) => Err(UsbError::Reset {
                serial: serial.to_owned(),
                reason: format!("the simulated ring answered {}", other.name()),
            }),
            Err(e) => Err(UsbError::Reset {
                serial: serial.to_owned(),
                reason: e.to_string(),
            }),
        }
    }
}

/// The child's whole job (`limbrigd --sim-ring-child`): build the simulated session of `preset`
/// and `seed`, pose the ring at the first acquisition, and serve its cameras on stdin/stdout
/// until the daemon closes the pipe.
///
/// # Errors
/// [`SimProcError::World`] when the world cannot be built, the link's errors.
pub fn child_main(preset: limbrig_sim::Preset, seed: u64) -> Result<(), SimProcError> {
    let sim = Arc::new(
        crate::simring::SimSession::new(preset, limbrig_sim::Side::Right, seed, 6)
            .map_err(|e| SimProcError::World(e.to_string()))?,
    );
    sim.pose(0, true)
        .map_err(|e| SimProcError::World(e.to_string()))?;
    let description = sim.description(&format!("patient {preset:?}, seed {seed}"));
    let factory = super::sim::SimFactory::with_scene(
        Arc::clone(&sim.world),
        Arc::clone(&sim) as Arc<dyn SceneControl>,
    );
    let usb = super::sim::SimUsbBus::new(Arc::clone(&sim.world));
    serve(
        &description,
        &factory,
        &usb,
        std::io::stdin().lock(),
        std::io::stdout().lock(),
    )
}

#[cfg(test)]
mod tests {
    use std::io::Cursor;

    use super::*;

    fn frame() -> Frame {
        let depth: Vec<u16> = (0..12u16).map(|v| v * 1000 + 7).collect();
        let color: Vec<u8> = (0..4 * 3 * 3).map(|v| v as u8).collect();
        Frame {
            serial: "000000000042".into(),
            depth: DepthImage::new(4, 3, 0.0001, depth).expect("depth"),
            color: RgbImage::new(4, 3, color).expect("colour"),
            depth_timestamp_us: 2_000_123,
            color_timestamp_us: 2_001_023,
            depth_frame_number: 61,
            color_frame_number: 61,
            exposure_us: Some(8_000),
        }
    }

    #[test]
    fn a_frame_crosses_the_pipe_unchanged() {
        let f = frame();
        let mut pipe = Vec::new();
        write_frame(&mut pipe, &f).expect("write");
        let mut r = Cursor::new(pipe);
        let Some(Reply::Frame(h)) = read_message::<_, Reply>(&mut r).expect("read") else {
            panic!("not a frame reply");
        };
        let back = read_frame_images(&mut r, h).expect("images");
        assert_eq!(back.serial, f.serial);
        assert_eq!(back.depth, f.depth);
        assert_eq!(back.color, f.color);
        assert_eq!(back.depth_timestamp_us, f.depth_timestamp_us);
        assert_eq!(back.color_timestamp_us, f.color_timestamp_us);
        assert_eq!(back.exposure_us, f.exposure_us);
        assert_eq!(
            r.position() as usize,
            r.get_ref().len(),
            "nothing left over"
        );
    }

    #[test]
    fn clean_end_truncation_and_oversize_are_told_apart() {
        let mut empty = Cursor::new(Vec::new());
        assert!(matches!(read_message::<_, Request>(&mut empty), Ok(None)));
        let mut pipe = Vec::new();
        write_message(&mut pipe, &Request::Open("123".into())).expect("write");
        pipe.pop();
        let e = read_message::<_, Request>(&mut Cursor::new(pipe)).expect_err("truncated");
        assert!(matches!(e, SimProcError::Io(_)), "{e}");
        let mut huge = (MAX_MESSAGE_BYTES + 1).to_le_bytes().to_vec();
        huge.extend_from_slice(&[0; 16]);
        let e = read_message::<_, Request>(&mut Cursor::new(huge)).expect_err("oversized");
        assert!(
            matches!(e, SimProcError::TooLarge { len, .. } if len == MAX_MESSAGE_BYTES + 1),
            "{e}"
        );
        let mut junk = 3u32.to_le_bytes().to_vec();
        junk.extend_from_slice(&[0xff, 0xff, 0xff]);
        let e = read_message::<_, Request>(&mut Cursor::new(junk)).expect_err("garbage");
        assert!(matches!(e, SimProcError::Decode(_)), "{e}");
    }

    #[test]
    fn impossible_frame_headers_are_refused_before_allocating() {
        let header = |w: u32, h: u32, units: f32| FrameHeader {
            serial: "1".into(),
            depth_width: w,
            depth_height: h,
            depth_units: units,
            color_width: 4,
            color_height: 3,
            depth_timestamp_us: 0,
            color_timestamp_us: 0,
            depth_frame_number: 0,
            color_frame_number: 0,
            exposure_us: None,
        };
        for (w, h) in [(0, 3), (4, 0), (MAX_IMAGE_SIDE + 1, 3), (4, u32::MAX)] {
            let e = read_frame_images(&mut Cursor::new(Vec::new()), header(w, h, 0.001))
                .expect_err("bad size");
            assert!(
                matches!(&e, SimProcError::BadFrame(m) if m.contains("depth")),
                "{w}x{h}: {e}"
            );
        }
        // Right sizes, bad depth units.
        let bytes = vec![0u8; 4 * 3 * 2 + 4 * 3 * 3];
        let e = read_frame_images(&mut Cursor::new(bytes), header(4, 3, -1.0)).expect_err("units");
        assert!(matches!(e, SimProcError::BadFrame(_)), "{e}");
        // A stream that ends inside the images.
        let e = read_frame_images(&mut Cursor::new(vec![0u8; 10]), header(4, 3, 0.001))
            .expect_err("short");
        assert!(matches!(e, SimProcError::Io(_)), "{e}");
    }

    #[test]
    fn a_broken_link_stays_broken_and_says_why() {
        use std::os::unix::net::UnixStream;
        let (daemon_end, ring_end) = UnixStream::pair().expect("socket pair");
        let ring = std::thread::spawn(move || {
            let mut r = ring_end.try_clone().expect("clone");
            let mut w = ring_end;
            let first: Option<Request> = read_message(&mut r).expect("describe");
            assert_eq!(first, Some(Request::Describe));
            let description = RingDescription {
                serials: vec!["1".into()],
                stream: StreamConfig::default(),
                nominal_ring_from_depth: vec![RigidTransform::IDENTITY],
                world: "test".into(),
                scene: false,
            };
            write_message(&mut w, &Reply::Described(description)).expect("reply");
            let second: Option<Request> = read_message(&mut r).expect("list");
            assert_eq!(second, Some(Request::List));
            // An oversized length where the reply should be.
            w.write_all(&u32::MAX.to_le_bytes()).expect("write");
        });
        let link = SimRingProcess::over_pipe(
            Box::new(daemon_end.try_clone().expect("clone")),
            Box::new(daemon_end),
        )
        .expect("described");
        assert_eq!(link.description().serials, ["1"]);
        assert!(link.pid().is_none());
        let factory = link.factory();
        let e = factory.list().expect_err("oversized reply");
        assert!(e.to_string().contains("limit"), "{e}");
        ring.join().expect("ring thread");
        let e = factory.list().expect_err("still broken");
        assert!(
            e.to_string().contains("limit"),
            "the first reason is kept: {e}"
        );
        let e = link
            .usb()
            .cameras()
            .expect_err("the USB side shares the link");
        assert!(e.to_string().contains("limit"), "{e}");
    }

    #[test]
    fn camera_errors_keep_their_kind_across_the_pipe() {
        let e: CameraError = WireCameraError::from(CameraError::Timeout {
            serial: "7".into(),
            timeout_ms: 500,
        })
        .into();
        assert!(matches!(
            e,
            CameraError::Timeout {
                timeout_ms: 500,
                ..
            }
        ));
        let e: CameraError =
            WireCameraError::from(CameraError::Disconnected { serial: "7".into() }).into();
        assert!(matches!(e, CameraError::Disconnected { serial } if serial == "7"));
        let e: CameraError = WireCameraError::from(CameraError::Unsupported {
            serial: "7".into(),
            capability: "temperature",
        })
        .into();
        assert!(matches!(
            e,
            CameraError::Unsupported {
                capability: "temperature",
                ..
            }
        ));
    }
}
