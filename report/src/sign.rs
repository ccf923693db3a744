//! The sign of a deviation: the one place the rule is written down.
//!
//! **The paper's rule, used for every figure limbrig reports.** The rigged model is the
//! reference, the scan (or, on the simulator, the true surface) the tester. A tester point's
//! deviation is its distance to the model surface, **positive (red) where the model surface lies
//! outside the tester** (the point is inside the model) and **negative (blue) where the model
//! lies inside it** (the point is outside the model). The same rule holds in a section plane,
//! with the model's contour in place of its surface.
//!
//! CloudCompare's cloud-to-mesh distance is signed the other way (positive on the side the
//! triangle normals point to, i.e. a scan point outside the model is positive): limbrig's
//! deviation is CloudCompare's with the sign flipped. `report.json` names the rule
//! ([`SIGN_RULE`]) beside every table.

use serde::Serialize;

/// The sign convention of every deviation limbrig reports (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SignRule {
    /// Positive where the model surface is outside the tester point (the point is inside the
    /// model): the paper's convention, CloudCompare's cloud-to-mesh sign flipped.
    PositiveWhereModelOutside,
}

/// The rule in force.
pub const SIGN_RULE: SignRule = SignRule::PositiveWhereModelOutside;

impl SignRule {
    /// One sentence for people (the page and `report.json` print it).
    #[must_use]
    pub fn text(self) -> &'static str {
        match self {
            SignRule::PositiveWhereModelOutside => {
                "model = reference, scan = tester; deviation = distance from the scan point to \
                 the model surface, positive (red) where the model surface lies outside the \
                 scan (the scan point is inside the model), negative (blue) where it lies \
                 inside; CloudCompare's cloud-to-mesh sign is the opposite"
            }
        }
    }

    /// The deviation of a tester point from its signed distance to the model, metres, with the
    /// geometry crate's convention (negative inside the model).
    #[must_use]
    #[inline]
    pub fn from_signed_distance(self, signed_distance_negative_inside: f32) -> f32 {
        match self {
            SignRule::PositiveWhereModelOutside => -signed_distance_negative_inside,
        }
    }

    /// The deviation of a point in a section plane: `distance` to the model's contour,
    /// `inside` whether the point lies inside the contour.
    #[must_use]
    #[inline]
    pub fn from_contour(self, distance: f64, inside: bool) -> f64 {
        match self {
            SignRule::PositiveWhereModelOutside => {
                if inside {
                    distance
                } else {
                    -distance
                }
            }
        }
    }
}

/// The rule as `report.json` writes it.
#[derive(Debug, Clone, Serialize)]
pub struct SignRuleJson {
    /// The rule's name.
    pub name: SignRule,
    /// What it means.
    pub text: &'static str,
    /// How a CloudCompare cloud-to-mesh figure converts to this one.
    pub cloudcompare: &'static str,
}

impl SignRuleJson {
    /// The rule in force.
    #[must_use]
    pub fn current() -> Self {
        Self {
            name: SIGN_RULE,
            text: SIGN_RULE.text(),
            cloudcompare: "limbrig deviation = -(CloudCompare C2M signed distance)",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_inside_the_model_is_positive() {
        // The geometry crate's signed distance is negative inside.
        assert!(SIGN_RULE.from_signed_distance(-0.001) > 0.0);
        assert!(SIGN_RULE.from_signed_distance(0.001) < 0.0);
        assert!(SIGN_RULE.from_contour(1.0, true) > 0.0);
        assert!(SIGN_RULE.from_contour(1.0, false) < 0.0);
    }
}
