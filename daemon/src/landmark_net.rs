//! The hand-landmark hook on MediaPipe Hands' networks (`limbrig-landmarks`): per camera the 2D
//! pipeline on the colour image, the lift to 3D with the depth image and the calibration, then
//! the fusion of the cameras into one set per acquisition.
//!
//! Everything that can be missing (the ONNX Runtime library, the two model files) is loaded in
//! [`NetLandmarks::new`], so a bad `[landmarks]` section stops the daemon at start-up with the
//! path in the message, never at the first capture.

use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

use limbrig_landmarks::{
    CameraGeometry, FuseConfig, Hand3d, HandLandmarker, Landmark3d, LandmarkError,
    LandmarkerConfig, LiftConfig, OrtConfig, fuse_with, lift_with,
};
use serde::{Deserialize, Serialize};

use crate::camera::Frame;
use crate::landmark::{
    CameraLandmarks, HAND_LANDMARKS, Landmark, LandmarkHook, Landmarks, PixelLandmark,
};
use crate::process::CameraModel;

/// Most inference workers (each holds its own copy of both networks).
pub const MAX_WORKERS: usize = 8;

/// The `[landmarks]` section of the daemon configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LandmarksConfig {
    /// Find hand landmarks on every capture. Off: every landmark is NaN with a note.
    pub enabled: bool,
    /// Directory holding `palm_detection_full.onnx` and `hand_landmark_full.onnx` (the
    /// repository's `assets/hand/`).
    pub model_dir: PathBuf,
    /// The ONNX Runtime shared library (`scripts/setup` fetches it into
    /// `.cache/onnxruntime/`).
    pub runtime_library: PathBuf,
    /// Smallest hand presence (landmark network) for a camera's hand to count, 0..1.
    pub min_presence: f32,
    /// Cameras processed in parallel, each worker on one core with its own networks
    /// (1 = one core for all cameras, in turn).
    pub workers: usize,
}

impl Default for LandmarksConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            model_dir: OrtConfig::default_model_dir(),
            runtime_library: OrtConfig::default_library(),
            min_presence: LandmarkerConfig::default().min_presence,
            workers: 1,
        }
    }
}

impl LandmarksConfig {
    /// Check the values: `Err((key, value, what is allowed))`.
    ///
    /// # Errors
    /// The first bad key.
    pub fn check(&self) -> Result<(), (&'static str, String, &'static str)> {
        if !(0.0..=1.0).contains(&self.min_presence) {
            return Err((
                "landmarks.min_presence",
                self.min_presence.to_string(),
                "must be in [0, 1] (default 0.5)",
            ));
        }
        if self.workers == 0 || self.workers > MAX_WORKERS {
            return Err((
                "landmarks.workers",
                self.workers.to_string(),
                "must be in 1..=8 (one per core the landmarks may use)",
            ));
        }
        Ok(())
    }
}

/// Errors starting the landmark hook.
#[derive(Debug, thiserror::Error)]
pub enum LandmarkNetError {
    /// The runtime or a model could not be loaded.
    #[error(
        "hand landmarks cannot start ([landmarks] in the daemon config; enabled = false runs \
         without them): {0}"
    )]
    Start(LandmarkError),
    /// A value in `[landmarks]` is out of range.
    #[error("`{key}` = {value}: {why}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// The value.
        value: String,
        /// What is allowed.
        why: &'static str,
    },
}

/// The landmark hook on the real networks.
pub struct NetLandmarks {
    workers: Vec<Mutex<HandLandmarker>>,
    lift: LiftConfig,
    fuse: FuseConfig,
}

impl std::fmt::Debug for NetLandmarks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetLandmarks")
            .field("workers", &self.workers.len())
            .field("lift", &self.lift)
            .field("fuse", &self.fuse)
            .finish()
    }
}

impl NetLandmarks {
    /// Load the runtime and both networks (once per worker) now.
    ///
    /// # Errors
    /// [`LandmarkNetError::Start`] naming the missing or bad file; [`LandmarkNetError::Invalid`].
    pub fn new(config: &LandmarksConfig) -> Result<Self, LandmarkNetError> {
        config
            .check()
            .map_err(|(key, value, why)| LandmarkNetError::Invalid { key, value, why })?;
        let mut ort = OrtConfig::with_paths(config.runtime_library.clone(), &config.model_dir);
        ort.intra_threads = 1;
        let landmarker_config = LandmarkerConfig {
            ort,
            min_presence: config.min_presence,
            ..LandmarkerConfig::default()
        };
        let workers = (0..config.workers)
            .map(|_| HandLandmarker::new(landmarker_config.clone()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(LandmarkNetError::Start)?;
        Ok(Self::from_landmarkers(workers))
    }

    /// A hook over landmarkers built elsewhere (another backend, or tests). An empty iterator
    /// gives a hook that finds nothing and says so.
    pub fn from_landmarkers(landmarkers: impl IntoIterator<Item = HandLandmarker>) -> Self {
        Self {
            workers: landmarkers.into_iter().map(Mutex::new).collect(),
            lift: LiftConfig::default(),
            fuse: FuseConfig::default(),
        }
    }

    /// One camera's hand: the colour-image pixels when the 2D pipeline found a hand (missing
    /// otherwise), and the hand in the ring frame, or why there is none.
    fn one_camera(
        &self,
        landmarker: &mut HandLandmarker,
        frame: &Frame,
        cameras: &[CameraModel],
    ) -> CameraResult {
        let mut pixels = [PixelLandmark::MISSING; HAND_LANDMARKS];
        let hand = (|| {
            let camera = cameras
                .iter()
                .find(|c| c.serial == frame.serial)
                .ok_or_else(|| format!("camera {} is not in the calibration", frame.serial))?;
            let geometry = CameraGeometry {
                depth: camera.depth,
                colour: camera.color,
                depth_from_colour: camera.depth_from_color,
                ring_from_depth: camera.ring_from_depth,
            };
            let hand = landmarker
                .detect_2d(&frame.color)
                .map_err(|e| format!("camera {}: {e}", frame.serial))?
                .ok_or_else(|| format!("camera {}: no hand in view", frame.serial))?;
            pixels = std::array::from_fn(|i| {
                let l = hand.landmarks[i];
                PixelLandmark {
                    u: l.x,
                    v: l.y,
                    score: hand.presence,
                }
            });
            lift_with(&hand, &frame.depth, &geometry, &self.lift)
                .map_err(|e| format!("camera {}: {e}", frame.serial))
        })();
        CameraResult { pixels, hand }
    }
}

/// What one camera gave: pixels (missing without a 2D hand) and the lifted hand or why not.
struct CameraResult {
    pixels: [PixelLandmark; HAND_LANDMARKS],
    hand: Result<Hand3d, String>,
}

impl Default for CameraResult {
    fn default() -> Self {
        Self {
            pixels: [PixelLandmark::MISSING; HAND_LANDMARKS],
            hand: Ok(Hand3d::missing()),
        }
    }
}

fn to_daemon(landmarks: &[Landmark3d; HAND_LANDMARKS]) -> [Landmark; HAND_LANDMARKS] {
    std::array::from_fn(|i| {
        let l = landmarks[i];
        if l.is_found() {
            Landmark {
                position: l.position,
                score: l.score,
            }
        } else {
            Landmark::MISSING
        }
    })
}

impl LandmarkHook for NetLandmarks {
    fn landmarks(&self, frames: &[Frame], cameras: &[CameraModel]) -> Landmarks {
        let mut results: Vec<CameraResult> =
            (0..frames.len()).map(|_| CameraResult::default()).collect();
        let run = |worker: &Mutex<HandLandmarker>, jobs: &mut [(usize, &mut CameraResult)]| {
            let mut landmarker = worker
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            for (i, slot) in jobs.iter_mut() {
                **slot = self.one_camera(&mut landmarker, &frames[*i], cameras);
            }
        };
        if self.workers.is_empty() {
            return Landmarks {
                per_camera: frames
                    .iter()
                    .map(|f| CameraLandmarks::missing(&f.serial))
                    .collect(),
                fused: [Landmark::MISSING; HAND_LANDMARKS],
                note: Some("no landmark worker configured".into()),
            };
        }
        // Frame i goes to worker i % workers; one worker runs on this thread.
        let n = self.workers.len().min(frames.len().max(1));
        let mut buckets: Vec<Vec<(usize, &mut CameraResult)>> =
            (0..n).map(|_| Vec::new()).collect();
        for (i, slot) in results.iter_mut().enumerate() {
            buckets[i % n].push((i, slot));
        }
        std::thread::scope(|s| {
            let mut buckets = buckets.into_iter().zip(&self.workers);
            let first = buckets.next();
            for (mut jobs, worker) in buckets {
                s.spawn(move || run(worker, &mut jobs));
            }
            if let Some((mut jobs, worker)) = first {
                run(worker, &mut jobs);
            }
        });
        let mut notes = Vec::new();
        let mut pixels = Vec::with_capacity(results.len());
        let hands: Vec<Hand3d> = results
            .into_iter()
            .map(|r| {
                pixels.push(r.pixels);
                r.hand.unwrap_or_else(|why| {
                    notes.push(why);
                    Hand3d::missing()
                })
            })
            .collect();
        let fused = fuse_with(&hands, &self.fuse);
        let landmarks = Landmarks {
            per_camera: frames
                .iter()
                .zip(&hands)
                .zip(pixels)
                .map(|((f, h), pixels)| CameraLandmarks {
                    serial: f.serial.clone(),
                    landmarks: to_daemon(&h.landmarks),
                    pixels,
                })
                .collect(),
            fused: to_daemon(&fused.landmarks),
            note: (!notes.is_empty()).then(|| notes.join("; ")),
        };
        tracing::debug!(
            found = landmarks.found(),
            cameras = frames.len(),
            "hand landmarks"
        );
        landmarks
    }
}

/// The hook used when landmarks are off or cannot run: every landmark NaN, with the reason.
#[derive(Debug, Clone)]
pub struct Unavailable {
    /// Why (shown on the host).
    pub note: String,
}

impl LandmarkHook for Unavailable {
    fn landmarks(&self, frames: &[Frame], _cameras: &[CameraModel]) -> Landmarks {
        Landmarks::missing(frames, self.note.clone())
    }
}

/// The hook a configuration asks for: the networks when enabled (an error when they cannot be
/// loaded), [`Unavailable`] when disabled.
///
/// # Errors
/// [`LandmarkNetError`] when enabled and the runtime or a model is missing or bad.
pub fn from_config(config: &LandmarksConfig) -> Result<Arc<dyn LandmarkHook>, LandmarkNetError> {
    if !config.enabled {
        return Ok(Arc::new(Unavailable {
            note: "hand landmarks are disabled in this daemon ([landmarks] enabled = false)".into(),
        }));
    }
    Ok(Arc::new(NetLandmarks::new(config)?))
}

/// The hook of the in-process simulated ring (`limbrig demo`, end-to-end tests): the networks
/// with the default paths when the runtime is installed, else [`Unavailable`] saying why
/// (logged once). Loaded once per process and shared.
#[must_use]
pub fn default_hook() -> Arc<dyn LandmarkHook> {
    static HOOK: OnceLock<Arc<dyn LandmarkHook>> = OnceLock::new();
    Arc::clone(
        HOOK.get_or_init(|| match NetLandmarks::new(&LandmarksConfig::default()) {
            Ok(net) => Arc::new(net),
            Err(e) => {
                tracing::warn!("{e}; captures carry no landmarks");
                Arc::new(Unavailable {
                    note: e.to_string(),
                })
            }
        }),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_runtime_library_is_an_error_at_start_naming_the_path() {
        let config = LandmarksConfig {
            runtime_library: PathBuf::from("/nonexistent/limbrig/libonnxruntime.so.1.31.1"),
            ..LandmarksConfig::default()
        };
        let e = from_config(&config).expect_err("no library there");
        let msg = e.to_string();
        assert!(
            msg.contains("/nonexistent/limbrig/libonnxruntime.so.1.31.1"),
            "{msg}"
        );
        assert!(msg.contains("scripts/setup"), "{msg}");
        assert!(msg.contains("[landmarks]"), "{msg}");
    }

    #[test]
    fn missing_model_is_an_error_at_start_naming_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = LandmarksConfig {
            model_dir: dir.path().to_path_buf(),
            ..LandmarksConfig::default()
        };
        let e = from_config(&config).expect_err("no models there");
        let msg = e.to_string();
        let want = dir.path().join("palm_detection_full.onnx");
        assert!(msg.contains(&want.display().to_string()), "{msg}");
    }

    #[test]
    fn disabled_gives_nan_with_a_note_and_bad_values_are_rejected() {
        let hook = from_config(&LandmarksConfig {
            enabled: false,
            runtime_library: PathBuf::from("/nonexistent"),
            ..LandmarksConfig::default()
        })
        .expect("disabled needs no files");
        let l = hook.landmarks(&[], &[]);
        assert_eq!(l.found(), 0);
        assert!(l.note.as_deref().is_some_and(|n| n.contains("disabled")));
        for bad in [
            LandmarksConfig {
                workers: 0,
                ..LandmarksConfig::default()
            },
            LandmarksConfig {
                min_presence: 1.5,
                ..LandmarksConfig::default()
            },
        ] {
            let e = NetLandmarks::new(&bad).expect_err("out of range");
            assert!(e.to_string().contains("landmarks."), "{e}");
        }
    }
}
