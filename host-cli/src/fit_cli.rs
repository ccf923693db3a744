//! `limbrig fit INPUT... --out DIR`: the whole job over `limbrig_host::pipeline`, with a
//! progress line per stage, a summary at the end, and batches that continue past a failed
//! session.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context as _;
use limbrig_host::pipeline::{self, Event, Input, Options, Outcome, TruthChoice};

/// The arguments of `limbrig fit`.
#[derive(Debug, clap::Args)]
#[command(after_help = "\
Result directory (one per input):
  scan/          the registration (a session input only): scan.ply, registration.json,
                 keypoints.json, scan.png
  model/         model.glb (rigged glTF 2.0, metres), model.stl (millimetres, for CAD),
                 model.ply, keypoints.json, fit.json, model.png
  report/        report.html (open it in a browser), report.json, deviation.ply
  summary.json   written last: Table 1, the worst region, the warnings, the timings

With several inputs, --out is a directory holding one result per input, named after the
input; a failed input is reported and the others go on (exit 1 if any failed).

On the simulated ring the report also compares with the truth that `limbrig demo` writes
beside its session (truth/), when it belongs to the same session.")]
pub struct FitArgs {
    /// Sessions (written by `limbrig capture` or `limbrig demo`) or scan directories (written
    /// by `limbrig register`).
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// The result directory to create (never replaced); with several inputs, the directory to
    /// put one result directory per input in.
    #[arg(long)]
    pub out: PathBuf,
    /// Print summary.json (one per input) on stdout instead of the summary; no progress lines.
    #[arg(long)]
    pub json: bool,
    /// Also write the shaped and posed template before the surface step (model/posed.glb,
    /// model/posed.ply).
    #[arg(long)]
    pub stages: bool,
    /// A template asset to use instead of the built-in one of the session's side.
    #[arg(long)]
    pub template: Option<PathBuf>,
    /// The paper's surface method (weighted shrinkwrap, then subdivision) instead of limbrig's.
    #[arg(long)]
    pub shrinkwrap: bool,
    /// Leave the deviation report out.
    #[arg(long)]
    pub no_report: bool,
    /// Set a keypoint by hand for the registration, NAME=X,Y,Z in metres in the scan frame
    /// (repeatable; sessions only).
    #[arg(long = "keypoint", value_name = "NAME=X,Y,Z")]
    pub keypoints: Vec<String>,
    /// The simulator's truth directory for the report (default: the demo's truth/ beside the
    /// session, when it is this session's).
    #[arg(long, conflicts_with = "no_truth")]
    pub truth: Option<PathBuf>,
    /// Leave the truth out even if one is found.
    #[arg(long)]
    pub no_truth: bool,
}

impl FitArgs {
    /// The pipeline's options.
    ///
    /// # Errors
    /// A malformed `--keypoint`.
    pub fn options(&self) -> anyhow::Result<Options> {
        let overrides = self
            .keypoints
            .iter()
            .map(|k| limbrig_host::register::parse_override(k))
            .collect::<Result<Vec<_>, _>>()?;
        let mut options = Options {
            register: limbrig_register::RegisterOptions {
                overrides,
                ..limbrig_register::RegisterOptions::default()
            },
            template: self.template.clone(),
            stages: self.stages,
            no_report: self.no_report,
            truth: match (&self.truth, self.no_truth) {
                (_, true) => TruthChoice::Off,
                (Some(d), false) => TruthChoice::Dir(d.clone()),
                (None, false) => TruthChoice::Auto,
            },
            ..Options::default()
        };
        if self.shrinkwrap {
            options.fit.method = limbrig_fit::Method::Shrinkwrap;
        }
        Ok(options)
    }
}

/// Run `limbrig fit`.
///
/// # Errors
/// The input's failure (one input), or how many of a batch failed.
pub fn run(args: &FitArgs) -> anyhow::Result<()> {
    let options = args.options()?;
    if let [input] = args.inputs.as_slice() {
        let outcome = run_one(input, &args.out, &options, args.json)?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&outcome)?);
        }
        return Ok(());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the batch directory {}", args.out.display()))?;
    let mut taken = Vec::new();
    let mut results = Vec::new();
    let mut failed = Vec::new();
    for (k, input) in args.inputs.iter().enumerate() {
        let out = pipeline::batch_dir(&args.out, input, &taken);
        taken.push(out.clone());
        if !args.json {
            eprintln!(
                "[{}/{}] {} -> {}",
                k + 1,
                args.inputs.len(),
                input.display(),
                out.display()
            );
        }
        match run_one(input, &out, &options, args.json) {
            Ok(o) => results.push(serde_json::json!({
                "input": input, "result": out, "ok": true, "summary": o,
            })),
            Err(e) => {
                let why = limbrig_daemon::report::chain(&e);
                if !args.json {
                    eprintln!("limbrig: {} failed: {why}", input.display());
                }
                results.push(serde_json::json!({
                    "input": input, "result": out, "ok": false, "error": why,
                }));
                failed.push((input.clone(), why));
            }
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
    } else {
        println!(
            "batch: {} of {} fitted into {}",
            args.inputs.len() - failed.len(),
            args.inputs.len(),
            args.out.display()
        );
        for (input, why) in &failed {
            println!("  failed: {}: {why}", input.display());
        }
    }
    if failed.is_empty() {
        Ok(())
    } else {
        anyhow::bail!(
            "{} of {} inputs failed: {}",
            failed.len(),
            args.inputs.len(),
            failed
                .iter()
                .map(|(i, _)| i.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )
    }
}

/// One input into one result directory, with progress lines (unless `quiet`) and the summary.
///
/// # Errors
/// The pipeline's, with the input named.
pub fn run_one(
    input: &Path,
    out: &Path,
    options: &Options,
    quiet: bool,
) -> anyhow::Result<Outcome> {
    let detected = Input::detect(input)?;
    let mut bar: Option<indicatif::ProgressBar> = None;
    let terminal = std::io::stderr().is_terminal();
    let mut progress = |e: Event| {
        if quiet {
            return;
        }
        match e {
            Event::Start {
                stage,
                index,
                count,
            } => {
                if terminal {
                    let b = indicatif::ProgressBar::new_spinner();
                    b.set_message(format!("[{index}/{count}] {} ...", stage.name()));
                    b.enable_steady_tick(Duration::from_millis(120));
                    bar = Some(b);
                }
            }
            Event::Done { stage, ms, line } => {
                if let Some(b) = bar.take() {
                    b.finish_and_clear();
                }
                eprintln!("{:<8} {:>6.2} s  {line}", stage.name(), ms / 1e3);
            }
        }
    };
    let outcome = pipeline::run(&detected, out, options, &mut progress)
        .with_context(|| format!("fitting {}", input.display()));
    if let Some(b) = bar.take() {
        b.finish_and_clear();
    }
    let outcome = outcome?;
    if !quiet {
        print!("{}", summary_text(&outcome));
    }
    Ok(outcome)
}

/// The summary a person reads at the end.
#[must_use]
pub fn summary_text(o: &Outcome) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(s, "result: {}", o.dir.display());
    let _ = writeln!(
        s,
        "  model:  {} ({})",
        o.model.join("model.glb").display(),
        o.model_files.join(", ")
    );
    if let Some(r) = &o.report {
        let _ = writeln!(
            s,
            "  report: {} (open it in a browser)",
            r.join("report.html").display()
        );
    }
    if let Some(t) = &o.table1_scan {
        let _ = writeln!(
            s,
            "  model vs scan (Table 1): Avg (+avg/-avg) {}; RMS {:.2}, p95 |d| {:.2} mm over {} points",
            t.cell(),
            t.rms_mm,
            t.p95_abs_mm,
            t.points
        );
    }
    if let Some(w) = &o.worst_region_scan {
        let _ = writeln!(
            s,
            "  worst region vs scan: {} (RMS {:.2} mm, mean {:+.2} mm)",
            w.region, w.rms_mm, w.mean_mm
        );
    }
    if let Some(t) = &o.table1_truth {
        let _ = writeln!(
            s,
            "  model vs the simulator's truth: Avg (+avg/-avg) {}; RMS {:.2} mm",
            t.cell(),
            t.rms_mm
        );
    }
    if let Some(w) = &o.worst_region_truth {
        let _ = writeln!(
            s,
            "  worst region vs truth: {} (RMS {:.2} mm)",
            w.region, w.rms_mm
        );
    }
    let total: f64 = o.timings_ms.iter().map(|(_, ms)| ms).sum();
    let _ = writeln!(
        s,
        "  time: {} = {:.2} s",
        o.timings_ms
            .iter()
            .map(|(n, ms)| format!("{n} {:.2}", ms / 1e3))
            .collect::<Vec<_>>()
            .join(" + "),
        total / 1e3
    );
    for w in &o.warnings {
        let _ = writeln!(s, "  warning: {w}");
    }
    s
}
