//! Report inputs from a simulated patient, for the cross-check script and for measuring the
//! report on the simulator's truth before fitted models exist:
//!
//! ```text
//! cargo run --release -p limbrig-report --example sim_fixture -- \
//!     --preset healthy --side right [--size medium] [--seed 1] [--model-offset-mm 0.4] OUT
//! ```
//!
//! writes `OUT/model/` (the simulator's 1.5 mm render mesh of the true surface, moved along its normals by a smooth offset of about
//! `--model-offset-mm`, rigged to the keypoint skeleton), `OUT/scan/` (points sampled on the true
//! surface, 1 mm apart, 0.15 mm noise, six holes) and `OUT/truth/` (the true surface and
//! keypoints). With `--model-offset-mm 0` the model *is* the truth.

use std::path::PathBuf;

use limbrig_report::fixture::{self, ScanLike};
use limbrig_sim::patient::{BodySize, Patient, PatientParams, Preset, Side as SimSide};
use limbrig_template::Side;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut preset = Preset::Healthy;
    let mut side = SimSide::Right;
    let mut size = BodySize::Medium;
    let mut seed = 1u64;
    let mut offset_mm = 0.4f32;
    let mut out = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().ok_or(format!("{a} needs a value"));
        match a.as_str() {
            "--preset" => preset = val()?.parse()?,
            "--side" => side = val()?.parse()?,
            "--size" => size = val()?.parse()?,
            "--seed" => seed = val()?.parse()?,
            "--model-offset-mm" => offset_mm = val()?.parse()?,
            _ if out.is_none() && !a.starts_with('-') => out = Some(PathBuf::from(a)),
            _ => return Err(format!("unknown argument {a}").into()),
        }
    }
    let out = out.ok_or("give an output directory")?;
    let params = PatientParams::preset(preset, size, side);
    let patient = Patient::build(&params)?;
    let tside = match side {
        SimSide::Left => Side::Left,
        SimSide::Right => Side::Right,
    };
    let kp = patient.keypoints.map(Some);
    // A smooth offset (0.5..1.5 x the mean) so the deviations vary over the limb.
    let o = offset_mm * 1e-3;
    let model = fixture::offset_mesh(&patient.render_mesh, |p| {
        o * (1.0 + 0.5 * (p.x * 40.0).sin() * (p.y * 30.0).cos())
    });
    let scan = fixture::scan_like(
        &patient.mesh,
        &ScanLike {
            seed,
            ..ScanLike::default()
        },
    );
    let scan_dir = out.join("scan");
    fixture::write_scan_dir(&scan_dir, &scan, &kp, tside)?;
    fixture::write_model_dir(&out.join("model"), &model, &kp, tside, Some(&scan_dir))?;
    fixture::write_truth_dir(
        &out.join("truth"),
        &patient.mesh,
        &kp,
        &serde_json::json!({
            "preset": preset.name(),
            "size": size.name(),
            "side": tside.name(),
            "seed": seed,
            "sim_measurements": patient.measurements,
            "model_offset_mm": offset_mm,
        }),
    )?;
    println!(
        "{}: model {} vertices, scan {} points, truth {} vertices",
        out.display(),
        model.vertex_count(),
        scan.len(),
        patient.mesh.vertex_count()
    );
    Ok(())
}
