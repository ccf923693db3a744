//! `deviation.ply`: the model with per-vertex colours and the deviation as named float
//! properties, binary little endian, metres, so MeshLab and CloudCompare open it with the
//! colour map and the values (CloudCompare shows each extra property as a scalar field).
//!
//! A small writer of its own until the geometry crate's PLY writer takes named extra scalars
//! (`PlyVertices::scalars`); then this module becomes a call to it.

use limbrig_geometry::TriangleMesh;

/// Encode `mesh` with `colours` and each `(name, values)` scalar (one value per vertex; NaN
/// where there is no data) as a binary little-endian PLY.
///
/// # Panics
/// Never: attribute lengths are checked by the caller's construction (one per vertex); a
/// shorter slice is padded with NaN.
#[must_use]
pub fn encode(mesh: &TriangleMesh, colours: &[[u8; 3]], scalars: &[(&str, &[f32])]) -> Vec<u8> {
    let n = mesh.vertex_count();
    let normals = mesh.compute_vertex_normals();
    let mut head = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by limbrig report\n\
         comment units: metres, scan frame; deviation in mm, sign: positive where the model \
         surface lies outside the scan (CloudCompare's C2M sign flipped); NaN = no scan point \
         near the vertex\nelement vertex {n}\nproperty float x\nproperty float y\n\
         property float z\nproperty float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n"
    );
    for (name, _) in scalars {
        head.push_str(&format!("property float {name}\n"));
    }
    head.push_str(&format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.triangle_count()
    ));
    let mut out =
        Vec::with_capacity(head.len() + n * (27 + 4 * scalars.len()) + mesh.triangle_count() * 13);
    out.extend_from_slice(head.as_bytes());
    for (i, p) in mesh.vertices().iter().enumerate() {
        for x in p.to_array() {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in normals[i].to_array() {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out.extend_from_slice(colours.get(i).unwrap_or(&[150, 150, 150]));
        for (_, v) in scalars {
            out.extend_from_slice(&v.get(i).copied().unwrap_or(f32::NAN).to_le_bytes());
        }
    }
    for t in mesh.triangles() {
        out.push(3);
        for i in t {
            out.extend_from_slice(&(*i as i32).to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn the_geometry_reader_reads_it_back() {
        let mesh = TriangleMesh::new(
            vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        )
        .unwrap();
        let bytes = encode(
            &mesh,
            &[[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]],
            &[("deviation_mm", &[0.5, -1.0, f32::NAN, 2.0])],
        );
        let back = limbrig_geometry::parse_ply(&bytes).unwrap();
        assert_eq!(back.cloud.positions(), mesh.vertices());
        assert_eq!(back.cloud.colors().unwrap()[3], [10, 11, 12]);
        assert_eq!(back.faces, mesh.triangles());
        // The scalar property sits after the colours: check its bytes directly.
        let end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        let rec = 4 * 6 + 3 + 4;
        let v1 = &bytes[end + rec + 27..end + rec + 31];
        assert_eq!(f32::from_le_bytes(v1.try_into().unwrap()), -1.0);
    }
}
