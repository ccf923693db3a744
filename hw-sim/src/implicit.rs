//! Implicit surfaces for virtual patients: signed distance bounds of simple primitives (round
//! cones with elliptical cross-sections, ellipsoids, rounded boxes) combined by polynomial smooth
//! minimum, grouped so that a polygoniser can cull whole groups exactly.
//!
//! Every primitive returns a *lower bound* of the Euclidean signed distance scaled so that the
//! field is 1-Lipschitz (at most [`Field::lipschitz`] once swelling terms are added). Negative
//! inside.

use glam::Vec3;

/// A large value standing for "far outside everything".
const FAR: f32 = 1.0e6;

/// Polynomial smooth minimum with blend radius `k` (metres). Returns `min(a, b)` exactly when
/// `|a - b| >= k`, which makes exact culling possible.
#[inline]
#[must_use]
pub fn smin(a: f32, b: f32, k: f32) -> f32 {
    if k <= 0.0 {
        return a.min(b);
    }
    let h = (k - (a - b).abs()).max(0.0) / k;
    a.min(b) - h * h * k * 0.25
}

/// An orthonormal frame: `u` along the primitive's axis, `v` and `w` across it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Axis direction.
    pub u: Vec3,
    /// First cross axis.
    pub v: Vec3,
    /// Second cross axis.
    pub w: Vec3,
}

impl Frame {
    /// A frame with axis `u` and first cross axis as close as possible to `v_hint`.
    #[must_use]
    pub fn new(u: Vec3, v_hint: Vec3) -> Self {
        let u = u.normalize_or(Vec3::X);
        let mut v = v_hint - u * v_hint.dot(u);
        if v.length_squared() < 1e-12 {
            v = u.any_orthonormal_vector();
        }
        let v = v.normalize();
        let w = u.cross(v);
        Self { u, v, w }
    }
}

/// One primitive shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Primitive {
    /// A round cone (capsule with linearly varying radius) from `a` to `a + len * frame.u`, with
    /// radii `ra`, `rb`; the cross-section is an ellipse with semi-axes `r * sv` along `frame.v`
    /// and `r * sw` along `frame.w`.
    RoundCone {
        /// Start point.
        a: Vec3,
        /// Length along `frame.u`.
        len: f32,
        /// Radius at the start.
        ra: f32,
        /// Radius at the end.
        rb: f32,
        /// Cross-section scales.
        sv: f32,
        /// Cross-section scales.
        sw: f32,
        /// Local frame.
        frame: Frame,
    },
    /// An ellipsoid with centre `c` and semi-axes `r` along the frame's `u`, `v`, `w`.
    Ellipsoid {
        /// Centre.
        c: Vec3,
        /// Semi-axes.
        r: Vec3,
        /// Local frame.
        frame: Frame,
    },
    /// A box with rounded edges: centre, half extents (including the rounding), rounding radius;
    /// the half extent along `v` tapers linearly along `u` by `taper` (fraction at -u end).
    RoundBox {
        /// Centre.
        c: Vec3,
        /// Half extents along u, v, w.
        half: Vec3,
        /// Edge rounding radius.
        round: f32,
        /// Breadth at the -u end as a fraction of the breadth at the +u end.
        taper: f32,
        /// Local frame.
        frame: Frame,
    },
}

impl Primitive {
    /// A round cone between two points with a circular or elliptical section.
    #[must_use]
    pub fn round_cone(a: Vec3, b: Vec3, ra: f32, rb: f32, v_hint: Vec3, sv: f32, sw: f32) -> Self {
        let d = b - a;
        let len = d.length().max(1e-6);
        // A round cone needs |ra - rb| < len; clamp the smaller radius if the segment is short.
        let (ra, rb) = if (ra - rb).abs() >= len * 0.95 {
            if ra > rb {
                (ra, ra - len * 0.95)
            } else {
                (rb - len * 0.95, rb)
            }
        } else {
            (ra, rb)
        };
        Self::RoundCone {
            a,
            len,
            ra,
            rb,
            sv,
            sw,
            frame: Frame::new(d, v_hint),
        }
    }

    /// A sphere.
    #[must_use]
    pub fn sphere(c: Vec3, r: f32) -> Self {
        Self::Ellipsoid {
            c,
            r: Vec3::splat(r),
            frame: Frame::new(Vec3::X, Vec3::Y),
        }
    }

    /// Signed distance lower bound at `p` (1-Lipschitz).
    #[must_use]
    #[inline]
    pub fn eval(&self, p: Vec3) -> f32 {
        match *self {
            Self::RoundCone {
                a,
                len,
                ra,
                rb,
                sv,
                sw,
                frame,
            } => {
                let q = p - a;
                let t = q.dot(frame.u);
                let y = q.dot(frame.v) / sv;
                let z = q.dot(frame.w) / sw;
                let rho = (y * y + z * z).sqrt();
                let b = (ra - rb) / len;
                let c = (1.0 - b * b).max(0.0).sqrt();
                let k = -b * rho + c * t;
                let d = if k < 0.0 {
                    (rho * rho + t * t).sqrt() - ra
                } else if k > c * len {
                    let tt = t - len;
                    (rho * rho + tt * tt).sqrt() - rb
                } else {
                    rho * c + t * b - ra
                };
                d * sv.min(sw).min(1.0)
            }
            Self::Ellipsoid { c, r, frame } => {
                let q = p - c;
                let s = Vec3::new(
                    q.dot(frame.u) / r.x,
                    q.dot(frame.v) / r.y,
                    q.dot(frame.w) / r.z,
                );
                (s.length() - 1.0) * r.min_element()
            }
            Self::RoundBox {
                c,
                half,
                round,
                taper,
                frame,
            } => {
                let q = p - c;
                let x = q.dot(frame.u);
                // Breadth tapers from `taper * half.y` at x = -half.x to half.y at x = +half.x.
                let f = ((x / half.x) * 0.5 + 0.5).clamp(0.0, 1.0);
                let hy = half.y * (taper + (1.0 - taper) * f);
                let local = Vec3::new(x.abs(), q.dot(frame.v).abs(), q.dot(frame.w).abs());
                let ext = Vec3::new(half.x, hy, half.z) - Vec3::splat(round);
                let d = local - ext;
                let outside = d.max(Vec3::ZERO).length();
                let inside = d.max_element().min(0.0);
                // The taper tilts the side faces slightly; 0.95 keeps the bound 1-Lipschitz.
                (outside + inside - round) * 0.95
            }
        }
    }

    /// A point the primitive's surface lies within `radius()` of (for bounds).
    #[must_use]
    pub fn centre(&self) -> Vec3 {
        match *self {
            Self::RoundCone { a, len, frame, .. } => a + frame.u * (len * 0.5),
            Self::Ellipsoid { c, .. } | Self::RoundBox { c, .. } => c,
        }
    }

    /// Radius of a sphere about [`Self::centre`] containing the primitive.
    #[must_use]
    pub fn radius(&self) -> f32 {
        match *self {
            Self::RoundCone {
                len,
                ra,
                rb,
                sv,
                sw,
                ..
            } => len * 0.5 + ra.max(rb) * sv.max(sw).max(1.0),
            Self::Ellipsoid { r, .. } => r.max_element(),
            Self::RoundBox { half, .. } => half.length(),
        }
    }
}

/// A local inflation (swelling or a bandage layer): the field is lowered by
/// `amount * window(t)` where `t` is the position along a segment and the window has soft edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inflation {
    /// Segment start.
    pub a: Vec3,
    /// Segment direction (unit).
    pub dir: Vec3,
    /// Segment length.
    pub len: f32,
    /// Maximum thickness added, metres.
    pub amount: f32,
    /// Width of the soft edge at each end, metres.
    pub edge: f32,
}

impl Inflation {
    /// Thickness added at `p`.
    #[must_use]
    #[inline]
    pub fn at(&self, p: Vec3) -> f32 {
        let t = (p - self.a).dot(self.dir);
        let e = self.edge.max(1e-4);
        // 1 on [0, len], falling to 0 over `edge` beyond either end.
        let up = ((t + e) / e).clamp(0.0, 1.0);
        let down = ((self.len + e - t) / e).clamp(0.0, 1.0);
        let rise = up.min(down);
        // Smoothstep keeps the gradient bounded by 1.5 * amount / edge.
        self.amount * rise * rise * (3.0 - 2.0 * rise)
    }
}

/// A group of primitives merged with one blend radius, optionally inflated.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    /// Name for diagnostics ("forearm", "index", ...).
    pub name: &'static str,
    /// Members.
    pub prims: Vec<Primitive>,
    /// Blend radius inside the group, metres.
    pub k_inner: f32,
    /// Blend radius with everything before this group, metres.
    pub k_outer: f32,
    /// Inflations applied to the group.
    pub inflations: Vec<Inflation>,
}

impl Group {
    /// The group's field at `p`.
    #[must_use]
    #[inline]
    pub fn eval(&self, p: Vec3) -> f32 {
        let mut d = FAR;
        for prim in &self.prims {
            d = smin(d, prim.eval(p), self.k_inner);
        }
        for inf in &self.inflations {
            d -= inf.at(p);
        }
        d
    }

    /// Bounding sphere `(centre, radius)` of the group's surface.
    #[must_use]
    pub fn bounds(&self) -> (Vec3, f32) {
        let mut lo = Vec3::splat(f32::MAX);
        let mut hi = Vec3::splat(f32::MIN);
        for p in &self.prims {
            lo = lo.min(p.centre() - Vec3::splat(p.radius()));
            hi = hi.max(p.centre() + Vec3::splat(p.radius()));
        }
        let extra = self.inflations.iter().map(|i| i.amount).fold(0.0, f32::max);
        let c = (lo + hi) * 0.5;
        (c, (hi - lo).length() * 0.5 + extra + self.k_inner)
    }
}

/// The groups and primitives that matter in one region (see [`Field::active_groups`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActiveGroup {
    /// Group index.
    pub group: u16,
    /// Primitive indices within the group, ascending.
    pub prims: Vec<u16>,
}

/// The whole implicit surface: groups merged in order, `acc = smin(acc, group_i, k_outer_i)`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Field {
    /// Groups in merge order.
    pub groups: Vec<Group>,
}

impl Field {
    /// Field value at `p` (negative inside).
    #[must_use]
    #[inline]
    pub fn eval(&self, p: Vec3) -> f32 {
        let mut acc = FAR;
        for g in &self.groups {
            acc = smin(acc, g.eval(p), g.k_outer);
        }
        acc
    }

    /// Upper bound of the field's Lipschitz constant: primitives are 1-Lipschitz, inflations add
    /// the steepest slope of their soft edges. The polygoniser's conservative tests use it.
    #[must_use]
    pub fn lipschitz(&self) -> f32 {
        let extra = self
            .groups
            .iter()
            .flat_map(|g| &g.inflations)
            .map(|i| 1.5 * i.amount / i.edge.max(1e-4))
            .fold(0.0, f32::max);
        1.0 + extra
    }

    /// Field value using only the listed groups and primitives, as chosen by
    /// [`Self::active_groups`]; bitwise equal to [`Self::eval`] inside the region it was chosen for.
    #[must_use]
    #[inline]
    pub fn eval_subset(&self, p: Vec3, active: &[ActiveGroup]) -> f32 {
        let mut acc = FAR;
        for a in active {
            let g = &self.groups[a.group as usize];
            let mut d = FAR;
            for &j in &a.prims {
                d = smin(d, g.prims[j as usize].eval(p), g.k_inner);
            }
            for inf in &g.inflations {
                d -= inf.at(p);
            }
            acc = smin(acc, d, g.k_outer);
        }
        acc
    }

    /// Which groups and primitives can change the field anywhere within `radius` of `c`, and
    /// the field at `c`.
    ///
    /// A merge step `smin(acc, g, k)` returns `acc` exactly when `g >= acc + k`; with an
    /// `L`-Lipschitz field ([`Self::lipschitz`]) that holds over the whole ball when
    /// `g(c) - acc(c) >= 2 L radius + k`, so skipping the step there changes no bit. The same
    /// holds for primitives inside a group (before its inflations, which are 0 or positive and
    /// applied after). The first step of each sequence is always kept (it seeds the accumulator).
    #[must_use]
    pub fn active_groups(&self, c: Vec3, radius: f32) -> (Vec<ActiveGroup>, f32) {
        let lip = self.lipschitz();
        let slack = 2.0 * lip * radius;
        let mut acc = FAR;
        let mut keep = Vec::with_capacity(self.groups.len());
        for (i, g) in self.groups.iter().enumerate() {
            let mut d = FAR;
            let mut prims = Vec::new();
            for (j, prim) in g.prims.iter().enumerate() {
                let v = prim.eval(c);
                // Primitives are 1-Lipschitz on their own.
                if j == 0 || v - d < 2.0 * radius + g.k_inner {
                    prims.push(j as u16);
                }
                d = smin(d, v, g.k_inner);
            }
            for inf in &g.inflations {
                d -= inf.at(c);
            }
            if i == 0 || d - acc < slack + g.k_outer {
                keep.push(ActiveGroup {
                    group: i as u16,
                    prims,
                });
            }
            acc = smin(acc, d, g.k_outer);
        }
        (keep, acc)
    }

    /// Index of the group whose own field is lowest at `p` (the anatomical region of a point).
    #[must_use]
    pub fn region(&self, p: Vec3) -> usize {
        let mut best = (f32::MAX, 0);
        for (i, g) in self.groups.iter().enumerate() {
            let v = g.eval(p);
            if v < best.0 {
                best = (v, i);
            }
        }
        best.1
    }

    /// Central-difference gradient.
    #[must_use]
    pub fn gradient(&self, p: Vec3, groups: &[ActiveGroup], h: f32) -> Vec3 {
        let e = |d: Vec3| self.eval_subset(p + d, groups) - self.eval_subset(p - d, groups);
        Vec3::new(e(Vec3::X * h), e(Vec3::Y * h), e(Vec3::Z * h)) / (2.0 * h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smin_is_exact_outside_blend() {
        assert_eq!(smin(1.0, 3.0, 1.5), 1.0);
        assert!(smin(1.0, 1.0, 1.0) < 1.0);
    }

    #[test]
    fn round_cone_distances() {
        let c = Primitive::round_cone(Vec3::ZERO, Vec3::X, 0.2, 0.1, Vec3::Y, 1.0, 1.0);
        assert!((c.eval(Vec3::new(-1.0, 0.0, 0.0)) - 0.8).abs() < 1e-5);
        assert!((c.eval(Vec3::new(2.0, 0.0, 0.0)) - 0.9).abs() < 1e-5);
        assert!(c.eval(Vec3::new(0.5, 0.0, 0.0)) < 0.0);
        let e = Primitive::round_cone(Vec3::ZERO, Vec3::X, 0.1, 0.1, Vec3::Y, 1.0, 0.5);
        // Semi-axes 0.1 along y and 0.05 along z.
        assert!(e.eval(Vec3::new(0.5, 0.099, 0.0)) < 0.0);
        assert!(e.eval(Vec3::new(0.5, 0.0, 0.051)) > 0.0);
    }

    #[test]
    fn culling_is_bitwise_exact() {
        let far = Group {
            name: "far",
            prims: vec![Primitive::sphere(Vec3::new(1.0, 0.0, 0.0), 0.1)],
            k_inner: 0.0,
            k_outer: 0.02,
            inflations: vec![],
        };
        let near = Group {
            name: "near",
            prims: vec![Primitive::sphere(Vec3::ZERO, 0.1)],
            ..far.clone()
        };
        let f = Field {
            groups: vec![near, far],
        };
        let (keep, _) = f.active_groups(Vec3::new(0.1, 0.0, 0.0), 0.01);
        assert_eq!(keep.len(), 1);
        for i in 0..50 {
            let p = Vec3::new(0.1 + (i as f32) * 1e-4, 0.003, -0.002);
            assert_eq!(f.eval(p).to_bits(), f.eval_subset(p, &keep).to_bits());
        }
    }
}
