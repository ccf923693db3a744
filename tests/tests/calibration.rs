//! Calibration through the daemon on the simulated ring, over 127.0.0.1: a ring that starts
//! uncalibrated refuses captures; the routine runs on the ring and its result is stored (with the
//! previous file kept as `.bak`) and used; a calibration with other cameras' serials is refused
//! with the serials named; the check re-measures the seam; status and button notices reach the
//! host.

use std::time::Duration;

use limbrig_calibration::Calibration;
use limbrig_calibration::routine;
use limbrig_daemon::calib::{CalibrationState, Stored};
use limbrig_daemon::trigger::{Offer, TriggerSource};
use limbrig_host::ring_calibration::{RingCalibrationError, RingLink};
use limbrig_protocol::Message;
use limbrig_protocol::capture::CaptureTrigger;
use limbrig_protocol::control::ErrorCode;
use limbrig_protocol::handshake::{HostHello, HostIdentity};
use limbrig_protocol::session::SessionId;
use limbrig_protocol::status::{FaultCode, Status, StatusRequest};
use limbrig_protocol::transport::{self, Connection};
use limbrig_tests::{SimTechnician, sim_session, start_daemon_with, test_key};
use tokio::net::TcpStream;

async fn raw(addr: std::net::SocketAddr) -> Connection<TcpStream> {
    let stream = TcpStream::connect(addr).await.expect("tcp");
    let hello = HostHello {
        host: HostIdentity {
            host_name: "test".into(),
            software_version: "test".into(),
        },
    };
    transport::connect(stream, &test_key(), &hello)
        .await
        .expect("connect")
        .0
}

/// The next message `pick` accepts, within 60 s.
async fn wait_for<T>(
    conn: &mut Connection<TcpStream>,
    mut pick: impl FnMut(Message) -> Option<T>,
) -> T {
    tokio::time::timeout(Duration::from_secs(60), async {
        loop {
            let m = conn.recv().await.expect("recv").expect("open");
            if let Some(t) = pick(m) {
                return t;
            }
        }
    })
    .await
    .expect("message within 60 s")
}

async fn status(conn: &mut Connection<TcpStream>) -> Status {
    conn.send(&Message::StatusRequest(StatusRequest {}))
        .await
        .expect("send");
    wait_for(conn, |m| match m {
        Message::Status(s) => Some(s),
        _ => None,
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uncalibrated_ring_is_calibrated_through_the_daemon_and_refuses_foreign_serials() {
    let spool = tempfile::tempdir().expect("tempdir");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("etc").join("calibration.toml");
    let sim = sim_session(1, 11);
    let mut d = start_daemon_with(sim.clone(), spool.path(), CalibrationState::load(&path)).await;

    // Uncalibrated: a host trigger is refused with the path and how to calibrate; the status says so.
    {
        let mut conn = raw(d.running.addr).await;
        let st = status(&mut conn).await;
        assert!(
            st.faults
                .iter()
                .any(|f| f.code == FaultCode::CALIBRATION_MISMATCH),
            "{st:?}"
        );
        conn.send(&Message::CaptureTrigger(CaptureTrigger {
            session: SessionId(1),
            request_id: 1,
        }))
        .await
        .expect("send");
        let e = wait_for(&mut conn, |m| match m {
            Message::Error(e) => Some(e),
            _ => None,
        })
        .await;
        assert_eq!(e.code, ErrorCode::NOT_CALIBRATED);
        assert!(e.message.contains("limbrig calibrate"), "{}", e.message);
        assert!(
            e.message.contains(&path.display().to_string()),
            "{}",
            e.message
        );
    }

    // Calibrate through the daemon: the routine runs on the ring, the host drives it.
    let mut link = RingLink::connect(&d.running.addr.to_string(), &test_key())
        .await
        .expect("link");
    assert_eq!(link.device.calibration_id, None);
    let mut tech = SimTechnician::new(sim.clone());
    let result = link
        .calibrate(
            limbrig_calibration::target::DEFAULT_TARGET_TOML,
            3,
            true,
            &mut tech,
        )
        .await
        .expect("calibration");
    assert!(result.applied);
    assert!(tech.seen.len() >= 3, "a quality report per placement");
    assert!(tech.seen.iter().all(|p| p.views.len() == 3));
    let seam = result.seam.as_ref().expect("seam measured");
    eprintln!(
        "seam {:.4} mm RMS over {} pairs",
        seam.rms_mm,
        seam.pairs.len()
    );
    assert!(seam.rms_mm <= 0.2, "seam {} mm", seam.rms_mm);
    // The estimate is close to the as-built truth (issue 5's acceptance bound).
    let estimated = Calibration::from_toml(&result.calibration.file_toml, &path).expect("valid");
    let truth: Vec<_> = sim.cameras.iter().map(|c| c.ring_from_depth).collect();
    for e in routine::pose_errors(&estimated.ring_from_depth(), &truth) {
        eprintln!("{e:?}");
        assert!(
            e.relative_rotation_deg <= 0.05 && e.rotation_deg <= 0.05,
            "{e:?}"
        );
        assert!(
            e.relative_translation_mm <= 0.2 && e.translation_mm <= 0.2,
            "{e:?}"
        );
    }
    // Stored at the configured path, and served back.
    let on_disk = Calibration::load(&path).expect("stored file loads");
    assert_eq!(on_disk.id().expect("id"), result.calibration.calibration_id);
    let served = link.get().await.expect("get");
    assert_eq!(served.problem, None);
    assert_eq!(
        served.calibration.map(|c| c.calibration_id),
        Some(result.calibration.calibration_id.clone())
    );

    // Captures now work and name the new calibration.
    d.sim.pose(0, false).expect("pose");
    assert_eq!(
        d.running.triggers.fire(TriggerSource::Script),
        Offer::Queued
    );
    let report = tokio::time::timeout(Duration::from_secs(120), d.reports.recv())
        .await
        .expect("capture")
        .expect("report");
    assert!(report.verdict.points > 5_000, "{:?}", report.verdict);

    // The check re-measures the seam with the stored calibration.
    let check = link
        .check(
            limbrig_calibration::target::DEFAULT_TARGET_TOML,
            1,
            &mut tech,
        )
        .await
        .expect("check");
    eprintln!("check: {}", check.verdict);
    assert_eq!(check.calibration_id, result.calibration.calibration_id);
    assert!(!check.recalibrate, "{}", check.verdict);

    // Set: the truth replaces the estimate; the estimate is kept as .bak.
    let truth_cal = sim.truth_calibration().expect("truth");
    let data = link.set(truth_cal.to_wire()).await.expect("set");
    assert_eq!(
        data.calibration.map(|c| c.calibration_id),
        Some(truth_cal.id.clone())
    );
    let bak = dir.path().join("etc").join("calibration.toml.bak");
    assert_eq!(
        Calibration::load(&bak)
            .expect("bak loads")
            .id()
            .expect("id"),
        result.calibration.calibration_id
    );
    assert_eq!(
        Calibration::load(&path).expect("loads").id().expect("id"),
        truth_cal.id
    );

    // Another ring's calibration: refused, naming the expected and the connected serials.
    let mut foreign = truth_cal.calibration.clone();
    foreign.cameras[0].serial = "000000000042".into();
    let foreign = Stored::from_calibration(foreign).expect("valid file");
    let err = link.set(foreign.to_wire()).await.expect_err("refused");
    let RingCalibrationError::Ring(msg) = &err else {
        panic!("{err}");
    };
    eprintln!("refused: {msg}");
    assert!(msg.contains("000000000042"), "{msg}");
    for s in sim.serials() {
        assert!(msg.contains(&s), "{msg} names {s}");
    }
    // ... and nothing changed.
    assert_eq!(
        Calibration::load(&path).expect("loads").id().expect("id"),
        truth_cal.id
    );
    drop(link);
    let _ = d.stop.take().map(|s| s.send(()));
    let _ = d.running.task.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_file_for_other_cameras_is_refused_at_start_and_status_and_button_reach_the_host() {
    let spool = tempfile::tempdir().expect("tempdir");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("calibration.toml");
    let sim = sim_session(1, 12);
    let mut foreign = sim.truth_calibration().expect("truth").calibration;
    foreign.cameras[2].serial = "999999999999".into();
    foreign.save(&path).expect("write");
    let mut d = start_daemon_with(sim.clone(), spool.path(), CalibrationState::load(&path)).await;
    let mut conn = raw(d.running.addr).await;
    let st = status(&mut conn).await;
    let fault = st
        .faults
        .iter()
        .find(|f| f.code == FaultCode::CALIBRATION_MISMATCH)
        .expect("mismatch fault");
    assert!(fault.message.contains("999999999999"), "{}", fault.message);
    for s in sim.serials() {
        assert!(fault.message.contains(&s), "{}", fault.message);
    }
    assert_eq!(st.cameras.len(), 3);
    // The ring's button: the host hears of the press, and the capture is refused.
    assert_eq!(
        d.running.triggers.fire(TriggerSource::Button),
        Offer::Queued
    );
    let mut pressed = false;
    let e = wait_for(&mut conn, |m| match m {
        Message::ButtonPressed(_) => {
            pressed = true;
            None
        }
        Message::Error(e) => Some(e),
        _ => None,
    })
    .await;
    assert!(pressed, "ButtonPressed before the refusal");
    assert_eq!(e.code, ErrorCode::NOT_CALIBRATED);
    assert!(e.message.contains("999999999999"), "{}", e.message);

    // With the right calibration set, a camera unplugged shows up unasked in the status.
    let mut link_conn = conn;
    link_conn
        .send(&Message::CalibrationSet(
            limbrig_protocol::calibration::CalibrationSet {
                calibration: sim.truth_calibration().expect("truth").to_wire(),
            },
        ))
        .await
        .expect("send");
    wait_for(&mut link_conn, |m| match m {
        Message::CalibrationData(d) => Some(d),
        Message::Error(e) => panic!("{}", e.message),
        _ => None,
    })
    .await;
    sim.world.with_ring(|r| r.unplug(1));
    sim.pose(0, false).expect("pose");
    assert_eq!(
        d.running.triggers.fire(TriggerSource::Script),
        Offer::Queued
    );
    let unasked = wait_for(&mut link_conn, |m| match m {
        Message::Status(s) if s.faults.iter().any(|f| f.code == FaultCode::CAMERA_MISSING) => {
            Some(s)
        }
        _ => None,
    })
    .await;
    assert!(!unasked.cameras[1].connected, "{unasked:?}");
    let _ = d.reports.recv().await;
    let _ = d.stop.take().map(|s| s.send(()));
    let _ = d.running.task.await;
}
