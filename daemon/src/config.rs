//! The daemon's TOML configuration (`/etc/limbrig/limbrigd.toml` on the ring). Every field has a
//! default except where a wrong guess would be dangerous; unknown keys are rejected so a typo is
//! an error, not a silently ignored setting. See `daemon/limbrigd.example.toml`.
//!
//! A relative path in the file is taken relative to the file's own directory, so a config kept
//! beside its key, calibration and spool works from any working directory. The hand models' and
//! ONNX Runtime's defaults come from `limbrig_landmarks::install` (next to the binary, the
//! package, or the checkout of a development build).

use std::net::{SocketAddr, ToSocketAddrs as _};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::HardwareSync;
use crate::feedback::{GpioIndicatorConfig, VerdictThresholds};
use crate::trigger::GpioButtonConfig;

/// Errors reading the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed or has an unknown/mistyped key.
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What toml said, with line and column.
        message: String,
    },
    /// `listen` is not a usable address.
    #[error("config {path}: `listen` = {value:?}: {why}")]
    Listen {
        /// The file.
        path: PathBuf,
        /// The value as written.
        value: String,
        /// What is wrong and what to write.
        why: String,
    },
    /// A name that is not one of the known ones.
    #[error("config {path}: `{key}` = {value:?}: {why}")]
    Name {
        /// The file.
        path: PathBuf,
        /// The key.
        key: &'static str,
        /// The value as written.
        value: String,
        /// The known names.
        why: String,
    },
    /// A value is out of range.
    #[error("config {path}: `{key}` = {value}: {why}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The key.
        key: &'static str,
        /// The value as written.
        value: String,
        /// What is allowed.
        why: &'static str,
    },
}

/// The port `limbrigd` listens on unless configured otherwise (and `limbrig` connects to when an
/// address gives none).
pub const DEFAULT_PORT: u16 = 7870;

/// Most neighbours the outlier filter may look at (its cost grows with them).
pub const MAX_OUTLIER_NEIGHBOURS: usize = 64;

/// Which cameras to drive.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BackendKind {
    /// The simulated ring (no hardware).
    #[default]
    Sim,
    /// Intel RealSense D415s (needs the `realsense` build feature).
    Realsense,
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Camera backend.
    pub backend: BackendKind,
    /// Address the server listens on, `host:port` (an IP address or a name such as `localhost`).
    pub listen: String,
    /// File holding the pairing key shared with the host.
    pub pairing_key: PathBuf,
    /// Calibration file (serials, intrinsics, `ring_from_depth`, `depth_from_color`).
    pub calibration: PathBuf,
    /// Directory of acquisitions not yet acknowledged by the host.
    pub spool_dir: PathBuf,
    /// Capture and synchronisation.
    pub capture: CaptureConfig,
    /// On-device processing.
    pub processing: ProcessingConfig,
    /// Trigger sources.
    pub triggers: TriggersConfig,
    /// LED / buzzer.
    pub feedback: FeedbackConfig,
    /// The simulated ring (backend = "sim").
    pub sim: SimConfig,
    /// Hand landmarks (runtime library, models).
    pub landmarks: crate::landmark_net::LandmarksConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            backend: BackendKind::Sim,
            listen: format!("0.0.0.0:{DEFAULT_PORT}"),
            pairing_key: PathBuf::from("/etc/limbrig/pairing.key"),
            calibration: PathBuf::from("/var/lib/limbrig/calibration.toml"),
            spool_dir: PathBuf::from("/var/lib/limbrig/spool"),
            capture: CaptureConfig::default(),
            processing: ProcessingConfig::default(),
            triggers: TriggersConfig::default(),
            feedback: FeedbackConfig::default(),
            sim: SimConfig::default(),
            landmarks: crate::landmark_net::LandmarksConfig::default(),
        }
    }
}

/// Capture and software synchronisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureConfig {
    /// Largest accepted timestamp spread across the cameras' frames, microseconds. At 0.1 m/s of
    /// hand motion 5 ms is 0.5 mm.
    pub skew_bound_us: u64,
    /// Framesets tried before giving up on a bound-respecting one (the best is then used and
    /// flagged).
    pub max_retries: u32,
    /// Stream restarts allowed to bring the free-running cameras' frame phases within the skew
    /// bound (each gives the restarted camera a new random phase; 0 disables the alignment).
    pub align_max_restarts: u32,
    /// Wait for one camera's frame, milliseconds.
    pub frame_timeout_ms: u64,
    /// Consecutive timeouts after which a camera is reset over USB.
    pub reset_after_timeouts: u32,
    /// Inter-camera hardware sync (the first calibrated camera is master).
    pub hardware_sync: HardwareSync,
    /// Triggers that may wait while a capture runs.
    pub trigger_queue: usize,
    /// Processed acquisitions that may wait for the network (backpressure beyond this).
    pub send_queue: usize,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            skew_bound_us: 5_000,
            max_retries: 4,
            align_max_restarts: 32,
            frame_timeout_ms: 500,
            reset_after_timeouts: 3,
            hardware_sync: HardwareSync::Off,
            trigger_queue: 1,
            send_queue: 4,
        }
    }
}

/// On-device processing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessingConfig {
    /// Thinning spacing, metres (at most one point per cell of this size).
    pub thinning_spacing_m: f32,
    /// Working volume in the ring frame, metres: points outside are cropped.
    pub crop_min_m: [f32; 3],
    /// Upper corner of the working volume, metres.
    pub crop_max_m: [f32; 3],
    /// Depth step to a 4-neighbour beyond which a pixel is a flying pixel, as a fraction of its depth.
    pub flying_pixel_ratio: f32,
    /// Neighbours looked at by the statistical outlier filter on the merged cloud (0, the
    /// default, turns it off; 8 is typical). Off by default because on one core of the ring's
    /// board it costs more than the rest of the processing together (~60 ms for ~80 k points,
    /// which would take capture-to-sent past 100 ms) while the per-pixel flying and isolated
    /// pixel tests already keep the p95 distance to the surface at ~0.18 mm on the simulated
    /// ring; it only trims the worst few points (max 2.4 -> 0.9 mm there). A board with cores to
    /// spare can turn it on. Normals need no such setting: they come from the depth image's pixel grid.
    pub outlier_neighbours: usize,
    /// Points whose mean neighbour distance exceeds mean + this many standard deviations are dropped.
    pub outlier_sigma: f32,
    /// Acceptance thresholds of the verdict.
    pub verdict: VerdictThresholds,
}

impl Default for ProcessingConfig {
    fn default() -> Self {
        Self {
            thinning_spacing_m: 0.001,
            crop_min_m: [-0.2, -0.2, -0.25],
            crop_max_m: [0.2, 0.2, 0.25],
            flying_pixel_ratio: 0.02,
            outlier_neighbours: 0,
            outlier_sigma: 2.5,
            verdict: VerdictThresholds::default(),
        }
    }
}

/// Trigger sources.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TriggersConfig {
    /// Accept capture requests from the connected host.
    pub host: bool,
    /// Fire on Enter on stdin (bench use; off under systemd).
    pub stdin: bool,
    /// The ring's button.
    pub gpio: Option<GpioButtonConfig>,
}

impl Default for TriggersConfig {
    fn default() -> Self {
        Self {
            host: true,
            stdin: false,
            gpio: None,
        }
    }
}

/// LED / buzzer.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FeedbackConfig {
    /// GPIO lines; without them feedback goes to the log.
    pub gpio: Option<GpioIndicatorConfig>,
}

/// The simulated ring.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Patient preset: healthy, sports-injury, stroke.
    pub patient: String,
    /// Random seed.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            patient: "healthy".into(),
            seed: 1,
        }
    }
}

impl Config {
    /// Parse and validate TOML text; `path` names the source in errors.
    ///
    /// # Errors
    /// [`ConfigError::Parse`], [`ConfigError::Invalid`].
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        config.validate(path)?;
        Ok(config)
    }

    /// Read, parse and validate a file; relative paths in it are made relative to its directory.
    ///
    /// # Errors
    /// [`ConfigError`].
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        let mut config = Self::from_toml(&text, path)?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        config.resolve_relative_to(&dir.canonicalize().unwrap_or(dir));
        Ok(config)
    }

    /// Make every relative path of the configuration relative to `dir`.
    pub fn resolve_relative_to(&mut self, dir: &Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        };
        fix(&mut self.pairing_key);
        fix(&mut self.calibration);
        fix(&mut self.spool_dir);
        fix(&mut self.landmarks.model_dir);
        fix(&mut self.landmarks.runtime_library);
    }

    /// The addresses `listen` names.
    ///
    /// # Errors
    /// A sentence saying what is wrong with it and what to write instead.
    pub fn listen_addrs(&self) -> Result<Vec<SocketAddr>, String> {
        listen_addrs(&self.listen)
    }

    /// The configuration as TOML, each number as written (an `f32` 0.001 prints as 0.001, not
    /// as the `f64` nearest to it).
    ///
    /// # Errors
    /// The serialiser's message (not expected).
    pub fn to_toml(&self) -> Result<String, String> {
        let mut value = toml::Value::try_from(self).map_err(|e| e.to_string())?;
        tidy_floats(&mut value);
        toml::to_string_pretty(&value).map_err(|e| e.to_string())
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |key, value: String, why| ConfigError::Invalid {
            path: path.to_owned(),
            key,
            value,
            why,
        };
        let s = self.processing.thinning_spacing_m;
        if !(s.is_finite() && s > 0.0 && s <= 0.01) {
            return Err(invalid(
                "processing.thinning_spacing_m",
                s.to_string(),
                "must be in (0, 0.01] metres (default 0.001)",
            ));
        }
        let (lo, hi) = (self.processing.crop_min_m, self.processing.crop_max_m);
        if (0..3).any(|i| !(lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i])) {
            return Err(invalid(
                "processing.crop_min_m",
                format!("{lo:?} .. {hi:?}"),
                "each crop_min_m coordinate must be finite and below crop_max_m",
            ));
        }
        if self.capture.skew_bound_us == 0 || self.capture.skew_bound_us > 100_000 {
            return Err(invalid(
                "capture.skew_bound_us",
                self.capture.skew_bound_us.to_string(),
                "must be in 1..=100000 microseconds",
            ));
        }
        if self.capture.frame_timeout_ms == 0 || self.capture.frame_timeout_ms > 10_000 {
            return Err(invalid(
                "capture.frame_timeout_ms",
                self.capture.frame_timeout_ms.to_string(),
                "must be in 1..=10000 milliseconds",
            ));
        }
        if self.capture.send_queue == 0 || self.capture.send_queue > 64 {
            return Err(invalid(
                "capture.send_queue",
                self.capture.send_queue.to_string(),
                "must be in 1..=64",
            ));
        }
        let k = self.processing.outlier_neighbours;
        if k == 1 || k > MAX_OUTLIER_NEIGHBOURS {
            return Err(invalid(
                "processing.outlier_neighbours",
                k.to_string(),
                "must be 0 (no outlier filter, the default) or 2..=64 (8 is typical)",
            ));
        }
        let sigma = self.processing.outlier_sigma;
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(invalid(
                "processing.outlier_sigma",
                sigma.to_string(),
                "must be a positive number of standard deviations (default 2.5)",
            ));
        }
        if let Err((key, value, why)) = self.landmarks.check() {
            return Err(invalid(key, value, why));
        }
        if let Err(why) = self.listen_addrs() {
            return Err(ConfigError::Listen {
                path: path.to_owned(),
                value: self.listen.clone(),
                why,
            });
        }
        if let Err(e) = self.sim.patient.parse::<limbrig_sim::Preset>() {
            return Err(ConfigError::Name {
                path: path.to_owned(),
                key: "sim.patient",
                value: self.sim.patient.clone(),
                why: e.to_string(),
            });
        }
        Ok(())
    }
}

/// The addresses a `host:port` names (a name is looked up).
fn listen_addrs(listen: &str) -> Result<Vec<SocketAddr>, String> {
    let help = format!(
        "write host:port, e.g. \"0.0.0.0:{DEFAULT_PORT}\" (every interface), \"127.0.0.1:{DEFAULT_PORT}\" or \"localhost:{DEFAULT_PORT}\""
    );
    if listen
        .rsplit_once(':')
        .is_none_or(|(_, port)| port.parse::<u16>().is_err())
    {
        return Err(format!("no port; {help}"));
    }
    match listen.to_socket_addrs() {
        Ok(addrs) => {
            let addrs: Vec<SocketAddr> = addrs.collect();
            if addrs.is_empty() {
                Err(format!("the name resolves to no address; {help}"))
            } else {
                Ok(addrs)
            }
        }
        Err(e) => Err(format!("{e}; {help}")),
    }
}

/// Replace every float that is exactly an `f32` by the shortest decimal that reads back as that
/// `f32` (the configuration's `f32` fields widen to `f64` on the way to TOML).
fn tidy_floats(value: &mut toml::Value) {
    match value {
        toml::Value::Float(x) => {
            let narrow = *x as f32;
            if f64::from(narrow) == *x
                && let Ok(short) = narrow.to_string().parse::<f64>()
            {
                *x = short;
            }
        }
        toml::Value::Array(items) => items.iter_mut().for_each(tidy_floats),
        toml::Value::Table(table) => table.iter_mut().for_each(|(_, v)| tidy_floats(v)),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_file_parses() {
        let text = include_str!("../limbrigd.example.toml");
        let c =
            Config::from_toml(text, Path::new("limbrigd.example.toml")).expect("example parses");
        assert_eq!(c.backend, BackendKind::Sim);
        assert!(c.processing.thinning_spacing_m <= 0.001);
        // The button's table, uncommented, reads as documented.
        let with_button = text
            .replace("# [triggers.gpio]", "[triggers.gpio]")
            .replace(
                "# chip = \"/dev/gpiochip0\"\n# line",
                "chip = \"/dev/gpiochip0\"\nline",
            )
            .replace("# active_low", "active_low")
            .replace("# debounce_ms", "debounce_ms");
        let c = Config::from_toml(&with_button, Path::new("limbrigd.example.toml"))
            .expect("example with the button");
        assert_eq!(c.triggers.gpio.as_ref().map(|g| g.line), Some(17));
    }

    #[test]
    fn example_file_is_the_defaults_and_runs_on_the_sim_backend() {
        let text = include_str!("../limbrigd.example.toml");
        let mut c =
            Config::from_toml(text, Path::new("limbrigd.example.toml")).expect("example parses");
        assert!(
            c.triggers.gpio.is_none(),
            "no button on a bench: the table ships commented out"
        );
        // The shipped values are the defaults, except the paths the resolver finds.
        c.landmarks.model_dir = Config::default().landmarks.model_dir;
        c.landmarks.runtime_library = Config::default().landmarks.runtime_library;
        assert_eq!(c, Config::default());
    }

    #[test]
    fn numbers_print_as_written_and_paths_follow_the_file() {
        let c = Config::default();
        let text = c.to_toml().expect("toml");
        assert!(text.contains("thinning_spacing_m = 0.001\n"), "{text}");
        assert!(!text.contains("0.0010000000474974513"), "{text}");
        let back = Config::from_toml(&text, Path::new("printed.toml")).expect("reads back");
        assert_eq!(back, c, "the printed configuration reads back the same");
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("limbrigd.toml");
        std::fs::write(
            &path,
            "pairing_key = \"pairing.key\"\nspool_dir = \"/abs/spool\"\n",
        )
        .expect("write");
        let c = Config::load(&path).expect("load");
        assert_eq!(c.pairing_key, dir.path().join("pairing.key"));
        assert_eq!(c.spool_dir, PathBuf::from("/abs/spool"));
    }

    #[test]
    fn listen_names_and_patients_are_checked_with_what_to_write() {
        let c = Config::from_toml("listen = \"localhost:7890\"", Path::new("c.toml"))
            .expect("a name resolves");
        let addrs = c.listen_addrs().expect("addrs");
        assert!(
            addrs
                .iter()
                .all(|a| a.port() == 7890 && a.ip().is_loopback()),
            "{addrs:?}"
        );
        for bad in [
            "localhost",
            "0.0.0.0",
            "1.2.3.4:99999",
            "no such host.invalid:7870",
        ] {
            let e = Config::from_toml(&format!("listen = \"{bad}\""), Path::new("c.toml"))
                .expect_err(bad);
            let msg = e.to_string();
            assert!(
                msg.contains("host:port") && msg.contains(bad),
                "{bad}: {msg}"
            );
        }
        let e = Config::from_toml("[sim]\npatient = \"helthy\"", Path::new("c.toml"))
            .expect_err("misspelt");
        let msg = e.to_string();
        assert!(
            msg.contains("helthy") && msg.contains("healthy, sports-injury, stroke"),
            "{msg}"
        );
        assert_eq!(
            Config::default().sim.patient,
            "healthy",
            "a name the error lists"
        );
    }

    #[test]
    fn empty_file_gives_defaults() {
        let c = Config::from_toml("", Path::new("x.toml")).expect("defaults");
        assert_eq!(c, Config::default());
    }

    #[test]
    fn typos_and_bad_values_are_errors() {
        let e = Config::from_toml("listen_adress = \"1.2.3.4:5\"", Path::new("c.toml"))
            .expect_err("unknown key");
        assert!(e.to_string().contains("listen_adress"), "{e}");
        let e = Config::from_toml(
            "[processing]\nthinning_spacing_m = 0.5",
            Path::new("c.toml"),
        )
        .expect_err("too coarse");
        assert!(e.to_string().contains("thinning_spacing_m"), "{e}");
        let e = Config::from_toml("backend = \"kinect\"", Path::new("c.toml")).expect_err("bad");
        assert!(e.to_string().contains("kinect"), "{e}");
        let e = Config::from_toml("[processing]\nnormal_neighbours = 12", Path::new("c.toml"))
            .expect_err("a removed key");
        assert!(e.to_string().contains("normal_neighbours"), "{e}");
        for bad in [
            "outlier_neighbours = 1",
            "outlier_neighbours = 65",
            "outlier_sigma = -1.0",
        ] {
            let e = Config::from_toml(&format!("[processing]\n{bad}"), Path::new("c.toml"))
                .expect_err(bad);
            let key = bad.split(' ').next().unwrap_or_default();
            assert!(e.to_string().contains(key), "{bad}: {e}");
        }
        assert_eq!(
            Config::default().processing.outlier_neighbours,
            0,
            "off by default"
        );
        let c = Config::from_toml("[processing]\noutlier_neighbours = 8", Path::new("c.toml"))
            .expect("8 turns the filter on");
        assert_eq!(c.processing.outlier_neighbours, 8);
    }
}
