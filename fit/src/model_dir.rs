//! The model directory (INTERFACES.md): `model.glb`, `model.stl`, `model.ply`,
//! `keypoints.json`, `fit.json`, `model.png`, and with `--stages` `posed.glb` and `posed.ply`.
//!
//! Built in `DIR.partial`, then renamed to `DIR` in one step
//! ([`limbrig_geometry::fsio::rename_dir_new`]), so a reader sees the whole directory or none;
//! an existing `DIR` (or a leftover `DIR.partial`) is never touched. The model's checks run
//! before anything is written: a model that fails one is an error, not a file.

use std::path::{Path, PathBuf};

use glam::Vec3;
use limbrig_geometry::keypoints::{KEYPOINT_COUNT, KEYPOINT_NAMES};
use limbrig_geometry::ply::{PlyFormat, PlyVertices, encode_ply};

use crate::check::{ModelChecks, check};
use crate::export::{self, ExportError};
use crate::pose::KeypointUse;
use crate::subdiv::RigMesh;
use crate::{FitInput, FitResult, KeypointSource};

/// Errors from writing the model directory.
#[derive(Debug, thiserror::Error)]
pub enum ModelDirError {
    /// The output exists.
    #[error("{0} exists; the fit never overwrites a model: choose a new --out")]
    Exists(PathBuf),
    /// A leftover partial directory exists.
    #[error("{0} is left over from an interrupted fit; remove it, then run again")]
    Partial(PathBuf),
    /// The output has no usable name.
    #[error("{0} has no directory name; give --out a new directory's path")]
    BadName(PathBuf),
    /// I/O.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Export.
    #[error(transparent)]
    Export(#[from] ExportError),
    /// The model failed a check.
    #[error("the fitted model fails a check ({0}); nothing was written")]
    Check(String),
    /// PLY encoding.
    #[error("cannot encode {path}: {message}")]
    Ply {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// Picture.
    #[error(transparent)]
    Preview(#[from] limbrig_preview::PreviewError),
}

/// What [`write`] produced.
#[derive(Debug, Clone)]
pub struct Written {
    /// The directory.
    pub dir: PathBuf,
    /// Files written, in order.
    pub files: Vec<String>,
    /// The model's checks.
    pub checks: ModelChecks,
    /// `fit.json`'s content.
    pub fit_json: serde_json::Value,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ModelDirError + '_ {
    move |source| ModelDirError::Io {
        path: path.to_owned(),
        source,
    }
}

fn ply_bytes(m: &RigMesh, path: &Path) -> Result<Vec<u8>, ModelDirError> {
    let normals = crate::surface::vertex_normals(&m.positions, &m.triangles);
    let mut out = Vec::new();
    encode_ply(
        &mut out,
        PlyVertices {
            positions: &m.positions,
            normals: Some(&normals),
            colors: None,
            confidence: None,
            scalars: &[],
        },
        &m.triangles,
        PlyFormat::BinaryLittleEndian,
    )
    .map_err(|e| ModelDirError::Ply {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    Ok(out)
}

/// `keypoints.json` of the model: the keypoints used, each marked measured, overridden,
/// from the scan, derived from the measured neighbours, or from the template.
#[must_use]
pub fn keypoints_json(result: &FitResult, input: &FitInput) -> serde_json::Value {
    let entries: Vec<serde_json::Value> = (0..KEYPOINT_COUNT)
        .map(|i| {
            let source = match (result.pose.sources[i], input.sources[i]) {
                (KeypointUse::Measured, KeypointSource::Override) => "override",
                (KeypointUse::Measured, _) => "measured",
                (KeypointUse::Override, _) => "override",
                (KeypointUse::Scan, _) => "scan",
                (KeypointUse::Template, _) => "template",
                (KeypointUse::Derived, _) => "derived",
            };
            serde_json::json!({
                "index": i,
                "name": KEYPOINT_NAMES[i],
                "position": result.pose.keypoints[i].to_array(),
                "source": source,
            })
        })
        .collect();
    serde_json::json!({
        "format": "limbrig-keypoints/1",
        "frame": "scan",
        "units": "m",
        "keypoints": entries,
    })
}

/// `fit.json`.
#[must_use]
pub fn fit_json(
    result: &FitResult,
    scan_dir: &str,
    checks: &ModelChecks,
    timings_ms: &[(String, f64)],
) -> serde_json::Value {
    let bones = result.template.bones();
    let modifiers: serde_json::Map<String, serde_json::Value> = result
        .modifiers
        .iter()
        .map(|(n, v)| (n.clone(), serde_json::json!(v)))
        .collect();
    let joints: Vec<serde_json::Value> = bones
        .iter()
        .zip(&result.pose.joints)
        .map(|(b, (h, t))| {
            serde_json::json!({"bone": b.name, "head": h.to_array(), "tail": t.to_array()})
        })
        .collect();
    let timings: serde_json::Map<String, serde_json::Value> = timings_ms
        .iter()
        .map(|(n, v)| (n.clone(), serde_json::json!(v)))
        .collect();
    serde_json::json!({
        "format": "limbrig-fit/1",
        "side": result.side.name(),
        "scan_dir": scan_dir,
        "method": result.method,
        "modifiers": modifiers,
        "stages": result.stages,
        "surface_rounds": result.rounds,
        "schedule": crate::surface::SCHEDULE,
        "timings_ms": timings,
        "joints": joints,
        "checks": checks,
        "repair": result.repair,
        "hand_search": result.hand_search,
        "warnings": result.warnings,
        "vertices": result.model.positions.len(),
        "triangles": result.model.triangles.len(),
    })
}

/// Points on the triangles about `spacing` apart, with their face normals (for the picture).
fn surface_samples(m: &RigMesh, spacing: f32) -> (Vec<Vec3>, Vec<Vec3>) {
    let normals = crate::surface::vertex_normals(&m.positions, &m.triangles);
    let mut pts = Vec::new();
    let mut nrm = Vec::new();
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| m.positions[i as usize]);
        let [na, nb, nc] = t.map(|i| normals[i as usize]);
        let e = a.distance(b).max(b.distance(c)).max(c.distance(a));
        let k = ((e / spacing).ceil() as usize).clamp(1, 12);
        for i in 0..=k {
            for j in 0..=(k - i) {
                let (u, v) = (i as f32 / k as f32, j as f32 / k as f32);
                let w = 1.0 - u - v;
                pts.push(a * w + b * u + c * v);
                nrm.push((na * w + nb * u + nc * v).normalize_or(Vec3::Z));
            }
        }
    }
    (pts, nrm)
}

/// The model's files for CAD and animation: `model.glb`, `model.stl`, `model.ply` (`partial`
/// is the directory they will be written in, for the PLY writer's messages).
fn model_files(
    result: &FitResult,
    partial: &Path,
) -> Result<Vec<(&'static str, Vec<u8>)>, ModelDirError> {
    let glb = mesh_glb(result, &result.model)?;
    let stl = export::stl_mm(&result.model.positions, &result.model.triangles);
    let ply = ply_bytes(&result.model, &partial.join("model.ply"))?;
    Ok(vec![
        ("model.glb", glb),
        ("model.stl", stl),
        ("model.ply", ply),
    ])
}

/// `mesh` (the model or the posed template) rigged with the fit's skeleton, as glTF bytes.
fn mesh_glb(result: &FitResult, mesh: &RigMesh) -> Result<Vec<u8>, ModelDirError> {
    let label = format!("arm-{}", result.side.name());
    Ok(export::glb(
        &result.template,
        mesh,
        &result.pose.joints,
        &result.pose.frames,
        &label,
    )?)
}

/// `model.png`: the model from three sides, its keypoints marked.
fn model_picture(result: &FitResult) -> Result<limbrig_geometry::RgbImage, ModelDirError> {
    let (pts, nrm) = surface_samples(&result.model, 0.0008);
    let markers: Vec<(Vec3, [u8; 3])> = result
        .pose
        .keypoints
        .iter()
        .enumerate()
        .map(|(i, p)| (*p, limbrig_preview::digit_colour(i.min(20))))
        .collect();
    Ok(limbrig_preview::render(
        &limbrig_preview::Scene {
            points: &pts,
            colours: None,
            normals: Some(&nrm),
            markers: &markers,
        },
        limbrig_preview::DEFAULT_TILE,
    )?)
}

/// Write the model directory for `result` at `out` (see the module docs).
///
/// # Errors
/// [`ModelDirError`]; on any error nothing is left at `out` and the partial directory is
/// removed.
pub fn write(
    result: &FitResult,
    input: &FitInput,
    scan_dir: &str,
    out: &Path,
    stages: bool,
    timings_ms: &[(String, f64)],
) -> Result<Written, ModelDirError> {
    let Some(name) = out.file_name() else {
        return Err(ModelDirError::BadName(out.to_owned()));
    };
    if std::fs::symlink_metadata(out).is_ok() {
        return Err(ModelDirError::Exists(out.to_owned()));
    }
    let partial = out.with_file_name(format!("{}.partial", name.to_string_lossy()));
    // The picture (a third of this step) is drawn while the model is checked and encoded.
    let (picture, checked) = rayon::join(
        || model_picture(result),
        || (check(&result.model), model_files(result, &partial)),
    );
    let (checks, encoded) = checked;
    if let Some(f) = checks.failure() {
        return Err(ModelDirError::Check(f));
    }
    if std::fs::symlink_metadata(&partial).is_ok() {
        return Err(ModelDirError::Partial(partial));
    }
    std::fs::create_dir(&partial).map_err(io(&partial))?;
    let result_files = (|| -> Result<(Vec<String>, serde_json::Value), ModelDirError> {
        let mut files = Vec::new();
        let mut put = |file: &str, bytes: &[u8]| -> Result<(), ModelDirError> {
            let p = partial.join(file);
            limbrig_geometry::fsio::write_atomic(&p, bytes).map_err(io(&p))?;
            files.push(file.to_owned());
            Ok(())
        };
        for (file, bytes) in encoded? {
            put(file, &bytes)?;
        }
        let kp = keypoints_json(result, input);
        put("keypoints.json", &json_bytes(&kp))?;
        let fj = fit_json(result, scan_dir, &checks, timings_ms);
        put("fit.json", &json_bytes(&fj))?;
        if stages {
            put("posed.glb", &mesh_glb(result, &result.posed)?)?;
            put(
                "posed.ply",
                &ply_bytes(&result.posed, &partial.join("posed.ply"))?,
            )?;
        }
        limbrig_preview::write_png(&partial.join("model.png"), &picture?)?;
        files.push("model.png".into());
        Ok((files, fj))
    })();
    let (files, fit_json) = match result_files {
        Ok(f) => f,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(e);
        }
    };
    if let Err(e) = limbrig_geometry::fsio::rename_dir_new(&partial, out) {
        let _ = std::fs::remove_dir_all(&partial);
        return Err(if e.kind() == std::io::ErrorKind::AlreadyExists {
            ModelDirError::Exists(out.to_owned())
        } else {
            ModelDirError::Io {
                path: out.to_owned(),
                source: e,
            }
        });
    }
    Ok(Written {
        dir: out.to_owned(),
        files,
        checks,
        fit_json,
    })
}

fn json_bytes(v: &serde_json::Value) -> Vec<u8> {
    let mut b = serde_json::to_vec_pretty(v).unwrap_or_default();
    b.push(b'\n');
    b
}
