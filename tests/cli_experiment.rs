//! The `fluorotrack` binary's working paths: the paper-sim experiment's JSON and text output,
//! its determinism, `implants export` feeding `check-model`, and `experiment acquisition`'s
//! report.
//!
//! Runs are kept small (2 views × 1 start, 0.5 mm distance maps, pixel contours only, two
//! methods): this tests the plumbing and the output contract, not the paper's accuracy. Every
//! run gets its own temporary cache directory so no run sees another's distance maps.

use std::path::Path;
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

const DOF_KEYS: [&str; 6] = ["tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"];
const METHODS: [&str; 2] = ["conventional", "proposed"];
const COMPONENTS: [&str; 2] = ["femoral", "tibial"];

fn fluorotrack(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
        .args(args)
        .env_remove("RUST_LOG")
        .env_remove("FLUOROTRACK_CACHE_DIR")
        .output()
        .expect("the binary runs")
}

fn stdout_of(what: &str, out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{what}: exit {:?}, stderr:\n{stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    String::from_utf8(out.stdout.clone()).expect("stdout is UTF-8")
}

/// `experiment paper-sim` with the small settings, extra arguments appended.
fn paper_sim(cache: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "experiment",
        "paper-sim",
        "--views",
        "2",
        "--trials",
        "1",
        "--methods",
        "conventional,proposed",
        "--contours",
        "pixel",
        "--map-spacing-mm",
        "0.5",
        "--cache-dir",
        cache.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    fluorotrack(&args)
}

/// Parses stdout as exactly one JSON object and nothing else.
fn one_json_object(stdout: &str) -> Value {
    let mut values = serde_json::Deserializer::from_str(stdout).into_iter::<Value>();
    let first = values
        .next()
        .expect("stdout holds a JSON value")
        .unwrap_or_else(|e| panic!("stdout is not JSON: {e}\n{stdout}"));
    assert!(
        values.next().is_none(),
        "more than one JSON value on stdout"
    );
    assert!(first.is_object(), "not an object: {first}");
    first
}

/// The JSON run of the documented command, made once and shared by the tests that read it.
fn json_run() -> &'static Value {
    static RUN: OnceLock<Value> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let cache = dir.path().join("cache");
        let out = paper_sim(&cache, &["--json"]);
        let v = one_json_object(&stdout_of("paper-sim --json", &out));
        // The two distance maps were cached where we said, and nowhere else was needed.
        let maps = std::fs::read_dir(&cache)
            .expect("cache directory created")
            .filter(|e| {
                e.as_ref()
                    .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "ftsdf"))
            })
            .count();
        assert_eq!(maps, 2, "one cached distance map per component");
        v
    })
}

fn finite(v: &Value, at: &str) -> f64 {
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{at} is not a number: {v}"));
    assert!(x.is_finite(), "{at} = {x} is not finite");
    x
}

fn get<'a>(v: &'a Value, key: &str, at: &str) -> &'a Value {
    v.get(key)
        .unwrap_or_else(|| panic!("{at} has no key {key:?}: {v}"))
}

/// The six per-DOF numbers of a `rmse`/`mean`/`sd` object.
fn per_dof(cell: &Value, key: &str, at: &str) -> [f64; 6] {
    let at = format!("{at}.{key}");
    let o = get(cell, key, &at);
    assert_eq!(
        o.as_object().map(|m| m.len()),
        Some(6),
        "{at} has other keys: {o}"
    );
    DOF_KEYS.map(|k| finite(get(o, k, &at), &format!("{at}.{k}")))
}

#[test]
fn paper_sim_json_has_the_documented_shape_with_finite_numbers() {
    let v = json_run();
    let contours = get(v, "contours", "top level");
    assert_eq!(
        contours.as_object().unwrap().keys().collect::<Vec<_>>(),
        ["pixel"],
        "only the requested contour precision"
    );
    let methods = get(get(contours, "pixel", "contours"), "methods", "pixel");
    assert_eq!(
        methods.as_object().unwrap().keys().collect::<Vec<_>>(),
        METHODS,
        "exactly the requested methods"
    );
    for m in METHODS {
        for c in COMPONENTS {
            let at = format!("contours.pixel.methods.{m}.{c}");
            let cell = get(get(methods, m, "methods"), c, &at);
            let rmse = per_dof(cell, "rmse", &at);
            let mean = per_dof(cell, "mean", &at);
            let sd = per_dof(cell, "sd", &at);
            for k in 0..6 {
                // RMSE² = mean² + population variance ≥ mean²; an SD is never negative.
                assert!(
                    rmse[k] + 1e-12 >= mean[k].abs() && sd[k] >= 0.0,
                    "{at} {}: rmse {} mean {} sd {}",
                    DOF_KEYS[k],
                    rmse[k],
                    mean[k],
                    sd[k]
                );
            }
            let rmsd = finite(get(cell, "rmsd_mm", &at), &format!("{at}.rmsd_mm"));
            let iterations = finite(get(cell, "iterations", &at), &format!("{at}.iterations"));
            let time = finite(get(cell, "time_ms", &at), &format!("{at}.time_ms"));
            assert!(
                rmsd >= 0.0 && iterations >= 1.0 && time > 0.0,
                "{at}: {cell}"
            );
            let failures = get(cell, "failures", &at)
                .as_u64()
                .unwrap_or_else(|| panic!("{at}.failures is not a count"));
            // 2 views × 1 start per component and method.
            assert_eq!(get(cell, "registrations", &at).as_u64(), Some(2), "{at}");
            // The runs are deterministic: with seed 2004 every start (≤ 10 mm / 10° off) is
            // recovered; a failure here is a registration regression, not chance.
            assert_eq!(failures, 0, "{at}: {cell}");
            assert!(rmse[0].hypot(rmse[1]) < 2.0, "{at}: in-plane RMSE {rmse:?}");
        }
    }
    // The settings echo what was asked for.
    let settings = get(v, "settings", "top level");
    assert_eq!(settings["views"], 2);
    assert_eq!(settings["trials"], 1);
    assert_eq!(settings["seed"], 2004);
}

/// Every number in `v`, with its JSON path, skipping wall-clock timings.
fn numbers_except_timings(v: &Value, path: String, out: &mut Vec<(String, f64)>) {
    match v {
        Value::Number(n) => out.push((path, n.as_f64().unwrap())),
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                numbers_except_timings(x, format!("{path}[{i}]"), out);
            }
        }
        Value::Object(o) => {
            for (k, x) in o {
                if !k.starts_with("time_ms") {
                    numbers_except_timings(x, format!("{path}.{k}"), out);
                }
            }
        }
        _ => {}
    }
}

#[test]
fn paper_sim_is_deterministic_for_a_seed() {
    let first = json_run();
    let dir = tempfile::tempdir().unwrap();
    let out = paper_sim(&dir.path().join("cache"), &["--json"]);
    let second = one_json_object(&stdout_of("second paper-sim --json", &out));
    let (mut a, mut b) = (Vec::new(), Vec::new());
    numbers_except_timings(first, String::new(), &mut a);
    numbers_except_timings(&second, String::new(), &mut b);
    // Not a vacuous comparison: 2 methods × 2 components × (18 per-DOF numbers + more).
    assert!(a.len() > 80, "only {} numbers compared", a.len());
    assert_eq!(a.len(), b.len(), "the two reports differ in shape");
    for ((pa, xa), (pb, xb)) in a.iter().zip(&b) {
        assert_eq!(pa, pb);
        assert_eq!(xa.to_bits(), xb.to_bits(), "{pa}: {xa} then {xb}");
    }
}

#[test]
fn paper_sim_seed_changes_the_starts() {
    // The counterpart of the determinism test, on a cheaper run (tibial, conventional): a
    // different seed gives different starts, hence different errors. Without it, identical
    // output could also mean the seed is ignored.
    let run = |seed: &str| {
        let dir = tempfile::tempdir().unwrap();
        let out = fluorotrack(&[
            "experiment",
            "paper-sim",
            "--views",
            "2",
            "--trials",
            "1",
            "--methods",
            "conventional",
            "--contours",
            "pixel",
            "--components",
            "tibial",
            "--map-spacing-mm",
            "0.5",
            "--seed",
            seed,
            "--json",
            "--cache-dir",
            dir.path().join("cache").to_str().unwrap(),
        ]);
        let v = one_json_object(&stdout_of(&format!("paper-sim --seed {seed}"), &out));
        v["contours"]["pixel"]["methods"]["conventional"]["tibial"]["mean"].clone()
    };
    let (a, b) = (run("2004"), run("7"));
    assert!(a.is_object() && b.is_object(), "{a} {b}");
    assert_ne!(a, b, "seeds 2004 and 7 gave the same mean errors");
}

#[test]
fn paper_sim_text_mode_prints_tables_one_and_two() {
    let dir = tempfile::tempdir().unwrap();
    // Tibial only: the cheaper component; the tables' layout does not depend on it.
    let out = paper_sim(&dir.path().join("cache"), &["--components", "tibial"]);
    let text = stdout_of("paper-sim (text)", &out);
    assert!(
        text.contains("TABLE I (pixel-level contours)"),
        "no Table I:\n{text}"
    );
    assert!(
        text.contains("TABLE II (pixel-level contours)"),
        "no Table II:\n{text}"
    );
    assert!(
        text.find("TABLE I ").unwrap() < text.find("TABLE II ").unwrap(),
        "{text}"
    );
    assert!(text.contains("2 views × 1 starts per component"), "{text}");
    // One row per method in each table, for the one component asked for.
    for m in METHODS {
        let rows = text
            .lines()
            .filter(|l| l.starts_with(m) && l.contains("tibial"))
            .count();
        assert_eq!(rows, 2, "{m} rows in Tables I and II:\n{text}");
    }
    assert!(!text.contains("femoral"), "{text}");
    assert!(
        !text.trim_start().starts_with('{'),
        "text mode printed JSON"
    );
}

#[test]
fn exported_implants_pass_check_model() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("implants");
    let out = fluorotrack(&["implants", "export", "--dir", out_dir.to_str().unwrap()]);
    let listing = stdout_of("implants export", &out);
    let mut files: Vec<String> = std::fs::read_dir(&out_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    // Exactly the two models, no temporary file left behind.
    assert_eq!(files, ["femoral.stl", "tibial.stl"]);
    for name in files {
        let path = out_dir.join(&name);
        assert!(listing.contains(&path.display().to_string()), "{listing}");
        // Binary STL: the length is fixed by the facet count.
        let bytes = std::fs::read(&path).unwrap();
        let n = u32::from_le_bytes(bytes[80..84].try_into().unwrap()) as usize;
        assert!(n > 1000, "{name}: {n} facets");
        assert_eq!(bytes.len(), 84 + 50 * n, "{name}");
        assert!(
            !bytes.starts_with(b"solid"),
            "{name}: binary header starts with 'solid'"
        );
        let check = fluorotrack(&["check-model", path.to_str().unwrap()]);
        let report = stdout_of(&format!("check-model {name}"), &check);
        assert!(report.contains("valid implant model"), "{report}");
        assert!(report.contains(&format!("triangles {n} ")), "{report}");
    }
}

/// `experiment acquisition` on two starts, 2 frames each: the JSON report's rows and counts,
/// the start 30 mm off in depth acquired on frame 0 (a person's alignment, not a frame's
/// motion: the first frame's limits), and no scratch left behind.
#[test]
fn acquisition_reports_each_start_and_leaves_no_scratch() {
    let dir = tempfile::tempdir().expect("temp dir");
    let runtime = dir.path().join("runtime");
    let out = Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
        .args([
            "experiment",
            "acquisition",
            "--frames",
            "2",
            "--in-plane-mm",
            "0",
            "--rotation-deg",
            "0",
            "--depth-mm=-30,0",
            "--json",
        ])
        .env_remove("RUST_LOG")
        .env("FLUOROTRACK_CACHE_DIR", dir.path().join("cache"))
        .env("FLUOROTRACK_RUNTIME_DIR", &runtime)
        .output()
        .expect("the binary runs");
    let v = one_json_object(&stdout_of("acquisition", &out));
    let rows = get(&v, "rows", "report").as_array().expect("rows");
    assert_eq!(rows.len(), 2, "{v}");
    let depths: Vec<f64> = rows
        .iter()
        .map(|r| finite(&r["offset"]["depth_mm"], "depth_mm"))
        .collect();
    assert_eq!(depths, [-30.0, 0.0]);
    for r in rows {
        for c in r["components"].as_array().expect("components") {
            assert_eq!(c["outcome"], "acquired", "{r}");
            assert_eq!(c["acquired_on_frame"], 0, "{r}");
            assert_eq!(c["frames_tracked"], 2, "{r}");
        }
    }
    assert_eq!(v["both_acquired"], 2, "{v}");
    assert_eq!(v["femoral"]["acquired"], 2, "{v}");
    let left: Vec<_> = std::fs::read_dir(&runtime)
        .map(|r| r.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "left behind: {left:?}");
}
