//! Where an installed or a development limbrig finds the files it loads at run time: the hand
//! networks (`palm_detection_full.onnx`, `hand_landmark_full.onnx`) and the ONNX Runtime
//! library. The one place that knows the install layout; `limbrigd`'s `[landmarks]` defaults,
//! `limbrig landmarks` and `limbrig info` all ask it.
//!
//! Order (the first candidate that holds the file wins):
//! 1. the environment: `$LIMBRIG_HAND_MODELS` (a directory), `$LIMBRIG_ORT_LIB` (the library file);
//! 2. next to the binary: `<exe dir>/../share/limbrig/models/hand/` then `<exe dir>/models/hand/`;
//!    `<exe dir>/../lib/limbrig/libonnxruntime.so.V` then `<exe dir>/libonnxruntime.so.V`;
//! 3. the package: `/usr/share/limbrig/models/hand/`, `/usr/lib/limbrig/libonnxruntime.so.V`;
//! 4. a source checkout, for a development build: the first directory holding `assets/hand/`
//!    found walking up from the binary (`target/release/` sits inside the checkout), then from
//!    the working directory (a `CARGO_TARGET_DIR` outside the checkout); its `assets/hand/` and
//!    `.cache/onnxruntime/` (where `scripts/setup` puts the library).
//!
//! Nothing here is a path of the machine that built the binary. When no candidate holds the file
//! the package path is given, so the error that follows names where a package puts it.

use std::path::{Path, PathBuf};

use crate::backend::{
    LANDMARK_MODEL_FILE, MODEL_DIR_ENV, ORT_LIB_ENV, ORT_VERSION, PALM_MODEL_FILE,
};

/// The package's directory of hand models.
pub const PACKAGE_MODEL_DIR: &str = "/usr/share/limbrig/models/hand";
/// The package's directory of private libraries (ONNX Runtime).
pub const PACKAGE_LIB_DIR: &str = "/usr/lib/limbrig";

/// How a path was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// An environment variable named it.
    Environment(&'static str),
    /// Beside the running binary.
    NextToBinary,
    /// The package's install path.
    Package,
    /// A source checkout (development build).
    Checkout,
    /// Nowhere: this is the package path, where the file is missing.
    Missing,
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Environment(v) => write!(f, "from ${v}"),
            Self::NextToBinary => f.write_str("next to the binary"),
            Self::Package => f.write_str("the package's"),
            Self::Checkout => f.write_str("the source checkout's"),
            Self::Missing => {
                f.write_str("missing: not next to the binary, not installed, no checkout")
            }
        }
    }
}

/// A resolved path and where it came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Found {
    /// The path.
    pub path: PathBuf,
    /// How it was found.
    pub origin: Origin,
}

/// What the search looks at (the running process's, or a test's).
#[derive(Debug, Clone)]
pub struct Search {
    /// The running binary's directory.
    pub exe_dir: Option<PathBuf>,
    /// The working directory.
    pub cwd: Option<PathBuf>,
    /// Root of the package paths (`/` on a real system).
    pub root: PathBuf,
    /// `$LIMBRIG_HAND_MODELS`.
    pub model_env: Option<PathBuf>,
    /// `$LIMBRIG_ORT_LIB`.
    pub ort_env: Option<PathBuf>,
}

fn env_path(name: &str) -> Option<PathBuf> {
    std::env::var_os(name)
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
}

impl Search {
    /// This process: its executable, working directory and environment.
    #[must_use]
    pub fn current() -> Self {
        Self {
            exe_dir: std::env::current_exe()
                .ok()
                .map(|p| p.canonicalize().unwrap_or(p))
                .and_then(|p| p.parent().map(Path::to_path_buf)),
            cwd: std::env::current_dir().ok(),
            root: PathBuf::from("/"),
            model_env: env_path(MODEL_DIR_ENV),
            ort_env: env_path(ORT_LIB_ENV),
        }
    }

    fn package(&self, p: &str) -> PathBuf {
        self.root.join(p.trim_start_matches('/'))
    }

    /// The source checkout the binary (or else the working directory) sits in.
    #[must_use]
    pub fn checkout(&self) -> Option<PathBuf> {
        [self.exe_dir.as_deref(), self.cwd.as_deref()]
            .into_iter()
            .flatten()
            .find_map(|start| {
                start
                    .ancestors()
                    .find(|d| d.join("assets/hand").is_dir())
                    .map(Path::to_path_buf)
            })
    }

    /// The directory of the hand networks.
    #[must_use]
    pub fn hand_models(&self) -> Found {
        let holds =
            |d: &Path| d.join(PALM_MODEL_FILE).is_file() && d.join(LANDMARK_MODEL_FILE).is_file();
        if let Some(p) = &self.model_env {
            return Found {
                path: p.clone(),
                origin: Origin::Environment(MODEL_DIR_ENV),
            };
        }
        let mut candidates = Vec::new();
        if let Some(exe) = &self.exe_dir {
            candidates.push((
                exe.join("../share/limbrig/models/hand"),
                Origin::NextToBinary,
            ));
            candidates.push((exe.join("models/hand"), Origin::NextToBinary));
        }
        candidates.push((self.package(PACKAGE_MODEL_DIR), Origin::Package));
        if let Some(root) = self.checkout() {
            candidates.push((root.join("assets/hand"), Origin::Checkout));
        }
        first(candidates, holds, self.package(PACKAGE_MODEL_DIR))
    }

    /// The ONNX Runtime shared library.
    #[must_use]
    pub fn onnx_runtime(&self) -> Found {
        let file = format!("libonnxruntime.so.{ORT_VERSION}");
        if let Some(p) = &self.ort_env {
            return Found {
                path: p.clone(),
                origin: Origin::Environment(ORT_LIB_ENV),
            };
        }
        let mut candidates = Vec::new();
        if let Some(exe) = &self.exe_dir {
            candidates.push((exe.join("../lib/limbrig").join(&file), Origin::NextToBinary));
            candidates.push((exe.join(&file), Origin::NextToBinary));
        }
        let package = self.package(PACKAGE_LIB_DIR).join(&file);
        candidates.push((package.clone(), Origin::Package));
        if let Some(root) = self.checkout() {
            candidates.push((
                root.join(".cache/onnxruntime").join(&file),
                Origin::Checkout,
            ));
        }
        first(candidates, |p| p.is_file(), package)
    }
}

fn first(
    candidates: Vec<(PathBuf, Origin)>,
    holds: impl Fn(&Path) -> bool,
    missing: PathBuf,
) -> Found {
    candidates.into_iter().find(|(p, _)| holds(p)).map_or(
        Found {
            path: missing,
            origin: Origin::Missing,
        },
        |(p, origin)| Found {
            // `<exe>/../share` reads better without the `..`.
            path: p.canonicalize().unwrap_or(p),
            origin,
        },
    )
}

/// The hand networks' directory for this process ([`Search::current`]).
#[must_use]
pub fn hand_models() -> Found {
    Search::current().hand_models()
}

/// The ONNX Runtime library for this process ([`Search::current`]).
#[must_use]
pub fn onnx_runtime() -> Found {
    Search::current().onnx_runtime()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
        std::fs::write(p, b"x").expect("write");
    }

    fn models(dir: &Path) {
        touch(&dir.join(PALM_MODEL_FILE));
        touch(&dir.join(LANDMARK_MODEL_FILE));
    }

    #[test]
    fn next_to_the_binary_then_the_package_then_the_checkout_never_the_build_path() {
        let t = tempfile::tempdir().expect("tempdir");
        let root = t.path().join("root");
        let checkout = t.path().join("src/limbrig");
        let exe_dir = checkout.join("target/release");
        std::fs::create_dir_all(&exe_dir).expect("mkdir");
        let lib = format!("libonnxruntime.so.{ORT_VERSION}");
        let search = Search {
            exe_dir: Some(exe_dir.clone()),
            cwd: None,
            root: root.clone(),
            model_env: None,
            ort_env: None,
        };
        // Nothing anywhere: the package path, marked missing.
        let f = search.hand_models();
        assert_eq!(f.origin, Origin::Missing);
        assert_eq!(f.path, root.join("usr/share/limbrig/models/hand"));
        assert_eq!(
            search.onnx_runtime().path,
            root.join("usr/lib/limbrig").join(&lib)
        );
        // A checkout (found by walking up from target/release).
        models(&checkout.join("assets/hand"));
        touch(&checkout.join(".cache/onnxruntime").join(&lib));
        assert_eq!(search.hand_models().origin, Origin::Checkout);
        assert_eq!(search.onnx_runtime().origin, Origin::Checkout);
        // The package wins over the checkout.
        models(&root.join("usr/share/limbrig/models/hand"));
        touch(&root.join("usr/lib/limbrig").join(&lib));
        assert_eq!(search.hand_models().origin, Origin::Package);
        assert_eq!(search.onnx_runtime().origin, Origin::Package);
        // Next to the binary wins over the package.
        models(&exe_dir.join("../share/limbrig/models/hand"));
        touch(&exe_dir.join(&lib));
        let f = search.hand_models();
        assert_eq!(f.origin, Origin::NextToBinary);
        assert!(
            f.path.ends_with("target/share/limbrig/models/hand"),
            "{f:?}"
        );
        assert_eq!(search.onnx_runtime().origin, Origin::NextToBinary);
        // The environment wins over everything.
        let env = Search {
            model_env: Some(PathBuf::from("/elsewhere/hand")),
            ort_env: Some(PathBuf::from("/elsewhere/libonnxruntime.so")),
            ..search
        };
        assert_eq!(env.hand_models().origin, Origin::Environment(MODEL_DIR_ENV));
        assert_eq!(
            env.onnx_runtime().path,
            PathBuf::from("/elsewhere/libonnxruntime.so")
        );
    }

    #[test]
    fn a_target_dir_outside_the_checkout_finds_it_from_the_working_directory() {
        let t = tempfile::tempdir().expect("tempdir");
        let checkout = t.path().join("limbrig");
        models(&checkout.join("assets/hand"));
        let search = Search {
            exe_dir: Some(t.path().join("elsewhere/target/release")),
            cwd: Some(checkout.join("daemon")),
            root: t.path().join("root"),
            model_env: None,
            ort_env: None,
        };
        assert_eq!(search.checkout(), Some(checkout.clone()));
        assert_eq!(search.hand_models().origin, Origin::Checkout);
    }
}
