//! `limbrig`: the host command line. A thin binary over the `limbrig_host` library.

use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

mod demo;
mod fit_cli;
mod report_cli;
mod sim_calibration;

/// limbrig turns a handheld 3D scan of a patient's arm into a watertight, rigged model.
///
/// Exit codes: 0 done; 1 an error (the message says what and how to fix it); 2 a bad command
/// line; 3 `calibrate check` measured the seam and advises recalibrating.
#[derive(Debug, Parser)]
#[command(name = "limbrig", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the version and what this build contains: features, the ONNX Runtime and hand
    /// models it finds (and their SHA-256), the built-in template arms' hashes.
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
    ///
    /// Without --trigger it waits for the operator to press the ring's button (saying how many
    /// presses remain); the simulated ring has no button, so use --trigger there. An interrupted
    /// capture leaves OUT.partial/, which the same command resumes (the ring resends what it
    /// still holds); one that stored nothing leaves nothing.
    Capture {
        /// The ring, host:port (the port defaults to 7870).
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
        /// Give up when no acquisition arrives for SECONDS (what was stored stays resumable).
        #[arg(long, value_name = "SECONDS")]
        timeout: Option<u64>,
        /// Move a partial capture at OUT.partial/ aside (to OUT.partial.discarded-<time>/)
        /// and start a new session, instead of resuming it.
        #[arg(long)]
        discard_partial: bool,
        /// As soon as the session is complete, fit it (as `limbrig fit OUT --out RESULT`) into
        /// the new directory RESULT.
        #[arg(long, value_name = "RESULT")]
        fit: Option<std::path::PathBuf>,
    },
    /// Look at a stored session: `show` verifies and summarises it, `export` writes its clouds
    /// and landmarks as PLY and JSON files for a viewer.
    #[command(subcommand)]
    Session(SessionCommand),
    /// The whole mission on the simulated ring, no hardware: calibrate the ring, capture ~6
    /// acquisitions (a scripted operator presses the button), register them, fit the rigged model
    /// and write its report, printing every stage's accuracy against the simulator's truth.
    Demo {
        /// Patient: a preset (healthy, sports-injury, stroke) or a patient TOML file.
        #[arg(long, default_value = "healthy")]
        patient: String,
        /// Which arm (overrides the file).
        #[arg(long)]
        side: Option<limbrig_sim::Side>,
        /// Body size for presets: small, medium, large.
        #[arg(long)]
        size: Option<limbrig_sim::BodySize>,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory (created; must be absent or empty). `scripts/main` passes
        /// out/demo-<UTC time>/.
        #[arg(long, default_value = "out/demo")]
        out: std::path::PathBuf,
        /// Print one JSON object per acquisition.
        #[arg(long)]
        json: bool,
    },
    /// The template arm (MakeHuman/MPFB2, CC0): build, inspect, export.
    #[command(subcommand)]
    Template(TemplateCommand),
    /// Register a stored session's acquisitions into one scan and find the 23 keypoints.
    ///
    /// Reads SESSION (never writes into it) and creates the directory --out with scan.ply (the
    /// merged scan in the scan frame, metres, normals, colours and each point's acquisition),
    /// registration.json (each acquisition's scan_from_ring and how it was found),
    /// keypoints.json (21 hand landmarks, elbow, arm start; null where not found) and scan.png
    /// (the scan from three sides coloured by acquisition, with the keypoints).
    Register {
        /// The session directory (as written by `limbrig capture` or `limbrig demo`).
        session: std::path::PathBuf,
        /// Directory to create (never replaced).
        #[arg(long)]
        out: std::path::PathBuf,
        /// Print the result as JSON (registration.json's content).
        #[arg(long)]
        json: bool,
        /// Set a keypoint by hand, NAME=X,Y,Z in metres in the scan frame (repeatable), e.g.
        /// --keypoint elbow=0.01,-0.02,-0.15.
        #[arg(long = "keypoint", value_name = "NAME=X,Y,Z")]
        keypoints: Vec<String>,
    },
    /// The whole job: register a session, fit the template arm (shape, pose, surface, rig) and
    /// report its deviations, into a new result directory (scan/, model/, report/,
    /// summary.json). Also takes a scan directory (`limbrig register`'s), and several inputs
    /// at once (one result each, going on past a failed one).
    Fit(fit_cli::FitArgs),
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
    /// Time the registration of a stored session (decoding not timed; one warm-up run); prints
    /// JSON with the median and the poses (`scripts/bench-register` compares it with Open3D).
    Register {
        /// The session directory.
        session: std::path::PathBuf,
        /// Timed repetitions.
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Time the report of one model (`limbrig report` without writing).
    Report(report_cli::BenchArgs),
    /// Time the whole `limbrig fit` (register, fit, report, files written) on a stored session
    /// or scan directory; prints JSON with the median and each stage's median.
    Fit {
        /// The session (or scan) directory.
        input: std::path::PathBuf,
        /// Timed repetitions (after one warm-up).
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Where to write the runs' scratch results (removed afterwards).
        #[arg(long, default_value_os_t = std::env::temp_dir())]
        scratch: std::path::PathBuf,
        /// Leave the report out (time register + fit only).
        #[arg(long)]
        no_report: bool,
    },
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
            timeout,
            discard_partial,
            fit,
        } => {
            if let Some(result) = &fit
                && std::fs::symlink_metadata(result).is_ok()
            {
                anyhow::bail!(
                    "--fit {} exists; a result is never overwritten: choose a new directory",
                    result.display()
                );
            }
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
            let control = limbrig_host::capture::CaptureControl {
                timeout: timeout.map(std::time::Duration::from_secs),
                discard_partial,
            };
            let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
            let outcome = rt.block_on(limbrig_host::capture::capture_with(
                &opts,
                &control,
                &mut |p| print_progress(p, trigger),
            ))?;
            println!(
                "stored {} acquisitions in {}",
                outcome.received.len(),
                outcome.dir.display()
            );
            if let Some(result) = fit {
                fit_cli::run_one(
                    &outcome.dir,
                    &result,
                    &limbrig_host::pipeline::Options::default(),
                    false,
                )?;
            }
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
            side,
            size,
            seed,
            out,
            json,
        } => demo::run(&demo::DemoOptions {
            patient,
            side,
            size,
            seed,
            out,
            json,
            acquisitions: 6,
        }),
        Command::Info => {
            print!("{}", info());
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
            which:
                BenchCommand::Register {
                    session,
                    reps,
                    threads,
                },
        } => {
            let report = limbrig_host::bench::run_register(&session, reps, threads)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
        Command::Bench {
            which:
                BenchCommand::Fit {
                    input,
                    reps,
                    scratch,
                    no_report,
                },
        } => {
            let options = limbrig_host::pipeline::Options {
                no_report,
                ..limbrig_host::pipeline::Options::default()
            };
            let report = limbrig_host::bench::run_fit(&input, reps, &scratch, &options)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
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
        Command::Register {
            session,
            out,
            json,
            keypoints,
        } => {
            let overrides = keypoints
                .iter()
                .map(|k| limbrig_host::register::parse_override(k))
                .collect::<Result<Vec<_>, _>>()?;
            let opts = limbrig_register::RegisterOptions {
                overrides,
                ..limbrig_register::RegisterOptions::default()
            };
            let (reg, dir) = limbrig_host::register::register_session(&session, &out, &opts)
                .with_context(|| format!("registering session {}", session.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&dir.registration)?);
            } else {
                print!("{}", limbrig_host::register::summary_text(&reg));
                println!("wrote {}", out.display());
            }
            Ok(())
        }
        Command::Fit(args) => fit_cli::run(&args),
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

/// `limbrig capture`'s lines for the operator, as things happen.
fn print_progress(p: limbrig_host::capture::Progress<'_>, trigger: bool) {
    use limbrig_host::capture::Progress;
    match p {
        Progress::RemovedEmptyPartial(path) => println!(
            "removed {}: a capture that stored nothing (refused or interrupted)",
            path.display()
        ),
        Progress::DiscardedPartial(path) => {
            println!("moved the partial capture aside to {}", path.display());
        }
        Progress::Resuming(partial) => println!(
            "resuming the partial capture in {} ({} acquisition(s) stored, session {}); \
             --discard-partial starts afresh instead",
            partial.path.display(),
            partial.stored,
            partial.session
        ),
        Progress::Connected(device) => {
            println!(
                "connected to ring {} ({} cameras, calibration {})",
                device.ring_id,
                device.cameras.len(),
                device.calibration_id.as_deref().unwrap_or("none")
            );
            let simulated = device.cameras.iter().any(|c| c.model.contains("simulated"));
            if simulated && !trigger {
                println!(
                    "note: this ring is simulated and has no capture button: add --trigger to \
                     request each capture from here (or start limbrigd with --stdin-trigger and \
                     press Enter there); --timeout SECONDS bounds the wait"
                );
            }
        }
        Progress::Waiting {
            remaining,
            button: true,
        } => println!(
            "waiting for the ring's capture button: {remaining} press(es) to go (Ctrl-C stops; \
             the same command resumes)"
        ),
        Progress::Waiting { remaining, .. } => {
            println!("requesting {remaining} capture(s) from the ring (--trigger)");
        }
        Progress::Stored(r, _) => {
            println!("{}", limbrig_host::capture::verdict_line(&r.acquisition));
        }
    }
}

/// `limbrig info`.
fn info() -> String {
    use std::fmt::Write as _;
    let sha = |p: &std::path::Path| {
        std::fs::read(p)
            .map(|b| limbrig_host::session::sha256_hex(&b))
            .unwrap_or_else(|e| format!("unreadable ({e})"))
    };
    let mut out = String::new();
    let _ = writeln!(out, "limbrig {}", env!("CARGO_PKG_VERSION"));
    let _ = writeln!(
        out,
        "build: {} profile; features: none (the RealSense backend is limbrigd's, built with \
         --features realsense; librealsense2 is not linked into limbrig)",
        if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }
    );
    let v = limbrig_protocol::version::PROTOCOL_VERSION;
    let _ = writeln!(out, "wire protocol: {}.{}", v.major, v.minor);
    let ort = limbrig_landmarks::install::onnx_runtime();
    let _ = writeln!(
        out,
        "ONNX Runtime {} (pinned): {} [{}]",
        limbrig_landmarks::backend::ORT_VERSION,
        ort.path.display(),
        ort.origin
    );
    let models = limbrig_landmarks::install::hand_models();
    let _ = writeln!(
        out,
        "hand models: {} [{}]",
        models.path.display(),
        models.origin
    );
    for f in [
        limbrig_landmarks::backend::PALM_MODEL_FILE,
        limbrig_landmarks::backend::LANDMARK_MODEL_FILE,
    ] {
        let _ = writeln!(out, "  {f} sha256 {}", sha(&models.path.join(f)));
    }
    for side in [
        limbrig_host::template::Side::Left,
        limbrig_host::template::Side::Right,
    ] {
        let hash = limbrig_host::template::builtin(side)
            .and_then(|t| t.to_bytes())
            .map(|b| limbrig_host::session::sha256_hex(&b))
            .unwrap_or_else(|e| format!("unreadable ({e})"));
        let _ = writeln!(
            out,
            "template {} (built in) sha256 {hash}",
            limbrig_host::template::asset_file_name(side)
        );
    }
    let _ = writeln!(
        out,
        "calibration target (built in): {} bytes, sha256 {}",
        limbrig_calibration::target::DEFAULT_TARGET_TOML.len(),
        limbrig_host::session::sha256_hex(
            limbrig_calibration::target::DEFAULT_TARGET_TOML.as_bytes()
        )
    );
    out
}

fn main() -> ExitCode {
    use std::io::IsTerminal as _;
    // The libraries' warnings (a dropped link being re-established, a ring's non-fatal error)
    // go to stderr; RUST_LOG=limbrig_host=debug shows more. Colour only on a terminal.
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .without_time()
        .with_target(false)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<limbrig_host::calibrate::RecalibrateAdvised>() => {
            eprintln!("limbrig: {}", limbrig_daemon::report::chain(&e));
            ExitCode::from(limbrig_host::calibrate::EXIT_RECALIBRATE)
        }
        Err(e) => {
            eprintln!("limbrig: error: {}", limbrig_daemon::report::chain(&e));
            ExitCode::FAILURE
        }
    }
}
