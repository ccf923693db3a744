//! Calibration files as a technician might find them on disk after a bad edit, a partial copy
//! or a newer tool: each is refused by `Calibration::load` with a message naming the file and
//! the field.

use std::path::{Path, PathBuf};

use glam::DVec3;
use limbrig_calibration::{Calibration, CameraCalibration, Extrinsics, Intrinsics, RingFrame};
use limbrig_geometry::RigidTransform;

fn sample() -> Calibration {
    let cameras = (0..3u32)
        .map(|i| CameraCalibration {
            serial: format!("82122212{:04}", 514 + i),
            depth_intrinsics: Intrinsics::pinhole(1280, 720, 895.0 + f64::from(i), 895.5),
            color_intrinsics: Intrinsics::pinhole(1920, 1080, 1386.0, 1386.0),
            extrinsics: Extrinsics {
                ring_from_depth: RigidTransform::from_scaled_axis(
                    DVec3::new(0.3, -1.2 + f64::from(i), 0.7),
                    DVec3::new(0.1 * f64::from(i), 0.3, -0.01),
                ),
                depth_from_color: RigidTransform::from_translation(DVec3::new(0.015, 0.0, 0.0)),
            },
            residual_rms_mm: 0.02,
            spheres_used: 18,
            placements_used: 3,
        })
        .collect();
    Calibration {
        created_utc: "2026-12-14T20:49:18Z".into(),
        target: "limbrig-sphere-tree-7".into(),
        ring_frame: RingFrame::Nominal,
        seam_rms_mm: 0.02,
        placements: 3,
        cameras,
    }
}

/// Save the sample, apply `edit` to the text of the file and load it back; the error text.
fn load_edited(edit: impl Fn(&str) -> String) -> (PathBuf, String) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("calibration.toml");
    sample().save(&path).expect("the sample is valid");
    let text = std::fs::read_to_string(&path).expect("read back");
    let edited = edit(&text);
    assert_ne!(edited, text, "the edit changed nothing");
    std::fs::write(&path, edited).expect("write edited");
    let e = Calibration::load(&path)
        .expect_err("an edited file must be refused")
        .to_string();
    assert!(
        e.contains(&path.display().to_string()),
        "no file name in: {e}"
    );
    // Keep the directory until the error is formatted.
    drop(dir);
    (path, e)
}

/// Drop the `n`-th line (0-based count of matches) starting with `prefix`.
fn drop_line(text: &str, prefix: &str, n: usize) -> String {
    let mut seen = 0;
    text.lines()
        .filter(|l| {
            if l.starts_with(prefix) {
                seen += 1;
                seen - 1 != n
            } else {
                true
            }
        })
        .map(|l| format!("{l}\n"))
        .collect()
}

/// Replace the `n`-th line starting with `prefix` by `f(line)`.
fn edit_line(text: &str, prefix: &str, n: usize, f: impl Fn(&str) -> String) -> String {
    let mut seen = 0;
    text.lines()
        .map(|l| {
            if l.starts_with(prefix) {
                seen += 1;
                if seen - 1 == n {
                    return format!("{}\n", f(l));
                }
            }
            format!("{l}\n")
        })
        .collect()
}

#[test]
fn the_sample_round_trips() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("c.toml");
    sample().save(&path).expect("save");
    let back = Calibration::load(&path).expect("load");
    assert_eq!(back.id().expect("id"), sample().id().expect("id"));
}

#[test]
fn a_missing_field_is_named() {
    // The second camera's depth fx (a nested table), a transform's translation, a top-level
    // field and a camera's serial.
    for (prefix, n, field) in [
        ("fx =", 2, "fx"),
        ("translation_m =", 3, "translation_m"),
        ("created_utc =", 0, "created_utc"),
        ("serial =", 1, "serial"),
        ("rotation =", 0, "rotation"),
    ] {
        let (_, e) = load_edited(|t| drop_line(t, prefix, n));
        assert!(
            e.contains(&format!("missing field `{field}`")),
            "{field}: {e}"
        );
    }
    let (_, e) = load_edited(|t| drop_line(t, "version =", 0));
    assert!(e.contains("no `version` field"), "{e}");
}

#[test]
fn a_wrong_version_is_named() {
    for v in ["0", "2", "99"] {
        let (_, e) = load_edited(|t| t.replacen("version = 1\n", &format!("version = {v}\n"), 1));
        assert!(
            e.contains(&format!("version {v}")) && e.contains("reads version 1"),
            "{e}"
        );
    }
    let (_, e) = load_edited(|t| t.replacen("version = 1\n", "version = \"1\"\n", 1));
    assert!(e.contains("version") && e.contains("integer"), "{e}");
}

#[test]
fn a_non_orthonormal_rotation_is_named_with_its_camera() {
    // Camera 1's ring_from_depth scaled by 1 % (a typo in one digit does the same).
    let (_, e) = load_edited(|t| {
        edit_line(t, "rotation =", 2, |l| {
            let nums: Vec<f64> = l
                .trim_start_matches("rotation =")
                .replace(['[', ']'], "")
                .split(',')
                .map(|x| x.trim().parse::<f64>().expect("number") * 1.01)
                .collect();
            format!(
                "rotation = [[{}, {}, {}], [{}, {}, {}], [{}, {}, {}]]",
                nums[0], nums[1], nums[2], nums[3], nums[4], nums[5], nums[6], nums[7], nums[8]
            )
        })
    });
    assert!(
        e.contains("cameras[1].ring_from_depth is not a rigid transform"),
        "{e}"
    );
    // A mirror (determinant -1) in camera 2's ring_from_depth.
    let (_, e) = load_edited(|t| {
        edit_line(t, "rotation =", 4, |l| {
            let nums: Vec<f64> = l
                .trim_start_matches("rotation =")
                .replace(['[', ']'], "")
                .split(',')
                .map(|x| x.trim().parse::<f64>().expect("number"))
                .collect();
            format!(
                "rotation = [[{}, {}, {}], [{}, {}, {}], [{}, {}, {}]]",
                -nums[0], -nums[1], -nums[2], nums[3], nums[4], nums[5], nums[6], nums[7], nums[8]
            )
        })
    });
    assert!(e.contains("cameras[2].ring_from_depth"), "{e}");
}

#[test]
fn a_missing_file_names_the_path() {
    let p = Path::new("/nonexistent/limbrig/calibration.toml");
    let e = Calibration::load(p).expect_err("no such file").to_string();
    assert!(e.contains("/nonexistent/limbrig/calibration.toml"), "{e}");
}
