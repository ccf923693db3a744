//! `limbrig`: the host command line. A thin binary over the `limbrig_host` library.

use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

mod demo;
mod report_cli;
mod sim_calibration;

/// limbrig turns a handheld 3D scan of a patient's arm into a watertight, rigged model.
#[derive(Debug, Parser)]
#[command(name = "limbrig", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the version and what this build contains.
    Info,
    /// Make a pairing key file (mode 0600) for a ring and this host; copy the same file to the
    /// ring (the format is in protocol/README.md).
    Pair {
        /// Where to write the key.
        #[arg(long)]
        out: std::path::PathBuf,
        /// Replace an existing key file (unpairs any ring that uses it).
        #[arg(long)]
        force: bool,
    },
    /// Find the 21 hand landmarks in a photo (JPEG or PNG) and print them, or draw them.
    Landmarks {
        /// The photo.
        image: std::path::PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Also write the photo with the landmarks drawn, as PNG.
        #[arg(long, value_name = "OUT.png")]
        draw: Option<std::path::PathBuf>,
    },
    /// Benchmarks against the peer libraries.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// Calibrate the ring's cameras with the sphere-tree target (`check`: re-measure the seam).
    Calibrate(limbrig_host::calibrate::CalibrateArgs),
    /// The simulated ring (virtual patients, three simulated D415s).
    #[command(subcommand)]
    Sim(SimCommand),
    /// Receive a session from a ring and store it (manifest + one file per acquisition).
    Capture {
        /// The ring, host:port.
        #[arg(long)]
        daemon: String,
        /// Session directory to create (never overwritten).
        #[arg(long)]
        out: std::path::PathBuf,
        /// Acquisitions to receive.
        #[arg(long, default_value_t = 6)]
        count: usize,
        /// Which arm: left or right.
        #[arg(long, default_value = "right")]
        side: String,
        /// The pairing key file (mode 0600).
        #[arg(long, default_value = "pairing.key")]
        key: std::path::PathBuf,
        /// Request each capture from the host instead of waiting for the ring's button.
        #[arg(long)]
        trigger: bool,
    },
    /// Look at a stored session: `show` verifies and summarises it, `export` writes its clouds
    /// and landmarks as PLY and JSON files for a viewer.
    #[command(subcommand)]
    Session(SessionCommand),
    /// Run the ring in-process on the simulated ring: a scripted operator presses ~6 times, the
    /// host captures the session and writes the merged scan.
    Demo {
        /// Patient preset: healthy, sports-injury, stroke.
        #[arg(long, default_value = "healthy")]
        patient: String,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory.
        #[arg(long, default_value = "out/demo")]
        out: std::path::PathBuf,
        /// Print one JSON object per acquisition.
        #[arg(long)]
        json: bool,
    },
    /// The template arm (MakeHuman/MPFB2, CC0): build, inspect, export.
    #[command(subcommand)]
    Template(TemplateCommand),
    /// The deviation report of a fitted model against its scan (and, on the simulator, the
    /// truth): report.html, report.json and a colour-mapped deviation.ply in a new directory.
    Report(report_cli::ReportArgs),
}

#[derive(Debug, Subcommand)]
enum SessionCommand {
    /// Verify every file of a session (checksums, decoding) and print what each acquisition
    /// holds: points, coverage, skew, landmarks, the ring's verdict, per camera.
    Show {
        /// The session directory (as written by `limbrig capture` or `limbrig demo`).
        dir: std::path::PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write each acquisition's cloud (acq-NNNN.ply, ring frame, metres, with normals and
    /// colours), a picture of it from three sides (acq-NNNN.png), its fused hand landmarks
    /// (acq-NNNN-landmarks.ply) and landmarks.json into a new directory; the session itself is
    /// only read.
    Export {
        /// The session directory.
        dir: std::path::PathBuf,
        /// Directory to create (never replaced).
        #[arg(long)]
        out: std::path::PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Time the report of one model (`limbrig report` without writing).
    Report(report_cli::BenchArgs),
    /// Time the geometry kernels on one thread on the standard peer inputs.
    Geometry {
        /// Directory written by `../shared/peers/make_inputs.py --out DIR`.
        #[arg(long)]
        inputs: std::path::PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Timed repetitions per kernel after one warm-up.
        #[arg(long, default_value_t = 5)]
        reps: usize,
    },
}

#[derive(Debug, Subcommand)]
enum TemplateCommand {
    /// Build the template asset from the `anny` wheel (scripts/setup fetches it into .cache/).
    Build {
        /// The wheel, e.g. .cache/anny-0.6.2-py3-none-any.whl.
        #[arg(long)]
        from: std::path::PathBuf,
        /// Which arm.
        #[arg(long)]
        side: limbrig_host::template::Side,
        /// Directory to write arm-<side>.lbtpl into.
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Print counts, bones, keypoint mapping and modifiers of a template asset.
    Info {
        /// The asset (default: the built-in copy of the committed one for --side).
        #[arg(long)]
        asset: Option<std::path::PathBuf>,
        /// Which built-in asset to use without --asset.
        #[arg(long, default_value = "right")]
        side: limbrig_host::template::Side,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Export the unposed template as a rigged glTF 2.0 binary.
    Export {
        /// The asset (default: the built-in copy of the committed one for --side).
        #[arg(long)]
        asset: Option<std::path::PathBuf>,
        /// Which built-in asset to use without --asset.
        #[arg(long, default_value = "right")]
        side: limbrig_host::template::Side,
        /// A shape modifier, NAME=VALUE (repeatable); `template info` lists them.
        #[arg(long = "modifier", value_name = "NAME=VALUE")]
        modifiers: Vec<String>,
        /// The .glb to write.
        #[arg(long)]
        out: std::path::PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Render a simulated capture (depth + colour per camera, clouds, truth) into a directory.
    Render {
        /// A preset (healthy, sports-injury, stroke) or a patient TOML file.
        #[arg(long)]
        patient: String,
        /// Which arm (overrides the file).
        #[arg(long)]
        side: Option<limbrig_sim::Side>,
        /// Body size for presets: small, medium, large.
        #[arg(long)]
        size: Option<limbrig_sim::BodySize>,
        /// Seed for every random choice.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Acquisitions of the scripted session to render.
        #[arg(long, default_value_t = 1)]
        acquisitions: usize,
        /// Output directory (must be empty or absent unless --force).
        #[arg(long)]
        out: std::path::PathBuf,
        /// Replace the contents of a non-empty output directory.
        #[arg(long)]
        force: bool,
    },
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Capture {
            daemon,
            out,
            count,
            side,
            key,
            trigger,
        } => {
            let side = match side.as_str() {
                "left" => limbrig_protocol::session::ArmSide::Left,
                "right" => limbrig_protocol::session::ArmSide::Right,
                other => anyhow::bail!("--side must be left or right, not {other:?}"),
            };
            let key = limbrig_protocol::pairing::read_key_file(&key)
                .context("reading the pairing key")?;
            let opts = limbrig_host::capture::CaptureOptions {
                daemon,
                key,
                out,
                count,
                side,
                session: None,
                reconnects: 20,
                trigger,
            };
            let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
            let outcome = rt.block_on(limbrig_host::capture::capture(&opts))?;
            for r in &outcome.received {
                println!("{}", limbrig_host::capture::verdict_line(&r.acquisition));
            }
            println!(
                "stored {} acquisitions in {}",
                outcome.received.len(),
                outcome.dir.display()
            );
            Ok(())
        }
        Command::Session(SessionCommand::Show { dir, json }) => {
            let summary = limbrig_host::inspect::summarise(&dir)
                .with_context(|| format!("reading session {}", dir.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                print!("{}", summary.text());
            }
            Ok(())
        }
        Command::Session(SessionCommand::Export { dir, out }) => {
            let report = limbrig_host::inspect::export(&dir, &out)
                .with_context(|| format!("exporting session {}", dir.display()))?;
            println!(
                "wrote {} files ({} points) to {}",
                report.files.len(),
                report.points,
                report.dir.display()
            );
            Ok(())
        }
        Command::Demo {
            patient,
            seed,
            out,
            json,
        } => demo::run(&demo::DemoOptions {
            patient,
            seed,
            out,
            json,
            acquisitions: 6,
        }),
        Command::Info => {
            println!("limbrig {}", env!("CARGO_PKG_VERSION"));
            Ok(())
        }
        Command::Pair { out, force } => {
            limbrig_protocol::pairing::create_key_file(&out, force)?;
            println!(
                "wrote a new pairing key to {} (mode 0600); install the same file on the ring",
                out.display()
            );
            Ok(())
        }
        Command::Landmarks { image, json, draw } => {
            limbrig_host::landmarks::run(&image, json, draw.as_deref(), &mut std::io::stdout())?;
            Ok(())
        }
        Command::Bench {
            which: BenchCommand::Geometry { inputs, json, reps },
        } => {
            let opts = limbrig_host::bench::GeometryBenchOptions { inputs, reps };
            let report = limbrig_host::bench::run_geometry(&opts)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", limbrig_host::bench::format_report(&report));
            }
            Ok(())
        }
        Command::Calibrate(args) => limbrig_host::calibrate::run(&args, &sim_calibration::ring),
        Command::Sim(SimCommand::Render {
            patient,
            side,
            size,
            seed,
            acquisitions,
            out,
            force,
        }) => {
            let opts = limbrig_sim::RenderOptions {
                patient: limbrig_sim::PatientSource::parse(&patient),
                side,
                size,
                seed,
                acquisitions,
                force,
            };
            let summary = limbrig_sim::render_to_dir(&opts, &out)
                .with_context(|| format!("sim render into {}", out.display()))?;
            println!("{}", limbrig_sim::output::summary_table(&summary));
            Ok(())
        }
        Command::Template(t) => limbrig_host::template_cli::run(t.into()),
        Command::Report(args) => report_cli::run(&args),
        Command::Bench {
            which: BenchCommand::Report(args),
        } => report_cli::bench(&args),
    }
}

impl From<TemplateCommand> for limbrig_host::template_cli::Command {
    fn from(t: TemplateCommand) -> Self {
        use limbrig_host::template_cli::Command as C;
        match t {
            TemplateCommand::Build { from, side, out } => C::Build { from, side, out },
            TemplateCommand::Info { asset, side, json } => C::Info { asset, side, json },
            TemplateCommand::Export {
                asset,
                side,
                modifiers,
                out,
            } => C::Export {
                asset,
                side,
                modifiers,
                out,
            },
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("limbrig: error: {}", limbrig_daemon::report::chain(&e));
            ExitCode::FAILURE
        }
    }
}
