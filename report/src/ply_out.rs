//! `deviation.ply`: the model with per-vertex colours and the deviation as named float
//! properties, binary little endian, metres, so MeshLab and CloudCompare open it with the
//! colour map and the values (CloudCompare shows each extra property as a scalar field).
//! Written by the geometry crate's PLY writer (`PlyVertices::scalars`); the units and the sign
//! rule are in `report.json` beside it (deviation in mm, positive where the model lies outside
//! the tester, NaN where no tester point is near the vertex).

use limbrig_geometry::{PlyError, PlyFormat, PlyVertices, TriangleMesh};

/// Encode `mesh` with its vertex normals, `colours` (one per vertex) and each `(name, values)`
/// scalar (one value per vertex; NaN where there is no data) as a binary little-endian PLY.
///
/// # Errors
/// [`PlyError`] when a slice's length differs from the vertex count or a name is reserved.
pub fn encode(
    mesh: &TriangleMesh,
    colours: &[[u8; 3]],
    scalars: &[(&str, &[f32])],
) -> Result<Vec<u8>, PlyError> {
    let normals = mesh.compute_vertex_normals();
    let mut out = Vec::with_capacity(
        512 + mesh.vertex_count() * (27 + 4 * scalars.len()) + mesh.triangle_count() * 13,
    );
    limbrig_geometry::ply::encode_ply(
        &mut out,
        PlyVertices {
            positions: mesh.vertices(),
            normals: Some(&normals),
            colors: Some(colours),
            confidence: None,
            scalars,
        },
        mesh.triangles(),
        PlyFormat::BinaryLittleEndian,
    )?;
    Ok(out)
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
            &[
                ("deviation_mm", &[0.5, -1.0, f32::NAN, 2.0]),
                ("truth_deviation_mm", &[0.1, 0.2, 0.3, 0.4]),
            ],
        )
        .unwrap();
        let back = limbrig_geometry::parse_ply(&bytes).unwrap();
        assert_eq!(back.cloud.positions(), mesh.vertices());
        assert_eq!(back.cloud.colors().unwrap()[3], [10, 11, 12]);
        assert_eq!(back.faces, mesh.triangles());
        let d = back.scalar("deviation_mm").unwrap();
        assert_eq!(&d[..2], &[0.5, -1.0]);
        assert!(d[2].is_nan());
        assert_eq!(d[3], 2.0);
        assert_eq!(
            back.scalar("truth_deviation_mm").unwrap(),
            &[0.1, 0.2, 0.3, 0.4]
        );
    }

    #[test]
    fn a_short_scalar_is_refused() {
        let mesh = TriangleMesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::Y], vec![[0, 1, 2]]).unwrap();
        assert!(encode(&mesh, &[[0, 0, 0]; 3], &[("deviation_mm", &[0.0])]).is_err());
    }
}
