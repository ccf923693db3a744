//! The one seam between the template builder and OBJ syntax: `base.obj` text in, positions and
//! named groups out. The reading itself is the geometry crate's OBJ reader.
//!
//! That reader fan-triangulates each quad `a b c d` into `a b c` + `a c d`, always along the
//! `a c` diagonal. The builder prefers the shorter diagonal (the `a c` split folds a triangle of
//! the hand at `hand-scale = -1`), so consecutive triangles of that fan pattern are joined back
//! into quads here. Were two genuine triangles joined by mistake, the builder would only split
//! the same quad along its other diagonal, and its topology check refuses a non-manifold result.

use limbrig_geometry::obj::{ObjGroupKind, parse_obj};

use crate::source::SourceMesh;

/// Read `text` as OBJ into positions and `g` groups (faces as triangles).
///
/// # Errors
/// The reader's message (with the line) if the text is not a readable OBJ.
pub fn read_groups(text: &str) -> Result<SourceMesh, String> {
    let data = parse_obj(text.as_bytes()).map_err(|e| e.to_string())?;
    let triangles = data.mesh.triangles();
    let groups = data
        .groups
        .iter()
        .filter(|g| g.kind == ObjGroupKind::Group)
        .map(|g| {
            let tris: Vec<[u32; 3]> = g.triangle_indices().map(|t| triangles[t]).collect();
            (g.name.clone(), rejoin_fan_quads(&tris))
        })
        .collect();
    Ok(SourceMesh {
        positions: data.mesh.vertices().iter().map(|v| v.as_dvec3()).collect(),
        groups,
    })
}

/// Join consecutive triangles `a b c`, `a c d` (a fan-triangulated quad) back into `a b c d`.
fn rejoin_fan_quads(tris: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut out = Vec::with_capacity(tris.len());
    let mut i = 0;
    while i < tris.len() {
        let [a, b, c] = tris[i];
        match tris.get(i + 1) {
            Some(&[a2, c2, d]) if a2 == a && c2 == c && d != b => {
                out.push(vec![a, b, c, d]);
                i += 2;
            }
            _ => {
                out.push(vec![a, b, c]);
                i += 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quads_come_back_as_quads_and_triangles_stay() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\ng body\nf 1 2 3 4\nf 2 5 3\ng joint-x\nf 1 2 4\n";
        let m = read_groups(text).expect("valid obj");
        assert_eq!(m.positions.len(), 5);
        let body = m.group_faces("body").expect("body group");
        assert_eq!(body, vec![&[0u32, 1, 2, 3][..], &[1, 4, 2][..]]);
        assert_eq!(m.group_vertices("joint-x"), Some(vec![0, 1, 3]));
        assert!(read_groups("v 0 0\nf 1 2 3\n").is_err());
    }
}
