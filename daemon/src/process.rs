//! On-device processing of one frameset into one merged, thinned, oriented point cloud in the
//! ring frame.
//!
//! Per camera: deproject every valid depth pixel through a precomputed ray table (exact for any
//! distortion model), drop flying pixels (a depth step to a 4-neighbour larger than a fraction of
//! the depth) and isolated pixels (too few valid 8-neighbours), estimate normals from the image
//! grid (cross product of the neighbour differences, oriented towards the camera), move to the
//! ring frame with `ring_from_depth`, crop to the working volume, and thin on a voxel grid. Only
//! the surviving points are coloured, through `color_from_depth` and the colour intrinsics. The
//! three clouds are then merged and thinned again across cameras (positions, normals and colours
//! averaged per cell), so overlap between cameras does not double the density. Last, a
//! statistical outlier filter on the merged cloud, off by default for its cost on one core
//! (`outlier_neighbours`, `outlier_sigma`; see `ProcessingConfig`; the
//! geometry crate's k-d tree) drops what survived the per-pixel tests: small floating clusters
//! of mismatched stereo, and points that two cameras' misregistered edges left between surfaces.
//!
//! Everything up to the outlier filter works on the image grid or a hash grid. Each depth pixel is visited
//! once and accumulated straight into its camera's voxel cell (no per-pixel point list); the
//! voxel cells are keyed by one `u64` (indices from the crop box's lower corner) in a hash map
//! with a cheap multiplicative hash, and kept in first-seen order, so no sort is needed for a
//! deterministic result and the colour lookups walk each colour image roughly in scan order.
//! A frameset takes tens of milliseconds on one core (see the daemon's `pipeline` benchmark).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use glam::{DVec2, Vec3};
use limbrig_calibration::{DistortionModel, Intrinsics};
use limbrig_geometry::{Aabb, PointCloud, RigidTransform};

use crate::camera::Frame;
use crate::config::ProcessingConfig;

/// Errors from processing a frameset.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// A frame's depth image does not match the calibrated depth intrinsics.
    #[error(
        "camera {serial}: depth frame is {got_w}x{got_h} but the calibration is for {want_w}x{want_h} \
         (stream at the calibrated resolution, or recalibrate)"
    )]
    Resolution {
        /// Serial.
        serial: String,
        /// Frame width.
        got_w: u32,
        /// Frame height.
        got_h: u32,
        /// Calibrated width.
        want_w: u32,
        /// Calibrated height.
        want_h: u32,
    },
    /// A frame from a camera that is not in the calibration.
    #[error("frame from camera {serial}, which the calibration does not know")]
    UnknownCamera {
        /// Serial.
        serial: String,
    },
    /// The geometry crate refused the result (a bug).
    #[error("building the cloud: {0}")]
    Cloud(#[from] limbrig_geometry::CloudError),
    /// The outlier filter refused its settings (check `outlier_neighbours` and `outlier_sigma`).
    #[error("outlier filter: {0}")]
    Outliers(#[from] limbrig_geometry::outlier::OutlierError),
}

/// What processing needs to know about one camera (from the calibration file).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Serial number.
    pub serial: String,
    /// Depth intrinsics.
    pub depth: Intrinsics,
    /// Colour intrinsics.
    pub color: Intrinsics,
    /// Pose of the depth camera on the ring.
    pub ring_from_depth: RigidTransform,
    /// Colour-to-depth extrinsic.
    pub depth_from_color: RigidTransform,
}

/// Per-camera precomputation: the rays of the depth intrinsics.
#[derive(Debug, Clone)]
struct CameraPrep {
    model: CameraModel,
    rays: RayTable,
}

/// `(x/z, y/z)` of a depth pixel.
trait Rays {
    fn ray(&self, x: usize, y: usize) -> [f32; 2];
}

/// Without distortion a ray is `((u - ppx) / fx, (v - ppy) / fy)`: one table per axis
/// (a few kilobytes instead of 7 MB per camera at 1280x720).
#[derive(Debug, Clone)]
struct SeparableRays {
    xs: Vec<f32>,
    ys: Vec<f32>,
}

impl Rays for SeparableRays {
    #[inline]
    fn ray(&self, x: usize, y: usize) -> [f32; 2] {
        [self.xs[x], self.ys[y]]
    }
}

/// One ray per pixel, row-major: exact for any distortion model.
#[derive(Debug, Clone)]
struct FullRays {
    width: usize,
    rays: Vec<[f32; 2]>,
}

impl Rays for FullRays {
    #[inline]
    fn ray(&self, x: usize, y: usize) -> [f32; 2] {
        self.rays[y * self.width + x]
    }
}

#[derive(Debug, Clone)]
enum RayTable {
    Separable(SeparableRays),
    Full(FullRays),
}

impl CameraPrep {
    fn new(model: CameraModel) -> Self {
        let k = &model.depth;
        let (w, h) = (k.width, k.height);
        let undistorted =
            matches!(k.model, DistortionModel::None) || k.coeffs.iter().all(|&c| c == 0.0);
        let rays = if undistorted {
            RayTable::Separable(SeparableRays {
                xs: (0..w)
                    .map(|u| ((f64::from(u) - k.ppx) / k.fx) as f32)
                    .collect(),
                ys: (0..h)
                    .map(|v| ((f64::from(v) - k.ppy) / k.fy) as f32)
                    .collect(),
            })
        } else {
            let mut rays = Vec::with_capacity(w as usize * h as usize);
            for v in 0..h {
                for u in 0..w {
                    let p = k.deproject(DVec2::new(f64::from(u), f64::from(v)), 1.0);
                    rays.push([p.x as f32, p.y as f32]);
                }
            }
            RayTable::Full(FullRays {
                width: w as usize,
                rays,
            })
        };
        Self { model, rays }
    }
}

/// The result of processing one frameset.
#[derive(Debug, Clone)]
pub struct Processed {
    /// Merged cloud in the ring frame, with normals and colours.
    pub cloud: PointCloud,
    /// Points each camera contributed after its own cropping and thinning, by camera order.
    pub points_per_camera: Vec<(String, usize)>,
    /// Fraction of angular sectors round the ring axis holding points, 0..1.
    pub coverage: f32,
    /// Points after deprojection before any filtering (for the compact-vs-raw report).
    pub raw_points: usize,
    /// Merged points the statistical outlier filter dropped.
    pub outliers: usize,
}

/// Angular sectors used for coverage (10 degrees each).
pub const COVERAGE_SECTORS: usize = 36;
/// Points a sector needs to count as seen.
pub const COVERAGE_MIN_POINTS: usize = 20;

/// The frameset processor for one calibrated ring.
#[derive(Debug, Clone)]
pub struct Processor {
    cameras: Vec<CameraPrep>,
    config: ProcessingConfig,
    crop: Aabb,
    grid: VoxelGrid,
}

impl Processor {
    /// A processor for these cameras and settings.
    #[must_use]
    pub fn new(cameras: Vec<CameraModel>, config: ProcessingConfig) -> Self {
        let crop = Aabb {
            min: Vec3::from_array(config.crop_min_m),
            max: Vec3::from_array(config.crop_max_m),
        };
        let grid = VoxelGrid::new(&crop, config.thinning_spacing_m);
        Self {
            cameras: cameras.into_iter().map(CameraPrep::new).collect(),
            config,
            crop,
            grid,
        }
    }

    /// The calibrated cameras, in calibration order.
    pub fn cameras(&self) -> impl Iterator<Item = &CameraModel> {
        self.cameras.iter().map(|c| &c.model)
    }

    /// Process the frames that arrived (one per camera at most; a missing camera is skipped).
    ///
    /// # Errors
    /// [`ProcessError`] for a frame that does not fit the calibration.
    pub fn process(&self, frames: &[Frame]) -> Result<Processed, ProcessError> {
        // Roughly what one camera contributes at 1 mm on an arm; the maps grow if needed.
        let mut per_camera = Cells::with_capacity(1 << 16);
        let mut merged = Cells::with_capacity(1 << 17);
        let mut points_per_camera = Vec::new();
        let mut raw_points = 0;
        for frame in frames {
            let (ci, cam) = self
                .cameras
                .iter()
                .enumerate()
                .find(|(_, c)| c.model.serial == frame.serial)
                .ok_or_else(|| ProcessError::UnknownCamera {
                    serial: frame.serial.clone(),
                })?;
            // Per-camera thinning first: averaging within a camera keeps its noise statistics.
            per_camera.clear();
            raw_points += self.camera_cells(cam, frame, &mut per_camera)?;
            points_per_camera.push((frame.serial.clone(), per_camera.len()));
            for c in &per_camera.acc {
                let p = c.p / c.count as f32;
                let n = c.n.normalize_or(Vec3::Z);
                merged.add(c.key, p, n, ci as u32);
            }
        }
        let n = merged.len();
        let mut positions = Vec::with_capacity(n);
        let mut normals = Vec::with_capacity(n);
        let mut sources = Vec::with_capacity(n);
        for a in &merged.acc {
            positions.push(a.p / a.count as f32);
            normals.push(a.n.normalize_or(Vec3::Z));
            sources.push(a.source as usize);
        }
        drop(merged);
        let outliers = self.remove_outliers(&mut positions, &mut normals, &mut sources)?;
        let colors = self.colour(&positions, &sources, frames);
        let coverage = coverage(&positions);
        let cloud = PointCloud::new(positions)
            .with_normals(normals)?
            .with_colors(colors)?;
        Ok(Processed {
            cloud,
            points_per_camera,
            coverage,
            raw_points,
            outliers,
        })
    }

    /// The statistical outlier filter over the merged points (off with `outlier_neighbours` 0):
    /// keeps the inliers in place, in order; returns how many it dropped.
    fn remove_outliers(
        &self,
        positions: &mut Vec<Vec3>,
        normals: &mut Vec<Vec3>,
        sources: &mut Vec<usize>,
    ) -> Result<usize, ProcessError> {
        let k = self.config.outlier_neighbours;
        if k == 0 || positions.len() <= k {
            return Ok(0);
        }
        // The geometry crate's neighbourhood counts the point itself.
        let result = limbrig_geometry::outlier::statistical_outlier_removal(
            positions,
            k + 1,
            f64::from(self.config.outlier_sigma),
        )?;
        let removed = result.removed();
        if removed > 0 {
            for (to, &from) in result.inliers.iter().enumerate() {
                positions[to] = positions[from];
                normals[to] = normals[from];
                sources[to] = sources[from];
            }
            let kept = result.inliers.len();
            positions.truncate(kept);
            normals.truncate(kept);
            sources.truncate(kept);
        }
        Ok(removed)
    }

    /// Deproject, filter, estimate normals and crop one camera's depth image, accumulating the
    /// ring-frame points and unit normals into `cells`; returns the count of valid depth pixels.
    fn camera_cells(
        &self,
        cam: &CameraPrep,
        frame: &Frame,
        cells: &mut Cells,
    ) -> Result<usize, ProcessError> {
        let depth = &frame.depth;
        let (w, h) = (depth.width(), depth.height());
        if w != cam.model.depth.width || h != cam.model.depth.height {
            return Err(ProcessError::Resolution {
                serial: frame.serial.clone(),
                got_w: w,
                got_h: h,
                want_w: cam.model.depth.width,
                want_h: cam.model.depth.height,
            });
        }
        let (w, h) = (w as usize, h as usize);
        if w < 3 || h < 3 {
            return Ok(0);
        }
        Ok(match &cam.rays {
            RayTable::Separable(r) => self.grid_cells(r, cam, frame, cells),
            RayTable::Full(r) => self.grid_cells(r, cam, frame, cells),
        })
    }

    /// The per-pixel pass of [`Processor::camera_cells`] over a checked depth image.
    fn grid_cells<R: Rays>(
        &self,
        rays: &R,
        cam: &CameraPrep,
        frame: &Frame,
        cells: &mut Cells,
    ) -> usize {
        let depth = &frame.depth;
        let (w, h) = (depth.width() as usize, depth.height() as usize);
        let units = depth.depth_units();
        let data = depth.data();
        let ratio = self.config.flying_pixel_ratio;
        let ring_from_depth = cam.model.ring_from_depth.to_f32();
        let mut raw = 0;
        for y in 1..h - 1 {
            // The three rows around y.
            let up = &data[(y - 1) * w..y * w];
            let mid = &data[y * w..(y + 1) * w];
            let down = &data[(y + 1) * w..(y + 2) * w];
            let point = |x: usize, y: usize, z: f32| {
                let r = rays.ray(x, y);
                Vec3::new(r[0] * z, r[1] * z, z)
            };
            for x in 1..w - 1 {
                let zc = mid[x];
                if zc == 0 {
                    continue;
                }
                raw += 1;
                let z = f32::from(zc) * units;
                let m = |v: u16| f32::from(v) * units;
                let (l, r, u, d) = (m(mid[x - 1]), m(mid[x + 1]), m(up[x]), m(down[x]));
                // Flying pixels: a large depth step to any valid 4-neighbour.
                let limit = ratio * z;
                let mut valid4 = 0;
                let mut flying = false;
                for nz in [l, r, u, d] {
                    if nz > 0.0 {
                        valid4 += 1;
                        flying |= (nz - z).abs() > limit;
                    }
                }
                if flying || valid4 < 3 {
                    continue;
                }
                // Isolated pixels: few valid diagonal neighbours as well.
                let mut diag = 0;
                for nz in [up[x - 1], up[x + 1], down[x - 1], down[x + 1]] {
                    let nz = m(nz);
                    if nz > 0.0 && (nz - z).abs() <= 2.0 * limit {
                        diag += 1;
                    }
                }
                if valid4 + diag < 6 {
                    continue;
                }
                let p = point(x, y, z);
                // Central differences where both sides are valid, else one-sided.
                let dx = if l > 0.0 && r > 0.0 {
                    point(x + 1, y, r) - point(x - 1, y, l)
                } else if r > 0.0 {
                    point(x + 1, y, r) - p
                } else {
                    p - point(x - 1, y, l)
                };
                let dy = if u > 0.0 && d > 0.0 {
                    point(x, y + 1, d) - point(x, y - 1, u)
                } else if d > 0.0 {
                    point(x, y + 1, d) - p
                } else {
                    p - point(x, y - 1, u)
                };
                let mut n = dx.cross(dy);
                let len = n.length();
                if len <= f32::EPSILON {
                    continue;
                }
                n /= len;
                // Towards the camera (the camera sits at the origin of its frame).
                if n.dot(p) > 0.0 {
                    n = -n;
                }
                let q = ring_from_depth.transform_point(p);
                if !self.crop.contains(q) {
                    continue;
                }
                cells.add(self.grid.key(q), q, ring_from_depth.transform_vector(n), 0);
            }
        }
        raw
    }

    /// Colour each merged point from the camera that contributed its cell first.
    fn colour(&self, positions: &[Vec3], sources: &[usize], frames: &[Frame]) -> Vec<[u8; 3]> {
        let prepared: Vec<Option<(RigidTransform, &Intrinsics, &Frame)>> = self
            .cameras
            .iter()
            .map(|c| {
                frames.iter().find(|f| f.serial == c.model.serial).map(|f| {
                    let color_from_ring =
                        c.model.depth_from_color.inverse() * c.model.ring_from_depth.inverse();
                    (color_from_ring, &c.model.color, f)
                })
            })
            .collect();
        positions
            .iter()
            .zip(sources)
            .map(|(p, &s)| {
                let Some(Some((color_from_ring, intr, frame))) = prepared.get(s) else {
                    return [128, 128, 128];
                };
                let q = color_from_ring.transform_point(p.as_dvec3());
                let Some(px) = intr.project(q) else {
                    return [128, 128, 128];
                };
                // Scale if the colour frame is streamed at another resolution than calibrated.
                let sx = f64::from(frame.color.width()) / f64::from(intr.width.max(1));
                let sy = f64::from(frame.color.height()) / f64::from(intr.height.max(1));
                let (u, v) = ((px.x + 0.5) * sx - 0.5, (px.y + 0.5) * sy - 0.5);
                if u < -0.5 || v < -0.5 {
                    return [128, 128, 128];
                }
                frame
                    .color
                    .get(u.round() as u32, v.round() as u32)
                    .unwrap_or([128, 128, 128])
            })
            .collect()
    }
}

/// Cells per axis at most (so three indices pack into one `u64`): 2^21.
const MAX_CELLS_PER_AXIS: u64 = 1 << 21;

/// The thinning grid over the crop box: a point's cell as one `u64`, exact (no collisions).
#[derive(Debug, Clone, Copy)]
struct VoxelGrid {
    origin: Vec3,
    inv_spacing: f32,
    last: [u64; 3],
    nx: u64,
    nxy: u64,
}

impl VoxelGrid {
    /// A grid of cubes of side `spacing` from `crop.min`. The side is raised where needed so each
    /// axis has at most [`MAX_CELLS_PER_AXIS`] cells (0.2 um over a 0.4 m box: never in practice).
    fn new(crop: &Aabb, spacing: f32) -> Self {
        let extent = crop.extent().max(Vec3::ZERO);
        let spacing = spacing
            .max(extent.max_element() / (MAX_CELLS_PER_AXIS - 1) as f32)
            .max(1e-7);
        let inv_spacing = 1.0 / spacing;
        let dims = (extent * inv_spacing).floor();
        let last = [
            (dims.x as u64).min(MAX_CELLS_PER_AXIS - 1),
            (dims.y as u64).min(MAX_CELLS_PER_AXIS - 1),
            (dims.z as u64).min(MAX_CELLS_PER_AXIS - 1),
        ];
        let nx = last[0] + 1;
        Self {
            origin: crop.min,
            inv_spacing,
            last,
            nx,
            nxy: nx * (last[1] + 1),
        }
    }

    /// The cell of a point inside the crop box (points outside are clamped to its border cells).
    #[inline]
    fn key(&self, p: Vec3) -> u64 {
        let c = ((p - self.origin) * self.inv_spacing).max(Vec3::ZERO);
        let x = (c.x as u64).min(self.last[0]);
        let y = (c.y as u64).min(self.last[1]);
        let z = (c.z as u64).min(self.last[2]);
        x + self.nx * y + self.nxy * z
    }
}

/// A hasher for voxel keys: one folded 64x64->128 bit multiply. The keys are not attacker
/// controlled (they come from our own grid), so `SipHash`'s flood resistance buys nothing and
/// costs most of the thinning time.
#[derive(Debug, Default, Clone, Copy)]
struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(self.0 ^ u64::from(b));
        }
    }

    #[inline]
    fn write_u64(&mut self, k: u64) {
        let m = u128::from(k ^ 0x243f_6a88_85a3_08d3) * 0x9e37_79b9_7f4a_7c15_u128;
        self.0 = (m as u64) ^ ((m >> 64) as u64);
    }
}

/// One voxel cell's running sums.
#[derive(Debug, Clone, Copy)]
struct Acc {
    key: u64,
    p: Vec3,
    n: Vec3,
    count: u32,
    /// The camera that first reached the cell (colours come from it).
    source: u32,
}

/// Voxel cells in first-seen order (deterministic without sorting).
#[derive(Debug)]
struct Cells {
    slot: HashMap<u64, u32, BuildHasherDefault<CellHasher>>,
    acc: Vec<Acc>,
    /// The cell added last and its slot: neighbouring pixels mostly share a cell (a 1 mm cell
    /// spans about three D415 pixels at the ring's working distance), so this skips the map.
    last: Option<(u64, usize)>,
}

impl Cells {
    fn with_capacity(n: usize) -> Self {
        Self {
            slot: HashMap::with_capacity_and_hasher(n, BuildHasherDefault::default()),
            acc: Vec::with_capacity(n),
            last: None,
        }
    }

    fn clear(&mut self) {
        self.slot.clear();
        self.acc.clear();
        self.last = None;
    }

    fn len(&self) -> usize {
        self.acc.len()
    }

    #[inline]
    fn add(&mut self, key: u64, p: Vec3, n: Vec3, source: u32) {
        let i = match self.last {
            Some((k, i)) if k == key => i,
            _ => {
                let next = self.acc.len() as u32;
                let i = *self.slot.entry(key).or_insert(next) as usize;
                self.last = Some((key, i));
                i
            }
        };
        if i == self.acc.len() {
            self.acc.push(Acc {
                key,
                p,
                n,
                count: 1,
                source,
            });
        } else {
            let a = &mut self.acc[i];
            a.p += p;
            a.n += n;
            a.count += 1;
        }
    }
}

/// Fraction of the 36 sectors round the ring's z axis that hold at least
/// [`COVERAGE_MIN_POINTS`] points.
#[must_use]
pub fn coverage(points: &[Vec3]) -> f32 {
    let mut bins = [0usize; COVERAGE_SECTORS];
    for p in points {
        let a = p.y.atan2(p.x); // -pi..pi
        let b =
            ((a + std::f32::consts::PI) / std::f32::consts::TAU * COVERAGE_SECTORS as f32) as usize;
        bins[b.min(COVERAGE_SECTORS - 1)] += 1;
    }
    bins.iter().filter(|&&c| c >= COVERAGE_MIN_POINTS).count() as f32 / COVERAGE_SECTORS as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use limbrig_geometry::{DepthImage, RgbImage};

    /// A camera at `ring_from_depth` looking at a plane z = `plane_z` in its own frame.
    fn plane_frame(model: &CameraModel, plane_z: f32) -> Frame {
        let (w, h) = (model.depth.width, model.depth.height);
        let units = 0.0001;
        let count = (plane_z / units).round() as u16;
        let depth = DepthImage::new(w, h, units, vec![count; (w * h) as usize]).expect("depth");
        let mut color = RgbImage::black(model.color.width, model.color.height);
        for y in 0..model.color.height {
            for x in 0..model.color.width {
                color.put(x, y, [200, 150, 120]);
            }
        }
        Frame {
            serial: model.serial.clone(),
            depth,
            color,
            depth_timestamp_us: 0,
            color_timestamp_us: 0,
            depth_frame_number: 1,
            color_frame_number: 1,
            exposure_us: None,
        }
    }

    fn model(serial: &str, ring_from_depth: RigidTransform) -> CameraModel {
        CameraModel {
            serial: serial.into(),
            depth: Intrinsics::pinhole(160, 120, 112.0, 112.0),
            color: Intrinsics::pinhole(240, 180, 170.0, 170.0),
            ring_from_depth,
            depth_from_color: RigidTransform::from_translation(DVec3::new(-0.015, 0.0, 0.0)),
        }
    }

    fn config() -> ProcessingConfig {
        ProcessingConfig {
            crop_min_m: [-1.0, -1.0, -1.0],
            crop_max_m: [1.0, 1.0, 1.0],
            ..ProcessingConfig::default()
        }
    }

    #[test]
    fn plane_lands_where_the_pose_puts_it() {
        // The camera sits at ring z = +0.3 and looks along ring -z.
        let ring_from_depth = RigidTransform::new(
            glam::DQuat::from_rotation_x(std::f64::consts::PI),
            DVec3::new(0.0, 0.0, 0.3),
        )
        .expect("pose");
        let m = model("A", ring_from_depth);
        let p = Processor::new(vec![m.clone()], config());
        let out = p.process(&[plane_frame(&m, 0.25)]).expect("process");
        assert!(out.cloud.len() > 1000, "{}", out.cloud.len());
        // The plane is at ring z = 0.3 - 0.25 = 0.05; normals point back up at the camera (+z).
        for (q, n) in out
            .cloud
            .positions()
            .iter()
            .zip(out.cloud.normals().expect("normals"))
        {
            assert!((q.z - 0.05).abs() < 1e-4, "z = {}", q.z);
            assert!(n.z > 0.99, "normal {n}");
        }
        // Thinning: no two points closer than the spacing along the plane by much.
        let s = config().thinning_spacing_m;
        let area = out
            .cloud
            .bounds()
            .map(|b| b.extent().x * b.extent().y)
            .unwrap_or(0.0);
        assert!((out.cloud.len() as f32) <= area / (s * s) * 1.3 + 100.0);
        // Colour came through the colour camera; points the (shifted) colour camera cannot see
        // are grey.
        let colors = out.cloud.colors().expect("colours");
        let skin = colors.iter().filter(|c| **c == [200, 150, 120]).count();
        let grey = colors.iter().filter(|c| **c == [128, 128, 128]).count();
        assert_eq!(skin + grey, colors.len());
        assert!(
            skin as f64 > 0.9 * colors.len() as f64,
            "{skin} of {}",
            colors.len()
        );
    }

    #[test]
    fn isolated_points_are_dropped_by_the_outlier_filter() {
        let m = model("A", RigidTransform::IDENTITY);
        let mut f = plane_frame(&m, 0.3);
        // Two 3x3 blobs at 0.15 m: their centre pixels pass every per-pixel test (all their
        // neighbours agree), the rest of each blob is a depth edge.
        let w = m.depth.width as usize;
        let units = f.depth.depth_units();
        for (cx, cy) in [(40usize, 30usize), (120, 90)] {
            for y in cy - 1..=cy + 1 {
                for x in cx - 1..=cx + 1 {
                    f.depth.data_mut()[y * w + x] = (0.15 / units) as u16;
                }
            }
        }
        let floating = |out: &Processed| out.cloud.positions().iter().filter(|q| q.z < 0.2).count();
        let off = Processor::new(
            vec![m.clone()],
            ProcessingConfig {
                outlier_neighbours: 0,
                ..config()
            },
        )
        .process(std::slice::from_ref(&f))
        .expect("process");
        assert_eq!(
            floating(&off),
            2,
            "without the filter both blob centres stay"
        );
        assert_eq!(off.outliers, 0);
        let on = Processor::new(
            vec![m],
            ProcessingConfig {
                outlier_neighbours: 8,
                ..config()
            },
        )
        .process(&[f])
        .expect("process");
        assert_eq!(floating(&on), 0, "the filter drops both");
        assert!(on.outliers >= 2);
        assert_eq!(on.cloud.len() + on.outliers, off.cloud.len());
        assert!(
            on.outliers * 20 < off.cloud.len(),
            "the plane stays: {} of {} dropped",
            on.outliers,
            off.cloud.len()
        );
    }

    #[test]
    fn flying_pixels_and_crop_are_removed() {
        let m = model("A", RigidTransform::IDENTITY);
        let mut f = plane_frame(&m, 0.3);
        // A depth edge: right half at 0.5 m, and one pixel midway on the edge (a flying pixel).
        let w = m.depth.width as usize;
        let units = f.depth.depth_units();
        for y in 0..m.depth.height as usize {
            for x in w / 2..w {
                f.depth.data_mut()[y * w + x] = (0.5 / units) as u16;
            }
            f.depth.data_mut()[y * w + w / 2] = (0.4 / units) as u16;
        }
        let cfg = ProcessingConfig {
            crop_min_m: [-1.0, -1.0, 0.0],
            crop_max_m: [1.0, 1.0, 0.45],
            ..ProcessingConfig::default()
        };
        let p = Processor::new(vec![m], cfg);
        let out = p.process(&[f]).expect("process");
        for q in out.cloud.positions() {
            assert!(
                (q.z - 0.3).abs() < 1e-3,
                "only the near plane survives: z = {}",
                q.z
            );
        }
        assert!(!out.cloud.is_empty());
    }

    #[test]
    fn two_cameras_merge_without_doubling() {
        let a = model("A", RigidTransform::IDENTITY);
        let b = model("B", RigidTransform::IDENTITY);
        let p = Processor::new(vec![a.clone(), b.clone()], config());
        let one = p.process(&[plane_frame(&a, 0.3)]).expect("one");
        let two = p
            .process(&[plane_frame(&a, 0.3), plane_frame(&b, 0.3)])
            .expect("two");
        assert_eq!(two.points_per_camera.len(), 2);
        assert!(two.cloud.len() <= one.cloud.len() + one.cloud.len() / 20);
        let err = p
            .process(&[plane_frame(&model("Z", RigidTransform::IDENTITY), 0.3)])
            .expect_err("unknown");
        assert!(err.to_string().contains('Z'));
    }

    #[test]
    fn voxel_keys_are_exact_cells_of_the_crop_box() {
        let crop = Aabb {
            min: Vec3::new(-0.2, -0.2, -0.25),
            max: Vec3::new(0.2, 0.2, 0.25),
        };
        let g = VoxelGrid::new(&crop, 0.001);
        // Same cell, same key; a step of one cell along any axis, another key.
        let p = Vec3::new(0.0123, -0.0456, 0.1781);
        assert_eq!(g.key(p), g.key(p + Vec3::splat(0.0004)));
        let mut keys = vec![g.key(p)];
        for d in [Vec3::X, Vec3::Y, Vec3::Z, -Vec3::X, -Vec3::Y, -Vec3::Z] {
            keys.push(g.key(p + d * 0.001));
        }
        keys.sort_unstable();
        keys.dedup();
        assert_eq!(keys.len(), 7);
        // The corners are the first and the last cell of the box.
        assert_eq!(g.key(crop.min), 0);
        let n = g.last.map(|l| l + 1);
        assert!(
            (400..=401).contains(&n[0]) && (500..=501).contains(&n[2]),
            "{n:?}"
        );
        assert_eq!(g.key(crop.max), n[0] * n[1] * n[2] - 1);
        // A spacing too fine for 21 bits per axis is raised, never wrapped into collisions.
        let fine = VoxelGrid::new(&crop, 1e-9);
        assert!(fine.key(crop.max) < (1u64 << 63));
        assert_ne!(fine.key(crop.min), fine.key(crop.max));
    }

    #[test]
    fn ray_tables_match_the_intrinsics() {
        // Pinhole: the separable tables; with distortion: one ray per pixel.
        let pinhole = CameraPrep::new(model("A", RigidTransform::IDENTITY));
        let mut m = model("B", RigidTransform::IDENTITY);
        m.depth.model = DistortionModel::InverseBrownConrady;
        m.depth.coeffs = [0.08, -0.03, 0.001, -0.002, 0.0];
        let distorted = CameraPrep::new(m.clone());
        for (prep, k) in [(&pinhole, &pinhole.model.depth), (&distorted, &m.depth)] {
            for (u, v) in [(0, 0), (17, 93), (159, 119), (80, 60)] {
                let want = k.deproject(DVec2::new(f64::from(u), f64::from(v)), 1.0);
                let got = match &prep.rays {
                    RayTable::Separable(r) => r.ray(u as usize, v as usize),
                    RayTable::Full(r) => r.ray(u as usize, v as usize),
                };
                assert!((f64::from(got[0]) - want.x).abs() < 1e-6, "{u},{v}");
                assert!((f64::from(got[1]) - want.y).abs() < 1e-6, "{u},{v}");
            }
        }
        assert!(matches!(pinhole.rays, RayTable::Separable(_)));
        assert!(matches!(distorted.rays, RayTable::Full(_)));
        // A plane seen through the distorted camera is still the plane.
        let p = Processor::new(vec![m.clone()], config());
        let out = p.process(&[plane_frame(&m, 0.3)]).expect("process");
        assert!(out.cloud.len() > 1000);
        for (q, n) in out
            .cloud
            .positions()
            .iter()
            .zip(out.cloud.normals().expect("normals"))
        {
            assert!((q.z - 0.3).abs() < 1e-4, "z = {}", q.z);
            assert!(n.z < -0.99, "normal {n} faces the camera");
        }
    }

    #[test]
    fn processing_is_deterministic() {
        let a = model("A", RigidTransform::IDENTITY);
        let mut b = model(
            "B",
            RigidTransform::from_translation(DVec3::new(0.01, 0.0, 0.0)),
        );
        b.depth_from_color = RigidTransform::IDENTITY;
        let p = Processor::new(vec![a.clone(), b.clone()], config());
        let frames = [plane_frame(&a, 0.3), plane_frame(&b, 0.28)];
        let one = p.process(&frames).expect("one");
        let two = p.process(&frames).expect("two");
        assert_eq!(one.cloud.positions(), two.cloud.positions());
        assert_eq!(one.cloud.normals(), two.cloud.normals());
        assert_eq!(one.cloud.colors(), two.cloud.colors());
        assert_eq!(one.points_per_camera, two.points_per_camera);
    }

    #[test]
    fn coverage_counts_sectors() {
        let ring: Vec<Vec3> = (0..3600)
            .map(|i| {
                let a = i as f32 / 3600.0 * std::f32::consts::TAU;
                Vec3::new(a.cos() * 0.05, a.sin() * 0.05, 0.0)
            })
            .collect();
        assert!((coverage(&ring) - 1.0).abs() < 1e-6);
        let half: Vec<Vec3> = ring.iter().copied().filter(|p| p.y > 0.0).collect();
        assert!((coverage(&half) - 0.5).abs() < 0.03);
    }
}
