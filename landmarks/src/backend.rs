//! Running the two networks: the [`HandNet`] trait the pipeline calls, and its ONNX Runtime
//! implementation [`OrtHandNet`].
//!
//! The trait is deliberately small (one call per network, flat `f32` buffers in and out) so that
//! another backend — a pure-Rust one such as `tract-onnx`, for a board where ONNX Runtime cannot
//! run — only has to implement two functions.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, TensorRef, ValueType};

/// Palm detector input side, pixels.
pub const PALM_INPUT: usize = 192;
/// Landmark network input side, pixels.
pub const LANDMARK_INPUT: usize = 224;
/// Number of SSD anchors (and so of candidate palms) the palm detector scores.
pub const PALM_ANCHORS: usize = 2016;
/// Values per anchor in the palm regressor output: box (4) + 7 keypoints x (x, y).
pub const PALM_COORDS: usize = 18;
/// Hand landmarks per hand.
pub const NUM_LANDMARKS: usize = limbrig_geometry::keypoints::HAND_LANDMARK_COUNT;

/// The ONNX Runtime version `scripts/setup` fetches.
pub const ORT_VERSION: &str = "1.31.1";
/// Environment variable naming the ONNX Runtime library file.
pub const ORT_LIB_ENV: &str = "LIMBRIG_ORT_LIB";
/// Environment variable naming the directory holding the two `.onnx` files.
pub const MODEL_DIR_ENV: &str = "LIMBRIG_HAND_MODELS";
/// File name of the palm detector.
pub const PALM_MODEL_FILE: &str = "palm_detection_full.onnx";
/// File name of the landmark network.
pub const LANDMARK_MODEL_FILE: &str = "hand_landmark_full.onnx";

/// Errors from loading or running the networks.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// The ONNX Runtime shared library is not where it was looked for.
    #[error(
        "ONNX Runtime library not found at {path}: run scripts/setup (it fetches \
         onnxruntime {ORT_VERSION} into .cache/onnxruntime/), or set {ORT_LIB_ENV} to the \
         libonnxruntime.so file"
    )]
    LibraryMissing {
        /// Where it was looked for.
        path: PathBuf,
    },
    /// The library exists but could not be loaded (wrong architecture, too old, corrupt).
    #[error(
        "cannot load the ONNX Runtime library {path}: {message} (limbrig needs onnxruntime >= \
         {ORT_VERSION} for this machine's architecture; scripts/setup fetches it)"
    )]
    LibraryLoad {
        /// The library file.
        path: PathBuf,
        /// What the loader said.
        message: String,
    },
    /// ONNX Runtime is already loaded in this process from another file.
    #[error(
        "ONNX Runtime is already loaded from {loaded} in this process; cannot switch to {wanted} \
         (use one library path per process)"
    )]
    LibraryConflict {
        /// The library in use.
        loaded: PathBuf,
        /// The one asked for.
        wanted: PathBuf,
    },
    /// A model file is missing.
    #[error(
        "hand model not found at {path}: the ONNX files live in the repository's assets/hand/ \
         (set {MODEL_DIR_ENV} to the directory holding {PALM_MODEL_FILE} and {LANDMARK_MODEL_FILE})"
    )]
    ModelMissing {
        /// Where it was looked for.
        path: PathBuf,
    },
    /// A model file exists but ONNX Runtime rejected it.
    #[error("cannot load hand model {path}: {message} (rebuild it with assets/hand/convert.sh)")]
    ModelLoad {
        /// The model file.
        path: PathBuf,
        /// What ONNX Runtime said.
        message: String,
    },
    /// A model does not have the inputs/outputs the pipeline expects.
    #[error("hand model {path} has an unexpected signature: {what}")]
    ModelSignature {
        /// The model file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// An input buffer has the wrong length (a bug in the caller).
    #[error("{net} input holds {got} values, expected {expected}")]
    InputSize {
        /// Which network.
        net: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
    },
    /// Running a network failed.
    #[error("{net} inference failed: {message}")]
    Run {
        /// Which network.
        net: &'static str,
        /// What the runtime said.
        message: String,
    },
}

/// Raw palm detector outputs for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct PalmOutput {
    /// `PALM_ANCHORS x PALM_COORDS` regressors, row per anchor, in pixels of the 192 input.
    pub regressors: Vec<f32>,
    /// `PALM_ANCHORS` score logits.
    pub scores: Vec<f32>,
}

/// Raw landmark network outputs for one hand crop.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkOutput {
    /// 21 x (x, y, z), in pixels of the 224 crop (z on the same scale as x).
    pub landmarks: [[f32; 3]; NUM_LANDMARKS],
    /// Hand presence probability, 0..1.
    pub presence: f32,
    /// Probability of MediaPipe's "Left" label (which assumes a mirrored image), 0..1.
    pub left_probability: f32,
    /// 21 x (x, y, z) world landmarks, metres, hand-centred, in the crop's rotation.
    pub world: [[f32; 3]; NUM_LANDMARKS],
}

/// The two hand networks behind one small interface.
///
/// Inputs are NHWC `f32` RGB in `[0, 1]`: `1 x 192 x 192 x 3` for the palm detector and
/// `1 x 224 x 224 x 3` for the landmark network.
pub trait HandNet: Send {
    /// Run the palm detector.
    ///
    /// # Errors
    /// [`BackendError::InputSize`], [`BackendError::Run`].
    fn palm(&mut self, input: &[f32]) -> Result<PalmOutput, BackendError>;

    /// Run the landmark network.
    ///
    /// # Errors
    /// [`BackendError::InputSize`], [`BackendError::Run`].
    fn landmarks(&mut self, input: &[f32]) -> Result<LandmarkOutput, BackendError>;
}

/// Where the runtime and models come from, and how many threads inference may use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OrtConfig {
    /// The ONNX Runtime shared library.
    pub library: PathBuf,
    /// The palm detector `.onnx`.
    pub palm_model: PathBuf,
    /// The landmark network `.onnx`.
    pub landmark_model: PathBuf,
    /// Threads inside one operator (1 = one core; the ring's board runs three cameras).
    pub intra_threads: usize,
}

impl OrtConfig {
    /// The default library path: `$LIMBRIG_ORT_LIB`, next to the binary, the package's, or a
    /// checkout's `.cache/onnxruntime/` ([`crate::install`]).
    #[must_use]
    pub fn default_library() -> PathBuf {
        crate::install::onnx_runtime().path
    }

    /// The default model directory: `$LIMBRIG_HAND_MODELS`, next to the binary, the package's,
    /// or a checkout's `assets/hand/` ([`crate::install`]).
    #[must_use]
    pub fn default_model_dir() -> PathBuf {
        crate::install::hand_models().path
    }

    /// Models from `dir`, the given library, one intra-op thread.
    #[must_use]
    pub fn with_paths(library: PathBuf, model_dir: &Path) -> Self {
        Self {
            library,
            palm_model: model_dir.join(PALM_MODEL_FILE),
            landmark_model: model_dir.join(LANDMARK_MODEL_FILE),
            intra_threads: 1,
        }
    }
}

impl Default for OrtConfig {
    fn default() -> Self {
        Self::with_paths(Self::default_library(), &Self::default_model_dir())
    }
}

/// The process-wide ONNX Runtime environment: ONNX Runtime allows one per process, and the
/// library can be loaded only once, so every [`OrtHandNet`] shares it.
static ENVIRONMENT: Mutex<Option<(PathBuf, ort::environment::Environment)>> = Mutex::new(None);

fn environment(library: &Path) -> Result<ort::environment::Environment, BackendError> {
    if !library.is_file() {
        return Err(BackendError::LibraryMissing {
            path: library.to_path_buf(),
        });
    }
    let mut slot = ENVIRONMENT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some((loaded, env)) = slot.as_ref() {
        if loaded == library {
            return Ok(env.clone());
        }
        return Err(BackendError::LibraryConflict {
            loaded: loaded.clone(),
            wanted: library.to_path_buf(),
        });
    }
    let load_err = |message: String| BackendError::LibraryLoad {
        path: library.to_path_buf(),
        message,
    };
    let env = ort::init_from(library)
        .map_err(|e| load_err(e.to_string()))?
        .with_name("limbrig-landmarks")
        .with_telemetry(false)
        .build()
        .map_err(|e| load_err(e.to_string()))?;
    *slot = Some((library.to_path_buf(), env.clone()));
    Ok(env)
}

/// [`HandNet`] on ONNX Runtime, loaded by path.
#[derive(Debug)]
pub struct OrtHandNet {
    palm: Session,
    landmark: Session,
    palm_outputs: [String; 2],
    landmark_outputs: [String; 4],
}

impl OrtHandNet {
    /// Load the library (once per process) and both models; every path is checked here, so a
    /// missing file fails at start-up, not at the first image.
    ///
    /// # Errors
    /// [`BackendError::LibraryMissing`], [`BackendError::LibraryLoad`],
    /// [`BackendError::LibraryConflict`], [`BackendError::ModelMissing`],
    /// [`BackendError::ModelLoad`], [`BackendError::ModelSignature`].
    pub fn new(config: &OrtConfig) -> Result<Self, BackendError> {
        // Check the model files first: a missing model is the cheaper error to report.
        for path in [&config.palm_model, &config.landmark_model] {
            if !path.is_file() {
                return Err(BackendError::ModelMissing { path: path.clone() });
            }
        }
        let env = environment(&config.library)?;
        let threads = config.intra_threads.max(1);
        let palm = load_session(&env, &config.palm_model, threads)?;
        let landmark = load_session(&env, &config.landmark_model, threads)?;
        check_signature(&palm, &config.palm_model, PALM_INPUT, 2)?;
        check_signature(&landmark, &config.landmark_model, LANDMARK_INPUT, 4)?;
        // tf2onnx keeps TFLite's output names: Identity, Identity_1, ... in the TFLite order.
        let palm_outputs = ["Identity".to_owned(), "Identity_1".to_owned()];
        let landmark_outputs = [
            "Identity".to_owned(),
            "Identity_1".to_owned(),
            "Identity_2".to_owned(),
            "Identity_3".to_owned(),
        ];
        for (session, names, path) in [
            (&palm, &palm_outputs[..], &config.palm_model),
            (&landmark, &landmark_outputs[..], &config.landmark_model),
        ] {
            for name in names {
                if !session.outputs().iter().any(|o| o.name() == name) {
                    return Err(BackendError::ModelSignature {
                        path: path.clone(),
                        what: format!("no output named {name}"),
                    });
                }
            }
        }
        Ok(Self {
            palm,
            landmark,
            palm_outputs,
            landmark_outputs,
        })
    }
}

fn load_session(
    env: &ort::environment::Environment,
    path: &Path,
    threads: usize,
) -> Result<Session, BackendError> {
    let err = |message: String| BackendError::ModelLoad {
        path: path.to_path_buf(),
        message,
    };
    Session::builder(env)
        .map_err(|e| err(e.to_string()))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(|e| err(e.to_string()))?
        .with_intra_threads(threads)
        .map_err(|e| err(e.to_string()))?
        .with_inter_threads(1)
        .map_err(|e| err(e.to_string()))?
        .commit_from_file(path)
        .map_err(|e| err(e.to_string()))
}

fn check_signature(
    session: &Session,
    path: &Path,
    side: usize,
    outputs: usize,
) -> Result<(), BackendError> {
    let bad = |what: String| BackendError::ModelSignature {
        path: path.to_path_buf(),
        what,
    };
    if session.inputs().len() != 1 {
        return Err(bad(format!(
            "{} inputs, expected 1 image",
            session.inputs().len()
        )));
    }
    if session.outputs().len() != outputs {
        return Err(bad(format!(
            "{} outputs, expected {outputs}",
            session.outputs().len()
        )));
    }
    let want = [1, side as i64, side as i64, 3];
    match session.inputs()[0].dtype() {
        ValueType::Tensor {
            ty: TensorElementType::Float32,
            shape,
            ..
        } if **shape == want => Ok(()),
        other => Err(bad(format!("input is {other:?}, expected f32 {want:?}"))),
    }
}

fn extract(
    outputs: &ort::session::SessionOutputs<'_>,
    name: &str,
    net: &'static str,
    expected: usize,
) -> Result<Vec<f32>, BackendError> {
    let value = outputs.get(name).ok_or_else(|| BackendError::Run {
        net,
        message: format!("output {name} missing"),
    })?;
    let (_, data) = value
        .try_extract_tensor::<f32>()
        .map_err(|e| BackendError::Run {
            net,
            message: format!("output {name}: {e}"),
        })?;
    if data.len() != expected {
        return Err(BackendError::Run {
            net,
            message: format!(
                "output {name} holds {} values, expected {expected}",
                data.len()
            ),
        });
    }
    Ok(data.to_vec())
}

fn triples(flat: &[f32]) -> [[f32; 3]; NUM_LANDMARKS] {
    let mut out = [[0.0; 3]; NUM_LANDMARKS];
    for (o, c) in out.iter_mut().zip(flat.chunks_exact(3)) {
        *o = [c[0], c[1], c[2]];
    }
    out
}

impl HandNet for OrtHandNet {
    fn palm(&mut self, input: &[f32]) -> Result<PalmOutput, BackendError> {
        const NET: &str = "palm detector";
        let expected = PALM_INPUT * PALM_INPUT * 3;
        if input.len() != expected {
            return Err(BackendError::InputSize {
                net: NET,
                got: input.len(),
                expected,
            });
        }
        let run_err = |e: ort::Error| BackendError::Run {
            net: NET,
            message: e.to_string(),
        };
        let tensor = TensorRef::from_array_view(([1usize, PALM_INPUT, PALM_INPUT, 3], input))
            .map_err(run_err)?;
        let outputs = self.palm.run(ort::inputs![tensor]).map_err(run_err)?;
        Ok(PalmOutput {
            regressors: extract(
                &outputs,
                &self.palm_outputs[0],
                NET,
                PALM_ANCHORS * PALM_COORDS,
            )?,
            scores: extract(&outputs, &self.palm_outputs[1], NET, PALM_ANCHORS)?,
        })
    }

    fn landmarks(&mut self, input: &[f32]) -> Result<LandmarkOutput, BackendError> {
        const NET: &str = "landmark network";
        let expected = LANDMARK_INPUT * LANDMARK_INPUT * 3;
        if input.len() != expected {
            return Err(BackendError::InputSize {
                net: NET,
                got: input.len(),
                expected,
            });
        }
        let run_err = |e: ort::Error| BackendError::Run {
            net: NET,
            message: e.to_string(),
        };
        let tensor =
            TensorRef::from_array_view(([1usize, LANDMARK_INPUT, LANDMARK_INPUT, 3], input))
                .map_err(run_err)?;
        let outputs = self.landmark.run(ort::inputs![tensor]).map_err(run_err)?;
        let names = &self.landmark_outputs;
        let screen = extract(&outputs, &names[0], NET, NUM_LANDMARKS * 3)?;
        let presence = extract(&outputs, &names[1], NET, 1)?;
        let left = extract(&outputs, &names[2], NET, 1)?;
        let world = extract(&outputs, &names[3], NET, NUM_LANDMARKS * 3)?;
        Ok(LandmarkOutput {
            landmarks: triples(&screen),
            presence: presence[0],
            left_probability: left[0],
            world: triples(&world),
        })
    }
}
