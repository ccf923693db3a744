//! Deterministic synthetic surfaces with analytic normals, for tests and benchmarks.
//!
//! The arm-like surface mirrors the peer benchmark's standard inputs (a tapered cylinder, radius
//! 45 mm -> 30 mm over 600 mm along +z, capped by an 80 x 25 x 100 mm hand block), so unit tests
//! and criterion benches exercise the kernels on the same kind of geometry without Python.

use glam::{DVec3, Vec3};

/// A small, fast, deterministic random generator (SplitMix64). Not for cryptography.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator from a seed.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// A point with each coordinate normal with standard deviation `sigma`.
    pub fn gaussian_vec(&mut self, sigma: f64) -> DVec3 {
        DVec3::new(self.normal(), self.normal(), self.normal()) * sigma
    }
}

/// Forearm radius at the elbow, metres.
pub const ARM_R0: f64 = 0.045;
/// Forearm radius at the wrist, metres.
pub const ARM_R1: f64 = 0.030;
/// Forearm length, metres.
pub const ARM_LENGTH: f64 = 0.600;
/// Hand block half extents (x, y) and length (z), metres.
pub const HAND: [f64; 3] = [0.040, 0.0125, 0.100];

/// `n` points with unit outward normals, area-uniform over the arm-like surface (open at the
/// elbow, like a real scan).
#[must_use]
pub fn arm_surface(n: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = SplitMix64::new(seed);
    let slope = (ARM_R1 - ARM_R0) / ARM_LENGTH;
    let a_cyl =
        std::f64::consts::PI * (ARM_R0 + ARM_R1) * ARM_LENGTH * (1.0 + slope * slope).sqrt();
    let [hx, hy, hz] = HAND;
    let l = ARM_LENGTH;
    // (area, origin, u, v, normal) of the hand block's five exposed faces.
    let faces: [(f64, DVec3, DVec3, DVec3, DVec3); 5] = [
        (
            2.0 * hy * hz,
            DVec3::new(hx, -hy, l),
            DVec3::new(0.0, 2.0 * hy, 0.0),
            DVec3::new(0.0, 0.0, hz),
            DVec3::X,
        ),
        (
            2.0 * hy * hz,
            DVec3::new(-hx, -hy, l),
            DVec3::new(0.0, 2.0 * hy, 0.0),
            DVec3::new(0.0, 0.0, hz),
            DVec3::NEG_X,
        ),
        (
            2.0 * hx * hz,
            DVec3::new(-hx, hy, l),
            DVec3::new(2.0 * hx, 0.0, 0.0),
            DVec3::new(0.0, 0.0, hz),
            DVec3::Y,
        ),
        (
            2.0 * hx * hz,
            DVec3::new(-hx, -hy, l),
            DVec3::new(2.0 * hx, 0.0, 0.0),
            DVec3::new(0.0, 0.0, hz),
            DVec3::NEG_Y,
        ),
        (
            4.0 * hx * hy,
            DVec3::new(-hx, -hy, l + hz),
            DVec3::new(2.0 * hx, 0.0, 0.0),
            DVec3::new(0.0, 2.0 * hy, 0.0),
            DVec3::Z,
        ),
    ];
    let total = a_cyl + faces.iter().map(|f| f.0).sum::<f64>();
    let k = 1.0 / (1.0 + slope * slope).sqrt();
    let mut pts = Vec::with_capacity(n);
    let mut nrm = Vec::with_capacity(n);
    for _ in 0..n {
        let mut pick = rng.uniform() * total;
        if pick < a_cyl {
            // z with density proportional to the radius (inverse CDF), angle uniform.
            let u = rng.uniform();
            let r1 = ARM_R0 + slope * l;
            let z = (-ARM_R0 + (ARM_R0 * ARM_R0 + u * (r1 * r1 - ARM_R0 * ARM_R0)).sqrt()) / slope;
            let th = rng.uniform() * std::f64::consts::TAU;
            let r = ARM_R0 + slope * z;
            pts.push(DVec3::new(r * th.cos(), r * th.sin(), z).as_vec3());
            nrm.push(DVec3::new(th.cos() * k, th.sin() * k, -slope * k).as_vec3());
            continue;
        }
        pick -= a_cyl;
        let mut chosen = faces[4];
        for f in faces {
            if pick < f.0 {
                chosen = f;
                break;
            }
            pick -= f.0;
        }
        let (_, o, u, v, nn) = chosen;
        let (s, t) = (rng.uniform(), rng.uniform());
        pts.push((o + u * s + v * t).as_vec3());
        nrm.push(nn.as_vec3());
    }
    (pts, nrm)
}

/// `n` points uniform on a sphere of radius `r` about `centre`, with outward normals.
#[must_use]
pub fn sphere(n: usize, centre: Vec3, r: f32, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            let z = rng.range(-1.0, 1.0);
            let th = rng.uniform() * std::f64::consts::TAU;
            let s = (1.0 - z * z).sqrt();
            let n = DVec3::new(s * th.cos(), s * th.sin(), z).as_vec3();
            (centre + n * r, n)
        })
        .unzip()
}

/// The closed box from `lo` to `hi` as 8 corners (corner `i` takes `hi` on x when bit 0 of `i`
/// is set, on y for bit 1, on z for bit 2) and 12 outward-facing triangles.
#[must_use]
pub fn cuboid(lo: Vec3, hi: Vec3) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let v = (0..8)
        .map(|i| {
            Vec3::new(
                if i & 1 == 0 { lo.x } else { hi.x },
                if i & 2 == 0 { lo.y } else { hi.y },
                if i & 4 == 0 { lo.z } else { hi.z },
            )
        })
        .collect();
    let t = vec![
        [0, 2, 1],
        [1, 2, 3],
        [4, 5, 6],
        [5, 7, 6],
        [0, 1, 4],
        [1, 5, 4],
        [2, 6, 3],
        [3, 6, 7],
        [0, 4, 2],
        [2, 4, 6],
        [1, 3, 5],
        [3, 7, 5],
    ];
    (v, t)
}

/// `n` points uniform on the square `[-h, h]^2` of the plane z = 0, normals +z.
#[must_use]
pub fn plane(n: usize, h: f32, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = SplitMix64::new(seed);
    let h = f64::from(h);
    (0..n)
        .map(|_| {
            let p = DVec3::new(rng.range(-h, h), rng.range(-h, h), 0.0).as_vec3();
            (p, Vec3::Z)
        })
        .unzip()
}

/// `n` points uniform on the open cylinder of radius `r` about the z axis, `z` in `[0, len]`,
/// outward normals.
#[must_use]
pub fn cylinder(n: usize, r: f32, len: f32, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            let th = rng.uniform() * std::f64::consts::TAU;
            let z = rng.range(0.0, f64::from(len));
            let n = DVec3::new(th.cos(), th.sin(), 0.0).as_vec3();
            (n * r + Vec3::new(0.0, 0.0, z as f32), n)
        })
        .unzip()
}

/// A closed, outward-facing UV sphere mesh: `rings` latitude bands, `segments` longitudes.
/// Returns vertices and triangles (for [`crate::TriangleMesh::new`]).
#[must_use]
pub fn uv_sphere(centre: Vec3, r: f32, rings: u32, segments: u32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let rings = rings.max(2);
    let segments = segments.max(3);
    let mut v = vec![centre + Vec3::Z * r];
    for i in 1..rings {
        let phi = std::f32::consts::PI * i as f32 / rings as f32;
        for j in 0..segments {
            let th = std::f32::consts::TAU * j as f32 / segments as f32;
            v.push(centre + Vec3::new(phi.sin() * th.cos(), phi.sin() * th.sin(), phi.cos()) * r);
        }
    }
    let south = v.len() as u32;
    v.push(centre - Vec3::Z * r);
    let at = |i: u32, j: u32| 1 + (i - 1) * segments + j % segments;
    let mut t = Vec::new();
    for j in 0..segments {
        t.push([0, at(1, j), at(1, j + 1)]);
    }
    for i in 1..rings - 1 {
        for j in 0..segments {
            t.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            t.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    for j in 0..segments {
        t.push([south, at(rings - 1, j + 1), at(rings - 1, j)]);
    }
    (v, t)
}

/// A random triangle soup: `n` triangles with corners in the unit cube (vertices not shared).
#[must_use]
pub fn random_triangles(n: usize, seed: u64) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let mut rng = SplitMix64::new(seed);
    let mut v = Vec::with_capacity(3 * n);
    let mut t = Vec::with_capacity(n);
    for i in 0..n as u32 {
        let c = DVec3::new(rng.uniform(), rng.uniform(), rng.uniform());
        for _ in 0..3 {
            v.push((c + rng.gaussian_vec(0.05)).as_vec3());
        }
        t.push([3 * i, 3 * i + 1, 3 * i + 2]);
    }
    (v, t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn surfaces_have_unit_normals_on_the_surface() {
        let (p, n) = arm_surface(2000, 7);
        assert_eq!(p.len(), 2000);
        assert!(n.iter().all(|n| (n.length() - 1.0).abs() < 1e-5));
        let (p, n) = sphere(500, Vec3::ONE, 2.0, 1);
        assert!(
            p.iter()
                .zip(&n)
                .all(|(p, n)| ((*p - Vec3::ONE) / 2.0 - *n).length() < 1e-5)
        );
        let (v, t) = uv_sphere(Vec3::ZERO, 1.0, 8, 12);
        let m = crate::TriangleMesh::new(v, t).unwrap();
        // A closed outward sphere has positive volume close to 4/3 pi.
        assert!((m.signed_volume() - 4.18879).abs() < 0.5);
    }
}
