//! Writing a simulated capture to a directory for people to look at: per camera 16-bit depth
//! PNG and RGB PNG, the deprojected clouds in the world frame (PLY), the truth mesh (PLY), the
//! truth keypoints and camera poses (JSON) and a `summary.json`.
//!
//! PLY goes through `limbrig_geometry::ply` (binary little-endian); every file is written to a
//! temporary name, synced and renamed.

use std::fs;
use std::path::{Path, PathBuf};

use glam::{DVec3, Vec3};
use limbrig_geometry::ply::{PlyError, PlyFormat, PlyVertices, write_ply};
use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};
use serde::Serialize;

use crate::patient::{
    BodySize, KEYPOINT_NAMES, Measurements, Patient, PatientError, PatientParams, Preset, Side,
};
use crate::ring::{DeviceError, RingConfig, RingError, SimRing};
use crate::scene::{Scene, SceneError};
use crate::session::{self, SessionConfig};

/// Errors from writing a capture.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The output directory exists and is not empty.
    #[error("output directory {0} exists and is not empty; choose another or pass --force")]
    NotEmpty(PathBuf),
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// PNG encoding failed.
    #[error("cannot encode {path}: {message}")]
    Png {
        /// The file.
        path: PathBuf,
        /// Cause.
        message: String,
    },
    /// Patient.
    #[error(transparent)]
    Patient(#[from] PatientError),
    /// Ring.
    #[error(transparent)]
    Ring(#[from] RingError),
    /// Scene.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// A camera failed.
    #[error("camera {camera}: {source}")]
    Device {
        /// Camera index.
        camera: usize,
        /// Cause.
        source: DeviceError,
    },
    /// A PLY file could not be written.
    #[error(transparent)]
    Ply(#[from] PlyError),
    /// JSON.
    #[error("cannot serialise {0}")]
    Json(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Write `bytes` to `path` atomically (temporary file in the same directory, then rename).
///
/// # Errors
/// [`OutputError::Io`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    limbrig_geometry::fsio::write_atomic(path, bytes).map_err(io_err(path))
}

/// Encode a depth image as a 16-bit greyscale PNG (raw counts, big-endian as PNG requires).
///
/// # Errors
/// [`OutputError::Png`].
pub fn depth_png(depth: &DepthImage, path: &Path) -> Result<Vec<u8>, OutputError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, depth.width(), depth.height());
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().map_err(|e| png_err(path, &e))?;
        let bytes: Vec<u8> = depth.data().iter().flat_map(|v| v.to_be_bytes()).collect();
        w.write_image_data(&bytes).map_err(|e| png_err(path, &e))?;
    }
    Ok(out)
}

/// A false-colour view of a depth image for people: near red/yellow, far blue, no data black.
#[must_use]
pub fn depth_preview(depth: &DepthImage) -> RgbImage {
    let valid: Vec<f32> = depth
        .data()
        .iter()
        .filter(|&&v| v > 0)
        .map(|&v| f32::from(v))
        .collect();
    let (lo, hi) = valid
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let span = (hi - lo).max(1.0);
    let mut img = RgbImage::black(depth.width(), depth.height());
    for (i, &v) in depth.data().iter().enumerate() {
        if v == 0 {
            continue;
        }
        let t = (f32::from(v) - lo) / span;
        // A simple warm-to-cool ramp.
        let r = (255.0 * (1.0 - t).powf(0.8)) as u8;
        let g = (255.0 * (1.0 - (2.0 * t - 1.0).abs()).max(0.0).powf(0.6)) as u8;
        let b = (255.0 * t.powf(0.8)) as u8;
        let x = (i % depth.width() as usize) as u32;
        let y = (i / depth.width() as usize) as u32;
        img.put(x, y, [r, g, b]);
    }
    img
}

/// Encode an RGB image as an 8-bit PNG.
///
/// # Errors
/// [`OutputError::Png`].
pub fn rgb_png(img: &RgbImage, path: &Path) -> Result<Vec<u8>, OutputError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, img.width(), img.height());
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().map_err(|e| png_err(path, &e))?;
        w.write_image_data(img.data())
            .map_err(|e| png_err(path, &e))?;
    }
    Ok(out)
}

fn png_err(path: &Path, e: &dyn std::fmt::Display) -> OutputError {
    OutputError::Png {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Where the patient comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum PatientSource {
    /// A preset.
    Preset(Preset),
    /// A TOML parameter file.
    File(PathBuf),
}

impl PatientSource {
    /// A preset name, or otherwise a path to a TOML file.
    #[must_use]
    pub fn parse(s: &str) -> Self {
        s.parse::<Preset>()
            .map_or_else(|_| Self::File(PathBuf::from(s)), Self::Preset)
    }
}

/// Options of `limbrig sim render`.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Patient.
    pub patient: PatientSource,
    /// Side override.
    pub side: Option<Side>,
    /// Size override (presets only).
    pub size: Option<BodySize>,
    /// Seed.
    pub seed: u64,
    /// Number of acquisitions to render (1 = the first of the scripted session).
    pub acquisitions: usize,
    /// Replace a non-empty output directory.
    pub force: bool,
}

/// Per-camera summary.
#[derive(Debug, Clone, Serialize)]
pub struct CameraSummary {
    /// Acquisition.
    pub acquisition: usize,
    /// Camera index.
    pub camera: usize,
    /// Serial.
    pub serial: String,
    /// Valid depth points.
    pub points: usize,
    /// Fraction of depth pixels with no data.
    pub invalid_fraction: f64,
    /// Pixels lost to grazing angles, the occlusion shadow, holes; flying pixels made.
    pub grazing: usize,
    /// Shadow pixels.
    pub shadow: usize,
    /// Hole pixels.
    pub holes: usize,
    /// Flying pixels.
    pub flying: usize,
    /// Device timestamp of the depth frame, microseconds.
    pub depth_timestamp_us: i64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Patient label.
    pub patient: String,
    /// Measurements on the truth mesh.
    pub measurements: Measurements,
    /// Truth mesh size.
    pub mesh_vertices: usize,
    /// Truth mesh triangles.
    pub mesh_triangles: usize,
    /// Open or non-manifold edges of the truth mesh.
    pub mesh_defect_edges: usize,
    /// Per camera and acquisition.
    pub cameras: Vec<CameraSummary>,
}

#[derive(Serialize)]
struct Keypoint {
    index: usize,
    name: &'static str,
    world: [f64; 3],
}

#[derive(Serialize)]
struct CameraTruth {
    camera: usize,
    serial: String,
    firmware: String,
    ring_from_depth: [[f64; 4]; 4],
    depth_from_color: [[f64; 4]; 4],
    depth_intrinsics: limbrig_calibration::Intrinsics,
    color_intrinsics: limbrig_calibration::Intrinsics,
    depth_units: f32,
}

#[derive(Serialize)]
struct AcqTruth {
    acquisition: usize,
    trigger_us: i64,
    world_from_ring: [[f64; 4]; 4],
    world_from_patient: [[f64; 4]; 4],
    world_from_depth: Vec<[[f64; 4]; 4]>,
}

#[derive(Serialize)]
struct PosesFile {
    cameras: Vec<CameraTruth>,
    acquisitions: Vec<AcqTruth>,
}

fn json<T: Serialize>(v: &T, what: &str) -> Result<Vec<u8>, OutputError> {
    serde_json::to_vec_pretty(v).map_err(|e| OutputError::Json(format!("{what}: {e}")))
}

fn prepare_dir(out: &Path, force: bool) -> Result<(), OutputError> {
    if out.exists() {
        let non_empty = fs::read_dir(out).map_err(io_err(out))?.next().is_some();
        if non_empty && !force {
            return Err(OutputError::NotEmpty(out.to_path_buf()));
        }
    }
    fs::create_dir_all(out).map_err(io_err(out))
}

/// Build the patient an options set asks for.
///
/// # Errors
/// [`PatientError`].
pub fn patient_params(opts: &RenderOptions) -> Result<PatientParams, PatientError> {
    let mut p = match &opts.patient {
        PatientSource::Preset(pr) => PatientParams::preset(
            *pr,
            opts.size.unwrap_or_default(),
            opts.side.unwrap_or_default(),
        ),
        PatientSource::File(f) => PatientParams::from_file(f)?,
    };
    if let Some(s) = opts.side {
        p.side = s;
    }
    Ok(p)
}

/// Render a capture and write it to `out` (see the module docs). Returns the summary.
///
/// # Errors
/// [`OutputError`]: a non-empty `out` without `force`, a bad patient, I/O.
pub fn render_to_dir(opts: &RenderOptions, out: &Path) -> Result<Summary, OutputError> {
    let params = patient_params(opts)?;
    params.validate()?;
    prepare_dir(out, opts.force)?;
    let patient = Patient::build(&params)?;
    let session_cfg = SessionConfig {
        acquisitions: opts.acquisitions.max(1),
        seed: opts.seed,
        ..SessionConfig::default()
    };
    let plan = session::plan(
        &SessionConfig {
            acquisitions: 6.max(session_cfg.acquisitions),
            ..session_cfg.clone()
        },
        &params,
    );
    let ring_cfg = RingConfig {
        seed: opts.seed,
        ..RingConfig::default()
    };
    let mut ring = SimRing::new(ring_cfg, &Scene::room())?;
    let mut cameras = Vec::new();
    let mut acq_truth = Vec::new();
    for acq in plan.iter().take(session_cfg.acquisitions) {
        let posed = session::posed_patient(&patient, acq)?;
        let mut scene = Scene::room();
        scene.add_patient(&posed, &acq.world_from_patient)?;
        ring.set_scene(&scene)?;
        ring.set_pose(
            acq.world_from_ring,
            DVec3::from_array(acq.ring_velocity_mps),
            DVec3::ZERO,
        );
        let dir = out.join(format!("acq_{:02}", acq.index));
        fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let mut world_from_depth = Vec::new();
        for (i, frame) in ring.frameset(acq.trigger_us).into_iter().enumerate() {
            let frame = frame.map_err(|source| OutputError::Device { camera: i, source })?;
            let p = dir.join(format!("cam{i}_depth.png"));
            write_atomic(&p, &depth_png(&frame.depth, &p)?)?;
            let p = dir.join(format!("cam{i}_depth_preview.png"));
            write_atomic(&p, &rgb_png(&depth_preview(&frame.depth), &p)?)?;
            if let Some(c) = &frame.color {
                let p = dir.join(format!("cam{i}_color.png"));
                write_atomic(&p, &rgb_png(c, &p)?)?;
            }
            let k = ring.camera_infos()[i].depth_intrinsics;
            let pts: Vec<Vec3> = crate::render::deproject(&frame.depth, &k)
                .into_iter()
                .map(|q| {
                    frame
                        .truth_world_from_depth
                        .transform_point(q.as_dvec3())
                        .as_vec3()
                })
                .collect();
            let p = dir.join(format!("cam{i}_cloud_world.ply"));
            write_ply(
                &p,
                PlyVertices {
                    positions: &pts,
                    normals: None,
                    colors: None,
                    confidence: None,
                    scalars: &[],
                },
                &[],
                PlyFormat::BinaryLittleEndian,
            )?;
            cameras.push(CameraSummary {
                acquisition: acq.index,
                camera: i,
                serial: frame.serial.clone(),
                points: pts.len(),
                invalid_fraction: frame.depth.invalid_fraction(),
                grazing: frame.stats.grazing,
                shadow: frame.stats.shadow,
                holes: frame.stats.holes,
                flying: frame.stats.flying,
                depth_timestamp_us: frame.depth_timestamp_us,
            });
            world_from_depth.push(frame.truth_world_from_depth.to_rows());
        }
        acq_truth.push(AcqTruth {
            acquisition: acq.index,
            trigger_us: acq.trigger_us,
            world_from_ring: acq.world_from_ring.to_rows(),
            world_from_patient: acq.world_from_patient.to_rows(),
            world_from_depth,
        });
        // The truth of a re-posed (tremor) patient differs per acquisition.
        if !acq.tremor_deg.is_empty() {
            write_truth_mesh(
                &posed,
                &acq.world_from_patient,
                &dir.join("truth_mesh_world.ply"),
            )?;
        }
    }
    let first = plan
        .first()
        .map_or(RigidTransform::IDENTITY, |a| a.world_from_patient);
    write_truth_mesh(&patient, &first, &out.join("truth_mesh_world.ply"))?;
    let keypoints: Vec<Keypoint> = patient
        .keypoints
        .iter()
        .enumerate()
        .map(|(index, k)| Keypoint {
            index,
            name: KEYPOINT_NAMES[index],
            world: first.transform_point(k.as_dvec3()).to_array(),
        })
        .collect();
    let kp = out.join("truth_keypoints.json");
    write_atomic(&kp, &json(&keypoints, "keypoints")?)?;
    let infos = ring.camera_infos();
    let poses = PosesFile {
        cameras: infos
            .iter()
            .zip(ring.ring_from_depth())
            .enumerate()
            .map(|(camera, (info, rfd))| CameraTruth {
                camera,
                serial: info.serial.clone(),
                firmware: info.firmware.clone(),
                ring_from_depth: rfd.to_rows(),
                depth_from_color: info.depth_from_color.to_rows(),
                depth_intrinsics: info.depth_intrinsics,
                color_intrinsics: info.color_intrinsics,
                depth_units: info.depth_units,
            })
            .collect(),
        acquisitions: acq_truth,
    };
    let pp = out.join("truth_poses.json");
    write_atomic(&pp, &json(&poses, "poses")?)?;
    let pf = out.join("patient.toml");
    write_atomic(&pf, params.to_toml().as_bytes())?;
    let summary = Summary {
        patient: params.name.clone(),
        measurements: patient.measurements,
        mesh_vertices: patient.mesh.vertex_count(),
        mesh_triangles: patient.mesh.triangle_count(),
        mesh_defect_edges: patient.defect_edges,
        cameras,
    };
    let sp = out.join("summary.json");
    write_atomic(&sp, &json(&summary, "summary")?)?;
    Ok(summary)
}

fn write_truth_mesh(
    patient: &Patient,
    world_from_patient: &RigidTransform,
    path: &Path,
) -> Result<(), OutputError> {
    let pts: Vec<Vec3> = patient
        .mesh
        .vertices()
        .iter()
        .map(|v| world_from_patient.transform_point(v.as_dvec3()).as_vec3())
        .collect();
    let normals: Vec<Vec3> = patient
        .mesh
        .normals()
        .unwrap_or(&[])
        .iter()
        .map(|n| world_from_patient.transform_vector(n.as_dvec3()).as_vec3())
        .collect();
    write_ply(
        path,
        PlyVertices {
            positions: &pts,
            normals: (normals.len() == pts.len()).then_some(&normals[..]),
            colors: Some(&patient.vertex_rgb),
            confidence: None,
            scalars: &[],
        },
        patient.mesh.triangles(),
        PlyFormat::BinaryLittleEndian,
    )?;
    Ok(())
}

/// A short human-readable summary (what `limbrig sim render` prints).
#[must_use]
pub fn summary_table(s: &Summary) -> String {
    let m = &s.measurements;
    let mut out = format!(
        "patient {}: forearm {:.0} mm, wrist circumference {:.0} mm, hand length {:.0} mm, hand breadth {:.0} mm; mesh {} triangles ({} defect edges)\n",
        s.patient,
        m.forearm_length_mm,
        m.wrist_circumference_mm,
        m.hand_length_mm,
        m.hand_breadth_mm,
        s.mesh_triangles,
        s.mesh_defect_edges
    );
    for c in &s.cameras {
        out.push_str(&format!(
            "acq {} cam {} ({}): {} points, {:.1}% invalid\n",
            c.acquisition,
            c.camera,
            c.serial,
            c.points,
            c.invalid_fraction * 100.0
        ));
    }
    out
}
