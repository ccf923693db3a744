//! `limbrig report` and `limbrig bench report`: thin wrappers over `limbrig_report`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

/// `limbrig report MODEL_DIR [--scan SCAN_DIR] [--truth TRUTH_DIR] --out DIR [--json]`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The model directory (`limbrig fit`'s output: model.glb, keypoints.json, fit.json).
    pub model: PathBuf,
    /// The scan directory (default: the one fit.json names).
    #[arg(long)]
    pub scan: Option<PathBuf>,
    /// Leave the scan out: measurements (and the truth comparison) only.
    #[arg(long, conflicts_with = "scan")]
    pub no_scan: bool,
    /// The simulator's truth directory (default: a `truth/` beside the model or the scan).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Leave the truth out even if one is found.
    #[arg(long, conflicts_with = "truth")]
    pub no_truth: bool,
    /// Directory to create for report.html, report.json and deviation.ply (never replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Print report.json on stdout instead of a summary.
    #[arg(long)]
    pub json: bool,
    /// Half-range of the colour map, mm.
    #[arg(long, default_value_t = limbrig_report::DEFAULT_COLOUR_RANGE_MM)]
    pub range_mm: f64,
}

fn paths(
    model: &Path,
    scan: Option<&PathBuf>,
    no_scan: bool,
    truth: Option<&PathBuf>,
    no_truth: bool,
) -> limbrig_report::ReportPaths {
    limbrig_report::ReportPaths {
        model: model.to_owned(),
        scan: scan.cloned(),
        truth: truth.cloned(),
        no_scan,
        no_truth,
    }
}

/// Run `limbrig report`.
pub fn run(a: &ReportArgs) -> anyhow::Result<()> {
    let options = limbrig_report::ReportOptions {
        colour_range_mm: a.range_mm,
    };
    let report = limbrig_report::run(
        &paths(
            &a.model,
            a.scan.as_ref(),
            a.no_scan,
            a.truth.as_ref(),
            a.no_truth,
        ),
        &a.out,
        &options,
    )
    .with_context(|| format!("reporting on {}", a.model.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report.json)?);
    } else {
        print!("{}", report.summary_text());
        println!(
            "wrote report.html, report.json, deviation.ply to {}",
            a.out.display()
        );
    }
    Ok(())
}

/// `limbrig bench report`: time the report of one model (reading the inputs, and making the
/// report in memory), over repetitions.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// The model directory.
    pub model: PathBuf,
    /// The scan directory (default: the one fit.json names).
    #[arg(long)]
    pub scan: Option<PathBuf>,
    /// The truth directory (default: found beside the model or scan, if any).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Leave the truth out even if one is found.
    #[arg(long, conflicts_with = "truth")]
    pub no_truth: bool,
    /// Repetitions.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
}

/// Run `limbrig bench report`.
pub fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    let p = paths(
        &a.model,
        a.scan.as_ref(),
        false,
        a.truth.as_ref(),
        a.no_truth,
    );
    let options = limbrig_report::ReportOptions::default();
    let (mut read, mut build) = (Vec::new(), Vec::new());
    // Each step's wall time (report.json's timings_ms; the steps overlap).
    let mut steps: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for _ in 0..a.reps.max(1) {
        let t = Instant::now();
        let inputs = limbrig_report::read_inputs(&p)
            .with_context(|| format!("reading {}", a.model.display()))?;
        read.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let r = limbrig_report::build(&inputs, &options)?;
        build.push(t.elapsed().as_secs_f64());
        for (k, v) in &r.json.timings_ms {
            if let Some(v) = v.as_f64() {
                steps.entry(k.clone()).or_default().push(v / 1e3);
            }
        }
        std::hint::black_box(r);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2] * 1e3
    };
    let (r, b) = (med(&mut read), med(&mut build));
    println!(
        "report of {}: read inputs {r:.0} ms, make report {b:.0} ms, together {:.0} ms (median of {} on {} threads)",
        a.model.display(),
        r + b,
        a.reps.max(1),
        rayon_threads()
    );
    let steps: Vec<String> = steps
        .into_iter()
        .filter(|(k, _)| k != "total")
        .map(|(k, mut v)| format!("{k} {:.0}", med(&mut v)))
        .collect();
    println!("  steps, ms (median; they overlap): {}", steps.join(", "));
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}
