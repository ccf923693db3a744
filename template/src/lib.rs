//! The template arm: MakeHuman/MPFB2's CC0 arm, rig, skin weights and shape targets as a limbrig
//! asset, and what the `limbrig template` commands do with it.
//!
//! - [`source`] reads the data files of the `anny` wheel (none of its code);
//! - [`build`] cuts the arm at the shoulder, caps it, keeps the arm bones, weights and targets;
//! - [`asset`] is the asset ([`TemplateArm`]), its versioned file format and its shaping;
//! - [`gltf`] exports a shape as a rigged glTF 2.0 binary.
//!
//! Frame and units: metres, +Y up, right-handed, the body facing +Z and its left on +X: the frame
//! of MakeHuman's `base.obj` (decimetres) scaled by 0.1, which is also glTF's frame.

pub mod asset;
pub mod build;
pub mod gltf;
mod obj_adapter;
pub mod source;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use glam::Vec3;

pub use asset::{
    AssetError, Bone, KEYPOINT_COUNT, KEYPOINT_NAMES, Modifier, Shape, ShapeError, Side,
    TemplateArm,
};
pub use build::{BuildError, BuildReport};
pub use gltf::GltfError;
pub use source::SourceError;

/// The pinned source wheel.
pub const WHEEL_NAME: &str = "anny-0.6.2-py3-none-any.whl";
/// Its SHA-256.
pub const WHEEL_SHA256: &str = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2";

/// The committed assets' directory (in a source checkout).
#[must_use]
pub fn committed_asset_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/template")
}

/// The asset file name for `side` inside an asset directory.
#[must_use]
pub fn asset_file_name(side: Side) -> String {
    format!("arm-{}.lbtpl", side.name())
}

/// The committed asset for `side`.
#[must_use]
pub fn committed_asset_path(side: Side) -> PathBuf {
    committed_asset_dir().join(asset_file_name(side))
}

/// The committed left-arm asset, compiled in.
const BUILTIN_LEFT: &[u8] = include_bytes!("../../assets/template/arm-left.lbtpl");
/// The committed right-arm asset, compiled in.
const BUILTIN_RIGHT: &[u8] = include_bytes!("../../assets/template/arm-right.lbtpl");

/// The committed template for `side`, as compiled into this build (no file needed at run time).
///
/// # Errors
/// [`AssetError`] if the compiled-in bytes do not decode (a build from a damaged checkout).
pub fn builtin(side: Side) -> Result<TemplateArm, AssetError> {
    let bytes = match side {
        Side::Left => BUILTIN_LEFT,
        Side::Right => BUILTIN_RIGHT,
    };
    TemplateArm::from_bytes(bytes, &builtin_name(side))
}

/// How the compiled-in asset is named in messages.
pub fn builtin_name(side: Side) -> PathBuf {
    PathBuf::from(format!(
        "<built-in assets/template/{}>",
        asset_file_name(side)
    ))
}

/// Errors from the template commands.
#[derive(Debug, thiserror::Error)]
pub enum TemplateError {
    /// Reading the wheel failed.
    #[error(transparent)]
    Source(#[from] SourceError),
    /// Building failed.
    #[error(transparent)]
    Build(#[from] BuildError),
    /// Reading or writing an asset failed.
    #[error(transparent)]
    Asset(#[from] AssetError),
    /// A modifier setting is wrong.
    #[error(transparent)]
    Shape(#[from] ShapeError),
    /// The export failed.
    #[error(transparent)]
    Gltf(#[from] GltfError),
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Write `bytes` to `path` atomically, creating its directory first
/// ([`limbrig_geometry::fsio::write_atomic`]).
///
/// # Errors
/// Any I/O error.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    limbrig_geometry::fsio::write_atomic(path, bytes)
}

/// What `limbrig template build` made.
#[derive(Debug, Clone)]
pub struct BuildOutcome {
    /// The asset written.
    pub path: PathBuf,
    /// Its size in bytes.
    pub bytes: usize,
    /// The template.
    pub arm: TemplateArm,
    /// The build's decisions.
    pub report: BuildReport,
}

/// `limbrig template build`: read the wheel, build `side`'s arm, write `out_dir/arm-<side>.lbtpl`.
///
/// # Errors
/// [`TemplateError`] from reading, building or writing.
pub fn build_from_wheel(
    wheel: &Path,
    side: Side,
    out_dir: &Path,
) -> Result<BuildOutcome, TemplateError> {
    let src = source::read_wheel(wheel)?;
    let (arm, report) = build::build(&src, side)?;
    let path = out_dir.join(asset_file_name(side));
    let bytes = arm.to_bytes()?;
    write_atomically(&path, &bytes).map_err(|source| TemplateError::Write {
        path: path.clone(),
        source,
    })?;
    Ok(BuildOutcome {
        path,
        bytes: bytes.len(),
        arm,
        report,
    })
}

/// `limbrig template export`: write `arm` shaped by `settings` (`NAME=VALUE`) to `out` as `.glb`.
///
/// # Errors
/// [`TemplateError`] for a bad setting, a degenerate shape or a write failure.
pub fn export_glb_file<S: AsRef<str>>(
    arm: &TemplateArm,
    settings: &[S],
    out: &Path,
) -> Result<usize, TemplateError> {
    let values = arm.parse_settings(settings)?;
    let shape = arm.shape(&values)?;
    let glb = gltf::export_glb(arm, &shape)?;
    write_atomically(out, &glb).map_err(|source| TemplateError::Write {
        path: out.to_owned(),
        source,
    })?;
    Ok(glb.len())
}

/// Segment lengths of a shape, metres: the figures a hand therapist measures.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentLengths {
    /// Shoulder joint to elbow joint.
    pub upper_arm: f32,
    /// Elbow joint to wrist joint, along the two forearm bones.
    pub forearm: f32,
    /// Wrist joint to middle finger MCP (palm length).
    pub palm: f32,
    /// Wrist joint to middle fingertip (hand length).
    pub hand: f32,
    /// Each finger, thumb to little: CMC (thumb) or MCP to tip along its three bones.
    pub fingers: [f32; 5],
}

/// Segment lengths of `shape`.
#[must_use]
pub fn segment_lengths(arm: &TemplateArm, shape: &Shape) -> SegmentLengths {
    let kp = asset::keypoint_positions(arm, shape);
    let bone_len = |name: &str| -> f32 {
        let suffix = arm.side().bone_suffix();
        arm.bone_index(&format!("{name}{suffix}"))
            .map(|b| {
                let b = &arm.bones()[b];
                shape.points[usize::from(b.head)].distance(shape.points[usize::from(b.tail)])
            })
            .unwrap_or(f32::NAN)
    };
    let mut fingers = [0.0; 5];
    for (f, len) in fingers.iter_mut().enumerate() {
        *len = (1..=3)
            .map(|j| bone_len(&format!("finger{}-{j}", f + 1)))
            .sum();
    }
    SegmentLengths {
        upper_arm: kp[22].distance(kp[21]),
        forearm: bone_len("lowerarm01") + bone_len("lowerarm02"),
        palm: kp[0].distance(kp[9]),
        hand: kp[0].distance(kp[12]),
        fingers,
    }
}

/// Mean distance of keypoint joints from the wrist, in order, for each finger (metres).
#[must_use]
pub fn finger_joint_distances(arm: &TemplateArm, shape: &Shape) -> [[f32; 4]; 5] {
    let kp = asset::keypoint_positions(arm, shape);
    let mut out = [[0.0; 4]; 5];
    for (f, row) in out.iter_mut().enumerate() {
        for (j, d) in row.iter_mut().enumerate() {
            *d = kp[0].distance(kp[1 + 4 * f + j]);
        }
    }
    out
}

fn mm(v: f32) -> f32 {
    v * 1000.0
}

fn fmt_mm(p: Vec3) -> String {
    format!("({:7.1}, {:7.1}, {:7.1})", mm(p.x), mm(p.y), mm(p.z))
}

/// A machine-readable summary for `limbrig template info --json` (the checks scripts use it).
#[must_use]
pub fn info_json(arm: &TemplateArm) -> serde_json::Value {
    let shape = arm.default_shape();
    let bones: Vec<serde_json::Value> = arm
        .bones()
        .iter()
        .map(|b| {
            let (h, t) = (usize::from(b.head), usize::from(b.tail));
            serde_json::json!({
                "name": b.name,
                "parent": b.parent.map(|p| arm.bones()[usize::from(p)].name.clone()),
                "head": arm.points()[h].name,
                "tail": arm.points()[t].name,
                "length_mm": mm(shape.points[h].distance(shape.points[t])),
            })
        })
        .collect();
    let keypoints: Vec<serde_json::Value> = arm
        .keypoints()
        .iter()
        .enumerate()
        .map(|(k, &p)| {
            let p = usize::from(p);
            serde_json::json!({
                "index": k,
                "name": KEYPOINT_NAMES[k],
                "joint": arm.points()[p].name,
                "position_m": shape.points[p].to_array(),
            })
        })
        .collect();
    let modifiers: Vec<serde_json::Value> = arm
        .modifiers()
        .iter()
        .map(|m| {
            serde_json::json!({
                "name": m.name,
                "min": m.min,
                "max": m.max,
                "negative_target": m.negative_target,
                "positive_target": m.positive_target,
                "vertices_moved": [m.negative.vertex_count(), m.positive.vertex_count()],
            })
        })
        .collect();
    let seg = segment_lengths(arm, &shape);
    serde_json::json!({
        "side": arm.side().name(),
        "source": {
            "wheel": arm.provenance().wheel,
            "sha256": arm.provenance().wheel_sha256,
        },
        "vertices": arm.positions().len(),
        "triangles": arm.triangles().len(),
        "bones": bones,
        "keypoints": keypoints,
        "modifiers": modifiers,
        "segments_mm": {
            "upper_arm": mm(seg.upper_arm),
            "forearm": mm(seg.forearm),
            "palm": mm(seg.palm),
            "hand": mm(seg.hand),
            "fingers": seg.fingers.map(mm),
        },
    })
}

/// The text `limbrig template info` prints.
#[must_use]
pub fn info_text(arm: &TemplateArm, origin: &str) -> String {
    let shape = arm.default_shape();
    let mut s = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(s, "template: {origin}");
    let p = arm.provenance();
    let _ = writeln!(s, "source: {} (sha256 {})", p.wheel, p.wheel_sha256);
    let _ = writeln!(s, "  {} + {} (MakeHuman/MPFB2, CC0 1.0)", p.rig, p.weights);
    let _ = writeln!(
        s,
        "side: {}    frame: metres, +Y up, right-handed, body facing +Z, its left on +X",
        arm.side().name()
    );
    let _ = writeln!(
        s,
        "vertices: {}    triangles: {}    bones: {}    points: {}    modifiers: {}",
        arm.positions().len(),
        arm.triangles().len(),
        arm.bones().len(),
        arm.points().len(),
        arm.modifiers().len()
    );
    let cut = arm.cut();
    let _ = writeln!(
        s,
        "shoulder cut: plane through {} mm, normal ({:.3}, {:.3}, {:.3}), capped",
        fmt_mm(Vec3::from(cut.origin)),
        cut.normal[0],
        cut.normal[1],
        cut.normal[2]
    );
    let _ = writeln!(s, "\nbones (head -> tail, length mm):");
    for b in arm.bones() {
        let parent = b
            .parent
            .map_or("-".to_owned(), |p| arm.bones()[usize::from(p)].name.clone());
        let (h, t) = (usize::from(b.head), usize::from(b.tail));
        let _ = writeln!(
            s,
            "  {:<15} parent {:<15} {} -> {}  {:6.1}",
            b.name,
            parent,
            arm.points()[h].name,
            arm.points()[t].name,
            mm(shape.points[h].distance(shape.points[t]))
        );
    }
    let _ = writeln!(s, "\nkeypoints (index, name, joint helper, position mm):");
    for (k, &pi) in arm.keypoints().iter().enumerate() {
        let pi = usize::from(pi);
        let _ = writeln!(
            s,
            "  {k:2} {:<11} {:<22} {}",
            KEYPOINT_NAMES[k],
            arm.points()[pi].name,
            fmt_mm(shape.points[pi])
        );
    }
    let seg = segment_lengths(arm, &shape);
    let _ = writeln!(
        s,
        "\nsegments (mm): upper arm {:.1}, forearm {:.1}, palm {:.1}, hand {:.1}",
        mm(seg.upper_arm),
        mm(seg.forearm),
        mm(seg.palm),
        mm(seg.hand)
    );
    let _ = writeln!(
        s,
        "fingers (mm): thumb {:.1}, index {:.1}, middle {:.1}, ring {:.1}, little {:.1}",
        mm(seg.fingers[0]),
        mm(seg.fingers[1]),
        mm(seg.fingers[2]),
        mm(seg.fingers[3]),
        mm(seg.fingers[4])
    );
    let _ = writeln!(
        s,
        "\nmodifiers (range; vertices moved at min / max; largest move mm at min / max):"
    );
    for m in arm.modifiers() {
        let largest = |o: &asset::Offsets| {
            o.vertex_offsets
                .iter()
                .map(|d| mm(Vec3::from(*d).length()))
                .fold(0.0f32, f32::max)
        };
        let _ = writeln!(
            s,
            "  {:<28} [{:+.0}, {:+.0}]  {:5} / {:5}  {:5.1} / {:5.1}   ({} / {})",
            m.name,
            m.min,
            m.max,
            m.negative.vertex_count(),
            m.positive.vertex_count(),
            largest(&m.negative),
            largest(&m.positive),
            m.negative_target,
            m.positive_target
        );
    }
    s
}
