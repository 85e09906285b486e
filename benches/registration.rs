//! Criterion benchmarks of the registration pipeline, all single-threaded: distance-map build
//! and cached load, one cost evaluation, one LM solve, depth refinement, and full cold and warm
//! registrations of both built-in components.
//!
//! # Running
//!
//! ```text
//! cargo bench --bench registration -- --noplot             # everything: about 3.5 min on 2 cores
//! cargo bench --bench registration -- --noplot register/   # one group (the filter is a regex)
//! FLUOROTRACK_BENCH_CLOCK=cpu cargo bench --bench registration -- --noplot
//! ```
//!
//! Criterion measures wall time. On a shared machine that includes the time other processes
//! hold the core; `FLUOROTRACK_BENCH_CLOCK=cpu` measures the benchmark thread's CPU time instead
//! (Linux), which leaves out the waiting (but not the slowdown from shared caches and memory
//! bandwidth, so compare runs made under similar load either way).
//!
//! # Reading the numbers
//!
//! Criterion writes one `estimates.json` per benchmark, at
//! `target/criterion/<group>/<bench>[/<component>]/new/estimates.json`, with every estimate in
//! nanoseconds (`median.point_estimate`, `mean.point_estimate`, …). One JSON line per benchmark,
//! median in ms:
//!
//! ```text
//! find target/criterion -path '*/new/estimates.json' | sort | while read -r f; do
//!   b=${f#target/criterion/}; jq -c --arg b "${b%/new/estimates.json}" \
//!     '{bench: $b, median_ms: (.median.point_estimate / 1e6)}' "$f"
//! done
//! ```
//!
//! The contour point counts and a per-start breakdown of the registrations (wall and CPU time,
//! verdict, RMSD, iterations, evaluations, pose error) are printed to stderr before each
//! registration bench; keep that output too. With `RUST_LOG` set (e.g.
//! `RUST_LOG=fluorotrack::registration=debug`) the library's log goes to stderr as well, which
//! shows the restarts each start triggers — but logging inside the timed loops slows them, so
//! take timings without it.
//!
//! # Fixtures
//!
//! Registration benches use the default-resolution components (about 5,000 triangles each, as
//! the `paper-sim` command does) in view 4 of the paper-simulation sweep at 850 mm, with
//! pixel-level contours from [`Silhouette`] and [`Fluoroscope::paper_simulation`]. Their
//! distance maps are cached in `target/bench-cache` (keyed by mesh content and parameters, so
//! a changed model is rebuilt), which makes repeated runs start quickly; only
//! `distance_map/build_15k` builds a map every iteration.

use std::hint::black_box;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use criterion::measurement::{Measurement, ValueFormatter, WallTime};
use criterion::{BenchmarkId, Criterion, SamplingMode};
use nalgebra::Vector3;

use fluorotrack::contours::ContourPoint;
use fluorotrack::depth::{DepthParams, refine_depth};
use fluorotrack::experiment::paper_sim::{
    PaperSimSettings, contour_noise_mm, random_start, view_pose,
};
use fluorotrack::imaging::Fluoroscope;
use fluorotrack::model::parametric::{self, Detail};
use fluorotrack::model::{Component, TriMesh};
use fluorotrack::pose::{Pose, PoseError, apply_camera_increment};
use fluorotrack::registration::cost::{Evaluation, Hints, RayCost};
use fluorotrack::registration::distance_map::{CacheOutcome, DistanceMap, DistanceMapParams};
use fluorotrack::registration::lm::{self, LmParams};
use fluorotrack::registration::{
    Method, Registration, RegistrationError, RegistrationParams, register_warm,
};
use fluorotrack::rng::Rng;
use fluorotrack::synthetic::silhouette::{ContourPrecision, Silhouette};

/// Views in the paper-simulation sweep.
const VIEWS: usize = 10;
/// The view benchmarked: femoral flexion 40°, whose 1,488 pixel-level contour points are the
/// "about 1,500" of a typical lateral view (the tibial tray gives about 790).
const VIEW: usize = 4;
/// Focus-to-model distance (mm), as in the paper.
const DISTANCE_MM: f64 = 850.0;
/// Start poses per registration bench. Each criterion sample times one of them, so with a
/// sample count that is a multiple of this every start contributes equally and criterion's
/// median is the median over starts (see [`bench_starts`]).
const STARTS: usize = 10;
/// Seed of the start poses, so that every run times the same registrations.
const SEED: u64 = 2004;
/// Perturbation of the pose whose minimisers seed `cost/evaluate_warm` (mm and deg): about
/// what one LM step near convergence moves the model.
const WARM_HINT_OFFSET: f64 = 0.2;

/// The simulated fluoroscope.
fn scope() -> Fluoroscope {
    Fluoroscope::paper_simulation()
}

/// Cold-start registration settings: the defaults, with the contour noise of pixel-level
/// contours in this geometry (as `paper-sim` sets it), which decides when restarts fire.
fn cold_params() -> RegistrationParams {
    RegistrationParams {
        contour_noise_mm: contour_noise_mm(&PaperSimSettings::default(), ContourPrecision::Pixel),
        ..RegistrationParams::default()
    }
}

/// Tracking settings (`RegistrationParams::tracking`): a start within a millimetre or a
/// degree needs no coarse stage.
fn warm_params() -> RegistrationParams {
    RegistrationParams {
        contour_noise_mm: cold_params().contour_noise_mm,
        ..RegistrationParams::tracking()
    }
}

/// LM without its coarse stage (`LmParams::tracking`).
fn fine_lm() -> LmParams {
    LmParams::tracking()
}

/// `target/bench-cache`: next to the build products, so `cargo clean` clears it too. Found from
/// the bench executable (`target/<profile>/deps/…`) by cargo's `CACHEDIR.TAG`, which also
/// follows `CARGO_TARGET_DIR` and `--target` layouts.
fn bench_cache_dir() -> PathBuf {
    let target = std::env::current_exe()
        .ok()
        .and_then(|exe| {
            exe.ancestors()
                .find(|d| d.join("CACHEDIR.TAG").is_file())
                .map(PathBuf::from)
        })
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target"));
    target.join("bench-cache")
}

/// A component in one simulated view, with everything the benches start from.
struct Scene {
    component: Component,
    mesh: TriMesh,
    map: DistanceMap,
    truth: Pose,
    points: Vec<ContourPoint>,
    /// Starts within ±10 mm and ±10° per axis (the paper's cold starts).
    cold_starts: Vec<Pose>,
    /// Starts within ±1 mm and ±1° per axis (frame-to-frame tracking).
    warm_starts: Vec<Pose>,
    /// Ray minimisers at each warm start: what the previous frame's converged fit, sitting
    /// where this frame starts, hands on as hints. (A real previous frame has its own contour
    /// points; these benches reuse one contour set so that hint `i` belongs to ray `i`.)
    warm_hints: Vec<Vec<[f64; 2]>>,
}

impl Scene {
    fn new(component: Component) -> Self {
        let started = Instant::now();
        let mesh = match component {
            Component::Femoral => parametric::femoral_component(Detail::default()),
            Component::Tibial => parametric::tibial_component(Detail::default()),
        };
        let (map, outcome) = DistanceMap::load_or_build(
            &mesh,
            &DistanceMapParams::default(),
            Some(&bench_cache_dir()),
        )
        .expect("distance map of a built-in component");
        let truth = view_pose(component, VIEW, VIEWS, DISTANCE_MM);
        let points = Silhouette::render(&mesh, &truth, &scope())
            .expect("silhouette of the benchmark view")
            .contour_points(&scope(), ContourPrecision::Pixel);
        let centroid = map.centroid_model();
        // Separate streams per component, and for cold and warm starts, so that changing one
        // list leaves the others as they were.
        let stream = |k: u64| Rng::seed_from_u64(SEED ^ ((component as u64) << 40) ^ k);
        let mut rng = stream(1);
        let cold_starts = (0..STARTS)
            .map(|_| random_start(&truth, &centroid, &mut rng, 10.0, 10.0))
            .collect();
        let mut rng = stream(2);
        let warm_starts: Vec<Pose> = (0..STARTS)
            .map(|_| random_start(&truth, &centroid, &mut rng, 1.0, 1.0))
            .collect();
        let mut scene = Self {
            component,
            mesh,
            map,
            truth,
            points,
            cold_starts,
            warm_starts,
            warm_hints: Vec::new(),
        };
        let warm_hints = {
            let mut cost = scene.cost();
            scene
                .warm_starts
                .iter()
                // As a tracker hands them on: the previous frame's minimisers, basins found by
                // the sparse global search (`Hints::Sparse`) that confirms a fit.
                .map(|s| cost.evaluate(s, Hints::Sparse(None), false).lambdas)
                .collect()
        };
        scene.warm_hints = warm_hints;
        eprintln!(
            "[fixture] {} view {VIEW}: {} triangles, {} pixel-level contour points, map {:?} ({:.1} MB), ready in {:.2} s",
            component.name(),
            scene.mesh.triangles.len(),
            scene.points.len(),
            outcome,
            scene.map.memory_bytes() as f64 / 1e6,
            started.elapsed().as_secs_f64()
        );
        scene
    }

    /// The cost of this view's contours, with the silhouette aid as `paper-sim` sets it up.
    fn cost(&self) -> RayCost<'_> {
        RayCost::new(&self.map, &scope(), &self.points).with_silhouette_aid(&self.mesh)
    }

    /// The starts and hints of a registration bench.
    fn starts(&self, warm: bool) -> Vec<(Pose, Option<&[[f64; 2]]>)> {
        if warm {
            self.warm_starts
                .iter()
                .zip(&self.warm_hints)
                .map(|(s, h)| (*s, Some(h.as_slice())))
                .collect()
        } else {
            self.cold_starts.iter().map(|s| (*s, None)).collect()
        }
    }
}

/// The shared scene of a component, built on first use so a filtered run builds only what it
/// needs.
fn scene(component: Component) -> &'static Scene {
    static FEMORAL: OnceLock<Scene> = OnceLock::new();
    static TIBIAL: OnceLock<Scene> = OnceLock::new();
    match component {
        Component::Femoral => FEMORAL.get_or_init(|| Scene::new(Component::Femoral)),
        Component::Tibial => TIBIAL.get_or_init(|| Scene::new(Component::Tibial)),
    }
}

fn hints_of(h: Option<&[[f64; 2]]>) -> Hints<'_> {
    h.map_or(Hints::Global, Hints::From)
}

/// Times `run` over a fixed list of starts: each criterion sample runs one start `iters`
/// times, the next sample the next start. Criterion's median over samples is then the median
/// over starts, not the mean that cycling within one sample would give; that matters because
/// a start that triggers restarts costs several times a typical one.
fn bench_starts<S, F>(
    b: &mut criterion::Bencher<'_, Clock>,
    starts: &[S],
    next: &mut usize,
    mut run: F,
) where
    F: FnMut(&S),
{
    let start = &starts[*next % starts.len()];
    *next += 1;
    b.iter_custom(|iters| {
        let t = clock_now();
        for _ in 0..iters {
            run(black_box(start));
        }
        clock_now().saturating_sub(t)
    });
}

/// The registration whatever its verdict: timing does not depend on acceptance.
fn registration_of(r: Result<Registration, RegistrationError>) -> (Registration, &'static str) {
    match r {
        Ok(r) => (r, "ok"),
        Err(RegistrationError::NotConverged { registration, .. }) => (*registration, "REJECTED"),
        Err(e) => panic!("benchmark fixture is invalid: {e}"),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// CPU time of the calling thread, where the platform offers it. The machine these benches run
/// on may be shared: wall time (what criterion measures) then includes time spent waiting for a
/// core, CPU time does not, and the per-start report prints both.
#[cfg(target_os = "linux")]
fn thread_cpu_time() -> Option<Duration> {
    #[repr(C)]
    struct Timespec {
        tv_sec: std::ffi::c_long,
        tv_nsec: std::ffi::c_long,
    }
    unsafe extern "C" {
        fn clock_gettime(clock: std::ffi::c_int, tp: *mut Timespec) -> std::ffi::c_int;
    }
    const CLOCK_THREAD_CPUTIME_ID: std::ffi::c_int = 3;
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec with the C layout; the call only writes it.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32))
}

#[cfg(not(target_os = "linux"))]
fn thread_cpu_time() -> Option<Duration> {
    None
}

/// Whether the benches measure thread CPU time (`FLUOROTRACK_BENCH_CLOCK=cpu`) rather than
/// wall time.
fn cpu_clock() -> bool {
    static CPU: OnceLock<bool> = OnceLock::new();
    *CPU.get_or_init(
        || match std::env::var("FLUOROTRACK_BENCH_CLOCK").as_deref() {
            Ok("cpu") => {
                assert!(
                    thread_cpu_time().is_some(),
                    "FLUOROTRACK_BENCH_CLOCK=cpu: no thread CPU clock on this platform"
                );
                true
            }
            Ok("wall") | Err(_) => false,
            Ok(other) => panic!("FLUOROTRACK_BENCH_CLOCK={other}: expected `wall` or `cpu`"),
        },
    )
}

/// A reading of the benchmark clock (only differences are meaningful).
fn clock_now() -> Duration {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    // Only on request: see the module documentation.
    if std::env::var_os("RUST_LOG").is_some() {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_writer(std::io::stderr)
            .try_init();
    }
    if cpu_clock() {
        thread_cpu_time().unwrap_or_default()
    } else {
        EPOCH.get_or_init(Instant::now).elapsed()
    }
}

/// Criterion's measurement: wall time by default, as criterion measures; thread CPU time on
/// request, for a shared machine, where the wall time of a single-threaded bench also counts
/// the time other processes hold the core.
struct Clock {
    /// Lends its formatter (criterion's own is private).
    wall: WallTime,
}

impl Measurement for Clock {
    type Intermediate = Duration;
    type Value = Duration;

    fn start(&self) -> Duration {
        clock_now()
    }
    fn end(&self, start: Duration) -> Duration {
        clock_now().saturating_sub(start)
    }
    fn add(&self, a: &Duration, b: &Duration) -> Duration {
        *a + *b
    }
    fn zero(&self) -> Duration {
        Duration::ZERO
    }
    fn to_f64(&self, value: &Duration) -> f64 {
        value.as_nanos() as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        self.wall.formatter()
    }
}

/// Runs every start once and prints what each costs and where it ends, so that the criterion
/// median can be read against the spread (restarts, rejections, false minima).
fn report_starts(s: &Scene, name: &str, method: Method, params: &RegistrationParams, warm: bool) {
    let (mut times, mut cpu_times) = (Vec::new(), Vec::new());
    eprintln!(
        "[starts] register/{name}/{} ({} points):",
        s.component.name(),
        s.points.len()
    );
    for (k, (start, hints)) in s.starts(warm).into_iter().enumerate() {
        let cpu0 = thread_cpu_time();
        let t = Instant::now();
        let mut cost = s.cost();
        let r = register_warm(&mut cost, &start, hints_of(hints), method, params);
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let cpu_ms = match (cpu0, thread_cpu_time()) {
            (Some(a), Some(b)) => (b - a).as_secs_f64() * 1e3,
            _ => f64::NAN,
        };
        times.push(ms);
        cpu_times.push(cpu_ms);
        let (reg, verdict) = registration_of(r);
        let e0 = PoseError::between(&start, &s.truth);
        let e = PoseError::between(&reg.pose, &s.truth);
        eprintln!(
            "  start {k}: {ms:8.2} ms (cpu {cpu_ms:8.2} ms)  {verdict:<8}  RMSD {:.3} mm  {:3} it  {:4} ev  start err {:5.2} mm {:5.2}°  final err {:6.3} mm {:6.3}° (depth {:+7.3} mm)",
            reg.rmsd_mm,
            reg.iterations,
            reg.evaluations,
            e0.translation_mm.norm(),
            e0.angle_rad().to_degrees(),
            e.in_plane_mm(),
            e.angle_rad().to_degrees(),
            e.translation_mm.z,
        );
    }
    eprintln!(
        "  single runs: median {:.2} ms (cpu {:.2} ms), max {:.2} ms (cpu {:.2} ms)",
        median(&mut times.clone()),
        median(&mut cpu_times.clone()),
        times.iter().copied().fold(0.0, f64::max),
        cpu_times.iter().copied().fold(0.0, f64::max)
    );
}

/// `distance_map/*`: building the 0.25 mm map of the 15k-triangle femoral component, and
/// loading it from a warm cache.
fn bench_distance_map(c: &mut Criterion<Clock>) {
    let mut g = c.benchmark_group("distance_map");
    let params = DistanceMapParams::default();
    let mesh = parametric::femoral_component(Detail::BENCHMARK);

    // A few seconds per build: the ten samples criterion requires at least, one build each
    // after a single warm-up build.
    g.sampling_mode(SamplingMode::Flat)
        .sample_size(10)
        .warm_up_time(Duration::from_millis(1))
        .measurement_time(Duration::from_secs(50));
    g.bench_function("build_15k", |b| {
        b.iter(|| DistanceMap::build(black_box(&mesh), &params).expect("distance map"));
    });

    g.sampling_mode(SamplingMode::Flat)
        .sample_size(30)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(6));
    let mut cache: Option<tempfile::TempDir> = None;
    g.bench_function("cached_load", |b| {
        let dir = cache.get_or_insert_with(|| {
            let dir = tempfile::tempdir().expect("temporary directory");
            let (_, outcome) =
                DistanceMap::load_or_build(&mesh, &params, Some(dir.path())).expect("cache");
            assert_eq!(outcome, CacheOutcome::BuiltAndCached);
            dir
        });
        b.iter(|| {
            let (map, outcome) =
                DistanceMap::load_or_build(black_box(&mesh), &params, Some(dir.path()))
                    .expect("cached map");
            // A silent rebuild would time the wrong thing.
            assert_eq!(outcome, CacheOutcome::Loaded);
            map
        });
    });
    g.finish();
}

/// `cost/*`: one evaluation (residuals and Jacobian) at the true pose of the femoral view.
///
/// Fixtures here and below are made inside the bench closures (criterion calls a closure only
/// when its benchmark passes the command-line filter), so a filtered run skips their setup.
fn bench_cost(c: &mut Criterion<Clock>) {
    let mut g = c.benchmark_group("cost");
    g.sample_size(50).measurement_time(Duration::from_secs(4));
    let mut global = Evaluation::default();
    g.bench_function("evaluate_global", |b| {
        let s = scene(Component::Femoral);
        let mut cost = s.cost();
        b.iter(|| cost.evaluate_into(black_box(&s.truth), Hints::Global, true, &mut global));
    });

    let mut hints: Option<Vec<[f64; 2]>> = None;
    let mut warm = Evaluation::default();
    let mut reported = false;
    g.bench_function("evaluate_warm", |b| {
        let s = scene(Component::Femoral);
        let mut cost = s.cost();
        // The minimisers at a pose 0.2 mm and 0.2° away, as the previous LM iterate leaves.
        let hints = hints.get_or_insert_with(|| {
            let axis = Vector3::new(1.0, 1.0, 1.0).normalize();
            let near = apply_camera_increment(
                &s.truth,
                &cost.centroid_camera(&s.truth),
                &(axis * WARM_HINT_OFFSET.to_radians()),
                &(axis * WARM_HINT_OFFSET),
            );
            cost.evaluate(&near, Hints::Global, false).lambdas
        });
        b.iter(|| cost.evaluate_into(black_box(&s.truth), Hints::From(hints), true, &mut warm));
        if !reported {
            reported = true;
            // The warm search descends from the hint, so it may settle in another basin of a
            // ray than the global search: say how often, or the comparison is not like for like.
            let reference = cost.evaluate(&s.truth, Hints::Global, false);
            let diffs: Vec<f64> = reference
                .residuals
                .iter()
                .zip(&warm.residuals)
                .map(|(a, b)| (a - b).abs())
                .collect();
            let worst = diffs.iter().copied().fold(0.0, f64::max);
            let differing = diffs.iter().filter(|&&d| d > 1e-6).count();
            eprintln!(
                "[cost] {} rays; global: {} fine / {} coarse / {} outside; warm: {} / {} / {}; \
                 {differing} rays differ by > 1e-6 mm, max |Δd| {worst:.2e} mm; \
                 RMSD global {:.4} mm, warm {:.4} mm",
                reference.residuals.len(),
                reference.fine_rays,
                reference.coarse_rays,
                reference.outside_rays,
                warm.fine_rays,
                warm.coarse_rays,
                warm.outside_rays,
                reference.rmsd_mm(),
                warm.rmsd_mm(),
            );
        }
    });
    g.finish();
}

/// `lm/solve_warm`: one fine-stage LM solve from the warm starts of the femoral view.
fn bench_lm(c: &mut Criterion<Clock>) {
    let mut g = c.benchmark_group("lm");
    g.sampling_mode(SamplingMode::Flat)
        .sample_size(3 * STARTS)
        .measurement_time(Duration::from_secs(5));
    let params = fine_lm();
    let mut next = 0;
    g.bench_function("solve_warm", |b| {
        let s = scene(Component::Femoral);
        let starts = s.starts(true);
        let mut cost = s.cost();
        bench_starts(b, &starts, &mut next, |(start, hints)| {
            black_box(lm::solve(&mut cost, start, hints_of(*hints), &params));
        });
    });
    g.finish();
}

/// `depth/refine`: the depth refinement (default, bracketed) after a converged LM.
fn bench_depth(c: &mut Criterion<Clock>) {
    let mut g = c.benchmark_group("depth");
    g.sample_size(30).measurement_time(Duration::from_secs(5));
    let (dp, lp) = (DepthParams::default(), LmParams::default());
    let mut fit = None;
    g.bench_function("refine", |b| {
        let s = scene(Component::Femoral);
        let mut cost = s.cost();
        let fit = fit.get_or_insert_with(|| {
            let (start, hints) = s.starts(true)[0];
            let fit = lm::solve(&mut cost, &start, hints_of(hints), &fine_lm());
            assert!(fit.converged(), "LM before depth refinement: {:?}", fit.termination);
            let out = refine_depth(&mut cost, &fit.pose, &fit.evaluation.lambdas, &dp, &lp);
            eprintln!(
                "[depth] after LM ({} it, RMSD {:.4} mm): {} window(s), {} evaluations, offset {:+.3} mm",
                fit.iterations,
                fit.rmsd_mm,
                out.windows.len(),
                out.evaluations,
                out.offset_mm
            );
            fit
        });
        b.iter(|| {
            refine_depth(
                &mut cost,
                black_box(&fit.pose),
                &fit.evaluation.lambdas,
                &dp,
                &lp,
            )
        });
    });
    g.finish();
}

/// `register/*/<component>`: full registrations, cold from ±10 mm/±10° and warm (tracking)
/// from ±1 mm/±1° with the previous fit's hints.
fn bench_register(c: &mut Criterion<Clock>) {
    let mut g = c.benchmark_group("register");
    let benches = [
        ("cold_conventional", Method::Conventional, false),
        ("cold_proposed", Method::Proposed, false),
        ("warm_proposed", Method::Proposed, true),
    ];
    for component in Component::BOTH {
        for (name, method, warm) in benches {
            let params = if warm { warm_params() } else { cold_params() };
            // Cold registrations take tens to hundreds of ms: two samples per start. Warm ones
            // are cheap enough for three.
            let (per_start, secs) = if warm { (3, 5) } else { (2, 12) };
            g.sampling_mode(SamplingMode::Flat)
                .sample_size(per_start * STARTS)
                .warm_up_time(Duration::from_secs(2))
                .measurement_time(Duration::from_secs(secs));
            let mut reported = false;
            let mut next = 0;
            let mut starts = Vec::new();
            g.bench_function(BenchmarkId::new(name, component.name()), |b| {
                let s = scene(component);
                if !reported {
                    reported = true;
                    report_starts(s, name, method, &params, warm);
                    starts = s.starts(warm);
                }
                bench_starts(b, &starts, &mut next, |(start, hints)| {
                    // The cost is part of every frame's work (new contours, new rays).
                    let mut cost = s.cost();
                    let _ = black_box(register_warm(
                        &mut cost,
                        start,
                        hints_of(*hints),
                        method,
                        &params,
                    ));
                });
            });
        }
    }
    g.finish();
}

fn main() {
    let mut c = Criterion::default()
        .with_measurement(Clock { wall: WallTime })
        .configure_from_args();
    // Only on request: see the module documentation.
    if std::env::var_os("RUST_LOG").is_some() {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_writer(std::io::stderr)
            .try_init();
    }
    if cpu_clock() {
        eprintln!("[clock] measuring thread CPU time (FLUOROTRACK_BENCH_CLOCK=cpu)");
    }
    bench_distance_map(&mut c);
    bench_cost(&mut c);
    bench_lm(&mut c);
    bench_depth(&mut c);
    bench_register(&mut c);
    c.final_summary();
}
