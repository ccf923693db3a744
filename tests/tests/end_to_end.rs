//! Daemon (simulated ring) and host over 127.0.0.1: a full session stored and checked against
//! the truth surface, and the delivery faults of the daemon issue's acceptance.

use std::time::Duration;

use glam::Vec3;
use limbrig_daemon::spool::Spool;
use limbrig_daemon::trigger::TriggerSource;
use limbrig_host::capture::{CaptureOptions, capture};
use limbrig_host::session::Session;
use limbrig_protocol::handshake::{HostHello, HostIdentity};
use limbrig_protocol::message::decode_messages;
use limbrig_protocol::session::{ArmSide, SessionId, SessionStart};
use limbrig_protocol::transport::{self, TransportError};
use limbrig_protocol::{Message, PairingKey};
use limbrig_tests::{TestDaemon, sim_session, start_daemon, test_key};

fn hello() -> HostHello {
    HostHello {
        host: HostIdentity {
            host_name: "test".into(),
            software_version: "test".into(),
        },
    }
}

/// The scripted operator: pose the ring for acquisition k, press, wait for the capture.
async fn press(d: &mut TestDaemon, k: usize) {
    d.sim.pose(k, false).expect("pose");
    assert_eq!(
        d.running.triggers.fire(TriggerSource::Script),
        limbrig_daemon::trigger::Offer::Queued
    );
    tokio::time::timeout(Duration::from_secs(120), d.reports.recv())
        .await
        .expect("capture within 2 minutes")
        .expect("report");
}

fn options(
    addr: std::net::SocketAddr,
    out: &std::path::Path,
    count: usize,
    session: u128,
) -> CaptureOptions {
    CaptureOptions {
        daemon: addr.to_string(),
        key: test_key(),
        out: out.to_owned(),
        count,
        side: ArmSide::Right,
        session: Some(session),
        reconnects: 5,
        trigger: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_session_is_stored_and_lies_on_the_truth_surface() {
    let spool = tempfile::tempdir().expect("tempdir");
    let out = tempfile::tempdir().expect("tempdir");
    let n = 6;
    let mut d = start_daemon(sim_session(n, 5), spool.path()).await;
    let dest = out.path().join("session");
    let opts = options(d.running.addr, &dest, n, 0xfeed);
    let host = tokio::spawn(async move { capture(&opts).await });
    // Let the host open its session before the first press.
    tokio::time::sleep(Duration::from_millis(300)).await;
    for k in 0..n {
        press(&mut d, k).await;
    }
    let outcome = tokio::time::timeout(Duration::from_secs(60), host)
        .await
        .expect("host finishes")
        .expect("join")
        .expect("capture");
    assert_eq!(outcome.received.len(), n, "every acquisition arrives");
    let session = Session::open(&dest).expect("stored session verifies");
    assert_eq!(session.manifest.acquisitions.len(), n);
    // D415 depth RMS at the far end of the working distance (0.35 m).
    let sigma_mm = 0.35_f64 * 0.35 * 0.08 / (896.0 * 0.055) * 1e3;
    for entry in &session.manifest.acquisitions {
        let bytes = session.read(entry).expect("read");
        let Some(Message::Acquisition(a)) =
            decode_messages(&bytes).expect("decode").into_iter().next()
        else {
            panic!("acquisition file holds an acquisition");
        };
        let k = (a.id.seq - 1) as usize;
        let cloud = a.cloud.decode().expect("cloud");
        let pts: Vec<Vec3> = cloud
            .positions
            .iter()
            .map(|p| Vec3::from_array(*p))
            .collect();
        let truth = d.sim.truth_in_ring(k).expect("truth");
        let stats = truth.stats(&pts);
        eprintln!(
            "seq {}: {} points, coverage {:.2}, skew {} us, distance mean {:.3} p95 {:.3} max {:.3} mm",
            a.id.seq,
            pts.len(),
            a.quality.coverage,
            a.skew_us,
            stats.mean_mm,
            stats.p95_mm,
            stats.max_mm
        );
        assert!(pts.len() > 5_000);
        // The daemon aligned the free-running cameras' frame phases before the first press.
        let bound = limbrig_daemon::config::CaptureConfig::default().skew_bound_us;
        assert!(
            u64::from(a.skew_us) <= bound,
            "skew {} us over the {bound} us bound",
            a.skew_us
        );
        // The 0.1 mm wire quantisation adds at most 0.087 mm.
        assert!(
            stats.p95_mm <= 3.0 * sigma_mm + 0.087,
            "p95 {:.3} mm",
            stats.p95_mm
        );
    }
    check_show_and_export(&session, &out.path().join("export"));
    // The last acknowledgement may still be on its way to the ring.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let _ = d.stop.take().map(|s| s.send(()));
    let spool_after = d.running.task.await.expect("daemon stops");
    assert!(spool_after.is_empty(), "everything acknowledged");
}

/// `limbrig session show` and `export` on a real stored session: the summary and the exported
/// files say what the acquisition files hold, the session is left as it was, an export never
/// replaces a directory, and a file filed under another sequence number is refused.
fn check_show_and_export(session: &Session, export_dir: &std::path::Path) {
    use limbrig_host::inspect;
    let listing = |dir: &std::path::Path| {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
            .expect("list")
            .map(|e| {
                let e = e.expect("entry");
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).expect("read"),
                )
            })
            .collect();
        v.sort();
        v
    };
    let before = listing(&session.dir);
    let summary = inspect::summarise(&session.dir).expect("summary");
    let n = session.manifest.acquisitions.len();
    assert_eq!(summary.acquisitions.len(), n);
    let report = inspect::export(&session.dir, export_dir).expect("export");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(export_dir.join("landmarks.json")).expect("json"))
            .expect("landmarks.json parses");
    let (mut total, mut files, mut good) = (0, 1, 0);
    for (k, (entry, s)) in session
        .manifest
        .acquisitions
        .iter()
        .zip(&summary.acquisitions)
        .enumerate()
    {
        let a = session.acquisition(entry).expect("decodes");
        let cloud = a.cloud.decode().expect("cloud");
        good += usize::from(a.quality.good);
        assert_eq!(s.seq, a.id.seq);
        assert_eq!(s.points as usize, cloud.positions.len());
        assert_eq!(s.landmarks_found, a.fused_landmarks.found());
        assert_eq!(s.cameras.len(), a.cameras.len());
        let ply = limbrig_geometry::ply::read_ply_cloud(
            export_dir.join(format!("acq-{:04}.ply", a.id.seq)),
        )
        .expect("exported cloud reads back");
        let back: Vec<[f32; 3]> = ply.positions().iter().map(|p| p.to_array()).collect();
        assert_eq!(back, cloud.positions, "every point exported as stored");
        assert_eq!(ply.normals().is_some(), cloud.normals.is_some());
        assert_eq!(ply.colors().map(<[_]>::to_vec), cloud.colours);
        let png = std::fs::read(export_dir.join(format!("acq-{:04}.png", a.id.seq)))
            .expect("picture written");
        assert_eq!(&png[1..4], b"PNG");
        files += 2;
        let found: Vec<[f32; 3]> = a
            .fused_landmarks
            .points
            .iter()
            .filter(|l| l.is_found())
            .map(|l| [l.x, l.y, l.z])
            .collect();
        if !found.is_empty() {
            let marks = limbrig_geometry::ply::read_ply_cloud(
                export_dir.join(format!("acq-{:04}-landmarks.ply", a.id.seq)),
            )
            .expect("landmarks read back");
            let marks: Vec<[f32; 3]> = marks.positions().iter().map(|p| p.to_array()).collect();
            assert_eq!(marks.len(), found.len());
            for (m, f) in marks.iter().zip(&found) {
                // ASCII PLY: shortest round-trip decimal, so exact.
                assert_eq!(m, f);
            }
            files += 1;
        }
        let fused = json["acquisitions"][k]["fused"]
            .as_object()
            .expect("fused landmarks by name");
        assert_eq!(fused.len(), 21);
        for (l, name) in a
            .fused_landmarks
            .points
            .iter()
            .zip(limbrig_geometry::keypoints::HAND_LANDMARK_NAMES)
        {
            let v = &fused[name];
            if l.is_found() {
                let p: Vec<f64> = v["position_m"]
                    .as_array()
                    .expect("position")
                    .iter()
                    .map(|x| x.as_f64().expect("number"))
                    .collect();
                let want = [l.x, l.y, l.z].map(f64::from);
                assert!(
                    p.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
                    "{name}"
                );
            } else {
                assert!(v.is_null(), "{name}");
            }
        }
        total += cloud.positions.len();
    }
    assert_eq!(report.points, total);
    assert_eq!(report.files.len(), files);
    assert!(
        summary
            .text()
            .contains(&format!("{good} of {n} acquisitions good")),
        "{}",
        summary.text()
    );
    let again = inspect::export(&session.dir, export_dir).expect_err("exists");
    assert!(again.to_string().contains("already exists"), "{again}");
    assert_eq!(
        listing(&session.dir),
        before,
        "show and export only read the session"
    );
    // Acquisition 2's file filed as acquisition 1 of another session: refused on reading.
    let root = export_dir.parent().expect("parent");
    let mut w = limbrig_host::session::SessionWriter::create(
        &root.join("misfiled"),
        "0123",
        "right",
        serde_json::Value::Null,
    )
    .expect("create");
    let second = session
        .read(&session.manifest.acquisitions[1])
        .expect("read");
    w.store(1, &second, serde_json::Value::Null).expect("store");
    let misfiled = Session::open(&w.finish().expect("finish")).expect("checksums match");
    let e = misfiled
        .acquisition(&misfiled.manifest.acquisitions[0])
        .expect_err("wrong seq");
    assert!(
        e.to_string()
            .contains("acquisition 2 where the manifest lists 1"),
        "{e}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_pairing_key_is_refused_and_nothing_is_sent() {
    let spool = tempfile::tempdir().expect("tempdir");
    let mut d = start_daemon(sim_session(1, 6), spool.path()).await;
    press(&mut d, 0).await; // something waits in the spool
    let stream = tokio::net::TcpStream::connect(d.running.addr)
        .await
        .expect("tcp");
    let wrong = PairingKey::from_bytes([0x11; 32]);
    let err = transport::connect(stream, &wrong, &hello())
        .await
        .expect_err("refused");
    assert!(matches!(err, TransportError::WrongKey(_)), "{err}");
    // The acquisition is still spooled: it went to nobody.
    let _ = d.stop.take().map(|s| s.send(()));
    let spool_after = d.running.task.await.expect("stops");
    assert_eq!(spool_after.len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn host_dropping_mid_transfer_loses_and_duplicates_nothing() {
    let spool = tempfile::tempdir().expect("tempdir");
    let out = tempfile::tempdir().expect("tempdir");
    let mut d = start_daemon(sim_session(3, 7), spool.path()).await;
    let session = 0xd00d_u128;
    // A host that opens the session, takes the first acquisition without acknowledging, drops.
    let stream = tokio::net::TcpStream::connect(d.running.addr)
        .await
        .expect("tcp");
    let (mut conn, _) = transport::connect(stream, &test_key(), &hello())
        .await
        .expect("connect");
    conn.send(&Message::SessionStart(SessionStart {
        session: SessionId(session),
        arm_side: ArmSide::Right,
        expected_captures: 3,
    }))
    .await
    .expect("start");
    let _started = conn.recv().await.expect("recv");
    press(&mut d, 0).await;
    let first = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            if let Ok(Some(Message::Acquisition(a))) = conn.recv().await {
                return a;
            }
        }
    })
    .await
    .expect("first acquisition");
    assert_eq!(first.id.seq, 1);
    drop(conn); // mid-session, unacknowledged
    press(&mut d, 1).await; // captured while no host is connected
    // The real host reconnects to the same session.
    let dest = out.path().join("s");
    let opts = options(d.running.addr, &dest, 3, session);
    let host = tokio::spawn(async move { capture(&opts).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    press(&mut d, 2).await;
    let outcome = tokio::time::timeout(Duration::from_secs(60), host)
        .await
        .expect("host finishes")
        .expect("join")
        .expect("capture");
    let seqs: Vec<u32> = outcome
        .received
        .iter()
        .map(|r| r.acquisition.id.seq)
        .collect();
    let mut sorted = seqs.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, vec![1, 2, 3], "each exactly once: {seqs:?}");
    assert_eq!(
        Session::open(&dest)
            .expect("verifies")
            .manifest
            .acquisitions
            .len(),
        3
    );
    tokio::time::sleep(Duration::from_millis(500)).await;
    let _ = d.stop.take().map(|s| s.send(()));
    assert!(d.running.task.await.expect("stops").is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_during_capture_leaves_the_spool_intact_for_the_restart() {
    let spool = tempfile::tempdir().expect("tempdir");
    let sim = sim_session(1, 8);
    let mut d = start_daemon(sim.clone(), spool.path()).await;
    sim.pose(0, false).expect("pose");
    d.running.triggers.fire(TriggerSource::Script);
    // SIGTERM arrives while the capture runs.
    tokio::time::sleep(Duration::from_millis(20)).await;
    let _ = d.stop.take().map(|s| s.send(()));
    let spool_after = d.running.task.await.expect("stops");
    assert_eq!(
        spool_after.len(),
        1,
        "the capture in progress finished and was spooled"
    );
    drop(spool_after);
    // Restart on the same spool: it opens clean and the host receives the acquisition.
    let reopened = Spool::open(spool.path()).expect("consistent spool");
    let pending = reopened.pending();
    assert_eq!(pending.len(), 1);
    let body = reopened.get(pending[0]).expect("complete entry");
    assert!(matches!(
        decode_messages(&body).expect("decodes").first(),
        Some(Message::Acquisition(_))
    ));
    drop(reopened);
    let d2 = start_daemon(sim, spool.path()).await;
    let stream = tokio::net::TcpStream::connect(d2.running.addr)
        .await
        .expect("tcp");
    let (mut conn, _) = transport::connect(stream, &test_key(), &hello())
        .await
        .expect("connect");
    let got = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            if let Ok(Some(Message::Acquisition(a))) = conn.recv().await {
                return a;
            }
        }
    })
    .await
    .expect("resent after restart");
    assert_eq!(got.id.seq, pending[0].seq);
}
