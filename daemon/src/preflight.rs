//! What `limbrigd --check-config` checks: every file, mode and name the start needs, through the
//! same calls the start makes (the pairing key reader, the spool's lock, the calibration loader,
//! the hand networks' loader), so a configuration that passes here does not fail at the start
//! for a reason the check could have seen.

use std::path::Path;

use crate::config::{BackendKind, Config};

/// How a check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// Fine.
    Ok,
    /// The daemon starts, but something needs doing (e.g. it is uncalibrated).
    Warn,
    /// The daemon would not start.
    Fail,
}

/// One check's outcome.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Check {
    /// How it came out.
    pub level: Level,
    /// What was checked and what was found, one sentence.
    pub line: String,
}

impl std::fmt::Display for Check {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let tag = match self.level {
            Level::Ok => "ok  ",
            Level::Warn => "warn",
            Level::Fail => "FAIL",
        };
        write!(f, "{tag} {}", self.line)
    }
}

fn check(level: Level, line: String) -> Check {
    Check { level, line }
}

/// Run every check on `config` (already parsed and validated: names, ranges, `listen`).
/// `load_landmarks` loads the hand networks as the start does (seconds; off for quick tests).
#[must_use]
pub fn run(config: &Config, load_landmarks: bool) -> Vec<Check> {
    let mut out = Vec::new();
    match config.backend {
        BackendKind::Sim => out.push(check(
            Level::Ok,
            format!(
                "backend \"sim\": patient {:?}, seed {} (the simulated ring runs in a process of its own)",
                config.sim.patient, config.sim.seed
            ),
        )),
        BackendKind::Realsense if cfg!(feature = "realsense") => {
            out.push(check(Level::Ok, "backend \"realsense\" (built in)".into()));
        }
        BackendKind::Realsense => out.push(check(
            Level::Fail,
            "backend \"realsense\" needs a limbrigd built with `--features realsense`; this one \
             was not"
                .into(),
        )),
    }
    match config.listen_addrs() {
        Ok(addrs) => out.push(check(
            Level::Ok,
            format!(
                "listen {:?}: {}",
                config.listen,
                addrs
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
        Err(why) => out.push(check(
            Level::Fail,
            format!("listen {:?}: {why}", config.listen),
        )),
    }
    out.push(
        match limbrig_protocol::pairing::read_key_file(&config.pairing_key) {
            Ok(_) => check(
                Level::Ok,
                format!(
                    "pairing key {}: a key, readable by this user only",
                    config.pairing_key.display()
                ),
            ),
            Err(e) => check(
                Level::Fail,
                format!("pairing key {}: {e}", config.pairing_key.display()),
            ),
        },
    );
    out.push(match crate::spool::Spool::check(&config.spool_dir) {
        Ok(state) => check(
            Level::Ok,
            format!("spool {}: {state}", config.spool_dir.display()),
        ),
        Err(e) => check(Level::Fail, e.to_string()),
    });
    let calibration = crate::calib::CalibrationState::load(&config.calibration);
    out.push(match (calibration.stored(), calibration.problem()) {
        (Some(s), None) => check(
            Level::Ok,
            format!(
                "calibration {}: {} ({} cameras; checked against the connected ones at start)",
                config.calibration.display(),
                s.id,
                s.calibration.cameras.len()
            ),
        ),
        (_, Some(p)) => check(Level::Warn, format!("calibration: {p}")),
        (None, None) => check(Level::Warn, "calibration: none".into()),
    });
    for (what, chip) in [
        (
            "capture button",
            config
                .triggers
                .gpio
                .as_ref()
                .map(|g| Path::new(g.chip.as_str())),
        ),
        (
            "status LED",
            config
                .feedback
                .gpio
                .as_ref()
                .map(|g| Path::new(g.chip.as_str())),
        ),
    ] {
        if let Some(chip) = chip {
            out.push(gpio(what, chip));
        }
    }
    if !config.landmarks.enabled {
        out.push(check(
            Level::Ok,
            "hand landmarks: disabled ([landmarks] enabled = false)".into(),
        ));
    } else if load_landmarks {
        out.push(
            match crate::landmark_net::NetLandmarks::new(&config.landmarks) {
                Ok(_) => check(
                    Level::Ok,
                    format!(
                        "hand landmarks: ONNX Runtime {} and the models in {} load",
                        config.landmarks.runtime_library.display(),
                        config.landmarks.model_dir.display()
                    ),
                ),
                Err(e) => check(Level::Fail, e.to_string()),
            },
        );
    } else {
        let missing: Vec<String> = [
            config.landmarks.runtime_library.clone(),
            config
                .landmarks
                .model_dir
                .join(limbrig_landmarks::backend::PALM_MODEL_FILE),
            config
                .landmarks
                .model_dir
                .join(limbrig_landmarks::backend::LANDMARK_MODEL_FILE),
        ]
        .iter()
        .filter(|p| !p.is_file())
        .map(|p| p.display().to_string())
        .collect();
        out.push(if missing.is_empty() {
            check(
                Level::Ok,
                "hand landmarks: runtime and models present".into(),
            )
        } else {
            check(
                Level::Fail,
                format!(
                    "hand landmarks: missing {} (run scripts/setup, install the package, or set \
                     [landmarks] enabled = false)",
                    missing.join(", ")
                ),
            )
        });
    }
    out
}

fn gpio(what: &str, chip: &Path) -> Check {
    use std::os::unix::fs::FileTypeExt as _;
    match std::fs::metadata(chip) {
        Ok(m) if m.file_type().is_char_device() => check(
            Level::Ok,
            format!("{what}: {} is a GPIO character device", chip.display()),
        ),
        Ok(_) => check(
            Level::Fail,
            format!("{what}: {} is not a GPIO character device", chip.display()),
        ),
        Err(e) => check(
            Level::Fail,
            format!(
                "{what}: {}: {e} (no GPIO chip there; remove the table on a bench without one)",
                chip.display()
            ),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_key_a_locked_spool_and_missing_models_fail_an_uncalibrated_ring_warns() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut config = Config {
            pairing_key: dir.path().join("no-such.key"),
            calibration: dir.path().join("calibration.toml"),
            spool_dir: dir.path().join("spool"),
            ..Config::default()
        };
        config.landmarks.model_dir = dir.path().join("no-models");
        let checks = run(&config, false);
        let level = |needle: &str| {
            checks
                .iter()
                .find(|c| c.line.contains(needle))
                .map(|c| c.level)
        };
        assert_eq!(level("pairing key"), Some(Level::Fail), "{checks:#?}");
        assert_eq!(level("spool"), Some(Level::Ok), "{checks:#?}");
        assert_eq!(level("calibration"), Some(Level::Warn), "{checks:#?}");
        assert_eq!(level("hand landmarks"), Some(Level::Fail), "{checks:#?}");
        // A good key, a spool held by another owner.
        limbrig_protocol::pairing::create_key_file(&config.pairing_key, false).expect("key");
        let held = crate::spool::Spool::open(&config.spool_dir).expect("spool");
        config.landmarks.enabled = false;
        let checks = run(&config, false);
        let spool = checks
            .iter()
            .find(|c| c.line.contains("in use by"))
            .expect("the spool check names the holder");
        assert_eq!(spool.level, Level::Fail);
        assert!(
            checks
                .iter()
                .filter(|c| c.level == Level::Fail)
                .all(|c| c.line.contains("in use by")),
            "{checks:#?}"
        );
        drop(held);
    }
}
