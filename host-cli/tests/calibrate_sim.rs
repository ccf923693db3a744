//! Acceptance of issue 5 on the simulated ring (limbrig-sim, default D415 error model, 1280x720,
//! 1 mm depth units, as-built camera mounts): `limbrig calibrate --sim --json` for 20 seeds; every
//! camera's recovered pose within 0.05 deg and 0.2 mm of the truth (after removing the ring-frame
//! gauge, and relative to camera 0), and the seam on the target <= 0.2 mm RMS. Then
//! `calibrate check` on the stored file passes, and the daemon path refuses clearly.
//!
//! Prints the worst case (run with `--nocapture` to see it).

use std::process::Command;

fn limbrig(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_limbrig"))
        .args(args)
        .output()
        .expect("the limbrig binary runs")
}

#[test]
fn twenty_seeds_recover_the_rig_within_tolerance() {
    let dir = tempfile::tempdir().expect("temp dir");
    let seeds: Vec<u64> = (1..=20).collect();
    let results: Vec<(u64, serde_json::Value)> = std::thread::scope(|s| {
        let handles: Vec<_> = seeds
            .chunks(10)
            .map(|chunk| {
                let dir = dir.path().to_path_buf();
                s.spawn(move || {
                    chunk
                        .iter()
                        .map(|&seed| {
                            let out = dir.join(format!("cal-{seed}.toml"));
                            let o = limbrig(&[
                                "calibrate",
                                "--sim",
                                "--seed",
                                &seed.to_string(),
                                "--json",
                                "--out",
                                out.to_str().expect("utf-8 path"),
                            ]);
                            assert!(
                                o.status.success(),
                                "seed {seed}: {}",
                                String::from_utf8_lossy(&o.stderr)
                            );
                            (
                                seed,
                                serde_json::from_slice(&o.stdout).expect("JSON report"),
                            )
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("worker"))
            .collect()
    });
    let (mut worst_rot, mut worst_trans, mut worst_seam) = ((0.0, 0), (0.0, 0), (0.0, 0));
    for (seed, r) in &results {
        let seam = r["seam_rms_mm"].as_f64().expect("seam");
        assert!(seam <= 0.2, "seed {seed}: seam {seam} mm");
        if seam > worst_seam.0 {
            worst_seam = (seam, *seed);
        }
        for c in r["cameras"].as_array().expect("cameras") {
            let t = &c["truth"];
            let rot = t["rotation_deg"]
                .as_f64()
                .expect("rot")
                .max(t["relative_rotation_deg"].as_f64().expect("rel rot"));
            let tr = t["translation_mm"]
                .as_f64()
                .expect("tr")
                .max(t["relative_translation_mm"].as_f64().expect("rel tr"));
            assert!(
                rot <= 0.05 && tr <= 0.2,
                "seed {seed} camera {}: {rot} deg, {tr} mm",
                c["camera"]
            );
            if rot > worst_rot.0 {
                worst_rot = (rot, *seed);
            }
            if tr > worst_trans.0 {
                worst_trans = (tr, *seed);
            }
        }
    }
    println!(
        "worst over 20 seeds: rotation {:.4} deg (seed {}), translation {:.4} mm (seed {}), seam {:.4} mm RMS (seed {})",
        worst_rot.0, worst_rot.1, worst_trans.0, worst_trans.1, worst_seam.0, worst_seam.1
    );

    // The stored calibration passes its check on the same ring.
    let cal = dir.path().join("cal-3.toml");
    let o = limbrig(&[
        "calibrate",
        "check",
        "--sim",
        "--seed",
        "3",
        "--calibration",
        cal.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("the calibration is good"), "{text}");
    // ...and is refused on another ring (other serials).
    let o = limbrig(&[
        "calibrate",
        "check",
        "--sim",
        "--seed",
        "4",
        "--calibration",
        cal.to_str().expect("utf-8"),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("the calibration is for cameras"));
}

#[test]
fn daemon_path_and_missing_source_are_refused_clearly() {
    let o = limbrig(&[
        "calibrate",
        "--daemon",
        "127.0.0.1:7878",
        "--out",
        "/nonexistent/x.toml",
    ]);
    assert!(!o.status.success());
    // No ring listens and no pairing key is given: the first thing missing is named.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("pairing key") || err.contains("127.0.0.1:7878"),
        "{err}"
    );
    let o = limbrig(&["calibrate", "--out", "/nonexistent/x.toml"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--sim"));
}

#[test]
fn check_flags_a_knocked_camera_for_recalibration() {
    let dir = tempfile::tempdir().expect("temp dir");
    let fresh = dir.path().join("fresh.toml");
    let o = limbrig(&[
        "calibrate",
        "--sim",
        "--seed",
        "7",
        "--out",
        fresh.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The ring is knocked: camera 1 turns by 0.5 deg and shifts by 1 mm.
    let mut cal = limbrig_calibration::Calibration::load(&fresh).expect("fresh calibration");
    let k = &mut cal.cameras[1].extrinsics.ring_from_depth;
    *k = limbrig_geometry::RigidTransform::from_scaled_axis(
        glam::DVec3::new(0.3, -1.0, 0.6).normalize() * 0.5_f64.to_radians(),
        glam::DVec3::new(0.0, 0.0006, -0.0008),
    ) * *k;
    let knocked = dir.path().join("knocked.toml");
    cal.save(&knocked).expect("save knocked");
    let check = |file: &std::path::Path| {
        let o = limbrig(&[
            "calibrate",
            "check",
            "--sim",
            "--seed",
            "7",
            "--json",
            "--calibration",
            file.to_str().expect("utf-8"),
        ]);
        let report =
            serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("JSON check report");
        // Exit 0: measured and good; 3: measured, recalibrate (`limbrig calibrate --help`).
        let expected = if report["recalibrate"] == true { 3 } else { 0 };
        assert_eq!(
            o.status.code(),
            Some(expected),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        report
    };
    let good = check(&fresh);
    assert_eq!(good["recalibrate"], false, "{good:#}");
    let bad = check(&knocked);
    assert_eq!(bad["recalibrate"], true, "{bad:#}");
    let verdict = bad["verdict"].as_str().expect("verdict");
    assert!(verdict.contains("recalibrate"), "{verdict}");
    let seam = bad["seam"]["rms_mm"].as_f64().expect("seam");
    assert!(seam > 0.3, "knocked seam {seam} mm");
    println!("fresh: {}\nknocked: {verdict}", good["verdict"]);
}
