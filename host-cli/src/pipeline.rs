//! The whole job in one call: a stored session (or a scan directory) in, a result directory
//! out, with the registration, the fitted model and its deviation report:
//!
//! ```text
//! RESULT/
//!   scan/         limbrig register's scan directory (only when the input is a session)
//!   model/        limbrig fit's model directory (model.glb, model.stl, model.ply, fit.json, ...)
//!   report/       limbrig report's directory (report.html, report.json, deviation.ply)
//!   summary.json  what was done, the Table 1 figures, the worst region, the warnings
//! ```
//!
//! Each stage writes its own directory atomically (built beside it and renamed into place), so a
//! stage's directory is whole or absent. `summary.json` is written last: a result directory
//! without it was interrupted or failed at the stage whose directory is missing. The result
//! directory itself is never replaced; the input is only read.
//!
//! On the simulated ring a `truth/` directory written by `limbrig demo` beside the session is
//! used by the report when its session id is the session's own, so the report also says how close
//! the model is to the patient.

use std::path::{Path, PathBuf};
use std::time::Instant;

use limbrig_register::RegisterOptions;

use crate::register::RegisterCmdError;

/// Format of `summary.json`.
pub const SUMMARY_FORMAT: &str = "limbrig-result/1";

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The input is neither a session nor a scan directory.
    #[error(
        "{0} is neither a session (no manifest.json) nor a scan directory (no scan.ply and \
         keypoints.json): give a directory written by `limbrig capture`/`limbrig demo` or by \
         `limbrig register`"
    )]
    NotAnInput(PathBuf),
    /// The result directory exists.
    #[error("{0} exists; a result is never overwritten: choose a new --out")]
    Exists(PathBuf),
    /// The result directory has no usable name.
    #[error("{0} names no directory; give --out a new directory's path")]
    BadName(PathBuf),
    /// The result directory would lie inside the input.
    #[error("{0} lies inside the input {1}; the input is only read: choose --out elsewhere")]
    InsideInput(PathBuf, PathBuf),
    /// A file operation failed.
    #[error("{path}: {action}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// Registration failed.
    #[error("registration: {0}")]
    Register(#[from] RegisterCmdError),
    /// The fit failed (reading the scan, the template, the fit, writing the model).
    #[error("the fit: {0}")]
    Fit(#[from] limbrig_fit::RunError),
    /// The report failed.
    #[error("the report: {0}")]
    Report(#[from] limbrig_report::ReportError),
}

fn io<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> PipelineError + 'a {
    move |source| PipelineError::Io {
        path: path.to_owned(),
        action,
        source,
    }
}

/// What the pipeline starts from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Input {
    /// A stored session (`manifest.json`): registered first.
    Session(PathBuf),
    /// A scan directory (`limbrig register`'s output): fitted directly.
    Scan(PathBuf),
}

impl Input {
    /// Tell a session from a scan directory by their files.
    ///
    /// # Errors
    /// [`PipelineError::NotAnInput`].
    pub fn detect(path: &Path) -> Result<Self, PipelineError> {
        if path.join("manifest.json").is_file() {
            Ok(Self::Session(path.to_owned()))
        } else if path.join("scan.ply").is_file() && path.join("keypoints.json").is_file() {
            Ok(Self::Scan(path.to_owned()))
        } else {
            Err(PipelineError::NotAnInput(path.to_owned()))
        }
    }

    /// Its directory.
    #[must_use]
    pub fn path(&self) -> &Path {
        match self {
            Self::Session(p) | Self::Scan(p) => p,
        }
    }
}

/// Where the truth for the report comes from.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum TruthChoice {
    /// A `truth/` beside the session whose session id matches (the demo's), if any.
    #[default]
    Auto,
    /// This directory.
    Dir(PathBuf),
    /// None.
    Off,
}

/// Options of [`run`].
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// The registration's options (keypoint overrides).
    pub register: RegisterOptions,
    /// The fit's settings.
    pub fit: limbrig_fit::FitSettings,
    /// A template asset instead of the built-in one of the session's side.
    pub template: Option<PathBuf>,
    /// Also write the shaped and posed template (posed.glb, posed.ply).
    pub stages: bool,
    /// Leave the report out.
    pub no_report: bool,
    /// The truth for the report.
    pub truth: TruthChoice,
    /// The report's options.
    pub report: limbrig_report::ReportOptions,
}

/// A stage of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Registration and keypoints.
    Register,
    /// Shape, pose, surface, rig, export.
    Fit,
    /// The deviation report.
    Report,
}

impl Stage {
    /// Its name.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Register => "register",
            Self::Fit => "fit",
            Self::Report => "report",
        }
    }
}

/// What the pipeline tells its caller as it goes.
#[derive(Debug, Clone)]
pub enum Event {
    /// A stage starts (`index` of `count`, from 1).
    Start {
        /// The stage.
        stage: Stage,
        /// Its number.
        index: usize,
        /// How many stages run.
        count: usize,
    },
    /// A stage finished.
    Done {
        /// The stage.
        stage: Stage,
        /// Wall time, ms.
        ms: f64,
        /// One line on what it did.
        line: String,
    },
}

/// Table 1's figures (model as reference, the tester's signed deviations), mm.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Table1 {
    /// Points compared.
    pub points: usize,
    /// Signed mean ("Avg").
    pub mean_mm: f64,
    /// Mean of the positive deviations.
    pub mean_positive_mm: f64,
    /// Mean of the negative deviations.
    pub mean_negative_mm: f64,
    /// Standard deviation.
    pub std_mm: f64,
    /// Mean of |d|.
    pub mean_abs_mm: f64,
    /// RMS.
    pub rms_mm: f64,
    /// 95th percentile of |d|.
    pub p95_abs_mm: f64,
}

impl Table1 {
    fn of(s: &limbrig_report::stats::Stats) -> Self {
        Self {
            points: s.count,
            mean_mm: s.mean_mm,
            mean_positive_mm: s.mean_positive_mm,
            mean_negative_mm: s.mean_negative_mm,
            std_mm: s.std_mm,
            mean_abs_mm: s.mean_abs_mm,
            rms_mm: s.rms_mm,
            p95_abs_mm: s.p95_abs_mm,
        }
    }

    /// The paper's cell: `Avg (+avg/-avg), Std`.
    #[must_use]
    pub fn cell(&self) -> String {
        format!(
            "{:+.2} ({:+.2}/{:+.2}), std {:.2} mm",
            self.mean_mm, self.mean_positive_mm, self.mean_negative_mm, self.std_mm
        )
    }
}

/// The worst region of a comparison (by RMS), with its RMS in mm.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Worst {
    /// Region name.
    pub region: String,
    /// Its RMS, mm.
    pub rms_mm: f64,
    /// Its signed mean, mm.
    pub mean_mm: f64,
}

/// What [`run`] produced (also written as `summary.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Outcome {
    /// `summary.json`'s format.
    pub format: &'static str,
    /// The input.
    pub input: String,
    /// The result directory.
    pub dir: PathBuf,
    /// The scan directory used (inside the result for a session, else the input).
    pub scan: PathBuf,
    /// The model directory.
    pub model: PathBuf,
    /// The model's files.
    pub model_files: Vec<String>,
    /// The report directory, unless left out.
    pub report: Option<PathBuf>,
    /// The truth directory the report compared with, if any.
    pub truth: Option<PathBuf>,
    /// Model against the scan, Table 1 (the whole model).
    pub table1_scan: Option<Table1>,
    /// Model against the truth, Table 1 (the simulator only).
    pub table1_truth: Option<Table1>,
    /// The region of the model furthest from the scan.
    pub worst_region_scan: Option<Worst>,
    /// The region of the model furthest from the truth.
    pub worst_region_truth: Option<Worst>,
    /// Warnings a person should read: acquisitions left out, hands that moved, keypoints that
    /// came from the template, the scan's own notes.
    pub warnings: Vec<String>,
    /// Wall time per stage, ms.
    pub timings_ms: Vec<(String, f64)>,
}

/// The result directory of `input` under a batch directory: its own name, made unique.
#[must_use]
pub fn batch_dir(batch: &Path, input: &Path, taken: &[PathBuf]) -> PathBuf {
    let base = input
        .file_name()
        .map_or_else(|| "result".to_owned(), |n| n.to_string_lossy().into_owned());
    let mut candidate = batch.join(&base);
    let mut k = 2;
    while taken.contains(&candidate) {
        candidate = batch.join(format!("{base}-{k}"));
        k += 1;
    }
    candidate
}

/// Run the whole job: register (a session), fit, report; see the module docs for the layout.
///
/// # Errors
/// [`PipelineError`]; the stages that finished keep their directories (a result directory in
/// which nothing finished is removed).
pub fn run(
    input: &Input,
    out: &Path,
    options: &Options,
    progress: &mut dyn FnMut(Event),
) -> Result<Outcome, PipelineError> {
    if out.file_name().is_none() {
        return Err(PipelineError::BadName(out.to_owned()));
    }
    if std::fs::symlink_metadata(out).is_ok() {
        return Err(PipelineError::Exists(out.to_owned()));
    }
    refuse_inside(input.path(), out)?;
    std::fs::create_dir(out).map_err(io(out, "creating the result directory"))?;
    let outcome = stages(input, out, options, progress);
    if outcome.is_err() {
        // Nothing finished: leave nothing behind (fails, as it should, on a non-empty one).
        let _ = std::fs::remove_dir(out);
    }
    outcome
}

fn stages(
    input: &Input,
    out: &Path,
    options: &Options,
    progress: &mut dyn FnMut(Event),
) -> Result<Outcome, PipelineError> {
    let count = match input {
        Input::Session(_) => 2,
        Input::Scan(_) => 1,
    } + usize::from(!options.no_report);
    let mut index = 0;
    let mut start = |stage: Stage, progress: &mut dyn FnMut(Event)| {
        index += 1;
        progress(Event::Start {
            stage,
            index,
            count,
        });
        Instant::now()
    };
    let mut warnings = Vec::new();
    let mut timings_ms = Vec::new();
    let scan_dir = match input {
        Input::Session(session) => {
            let t = start(Stage::Register, progress);
            let scan = out.join("scan");
            let (reg, _) = crate::register::register_session(session, &scan, &options.register)?;
            let ms = elapsed_ms(t);
            warnings.extend(reg.warnings.iter().cloned());
            let found = reg
                .keypoints
                .0
                .iter()
                .filter(|k| k.position.is_some())
                .count();
            progress(Event::Done {
                stage: Stage::Register,
                ms,
                line: format!(
                    "{} acquisitions registered, {} points, {found} of 23 keypoints",
                    reg.acquisitions.len(),
                    reg.scan.len()
                ),
            });
            timings_ms.push(("register".to_owned(), ms));
            scan
        }
        Input::Scan(dir) => {
            // The registration's own warnings (registration.json; the fit reads the rest).
            let registration: Option<serde_json::Value> =
                std::fs::read(dir.join("registration.json"))
                    .ok()
                    .and_then(|b| serde_json::from_slice(&b).ok());
            if let Some(w) = registration
                .as_ref()
                .and_then(|r| r.get("warnings"))
                .and_then(|w| w.as_array())
            {
                warnings.extend(w.iter().filter_map(|x| x.as_str().map(str::to_owned)));
            }
            dir.clone()
        }
    };
    let t = start(Stage::Fit, progress);
    let model_dir = out.join("model");
    let scan_label = match input {
        // Relative to the model directory, so the result directory can be moved.
        Input::Session(_) => "../scan".to_owned(),
        Input::Scan(dir) => std::path::absolute(dir)
            .unwrap_or_else(|_| dir.clone())
            .display()
            .to_string(),
    };
    let FitStage {
        written,
        warnings: fit_warnings,
        ..
    } = fit_stage(&scan_dir, &model_dir, &scan_label, options)?;
    let ms = elapsed_ms(t);
    warnings.extend(fit_warnings);
    progress(Event::Done {
        stage: Stage::Fit,
        ms,
        line: format!(
            "{} vertices, {} triangles, watertight; {}",
            written.checks.vertices,
            written.checks.triangles,
            written.files.join(", ")
        ),
    });
    timings_ms.push(("fit".to_owned(), ms));
    let truth = match (&options.truth, input) {
        (TruthChoice::Off, _) => None,
        (TruthChoice::Dir(d), _) => Some(d.clone()),
        (TruthChoice::Auto, Input::Session(s)) => truth_beside(s),
        (TruthChoice::Auto, Input::Scan(s)) => truth_beside_scan(s),
    };
    let mut outcome = Outcome {
        format: SUMMARY_FORMAT,
        input: input.path().display().to_string(),
        dir: out.to_owned(),
        scan: scan_dir.clone(),
        model: model_dir.clone(),
        model_files: written.files.clone(),
        report: None,
        truth: None,
        table1_scan: None,
        table1_truth: None,
        worst_region_scan: None,
        worst_region_truth: None,
        warnings,
        timings_ms,
    };
    if !options.no_report {
        let t = start(Stage::Report, progress);
        let report_dir = out.join("report");
        let paths = limbrig_report::ReportPaths {
            model: model_dir.clone(),
            scan: Some(scan_dir.clone()),
            truth: truth.clone(),
            no_scan: false,
            no_truth: truth.is_none(),
        };
        let report = limbrig_report::run(&paths, &report_dir, &options.report)?;
        let ms = elapsed_ms(t);
        let j = &report.json;
        outcome.table1_scan = j.deviation.as_ref().map(|c| Table1::of(&c.whole));
        outcome.worst_region_scan = j.deviation.as_ref().and_then(worst);
        if let Some(tr) = &j.truth {
            outcome.table1_truth = Some(Table1::of(&tr.deviation.whole));
            outcome.worst_region_truth = worst(&tr.deviation);
            outcome.truth = truth;
        }
        progress(Event::Done {
            stage: Stage::Report,
            ms,
            line: outcome.table1_scan.as_ref().map_or_else(
                || "no scan points to compare".to_owned(),
                |t| format!("model vs scan {}", t.cell()),
            ),
        });
        outcome.timings_ms.push(("report".to_owned(), ms));
        outcome.report = Some(report_dir);
    }
    let text = serde_json::to_string_pretty(&outcome).unwrap_or_default() + "\n";
    let path = out.join("summary.json");
    limbrig_geometry::fsio::write_atomic(&path, text.as_bytes()).map_err(io(&path, "writing"))?;
    Ok(outcome)
}

/// Fit the scan directory `scan_dir` into the new model directory `model_dir`; `scan_label`
/// is what fit.json records as the scan. Returns what was written and the names of the keypoints
/// the fit took from the template.
///
/// # Errors
/// [`PipelineError`].
pub fn fit_stage(
    scan_dir: &Path,
    model_dir: &Path,
    scan_label: &str,
    options: &Options,
) -> Result<FitStage, PipelineError> {
    let run = limbrig_fit::fit_scan_dir_as(
        scan_dir,
        scan_label,
        model_dir,
        options.stages,
        options.template.as_deref(),
        &options.fit,
    )?;
    let mut warnings = Vec::new();
    if !run.from_template.is_empty() {
        warnings.push(format!(
            "{} keypoint(s) not measured, posed from the template: {}",
            run.from_template.len(),
            run.from_template.join(", ")
        ));
    }
    // The fit's own (a folded surface repaired from the posed template, a hand turned by the
    // scan's search): the model passed its checks, but that region follows the template.
    warnings.extend(run.warnings.iter().cloned());
    Ok(FitStage {
        written: run.written,
        from_template: run.from_template,
        warnings,
    })
}

/// What the fit stage wrote and what it warns of.
#[derive(Debug)]
pub struct FitStage {
    /// The model directory's files and checks.
    pub written: limbrig_fit::model_dir::Written,
    /// Keypoints posed from the template (not measured, not found on the scan).
    pub from_template: Vec<String>,
    /// Warnings for the summary: keypoints from the template, the fit's repairs.
    pub warnings: Vec<String>,
}

fn worst(c: &limbrig_report::Comparison) -> Option<Worst> {
    c.regions
        .iter()
        .filter(|r| r.stats.count > 0 && r.stats.rms_mm.is_finite())
        .max_by(|a, b| a.stats.rms_mm.total_cmp(&b.stats.rms_mm))
        .map(|r| Worst {
            region: r.region.to_owned(),
            rms_mm: r.stats.rms_mm,
            mean_mm: r.stats.mean_mm,
        })
}

fn elapsed_ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Refuse an output inside the input (the input is only read).
fn refuse_inside(input: &Path, out: &Path) -> Result<(), PipelineError> {
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if let (Ok(i), Ok(p)) = (input.canonicalize(), parent.canonicalize())
        && p.starts_with(&i)
    {
        return Err(PipelineError::InsideInput(out.to_owned(), input.to_owned()));
    }
    Ok(())
}

/// The demo's `truth/` beside a session, when it is this session's (its `session` field).
#[must_use]
pub fn truth_beside(session: &Path) -> Option<PathBuf> {
    truth_of(session, "manifest.json")
}

/// The demo's `truth/` beside a scan directory, when its session is the scan's.
fn truth_beside_scan(scan: &Path) -> Option<PathBuf> {
    truth_of(scan, "registration.json")
}

/// `dir/../truth` when its `truth.json` names the session that `dir/record`'s `session` does.
fn truth_of(dir: &Path, record: &str) -> Option<PathBuf> {
    let json = |p: PathBuf| -> Option<serde_json::Value> {
        serde_json::from_slice(&std::fs::read(p).ok()?).ok()
    };
    let truth_dir = dir.parent()?.join("truth");
    let truth = json(truth_dir.join("truth.json"))?;
    let ours = json(dir.join(record))?;
    (truth.get("session")?.as_str()? == ours.get("session")?.as_str()?).then_some(truth_dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detects_sessions_and_scans_and_refuses_others() {
        let d = tempfile::tempdir().expect("tmp");
        let s = d.path().join("s");
        std::fs::create_dir(&s).expect("mkdir");
        assert!(matches!(
            Input::detect(&s),
            Err(PipelineError::NotAnInput(_))
        ));
        std::fs::write(s.join("manifest.json"), "{}").expect("write");
        assert_eq!(
            Input::detect(&s).expect("session"),
            Input::Session(s.clone())
        );
        let c = d.path().join("c");
        std::fs::create_dir(&c).expect("mkdir");
        std::fs::write(c.join("scan.ply"), "").expect("write");
        assert!(Input::detect(&c).is_err(), "a scan needs its keypoints too");
        std::fs::write(c.join("keypoints.json"), "").expect("write");
        assert_eq!(Input::detect(&c).expect("scan"), Input::Scan(c.clone()));
    }

    #[test]
    fn batch_names_are_unique() {
        let b = Path::new("/r");
        let mut taken = Vec::new();
        for input in ["/a/p01", "/b/p01", "/c/p02", "/d/p01"] {
            let d = batch_dir(b, Path::new(input), &taken);
            taken.push(d);
        }
        let names: Vec<String> = taken.iter().map(|p| p.display().to_string()).collect();
        assert_eq!(names, ["/r/p01", "/r/p01-2", "/r/p02", "/r/p01-3"]);
    }

    #[test]
    fn refuses_existing_and_nested_outputs_before_writing() {
        let d = tempfile::tempdir().expect("tmp");
        let s = d.path().join("s");
        std::fs::create_dir(&s).expect("mkdir");
        std::fs::write(s.join("manifest.json"), "{}").expect("write");
        let input = Input::detect(&s).expect("session");
        let mut events = |_e: Event| {};
        let inside = s.join("result");
        assert!(matches!(
            run(&input, &inside, &Options::default(), &mut events),
            Err(PipelineError::InsideInput(..))
        ));
        assert!(!inside.exists());
        let taken = d.path().join("taken");
        std::fs::create_dir(&taken).expect("mkdir");
        assert!(matches!(
            run(&input, &taken, &Options::default(), &mut events),
            Err(PipelineError::Exists(_))
        ));
        // A session that does not read: the error names the manifest, the result keeps nothing
        // but its (empty) directory.
        let out = d.path().join("out");
        let e = run(&input, &out, &Options::default(), &mut events).expect_err("bad manifest");
        assert!(e.to_string().contains("manifest"), "{e}");
        assert!(!out.exists(), "nothing finished, so nothing is left");
    }
}
