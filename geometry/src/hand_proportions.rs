//! Published proportions of an adult hand, in millimetres: the one copy of the table that the
//! registration (the wrist's place from the hand's size) and the fit (a fist's digit lengths)
//! both use.

/// Bone lengths of an adult hand, mm, on radiographs of 66 adults (A. Buryanov, V. Kotiuk,
/// "Proportions of hand segments", Int. J. Morphol. 28(3):755-758, 2010, table I means): per
/// finger (index .. little) the metacarpal, proximal, middle and distal phalanx.
pub const BK_FINGER_MM: [[f32; 4]; 4] = [
    [68.1, 39.8, 22.4, 15.8],
    [64.6, 44.6, 26.3, 17.4],
    [58.0, 41.4, 25.7, 17.3],
    [53.7, 32.7, 18.1, 16.0],
];

/// The pulp past each distal phalanx, mm (the same source, index .. little): a finger's MCP ->
/// tip centre is its three phalanges plus this.
pub const BK_PULP_MM: [f32; 4] = [3.8, 4.0, 4.0, 3.7];

/// The thumb's metacarpal, proximal and distal phalanx, mm (the same source and table).
pub const BK_THUMB_MM: [f32; 3] = [46.2, 31.6, 21.7];

/// The pulp past the thumb's distal phalanx, mm (the same source).
pub const BK_THUMB_PULP_MM: f32 = 5.7;

/// The wrist's joint centre to the middle metacarpal's base, mm (the capitate's length, about
/// 22 mm in adults): with [`BK_FINGER_MM`]'s middle metacarpal the palm (wrist -> middle MCP)
/// is 86.8 mm in the table. The simulator's index has the table's proportion to its palm (its
/// medium: palm 92.3 mm, index MCP -> tip centre 87.0 against the table's 81.8 x 92.3 / 86.8 =
/// 87.0), but its middle, ring and little fingers are 2-4 % short of it (ratios 1.035, 1.024,
/// 1.021 against the palm's 1.064), so a palm scaled by the fingers' median comes out ~3 %
/// short on the simulator: the wrist prior lies +1.2..+4.2 mm distal there (session 10).
/// The table's means are kept: they are a population's, the simulator's hand is one template's.
pub const CAPITATE_MM: f32 = 22.2;

/// The table's palm, wrist -> middle MCP, mm: the middle metacarpal plus the capitate.
#[must_use]
pub fn palm_mm() -> f32 {
    BK_FINGER_MM[1][0] + CAPITATE_MM
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tables_palm_is_the_middle_metacarpal_and_the_capitate() {
        assert!((palm_mm() - 86.8).abs() < 1e-4);
        // The fingers' order: the middle finger's proximal phalanx is the longest.
        assert!(BK_FINGER_MM.iter().all(|r| r[1] <= BK_FINGER_MM[1][1]));
    }
}
