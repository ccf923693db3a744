//! `limbrigd`: the scanner daemon on the ring's board. A thin binary over the `limbrig_daemon`
//! library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::Parser;
use limbrig_daemon::config::Config;
use limbrig_daemon::usb::{RusbBus, UsbBus as _, warn_slow_links};

/// limbrigd drives the limbrig scanner ring: three depth cameras, the capture button and the
/// status LED. On each press it takes one synchronised frameset from all three cameras, merges it
/// into one point cloud in the ring's frame, judges it (points, arm coverage, camera skew), spools
/// it to disk and sends it to the paired host, keeping it until the host acknowledges it.
///
/// Configuration is a TOML file (see limbrigd.example.toml; relative paths in it are taken
/// relative to its directory); logs go to stderr, coloured only on a terminal (set RUST_LOG, e.g.
/// RUST_LOG=limbrig_daemon=debug). Stop it with SIGTERM or Ctrl-C: a capture in progress finishes
/// and the spool stays consistent.
///
/// Exit codes: 0 stopped cleanly (or the check passed); 1 an error (the message says which), or
/// --check-config found a problem that would stop the start; 2 a bad command line.
#[derive(Debug, Parser)]
#[command(name = "limbrigd", version, about, long_about)]
struct Cli {
    /// Configuration file.
    #[arg(short, long, default_value = "/etc/limbrig/limbrigd.toml")]
    config: PathBuf,
    /// Print the configuration as the daemon reads it (defaults filled in, paths resolved),
    /// check every file, mode and name the start needs (pairing key, spool and its lock,
    /// calibration, GPIO chips, the hand networks: loaded), and exit: 0 when the daemon would
    /// start, 1 when not.
    #[arg(long)]
    check_config: bool,
    /// List the D415s on the USB bus (serial, link speed) and exit.
    #[arg(long)]
    list_usb: bool,
    /// Also fire a capture for each Enter on stdin (bench use).
    #[arg(long)]
    stdin_trigger: bool,
    /// Internal: be the simulated ring's process (limbrigd starts it itself for backend = "sim"
    /// and talks to it over stdin/stdout).
    #[arg(long, hide = true)]
    sim_ring_child: bool,
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let mut config = if cli.config.exists() || !cli.check_config {
        Config::load(&cli.config).with_context(|| "loading the configuration")?
    } else {
        println!(
            "# no configuration at {}: the defaults",
            cli.config.display()
        );
        Config::default()
    };
    if cli.sim_ring_child {
        let preset = sim_preset(&config.sim.patient)?;
        limbrig_daemon::camera::simproc::child_main(preset, config.sim.seed)
            .context("simulated ring process")?;
        return Ok(ExitCode::SUCCESS);
    }
    if cli.stdin_trigger {
        config.triggers.stdin = true;
    }
    if cli.check_config {
        return check_config(&config, &cli.config);
    }
    if cli.list_usb {
        let bus = RusbBus::new().context("opening the USB bus")?;
        let cameras = bus.cameras().context("listing D415s")?;
        if cameras.is_empty() {
            println!("no D415 (8086:0ad3) on the USB bus");
        }
        for c in &cameras {
            println!(
                "{}  bus {} address {}  {}",
                c.serial, c.bus, c.address, c.link
            );
        }
        warn_slow_links(&cameras);
        return Ok(ExitCode::SUCCESS);
    }
    serve(config, &cli.config)?;
    Ok(ExitCode::SUCCESS)
}

/// `--check-config`: the configuration as read (valid TOML), then each check as a comment.
fn check_config(config: &Config, path: &std::path::Path) -> anyhow::Result<ExitCode> {
    use limbrig_daemon::preflight::{self, Level};
    println!(
        "# limbrigd configuration from {} (defaults filled in, paths resolved)",
        path.display()
    );
    print!(
        "{}",
        config
            .to_toml()
            .map_err(|e| anyhow::anyhow!("printing the configuration: {e}"))?
    );
    println!();
    println!("# checks (what the start needs)");
    let checks = preflight::run(config, true);
    for c in &checks {
        println!("# {c}");
    }
    let failed = checks.iter().filter(|c| c.level == Level::Fail).count();
    let warned = checks.iter().filter(|c| c.level == Level::Warn).count();
    if failed > 0 {
        println!("# limbrigd would not start: {failed} check(s) failed");
        Ok(ExitCode::FAILURE)
    } else {
        println!("# limbrigd would start ({warned} warning(s))");
        Ok(ExitCode::SUCCESS)
    }
}

/// The `[sim] patient` preset (the configuration has checked the name).
fn sim_preset(name: &str) -> anyhow::Result<limbrig_sim::Preset> {
    name.parse()
        .map_err(|e| anyhow::anyhow!("config `sim.patient` = {name:?}: {e}"))
}

fn serve(config: Config, config_path: &std::path::Path) -> anyhow::Result<()> {
    use limbrig_daemon::config::BackendKind;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    // Load the hand networks before anything else: a missing library or model stops the daemon
    // here, naming the path, not at the first capture.
    let landmarks = limbrig_daemon::landmark_net::from_config(&config.landmarks)
        .context("starting the hand landmarks")?;
    rt.block_on(async move {
        let key = limbrig_protocol::pairing::read_key_file(&config.pairing_key)
            .with_context(|| format!("reading the pairing key {}", config.pairing_key.display()))?;
        let spool = limbrig_daemon::spool::Spool::open(&config.spool_dir)
            .with_context(|| format!("opening the spool {}", config.spool_dir.display()))?;
        if !spool.is_empty() {
            tracing::info!(count = spool.len(), "acquisitions from before the restart wait for the host");
        }
        let listener = tokio::net::TcpListener::bind(config.listen.as_str())
            .await
            .with_context(|| format!("listening on {} (config `listen`)", config.listen))?;
        let shutdown = async {
            let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(e) => {
                    tracing::error!("cannot watch SIGTERM: {e}");
                    return std::future::pending::<()>().await;
                }
            };
            let why = tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = tokio::signal::ctrl_c() => "interrupted",
            };
            tracing::info!("{why}: stopping (a capture in progress, or a press already accepted, is finished and spooled first)");
        };
        // The calibration is loaded for every backend. Without a usable one the daemon still
        // starts (so that it can be calibrated through it) but refuses captures; see `calib`.
        let calibration = limbrig_daemon::calib::CalibrationState::load(&config.calibration);
        // The simulated ring lives as long as the service.
        let mut sim_ring = None;
        let running = match config.backend {
            BackendKind::Sim => {
                sim_preset(&config.sim.patient)?;
                // The simulated ring runs in a process of its own, as the real cameras are
                // devices of their own: the daemon's memory and CPU stay its own.
                let program = std::env::current_exe().context("finding limbrigd's own executable")?;
                let args = [
                    std::ffi::OsString::from("--config"),
                    config_path.as_os_str().to_owned(),
                    std::ffi::OsString::from("--sim-ring-child"),
                ];
                let ring = limbrig_daemon::camera::simproc::SimRingProcess::spawn(&program, &args)
                    .context("starting the simulated ring")?;
                tracing::info!(
                    pid = ring.pid().unwrap_or(0), world = %ring.description().world,
                    "simulated ring running in its own process"
                );
                let running = limbrig_daemon::simring::start_on_sim_cameras(
                    Box::new(ring.factory()),
                    Box::new(ring.usb()),
                    &ring.description().clone(),
                    config.clone(),
                    calibration,
                    landmarks,
                    listener,
                    spool,
                    key,
                    None,
                    shutdown,
                )
                .context("starting the service")?;
                sim_ring = Some(ring);
                tracing::info!(addr = %running.addr, "limbrigd (simulated ring) ready");
                running
            }
            BackendKind::Realsense => realsense(&config, calibration, landmarks, listener, spool, key, shutdown)?,
        };
        if config.triggers.stdin {
            limbrig_daemon::trigger::spawn_stdin_reader(running.triggers.clone())
                .context("reading stdin for triggers")?;
        }
        if let Some(g) = &config.triggers.gpio {
            limbrig_daemon::trigger::spawn_gpio_button(g, running.triggers.clone(), running.button.clone())
                .context("watching the capture button")?;
        }
        let spool = running.task.await.context("service task")?;
        drop(sim_ring);
        match spool.len() {
            0 => tracing::info!("limbrigd stopped; the spool is empty"),
            n => tracing::info!(
                spool = %spool.dir().display(),
                "limbrigd stopped; {n} unacknowledged acquisition(s) wait in the spool for the host"
            ),
        }
        Ok(())
    })
}

#[cfg(feature = "realsense")]
fn realsense(
    config: &Config,
    calibration: limbrig_daemon::calib::CalibrationState,
    landmarks: std::sync::Arc<dyn limbrig_daemon::landmark::LandmarkHook>,
    listener: tokio::net::TcpListener,
    spool: limbrig_daemon::spool::Spool,
    key: limbrig_protocol::PairingKey,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<limbrig_daemon::server::Running> {
    use limbrig_daemon::camera::realsense::RealsenseFactory;
    use limbrig_protocol::handshake::{CameraIdentity, DeviceIdentity};
    let factory = RealsenseFactory::new().context("starting librealsense")?;
    let usb: Option<Box<dyn limbrig_daemon::UsbBus>> = match RusbBus::new() {
        Ok(b) => Some(Box::new(b)),
        Err(e) => {
            tracing::warn!("no USB bus access ({e}); link speeds and USB resets are unavailable");
            None
        }
    };
    let stream = limbrig_daemon::StreamConfig {
        hardware_sync: config.capture.hardware_sync,
        ..limbrig_daemon::StreamConfig::default()
    };
    let (rig, calibration) =
        limbrig_daemon::calib::open_rig(Box::new(factory), usb, calibration, stream)
            .context("opening the cameras")?;
    let indicator: Box<dyn limbrig_daemon::Indicator> = match &config.feedback.gpio {
        Some(g) => Box::new(
            limbrig_daemon::feedback::GpioIndicator::open(g).context("opening the status LED")?,
        ),
        None => Box::new(limbrig_daemon::LogIndicator),
    };
    let identity = DeviceIdentity {
        ring_id: hostname(),
        software_version: env!("CARGO_PKG_VERSION").into(),
        cameras: rig
            .serials()
            .into_iter()
            .enumerate()
            .map(|(i, serial)| CameraIdentity {
                slot: u8::try_from(i).unwrap_or(u8::MAX),
                model: "Intel RealSense D415".into(),
                serial,
                firmware: String::new(),
            })
            .collect(),
        calibration_id: None,
    };
    let parts = limbrig_daemon::server::DaemonParts {
        rig,
        calibration,
        processing: config.processing.clone(),
        // The ring frame of a calibration made here is camera 0's (no design poses configured).
        nominal_ring_from_depth: None,
        landmarks,
        indicator,
        spool,
        key,
        identity,
        capture: config.capture.clone(),
        thresholds: config.processing.verdict,
        host_triggers: config.triggers.host,
        reports: None,
    };
    let running = limbrig_daemon::server::start(listener, parts, shutdown);
    tracing::info!(addr = %running.addr, "limbrigd (RealSense) ready");
    Ok(running)
}

#[cfg(feature = "realsense")]
fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_owned())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "limbrig-ring".into())
}

#[cfg(not(feature = "realsense"))]
fn realsense(
    _config: &Config,
    _calibration: limbrig_daemon::calib::CalibrationState,
    _landmarks: std::sync::Arc<dyn limbrig_daemon::landmark::LandmarkHook>,
    _listener: tokio::net::TcpListener,
    _spool: limbrig_daemon::spool::Spool,
    _key: limbrig_protocol::PairingKey,
    _shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<limbrig_daemon::server::Running> {
    anyhow::bail!(
        "backend \"realsense\" needs a limbrigd built with `--features realsense` (this one was not); \
         rebuild it, or use backend = \"sim\""
    )
}

fn main() -> ExitCode {
    use std::io::IsTerminal as _;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, never in a log file or the journal.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("limbrigd: error: {}", limbrig_daemon::report::chain(&e));
            ExitCode::FAILURE
        }
    }
}
