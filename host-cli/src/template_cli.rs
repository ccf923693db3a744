//! The `limbrig template` commands, as the binary dispatches them.

use std::path::PathBuf;

use anyhow::Context as _;

use limbrig_template::{Side, TemplateArm};

/// One `limbrig template` command.
#[derive(Debug, Clone)]
pub enum Command {
    /// `template build`.
    Build {
        /// The wheel.
        from: PathBuf,
        /// Which arm.
        side: Side,
        /// Output directory.
        out: PathBuf,
    },
    /// `template info`.
    Info {
        /// Asset path, or the built-in one for `side`.
        asset: Option<PathBuf>,
        /// Side of the built-in asset.
        side: Side,
        /// Print JSON instead of text.
        json: bool,
    },
    /// `template export`.
    Export {
        /// Asset path, or the built-in one for `side`.
        asset: Option<PathBuf>,
        /// Side of the built-in asset.
        side: Side,
        /// `NAME=VALUE` settings.
        modifiers: Vec<String>,
        /// The `.glb` to write.
        out: PathBuf,
    },
}

fn load(asset: Option<PathBuf>, side: Side) -> anyhow::Result<(TemplateArm, PathBuf)> {
    match asset {
        Some(path) => {
            let arm = TemplateArm::load(&path).context("loading the template")?;
            Ok((arm, path))
        }
        None => Ok((
            limbrig_template::builtin(side).context("loading the built-in template")?,
            limbrig_template::builtin_name(side),
        )),
    }
}

/// Run one command, printing its report on stdout.
///
/// # Errors
/// Whatever the command fails with, with context.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Build { from, side, out } => {
            let o = limbrig_template::build_from_wheel(&from, side, &out).with_context(|| {
                format!("building the {} arm from {}", side.name(), from.display())
            })?;
            println!(
                "wrote {} ({} bytes): {} vertices, {} triangles, {} bones, {} modifiers",
                o.path.display(),
                o.bytes,
                o.arm.positions().len(),
                o.arm.triangles().len(),
                o.arm.bones().len(),
                o.arm.modifiers().len()
            );
            println!(
                "shoulder cut {:.0} mm from the shoulder joint, tilted {:+.0} deg; loop of {} vertices; kept vertices >= {:.2} arm-weighted; {} vertices pruned to 4 influences",
                o.report.cut_offset_m * 1000.0,
                o.report.cut_tilt_deg,
                o.report.cut_loop_vertices,
                o.report.min_arm_fraction,
                o.report.pruned_vertices
            );
            Ok(())
        }
        Command::Info { asset, side, json } => {
            let (arm, path) = load(asset, side)?;
            if json {
                println!("{:#}", limbrig_template::info_json(&arm));
            } else {
                print!(
                    "{}",
                    limbrig_template::info_text(&arm, &path.display().to_string())
                );
            }
            Ok(())
        }
        Command::Export {
            asset,
            side,
            modifiers,
            out,
        } => {
            let (arm, _) = load(asset, side)?;
            let bytes = limbrig_template::export_glb_file(&arm, &modifiers, &out)
                .with_context(|| format!("exporting {}", out.display()))?;
            println!("wrote {} ({bytes} bytes)", out.display());
            Ok(())
        }
    }
}
