//! STL reading (ASCII and binary, detected from the content, not the file name) and writing.

use std::path::Path;

use nalgebra::Point3;

use super::{MeshError, TriMesh};

/// Reads an STL file of either flavour.
pub fn read_stl(path: &Path) -> Result<TriMesh, MeshError> {
    let bytes =
        crate::files::read_bounded(path, crate::files::MAX_MESH_BYTES).map_err(|source| {
            MeshError::Io {
                path: path.to_path_buf(),
                source,
            }
        })?;
    parse_stl(&bytes, path)
}

/// Parses STL bytes; `path` is only used in error messages.
pub fn parse_stl(bytes: &[u8], path: &Path) -> Result<TriMesh, MeshError> {
    let err = |message: String| MeshError::Format {
        path: path.to_path_buf(),
        message,
    };
    // A binary file's length is fixed by its triangle count; this is what tells the two
    // flavours apart, since many binary exporters also start their header with "solid".
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if n.checked_mul(50).and_then(|b| b.checked_add(84)) == Some(bytes.len()) {
            return parse_binary(bytes, n, path);
        }
    }
    let looks_text = bytes
        .iter()
        .take(512)
        .all(|&b| b.is_ascii_graphic() || b.is_ascii_whitespace());
    let looks_ascii = looks_text
        && bytes
            .iter()
            .position(|b| !b.is_ascii_whitespace())
            .is_some_and(|i| bytes[i..].starts_with(b"solid"));
    if looks_ascii {
        let text = std::str::from_utf8(bytes)
            .map_err(|e| err(format!("ASCII STL is not valid UTF-8 text: {e}")))?;
        return parse_ascii(text, path);
    }
    // Text that is not ASCII STL (a wrong file passed): calling it a truncated binary STL,
    // with a facet count read from its characters, would only mislead.
    if looks_text && bytes.len() >= 84 {
        let first: String = String::from_utf8_lossy(bytes)
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty())
            .unwrap_or("")
            .chars()
            .take(40)
            .collect();
        return Err(err(format!(
            "not an STL file (text that does not begin with the ASCII STL header 'solid'; first line {first:?})"
        )));
    }
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        return Err(err(format!(
            "binary STL announces {n} triangles ({} bytes) but the file has {} bytes: truncated or corrupt",
            84u64 + 50 * n as u64,
            bytes.len()
        )));
    }
    Err(err(format!(
        "not an STL file ({} bytes: too short for binary, no ASCII 'solid' header)",
        bytes.len()
    )))
}

fn parse_binary(bytes: &[u8], n: usize, path: &Path) -> Result<TriMesh, MeshError> {
    let mut soup = Vec::with_capacity(n);
    for i in 0..n {
        let rec = &bytes[84 + 50 * i..84 + 50 * (i + 1)];
        let f = |k: usize| {
            let o = 12 + 4 * k;
            f32::from_le_bytes([rec[o], rec[o + 1], rec[o + 2], rec[o + 3]]) as f64
        };
        let tri = [
            Point3::new(f(0), f(1), f(2)),
            Point3::new(f(3), f(4), f(5)),
            Point3::new(f(6), f(7), f(8)),
        ];
        if tri
            .iter()
            .any(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()))
        {
            return Err(MeshError::Format {
                path: path.to_path_buf(),
                message: format!("triangle {i} has a non-finite vertex coordinate"),
            });
        }
        soup.push(tri);
    }
    if soup.is_empty() {
        return Err(MeshError::Format {
            path: path.to_path_buf(),
            message: "binary STL with no triangles".into(),
        });
    }
    Ok(TriMesh::from_soup(&soup))
}

fn parse_ascii(text: &str, path: &Path) -> Result<TriMesh, MeshError> {
    let err = |line: usize, message: String| MeshError::Format {
        path: path.to_path_buf(),
        message: format!("line {line}: {message}"),
    };
    let mut soup = Vec::new();
    let mut corners: Vec<Point3<f64>> = Vec::with_capacity(3);
    let mut in_facet = false;
    let mut in_loop = false;
    let mut ended = false;
    let mut last_line = 0;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        last_line = n;
        let mut tok = line.split_whitespace();
        let Some(word) = tok.next() else { continue };
        match word {
            "solid" if soup.is_empty() && !in_facet => {}
            "facet" => {
                if in_facet {
                    return Err(err(n, "'facet' inside a facet (missing 'endfacet')".into()));
                }
                in_facet = true;
            }
            "outer" => {
                if !in_facet || in_loop {
                    return Err(err(n, "'outer loop' outside a facet".into()));
                }
                in_loop = true;
                corners.clear();
            }
            "vertex" => {
                if !in_loop {
                    return Err(err(n, "'vertex' outside an 'outer loop'".into()));
                }
                let mut c = [0.0f64; 3];
                for v in &mut c {
                    let t = tok
                        .next()
                        .ok_or_else(|| err(n, "vertex needs three coordinates".into()))?;
                    *v = t
                        .parse::<f64>()
                        .map_err(|_| err(n, format!("{t:?} is not a number")))?;
                    if !v.is_finite() {
                        return Err(err(n, format!("non-finite vertex coordinate {t:?}")));
                    }
                }
                corners.push(Point3::new(c[0], c[1], c[2]));
            }
            "endloop" => {
                if corners.len() != 3 {
                    return Err(err(
                        n,
                        format!("a facet loop has {} vertices, STL needs 3", corners.len()),
                    ));
                }
                in_loop = false;
            }
            "endfacet" => {
                if in_loop || corners.len() != 3 {
                    return Err(err(n, "'endfacet' before a complete 'outer loop'".into()));
                }
                soup.push([corners[0], corners[1], corners[2]]);
                corners.clear();
                in_facet = false;
            }
            "endsolid" => {
                if in_facet {
                    return Err(err(n, "'endsolid' inside a facet".into()));
                }
                ended = true;
                break;
            }
            other => return Err(err(n, format!("unexpected keyword {other:?}"))),
        }
    }
    if !ended {
        return Err(err(
            last_line,
            format!(
                "file ends without 'endsolid' after {} complete facets: truncated",
                soup.len()
            ),
        ));
    }
    if soup.is_empty() {
        return Err(err(last_line, "no facets".into()));
    }
    Ok(TriMesh::from_soup(&soup))
}

/// Encodes a mesh as binary STL (facet normals from the winding).
pub fn encode_binary(mesh: &TriMesh, header: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(84 + 50 * mesh.triangles.len());
    let mut h = [b' '; 80];
    for (d, s) in h.iter_mut().zip(header.bytes()) {
        *d = s;
    }
    // Binary files must not begin with "solid", or naive readers take them for ASCII.
    if h.starts_with(b"solid") {
        h[0] = b'S';
    }
    out.extend_from_slice(&h);
    out.extend_from_slice(&(mesh.triangles.len() as u32).to_le_bytes());
    for i in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(i);
        let n = (b - a).cross(&(c - a));
        let n = if n.norm() > 0.0 { n.normalize() } else { n };
        for v in [n.x, n.y, n.z, a.x, a.y, a.z, b.x, b.y, b.z, c.x, c.y, c.z] {
            out.extend_from_slice(&(v as f32).to_le_bytes());
        }
        out.extend_from_slice(&[0, 0]);
    }
    out
}

/// Writes a binary STL file (through a temporary name, so no half-written model is left).
pub fn write_binary(path: &Path, mesh: &TriMesh, header: &str) -> Result<(), MeshError> {
    let io = |source| MeshError::Io {
        path: path.to_path_buf(),
        source,
    };
    crate::files::write_atomically(path, &encode_binary(mesh, header)).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::cuboid;
    use nalgebra::Vector3;

    fn ascii(mesh: &TriMesh) -> String {
        let mut s = String::from("solid test\n");
        for i in 0..mesh.triangles.len() {
            s += "  facet normal 0 0 0\n    outer loop\n";
            for p in mesh.corners(i) {
                s += &format!("      vertex {:e} {:e} {:e}\n", p.x, p.y, p.z);
            }
            s += "    endloop\n  endfacet\n";
        }
        s += "endsolid test\n";
        s
    }

    #[test]
    fn ascii_and_binary_read_the_same_mesh_whatever_the_name() {
        let m = cuboid(Vector3::new(20.0, 15.0, 10.0));
        let a = parse_stl(ascii(&m).as_bytes(), Path::new("model.bin")).unwrap();
        let b = parse_stl(
            &encode_binary(&m, "solid but binary"),
            Path::new("model.txt"),
        )
        .unwrap();
        assert_eq!(a.triangles.len(), 12);
        assert_eq!(a.vertices.len(), 8);
        assert_eq!(a, b);
        assert!(a.validate("a").is_ok());
    }

    #[test]
    fn truncated_and_malformed_files_name_the_fault() {
        let m = cuboid(Vector3::new(20.0, 15.0, 10.0));
        let bin = encode_binary(&m, "x");
        let e = parse_stl(&bin[..bin.len() - 7], Path::new("cut.stl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cut.stl") && e.contains("truncated"), "{e}");

        let text = ascii(&m);
        let cut = &text[..text.len() / 2];
        let e = parse_stl(cut.as_bytes(), Path::new("half.stl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("half.stl") && e.contains("line"), "{e}");

        let bad = text.replacen("vertex ", "vertex nan ", 1);
        let e = parse_stl(bad.as_bytes(), Path::new("nan.stl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("nan.stl: line 4"), "{e}");

        let e = parse_stl(b"\x00\x01garbage", Path::new("g.stl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an STL"), "{e}");
    }
}
