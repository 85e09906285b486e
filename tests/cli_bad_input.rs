//! The `fluorotrack` binary on bad implant files: every fault must end in exit code 1 and one
//! `error:` message that names the file and what is wrong with it — never a panic, never a
//! model that loads anyway. Each bad file is written from code into a temporary directory.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// One facet: three corners, counter-clockwise seen from outside.
type Facet = [[f32; 3]; 3];

/// An axis-aligned box of half-extents `h` (mm), outward oriented, as 12 facets.
fn cuboid(h: [f32; 3]) -> Vec<Facet> {
    let mesh = fluorotrack::model::TriMesh::cuboid(nalgebra::Vector3::from(h.map(f64::from)));
    (0..mesh.triangles.len())
        .map(|t| {
            mesh.corners(t)
                .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        })
        .collect()
}

/// A knee-sized box: 40 × 30 × 20 mm.
fn implant_box() -> Vec<Facet> {
    cuboid([20.0, 15.0, 10.0])
}

/// Binary STL: 80-byte header, u32 facet count, 50 bytes per facet (normal, 3 corners, u16).
fn binary_stl(facets: &[Facet]) -> Vec<u8> {
    let mut out = vec![b' '; 80];
    let name = b"fluorotrack test";
    out[..name.len()].copy_from_slice(name);
    out.extend_from_slice(&(facets.len() as u32).to_le_bytes());
    for f in facets {
        // A zero normal is legal: readers recompute it from the winding.
        for v in std::iter::once([0.0f32; 3]).chain(f.iter().copied()) {
            for c in v {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out.extend_from_slice(&[0, 0]);
    }
    out
}

/// ASCII STL of the facets.
fn ascii_stl(facets: &[Facet]) -> String {
    let mut s = String::from("solid test\n");
    for f in facets {
        s += "  facet normal 0 0 0\n    outer loop\n";
        for v in f {
            s += &format!("      vertex {} {} {}\n", v[0], v[1], v[2]);
        }
        s += "    endloop\n  endfacet\n";
    }
    s + "endsolid test\n"
}

fn reversed(facets: &[Facet]) -> Vec<Facet> {
    facets.iter().map(|f| [f[0], f[2], f[1]]).collect()
}

fn scaled(facets: &[Facet], k: f32) -> Vec<Facet> {
    facets.iter().map(|f| f.map(|v| v.map(|c| c * k))).collect()
}

fn write(dir: &Path, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn fluorotrack(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
        .args(args)
        .env_remove("RUST_LOG")
        .output()
        .expect("the binary runs")
}

fn check_model(stl: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["check-model", stl.to_str().unwrap()];
    args.extend_from_slice(extra);
    fluorotrack(&args)
}

/// The cheapest paper-sim that loads the femoral model from `stl`: the model is loaded (and
/// rejected) before any distance map is built, so this costs no more than `check-model`.
fn paper_sim_with_femoral(stl: &Path, cache: &Path) -> Output {
    fluorotrack(&[
        "experiment",
        "paper-sim",
        "--femoral",
        stl.to_str().unwrap(),
        "--views",
        "2",
        "--trials",
        "1",
        "--methods",
        "conventional",
        "--contours",
        "pixel",
        "--map-spacing-mm",
        "0.5",
        "--cache-dir",
        cache.to_str().unwrap(),
    ])
}

/// Asserts a clean failure: exit code 1 (not clap's 2, not a panic's 101), no panic message,
/// and a message naming `file` and containing every one of `faults`.
fn assert_rejects(what: &str, out: &Output, file: &Path, faults: &[&str]) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(1),
        "{what}: exit status {:?}, stderr:\n{stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "{what}: panicked:\n{stderr}");
    assert!(
        stderr.starts_with("error: "),
        "{what}: no error line:\n{stderr}"
    );
    assert!(
        stderr.contains(&file.display().to_string()),
        "{what}: message does not name {}:\n{stderr}",
        file.display()
    );
    for f in faults {
        assert!(
            stderr.contains(f),
            "{what}: message does not say {f:?}:\n{stderr}"
        );
    }
    assert!(
        !String::from_utf8_lossy(&out.stdout).contains("valid implant model"),
        "{what}: reported as valid"
    );
}

/// A bad file must be rejected the same way by `check-model` and by `paper-sim --femoral`.
fn assert_both_reject(name: &str, bytes: impl AsRef<[u8]>, faults: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let stl = write(dir.path(), name, bytes);
    assert_rejects(
        &format!("check-model {name}"),
        &check_model(&stl, &[]),
        &stl,
        faults,
    );
    let cache = dir.path().join("cache");
    let out = paper_sim_with_femoral(&stl, &cache);
    assert_rejects(&format!("paper-sim --femoral {name}"), &out, &stl, faults);
    // paper-sim says which model it was loading.
    assert!(String::from_utf8_lossy(&out.stderr).contains("femoral model"));
    // Nothing was built for a model that was rejected.
    assert!(
        !cache.exists() || std::fs::read_dir(&cache).unwrap().next().is_none(),
        "paper-sim cached a distance map before rejecting {name}"
    );
}

fn assert_accepts(what: &str, out: &Output) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{what}: failed:\n{stderr}");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("valid implant model"),
        "{what}: {}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn well_formed_box_is_accepted_in_both_flavours() {
    // The baseline for every test below: the same box, unbroken, loads.
    let dir = tempfile::tempdir().unwrap();
    let bin = write(dir.path(), "box.stl", binary_stl(&implant_box()));
    let out = check_model(&bin, &[]);
    assert_accepts("binary box", &out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("triangles 12  vertices 8"), "{stdout}");
    assert!(stdout.contains("40.0 × 30.0 × 20.0 mm"), "{stdout}");
    let txt = write(dir.path(), "box_ascii.stl", ascii_stl(&implant_box()));
    assert_accepts("ASCII box", &check_model(&txt, &[]));
}

#[test]
fn truncated_binary_stl_is_rejected() {
    let bin = binary_stl(&implant_box());
    assert_both_reject(
        "truncated.stl",
        &bin[..bin.len() - 7],
        &["truncated", "announces 12 triangles"],
    );
}

#[test]
fn binary_stl_missing_whole_facets_is_rejected() {
    // Cut on a facet boundary: the length is still 84 + 50·k, just not for the count announced.
    let bin = binary_stl(&implant_box());
    assert_both_reject(
        "short.stl",
        &bin[..84 + 50 * 5],
        &["truncated", "announces 12 triangles"],
    );
}

#[test]
fn ascii_stl_cut_mid_facet_is_rejected_with_its_line() {
    let text = ascii_stl(&implant_box());
    // "solid" (line 1), the first facet (lines 2–8), then the second facet up to its first
    // vertex (lines 9–11): the file ends inside a facet, as a write interrupted there leaves it.
    let lines: Vec<&str> = text.lines().collect();
    let cut = lines[..11].join("\n") + "\n";
    assert!(lines[10].trim().starts_with("vertex") && lines[8].trim().starts_with("facet"));
    assert_both_reject(
        "cut.stl",
        cut,
        &[
            "line 11",
            "truncated",
            "without 'endsolid'",
            "after 1 complete facets",
        ],
    );
    // Cut in the middle of that vertex line, after two of its three coordinates.
    let mid = lines[..10].join("\n") + "\n      vertex -20 -15";
    assert_both_reject("cut_mid_line.stl", mid, &["line 11", "three coordinates"]);
}

#[test]
fn ascii_stl_with_nan_vertex_is_rejected_with_its_line() {
    let text = ascii_stl(&implant_box()).replacen("vertex 20", "vertex NaN", 1);
    let line = text.lines().position(|l| l.contains("NaN")).unwrap() + 1;
    assert_both_reject(
        "nan_ascii.stl",
        text,
        &[&format!("line {line}"), "non-finite vertex coordinate"],
    );
}

#[test]
fn binary_stl_with_nan_vertex_is_rejected() {
    let mut facets = implant_box();
    facets[4][1][2] = f32::NAN;
    assert_both_reject(
        "nan_binary.stl",
        binary_stl(&facets),
        &["triangle 4", "non-finite"],
    );
}

#[test]
fn open_mesh_is_rejected() {
    let mut facets = implant_box();
    facets.pop();
    assert_both_reject(
        "open.stl",
        binary_stl(&facets),
        &["not closed", "3 boundary edge(s)"],
    );
}

#[test]
fn inside_out_mesh_is_rejected_and_loads_with_reverse_winding() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = binary_stl(&reversed(&implant_box()));
    let stl = write(dir.path(), "inside_out.stl", &bytes);
    assert_rejects(
        "inside-out",
        &check_model(&stl, &[]),
        &stl,
        &["inside-out", "--winding reverse"],
    );
    assert_accepts(
        "inside-out with --winding reverse",
        &check_model(&stl, &["--winding", "reverse"]),
    );
    // And the reverse is not a blanket pass: a correctly wound file is then inside-out.
    let good = write(dir.path(), "good.stl", binary_stl(&implant_box()));
    assert_rejects(
        "outward file with --winding reverse",
        &check_model(&good, &["--winding", "reverse"]),
        &good,
        &["inside-out"],
    );
    assert_both_reject(
        "inside_out.stl",
        bytes,
        &["inside-out", "--winding reverse"],
    );
}

#[test]
fn mesh_in_metres_suggests_units_m_which_then_loads() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = binary_stl(&scaled(&implant_box(), 1e-3));
    let stl = write(dir.path(), "metres.stl", &bytes);
    assert_rejects(
        "metres",
        &check_model(&stl, &[]),
        &stl,
        &["implausible size", "--units m"],
    );
    let out = check_model(&stl, &["--units", "m"]);
    assert_accepts("metres with --units m", &out);
    // Converted to mm on loading (f32 file values, so to 0.1 mm as printed).
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("40.0 × 30.0 × 20.0 mm"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert_both_reject("metres.stl", bytes, &["--units m"]);
}

#[test]
fn mesh_in_inches_suggests_units_in() {
    let dir = tempfile::tempdir().unwrap();
    let stl = write(
        dir.path(),
        "inches.stl",
        binary_stl(&scaled(&implant_box(), 1.0 / 25.4)),
    );
    assert_rejects("inches", &check_model(&stl, &[]), &stl, &["--units in"]);
    assert_accepts("inches", &check_model(&stl, &["--units", "in"]));
}

#[test]
fn short_non_stl_file_is_rejected() {
    assert_both_reject("notes.stl", "hello, world\n", &["not an STL file"]);
}

#[test]
fn empty_file_is_rejected() {
    assert_both_reject("empty.stl", "", &["not an STL file", "0 bytes"]);
}

#[test]
fn long_non_stl_file_is_rejected() {
    // A PNG's signature and some body, longer than a binary STL header: the facet count read
    // from bytes 80..84 cannot match the length.
    let mut png = b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR".to_vec();
    png.resize(300, 0xAB);
    assert_both_reject("image.stl", png, &["truncated or corrupt"]);
}

#[test]
fn text_file_without_solid_header_is_rejected() {
    // Text longer than 84 bytes that is not ASCII STL (here a calibration file passed by
    // mistake) must not be reported as a truncated *binary* STL.
    let toml = "[fluoroscope]\nprincipal_distance_mm = 1198.0\npixel_pitch_mm = 0.373\n\
                width_px = 1024\nheight_px = 1024\n";
    assert_both_reject("calibration.stl", toml, &["not an STL file", "'solid'"]);
}

#[test]
fn ascii_stl_with_unknown_keyword_is_rejected_with_its_line() {
    let text = ascii_stl(&implant_box()).replacen("outer loop", "outer loop\n      colour red", 1);
    assert_both_reject(
        "keyword.stl",
        text,
        &["line 4", "unexpected keyword \"colour\""],
    );
}

#[test]
fn missing_file_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("does_not_exist.stl");
    for (what, out) in [
        ("check-model", check_model(&stl, &[])),
        (
            "paper-sim",
            paper_sim_with_femoral(&stl, &dir.path().join("cache")),
        ),
    ] {
        assert_rejects(what, &out, &stl, &["No such file"]);
    }
}

#[test]
fn unknown_units_are_a_usage_error() {
    // A bad option value is clap's business: usage error, exit code 2, no panic.
    let dir = tempfile::tempdir().unwrap();
    let stl = write(dir.path(), "box.stl", binary_stl(&implant_box()));
    let out = check_model(&stl, &["--units", "furlong"]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("furlong") && !stderr.contains("panicked"),
        "{stderr}"
    );
}

#[test]
fn zero_views_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let out = fluorotrack(&[
        "experiment",
        "paper-sim",
        "--views",
        "0",
        "--cache-dir",
        dir.path().join("cache").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--views and --trials must be at least 1"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"));
}
