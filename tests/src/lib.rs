//! Shared helpers for limbrig's end-to-end tests (daemon + simulated ring + host in one run,
//! checked against the simulator's ground truth). The tests themselves live in `tests/tests/`.

pub mod faults;

use std::path::Path;
use std::sync::Arc;

use limbrig_daemon::calib::CalibrationState;
use limbrig_daemon::server::{CaptureReport, Running};
use limbrig_daemon::simring::{SimSession, start_in_process};
use limbrig_daemon::spool::Spool;
use limbrig_protocol::PairingKey;
use limbrig_sim::{Preset, Side};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot};

/// The pairing key the tests share between daemon and host.
#[must_use]
pub fn test_key() -> PairingKey {
    PairingKey::from_bytes([0x4c; 32])
}

/// A running in-process daemon on the simulated ring.
#[derive(Debug)]
pub struct TestDaemon {
    /// The session being scanned.
    pub sim: Arc<SimSession>,
    /// The service.
    pub running: Running,
    /// Capture reports.
    pub reports: mpsc::Receiver<CaptureReport>,
    /// Resolve to shut down (SIGTERM in production).
    pub stop: Option<oneshot::Sender<()>>,
}

/// Start a daemon on 127.0.0.1 with its spool in `spool_dir`, merging with the ring's true
/// camera poses (tests of delivery and merging that must not depend on the calibration routine).
///
/// # Panics
/// When the simulated ring cannot be built (a test set-up bug).
pub async fn start_daemon(sim: Arc<SimSession>, spool_dir: &Path) -> TestDaemon {
    let truth = sim.truth_calibration().expect("truth calibration");
    start_daemon_with(sim, spool_dir, CalibrationState::with(truth, None)).await
}

/// Start a daemon on 127.0.0.1 with its spool in `spool_dir` and the given calibration.
///
/// # Panics
/// When the simulated ring cannot be built (a test set-up bug).
pub async fn start_daemon_with(
    sim: Arc<SimSession>,
    spool_dir: &Path,
    calibration: CalibrationState,
) -> TestDaemon {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let (reports_tx, reports) = mpsc::channel(16);
    let (stop, stop_rx) = oneshot::channel::<()>();
    let running = start_in_process(
        &sim,
        calibration,
        listener,
        Spool::open(spool_dir).expect("spool"),
        test_key(),
        Some(reports_tx),
        async {
            let _ = stop_rx.await;
        },
    )
    .expect("daemon");
    TestDaemon {
        sim,
        running,
        reports,
        stop: Some(stop),
    }
}

/// A simulated session of `n` acquisitions of a preset patient (medium size).
///
/// # Panics
/// When the simulated ring cannot be built.
#[must_use]
pub fn sim_session_of(preset: Preset, side: Side, n: usize, seed: u64) -> Arc<SimSession> {
    Arc::new(SimSession::new(preset, side, seed, n).expect("sim session"))
}

/// A simulated session of `n` acquisitions.
///
/// # Panics
/// When the simulated ring cannot be built.
#[must_use]
pub fn sim_session(n: usize, seed: u64) -> Arc<SimSession> {
    Arc::new(SimSession::new(Preset::Healthy, Side::Right, seed, n).expect("sim session"))
}

/// The scripted technician for calibrations through the daemon: places the target in the
/// simulated ring at each prompt and has the host trigger the capture.
#[derive(Debug)]
pub struct SimTechnician {
    /// The simulated ring.
    pub sim: Arc<SimSession>,
    /// The target it places.
    pub target: limbrig_calibration::TargetGeometry,
    /// Placement reports seen.
    pub seen: Vec<limbrig_protocol::calibration::PlacementQuality>,
}

impl SimTechnician {
    /// A technician with the committed sphere tree.
    ///
    /// # Panics
    /// When the committed target does not load (a broken asset).
    #[must_use]
    pub fn new(sim: Arc<SimSession>) -> Self {
        Self {
            sim,
            target: limbrig_calibration::TargetGeometry::default_tree().expect("target"),
            seen: Vec::new(),
        }
    }
}

impl limbrig_host::ring_calibration::Technician for SimTechnician {
    fn place(&mut self, placement: u16, _wanted: u16) -> Result<bool, String> {
        self.sim
            .place_target(&self.target, usize::from(placement))
            .map(|_| true)
            .map_err(|e| e.to_string())
    }

    fn placement(&mut self, quality: &limbrig_protocol::calibration::PlacementQuality) {
        self.seen.push(quality.clone());
    }
}
