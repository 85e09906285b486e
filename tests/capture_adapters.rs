//! The capture adapters on small inputs: what each delivers (frames, order, times, truth,
//! session context), live pacing and dropping on an injected clock, and bad inputs
//! (unreadable files mid-sequence, empty folders, missing or truncated recordings, wrong
//! topics, undecodable messages, a watched folder written slowly or through renames).

use std::collections::BTreeMap;
use std::error::Error;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use foxglove::Encode;
use foxglove::messages::RawImage;

use fluorotrack::imaging::{Fluoroscope, GrayFrame};
use fluorotrack::pipeline::capture::{
    CaptureConfig, CaptureError, CaptureItem, CapturedFrame, FrameSource, ManualClock, OpenOptions,
    Pacing, StopSignal, open_source,
};
use fluorotrack::recording::topics;
use fluorotrack::synthetic::export::{self, ImageFormat};
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};

type TestResult = Result<(), Box<dyn Error>>;

/// A 3-frame chair rise on 256² frames of 1.2 mm pixels (same field of view as 1024² × 0.3).
fn small_world() -> SynthSettings {
    let mut s = SynthSettings {
        frames: 3,
        fluoroscope: Fluoroscope {
            pixel_pitch_mm: 1.2,
            width_px: 256,
            height_px: 256,
            ..Fluoroscope::paper_simulation()
        },
        ..SynthSettings::default()
    };
    s.xray.supersample = 2;
    s
}

fn synthetic(frames: Option<u64>, paced: bool) -> CaptureConfig {
    CaptureConfig::Synthetic {
        world: small_world(),
        frames,
        duration_s: None,
        paced,
    }
}

fn manual(clock: &Arc<ManualClock>) -> OpenOptions {
    OpenOptions {
        clock: Arc::clone(clock) as Arc<dyn fluorotrack::pipeline::capture::Clock>,
        stop: StopSignal::default(),
    }
}

/// Every item until the end of the stream.
fn drain(source: &mut dyn FrameSource) -> Result<Vec<CaptureItem>, CaptureError> {
    let mut items = Vec::new();
    while let Some(item) = source.next_item()? {
        items.push(item);
    }
    Ok(items)
}

fn frame_of(item: &CaptureItem) -> Option<&CapturedFrame> {
    match item {
        CaptureItem::Frame(f) => Some(f),
        CaptureItem::Bad { .. } => None,
    }
}

/// A 16×16 test frame whose samples encode `k` (12-bit).
fn test_frame(k: u16, size: u32) -> GrayFrame {
    GrayFrame {
        width: size,
        height: size,
        bits: 12,
        pixels: (0..size * size)
            .map(|i| (k * 100 + (i % 64) as u16 + 2048).min(4095))
            .collect(),
    }
}

fn save(frame: &GrayFrame, path: &Path) -> TestResult {
    let img = frame.to_image16().ok_or("frame buffer")?;
    img.save(path)?;
    Ok(())
}

fn png_bytes(frame: &GrayFrame) -> Result<Vec<u8>, Box<dyn Error>> {
    let img = frame.to_image16().ok_or("frame buffer")?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

#[test]
fn synthetic_unpaced_plays_the_trial_forwards_then_back_with_fresh_noise_and_carries_truth()
-> TestResult {
    let mut source = open_source(&synthetic(Some(5), false), &OpenOptions::default())?;
    assert!(!source.is_live());
    assert!(
        source.describe().contains("5 frames"),
        "{}",
        source.describe()
    );
    let context = source.session_context().clone();
    let grid = context.distortion_grid.as_ref().ok_or("no grid frame")?;
    assert_eq!((grid.frame.width, grid.frame.height), (256, 256));
    assert_eq!(grid.pitch_mm, 10.0);
    assert_eq!(context.scope.map(|s| s.width_px), Some(256));
    assert!(context.femoral_mesh.is_some() && context.tibial_mesh.is_some());
    assert!(context.response.is_some());
    assert_eq!(
        context.initial_poses, [None; 2],
        "truth is not a start pose"
    );
    assert_eq!(context.frame_count, Some(5));

    let items = drain(&mut *source)?;
    let frames: Vec<&CapturedFrame> = items.iter().filter_map(frame_of).collect();
    assert_eq!(frames.len(), 5);
    let mut world = SyntheticWorld::new(small_world())?;
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.frame_index, k as u64);
        assert_eq!(f.capture_time_ns, world.capture_time_ns(k));
        let truth = f.truth.ok_or("no truth")?;
        // A 3-frame trial, rising then sitting back down: 0, 1, 2, 1, 0.
        let t = world.truth()[[0, 1, 2, 1, 0][k]];
        assert_eq!(world.trial_index(k as u64), [0, 1, 2, 1, 0][k]);
        assert_eq!(truth.camera_from_femoral, t.camera_from_femoral);
        assert_eq!(truth.camera_from_tibial, t.camera_from_tibial);
    }
    // Inside the trial: exactly the world's frames; past it, the same poses backwards with
    // new noise.
    for (k, f) in frames.iter().take(3).enumerate() {
        assert_eq!(f.frame, world.render_frame(k)?);
    }
    assert_eq!(frames[3].truth, frames[1].truth);
    assert_ne!(frames[3].frame, frames[1].frame);
    assert_eq!(frames[4].truth, frames[0].truth);
    assert_ne!(frames[4].frame, frames[0].frame);
    assert_eq!(source.dropped(), 0);
    Ok(())
}

#[test]
fn synthetic_paced_delivers_at_its_instants_and_drops_what_it_was_asked_for_too_late() -> TestResult
{
    let start_ns = 1_000_000_000;
    let clock = Arc::new(ManualClock::new(start_ns));
    let mut source = open_source(&synthetic(Some(6), true), &manual(&clock))?;
    assert!(source.is_live());
    let period_ns = 1e9 / 7.5;
    let at = |k: f64| start_ns + (k * period_ns).round() as u64;

    let first = source.next_item()?.ok_or("ended")?;
    let first = frame_of(&first).ok_or("bad item")?.clone();
    assert_eq!((first.frame_index, first.arrival_ns), (0, at(0.0)));
    // A prompt consumer: frame 1 arrives at its instant, not earlier.
    let second = source.next_item()?.ok_or("ended")?;
    assert_eq!(
        frame_of(&second).map(|f| (f.frame_index, f.arrival_ns)),
        Some((1, at(1.0)))
    );
    // The consumer takes 2.5 periods: instant 2 and 3 have passed; 3 is the current one.
    clock.advance((2.5 * period_ns) as u64);
    let late = source.next_item()?.ok_or("ended")?;
    let late = frame_of(&late).ok_or("bad item")?.clone();
    assert_eq!(late.frame_index, 3);
    assert_eq!(source.dropped(), 1);
    // It is not caught up on: the next frame keeps the instant grid.
    let next = source.next_item()?.ok_or("ended")?;
    assert_eq!(
        frame_of(&next).map(|f| (f.frame_index, f.arrival_ns)),
        Some((4, at(4.0)))
    );
    // Very late: everything but the end is gone, the count stops at the run's length.
    clock.advance((10.0 * period_ns) as u64);
    assert!(source.next_item()?.is_none());
    assert_eq!(source.dropped(), 2);
    Ok(())
}

#[test]
fn synthetic_settings_that_cannot_work_are_refused() -> TestResult {
    let both = CaptureConfig::Synthetic {
        world: small_world(),
        frames: Some(3),
        duration_s: Some(1.0),
        paced: false,
    };
    let zero = synthetic(Some(0), false);
    let mut bad_world = small_world();
    bad_world.fps = -1.0;
    let bad_fps = CaptureConfig::Synthetic {
        world: bad_world,
        frames: None,
        duration_s: None,
        paced: true,
    };
    for (config, says) in [(both, "not both"), (zero, "frames"), (bad_fps, "fps")] {
        match open_source(&config, &OpenOptions::default()) {
            Err(e) => assert!(e.to_string().contains(says), "{e}"),
            Ok(_) => return Err(format!("{config:?} was accepted").into()),
        }
    }
    // duration_s: ceil(0.5 s × 7.5 fps) = 4 frames.
    let by_time = CaptureConfig::Synthetic {
        world: small_world(),
        frames: None,
        duration_s: Some(0.5),
        paced: false,
    };
    let source = open_source(&by_time, &OpenOptions::default())?;
    assert_eq!(source.session_context().frame_count, Some(4));
    Ok(())
}

#[test]
fn a_stop_request_ends_a_paced_stream() -> TestResult {
    let options = OpenOptions::default();
    let mut source = open_source(&synthetic(Some(100), true), &options)?;
    assert!(source.next_item()?.is_some());
    options.stop.stop();
    assert!(source.next_item()?.is_none());
    Ok(())
}

fn images(path: &str, fps: Option<f64>) -> CaptureConfig {
    CaptureConfig::Images {
        path: path.to_string(),
        fps,
        bits: None,
        calibration: None,
        grid_frame: None,
        grid_pitch_mm: None,
        femoral: None,
        tibial: None,
        init_femoral: None,
        init_tibial: None,
    }
}

#[test]
fn images_come_in_natural_order_and_an_unreadable_file_is_skipped_with_its_name() -> TestResult {
    let dir = tempfile::tempdir()?;
    let d = dir.path();
    save(&test_frame(1, 16), &d.join("frame_1.png"))?;
    save(&test_frame(2, 16), &d.join("frame_2.tif"))?;
    std::fs::write(d.join("frame_3.png"), b"not a png at all")?;
    save(&test_frame(4, 32), &d.join("frame_4.png"))?; // another size
    save(&test_frame(10, 16), &d.join("frame_10.png"))?;
    std::fs::write(d.join("notes.txt"), b"ignored")?;
    save(&test_frame(9, 16), &d.join(".hidden.png"))?;

    let mut source = open_source(&images(&d.to_string_lossy(), None), &OpenOptions::default())?;
    assert!(!source.is_live());
    let items = drain(&mut *source)?;
    let names: Vec<String> = items
        .iter()
        .map(|i| {
            Path::new(i.source())
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    assert_eq!(
        names,
        [
            "frame_1.png",
            "frame_2.tif",
            "frame_3.png",
            "frame_4.png",
            "frame_10.png"
        ]
    );
    let period_ns = 1e9 / 7.5;
    for (k, item) in items.iter().enumerate() {
        assert_eq!(item.frame_index(), k as u64);
        match item {
            CaptureItem::Frame(f) => {
                assert_eq!(f.capture_time_ns, (k as f64 * period_ns).round() as u64);
                assert_eq!(f.frame.pixels, test_frame([1, 2, 0, 0, 10][k], 16).pixels);
                assert_eq!(f.frame.bits, 12);
                assert!(f.truth.is_none());
            }
            CaptureItem::Bad { reason, source, .. } => {
                assert!(k == 2 || k == 3, "{source}: {reason}");
                if k == 3 {
                    assert!(reason.contains("32×32"), "{reason}");
                }
            }
        }
    }
    assert_eq!(items.iter().filter_map(frame_of).count(), 3);

    // A glob picks only what it matches, at the rate given.
    let pattern = format!("{}/frame_1*.png", d.display());
    let mut globbed = open_source(&images(&pattern, Some(30.0)), &OpenOptions::default())?;
    let items = drain(&mut *globbed)?;
    let times: Vec<u64> = items
        .iter()
        .filter_map(frame_of)
        .map(|f| f.capture_time_ns)
        .collect();
    assert_eq!(times, [0, (1e9f64 / 30.0).round() as u64]);
    Ok(())
}

#[test]
fn an_empty_folder_or_glob_is_an_error_that_names_it() -> TestResult {
    let dir = tempfile::tempdir()?;
    std::fs::write(dir.path().join("readme.txt"), b"no frames here")?;
    let as_dir = dir.path().to_string_lossy().into_owned();
    let pattern = format!("{as_dir}/*.tif");
    for what in [as_dir, pattern] {
        match open_source(&images(&what, None), &OpenOptions::default()) {
            Err(e @ CaptureError::NoFrames { .. }) => {
                assert!(e.to_string().contains(&what), "{e}")
            }
            Err(e) => return Err(format!("unexpected error {e}").into()),
            Ok(_) => return Err(format!("{what} opened").into()),
        }
    }
    let bad = images("/no/such/dir/[", None);
    assert!(open_source(&bad, &OpenOptions::default()).is_err());
    Ok(())
}

/// A frame index whose times do not increase in the order the frames are taken (name order),
/// or that lists a file twice, is refused naming the index and the frames: results are
/// filed by capture time.
#[test]
fn a_frame_index_out_of_time_order_or_listing_a_file_twice_is_refused() -> TestResult {
    let dir = tempfile::tempdir()?;
    let d = dir.path();
    for k in 1..4 {
        save(&test_frame(k, 16), &d.join(format!("frame_{k}.png")))?;
    }
    let index = d.join("frames.csv");
    let cases = [
        (
            "frame,file,capture_time_ns\n0,frame_1.png,0\n1,frame_2.png,200\n2,frame_3.png,200\n",
            "frame_3.png is taken after frame_2.png",
        ),
        (
            "frame,file,capture_time_ns\n0,frame_1.png,300\n1,frame_2.png,100\n",
            "frame_2.png is taken after frame_1.png",
        ),
        (
            "frame,file,capture_time_ns\n0,frame_1.png,0\n1,frame_1.png,100\n",
            "line 3: \"frame_1.png\" is listed a second time",
        ),
    ];
    for (text, expected) in cases {
        std::fs::write(&index, text)?;
        let e = open_err(&images(&d.to_string_lossy(), None))?;
        assert!(e.contains("frames.csv") && e.contains(expected), "{e}");
    }
    std::fs::write(
        &index,
        "frame,file,capture_time_ns\n0,frame_1.png,0\n1,frame_2.png,100\n2,frame_3.png,250\n",
    )?;
    let mut source = open_source(&images(&d.to_string_lossy(), None), &OpenOptions::default())?;
    let times: Vec<u64> = drain(&mut *source)?
        .iter()
        .filter_map(frame_of)
        .map(|f| f.capture_time_ns)
        .collect();
    assert_eq!(times, [0, 100, 250]);
    Ok(())
}

#[test]
fn a_synth_image_sequence_replays_with_its_times_and_side_files() -> TestResult {
    let dir = tempfile::tempdir()?;
    let seq = dir.path().join("seq");
    let mut world = SyntheticWorld::new(small_world())?;
    export::write_image_sequence(&mut world, &seq, ImageFormat::Tiff, false, || {})?;
    let mut source = open_source(
        &images(&seq.to_string_lossy(), None),
        &OpenOptions::default(),
    )?;
    let context = source.session_context().clone();
    assert_eq!(context.scope, Some(small_world().fluoroscope));
    assert_eq!(context.distortion_grid.map(|g| g.pitch_mm), Some(10.0));
    assert!(context.femoral_mesh.is_some() && context.tibial_mesh.is_some());
    assert_eq!(
        context.response.map(|r| r.gamma),
        Some(small_world().xray.gamma)
    );
    let frames: Vec<CapturedFrame> = drain(&mut *source)?
        .iter()
        .filter_map(frame_of)
        .cloned()
        .collect();
    assert_eq!(frames.len(), 3, "the phantom frames are not trial frames");
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.capture_time_ns, world.capture_time_ns(k));
        assert_eq!(f.frame.pixels, world.render_frame(k)?.pixels);
    }
    Ok(())
}

#[test]
fn a_recording_replays_with_truth_context_and_recorded_pacing() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("s.mcap");
    let mut world = SyntheticWorld::new(small_world())?;
    export::write_recording(&mut world, &path, false, || {})?;
    let config = CaptureConfig::Mcap {
        path: path.clone(),
        topic: topics::RAW_FRAMES.into(),
        pacing: Pacing::Recorded,
    };
    let clock = Arc::new(ManualClock::new(5_000));
    let mut source = open_source(&config, &manual(&clock))?;
    assert!(!source.is_live());
    let context = source.session_context().clone();
    assert_eq!(context.scope, Some(small_world().fluoroscope));
    assert!(context.distortion_grid.is_some());
    assert!(context.femoral_mesh.is_some() && context.tibial_mesh.is_some());
    assert_eq!(context.nominal_fps, Some(7.5));
    let frames: Vec<CapturedFrame> = drain(&mut *source)?
        .iter()
        .filter_map(frame_of)
        .cloned()
        .collect();
    assert_eq!(frames.len(), 3);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.capture_time_ns, world.capture_time_ns(k));
        // Recorded intervals, reproduced on the clock.
        assert_eq!(
            f.arrival_ns - frames[0].arrival_ns,
            world.capture_time_ns(k) - world.capture_time_ns(0)
        );
        assert_eq!(f.frame, world.render_frame(k)?);
        let truth = f.truth.ok_or("no truth")?;
        assert_eq!(
            truth.camera_from_femoral.translation,
            world.truth()[k].camera_from_femoral.translation
        );
        assert!(f.source.contains("s.mcap#"), "{}", f.source);
    }
    Ok(())
}

fn mcap(path: &Path, topic: &str) -> CaptureConfig {
    CaptureConfig::Mcap {
        path: path.to_path_buf(),
        topic: topic.to_string(),
        pacing: Pacing::Asap,
    }
}

fn open_err(config: &CaptureConfig) -> Result<String, Box<dyn Error>> {
    match open_source(config, &OpenOptions::default()) {
        Err(e) => Ok(e.to_string()),
        Ok(_) => Err(format!("{config:?} opened").into()),
    }
}

#[test]
fn missing_truncated_or_frameless_recordings_and_wrong_topics_are_errors() -> TestResult {
    let dir = tempfile::tempdir()?;
    let missing = dir.path().join("missing.mcap");
    assert!(open_err(&mcap(&missing, topics::RAW_FRAMES))?.contains("missing.mcap"));

    let path = dir.path().join("s.mcap");
    let mut world = SyntheticWorld::new(small_world())?;
    export::write_recording(&mut world, &path, false, || {})?;
    let e = open_err(&mcap(&path, "/camera/raw"))?;
    assert!(
        e.contains("/camera/raw") && e.contains("/fluoro/raw"),
        "{e}"
    );
    let e = open_err(&mcap(&path, topics::GROUND_TRUTH_FEMORAL_POSE))?;
    assert!(e.contains("foxglove.RawImage"), "{e}");

    let bytes = std::fs::read(&path)?;
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3])?;
    let e = open_err(&mcap(&cut, topics::RAW_FRAMES))?;
    assert!(e.contains("cut.mcap"), "{e}");

    let empty = dir.path().join("empty.mcap");
    write_raw_frames(&empty, &[])?;
    let e = open_err(&mcap(&empty, topics::RAW_FRAMES))?;
    assert!(e.contains("empty.mcap") && e.contains("no messages"), "{e}");
    Ok(())
}

fn raw_image(k: u16, data_ok: bool) -> RawImage {
    let frame = test_frame(k, 16);
    let mut data: Vec<u8> = frame.pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
    if !data_ok {
        data.truncate(100);
    }
    RawImage {
        timestamp: None,
        frame_id: "fluoroscope".into(),
        width: 16,
        height: 16,
        encoding: "mono16".into(),
        step: 32,
        data: data.into(),
    }
}

/// An MCAP with only a `/fluoro/raw` channel and the given images at 100 ms intervals.
fn write_raw_frames(path: &Path, images: &[RawImage]) -> TestResult {
    write_raw_frames_with(path, images, None, None)
}

/// [`write_raw_frames`], with a `JT_INTCALIB` calibration attachment if given (it states no
/// size: the reader sizes it from the frames), at the given log times if given.
fn write_raw_frames_with(
    path: &Path,
    images: &[RawImage],
    intcalib: Option<&str>,
    times_ns: Option<&[u64]>,
) -> TestResult {
    write_raw_frames_as(mcap::WriteOptions::new(), path, images, intcalib, times_ns)
}

/// [`write_raw_frames_with`] with the writer's `options` (e.g. no chunks: a file read in
/// file order).
fn write_raw_frames_as(
    options: mcap::WriteOptions,
    path: &Path,
    images: &[RawImage],
    intcalib: Option<&str>,
    times_ns: Option<&[u64]>,
) -> TestResult {
    let file = std::fs::File::create(path)?;
    let mut w = options.create(std::io::BufWriter::new(file))?;
    if let Some(text) = intcalib {
        w.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: fluorotrack::recording::names::CALIBRATION_ATTACHMENT.into(),
            media_type: "text/plain".into(),
            data: std::borrow::Cow::Borrowed(text.as_bytes()),
        })?;
    }
    let schema = RawImage::get_schema().ok_or("schema")?;
    let sid = w.add_schema(&schema.name, &schema.encoding, &schema.data)?;
    let ch = w.add_channel(sid, topics::RAW_FRAMES, "protobuf", &BTreeMap::new())?;
    for (seq, img) in images.iter().enumerate() {
        let mut buf = Vec::new();
        img.encode(&mut buf)?;
        let t = times_ns.map_or(1_000 + seq as u64 * 100_000_000, |t| t[seq]);
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: seq as u32,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, &buf)?;
    }
    w.finish()?;
    Ok(())
}

#[test]
fn an_undecodable_frame_is_skipped_and_the_replay_goes_on() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("other_tool.mcap");
    write_raw_frames(
        &path,
        &[raw_image(1, true), raw_image(2, false), raw_image(3, true)],
    )?;
    let mut source = open_source(&mcap(&path, topics::RAW_FRAMES), &OpenOptions::default())?;
    assert_eq!(source.session_context().scope, None);
    let items = drain(&mut *source)?;
    assert_eq!(items.len(), 3);
    assert!(matches!(
        &items[1],
        CaptureItem::Bad {
            frame_index: 1,
            capture_time_ns: 100_001_000,
            ..
        }
    ));
    let pixels: Vec<u16> = items
        .iter()
        .filter_map(frame_of)
        .map(|f| f.frame.pixels[0])
        .collect();
    assert_eq!(
        pixels,
        [test_frame(1, 16).pixels[0], test_frame(3, 16).pixels[0]]
    );
    Ok(())
}

/// A recording whose first frame does not decode, or has another size, is still sized by
/// its other frames: that frame is the one skipped, with its reason, not the session refused
/// or every later frame skipped.
#[test]
fn a_bad_or_odd_first_frame_is_skipped_not_taken_for_the_session() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut odd = raw_image(1, true);
    odd.width = 8;
    odd.height = 32;
    for (name, first) in [("undecodable", raw_image(1, false)), ("odd", odd)] {
        let path = dir.path().join(format!("{name}.mcap"));
        let rest: Vec<RawImage> = (2..5).map(|k| raw_image(k, true)).collect();
        let images: Vec<RawImage> = std::iter::once(first).chain(rest).collect();
        write_raw_frames_with(&path, &images, Some("JT_INTCALIB\n1050\n0\n0\n0.3\n"), None)?;
        let mut source = open_source(&mcap(&path, topics::RAW_FRAMES), &OpenOptions::default())?;
        let scope = source.session_context().scope.ok_or("a calibration")?;
        assert_eq!((scope.width_px, scope.height_px), (16, 16), "{name}");
        let items = drain(&mut *source)?;
        assert!(
            matches!(&items[0], CaptureItem::Bad { frame_index: 0, .. }),
            "{name}"
        );
        assert_eq!(items.iter().filter_map(frame_of).count(), 3, "{name}");
    }
    Ok(())
}

/// Recorded pacing keeps each recorded interval, but no pause longer than 5 s: a corrupt
/// timestamp (here a frame recorded 1000 s late) must not hold the replay that long.
#[test]
fn recorded_pacing_caps_a_long_gap() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("gap.mcap");
    let s = 1_000_000_000u64;
    let times = [s, s + s / 10, 1000 * s, 1000 * s + s / 10];
    let images: Vec<RawImage> = (1..5).map(|k| raw_image(k, true)).collect();
    write_raw_frames_with(&path, &images, None, Some(&times))?;
    let config = CaptureConfig::Mcap {
        path,
        topic: topics::RAW_FRAMES.into(),
        pacing: Pacing::Recorded,
    };
    let clock = Arc::new(ManualClock::new(5_000));
    let mut source = open_source(&config, &manual(&clock))?;
    let arrivals: Vec<u64> = drain(&mut *source)?
        .iter()
        .filter_map(frame_of)
        .map(|f| f.arrival_ns)
        .collect();
    let gaps: Vec<u64> = arrivals.windows(2).map(|w| w[1] - w[0]).collect();
    assert_eq!(gaps, [s / 10, 5 * s, s / 10]);
    Ok(())
}

/// Results are matched to frames and truth by capture time, so a recording's frames must have
/// distinct times: a frame at the instant of any frame before it (indexed files are read in
/// log-time order, unindexed ones in file order), decodable or not, is skipped with its reason,
/// and only that frame.
#[test]
fn a_frame_at_the_instant_of_an_earlier_one_is_skipped_and_named() -> TestResult {
    let dir = tempfile::tempdir()?;
    let s = 1_000_000_000u64;
    let images: Vec<RawImage> = (1..6).map(|k| raw_image(k, true)).collect();
    let mut undecodable_first: Vec<RawImage> = (1..5).map(|k| raw_image(k, true)).collect();
    undecodable_first[1] = raw_image(2, false);
    let cases = [
        (
            "indexed",
            mcap::WriteOptions::new(),
            images.clone(),
            vec![s, s, 2 * s, 3 * s, 4 * s],
            vec![0, 2, 3, 4],
            vec![(1, 0)],
        ),
        (
            "unindexed",
            mcap::WriteOptions::new().use_chunks(false),
            images.clone(),
            vec![s, 3 * s, 2 * s, 3 * s, 4 * s],
            vec![0, 1, 2, 4],
            vec![(3, 1)],
        ),
        (
            "after an undecodable frame",
            mcap::WriteOptions::new().use_chunks(false),
            undecodable_first,
            vec![s, 2 * s, 2 * s, 3 * s],
            vec![0, 3],
            vec![(2, 1)],
        ),
    ];
    for (name, options, images, times, kept, repeats) in cases {
        let path = dir.path().join(format!("{}.mcap", name.replace(' ', "_")));
        write_raw_frames_as(options, &path, &images, None, Some(&times))?;
        let mut source = open_source(&mcap(&path, topics::RAW_FRAMES), &OpenOptions::default())?;
        let items = drain(&mut *source)?;
        let good: Vec<u64> = items
            .iter()
            .filter_map(frame_of)
            .map(|f| f.frame_index)
            .collect();
        assert_eq!(good, kept, "{name}");
        for (k, first) in repeats {
            match &items[k] {
                CaptureItem::Bad { reason, .. } => assert!(
                    reason.contains(&format!("the same instant as frame {first}")),
                    "{name}: {reason}"
                ),
                CaptureItem::Frame(_) => panic!("{name}: frame {k} was kept"),
            }
        }
    }
    Ok(())
}

fn watch(dir: &Path, existing: bool) -> CaptureConfig {
    watch_session(dir, existing, None, None)
}

/// [`watch`] with a calibration and the side files of a synthetic image sequence `seq`
/// (models; start poses when `init` says which: femoral, tibial).
fn watch_session(
    dir: &Path,
    existing: bool,
    seq: Option<&Path>,
    init: Option<[bool; 2]>,
) -> CaptureConfig {
    let side = |name: &str| seq.map(|s| s.join(name));
    let [f, t] = init.unwrap_or([false, false]);
    CaptureConfig::Watch {
        dir: dir.to_path_buf(),
        pattern: "frame_*".into(),
        existing,
        poll_interval_ms: 10,
        idle_timeout_s: 0.6,
        unreadable_timeout_s: 1.0,
        bits: None,
        calibration: side("calibration.txt"),
        femoral: side("femoral.stl"),
        tibial: side("tibial.stl"),
        init_femoral: side("fem.jts").filter(|_| f),
        init_tibial: side("tib.jts").filter(|_| t),
    }
}

/// A watched folder's session takes its models, start poses and calibration from the config,
/// as a run needs them (the frame grabber's folder holds only frames).
#[test]
fn watch_reads_the_models_and_start_poses_it_is_given() -> TestResult {
    let dir = tempfile::tempdir()?;
    let seq = dir.path().join("seq");
    let mut world = SyntheticWorld::new(small_world())?;
    export::write_image_sequence(&mut world, &seq, ImageFormat::Tiff, false, || {})?;
    let grabbed = dir.path().join("grabbed");
    std::fs::create_dir(&grabbed)?;
    let config = watch_session(&grabbed, true, Some(&seq), Some([true, true]));
    let source = open_source(&config, &OpenOptions::default())?;
    let context = source.session_context();
    assert!(context.scope.is_some());
    assert!(context.femoral_mesh.is_some() && context.tibial_mesh.is_some());
    let start = context.initial_poses[0].ok_or("femoral start pose")?;
    assert!(context.initial_poses[1].is_some(), "tibial start pose");
    let truth = world.truth()[0].camera_from_femoral.translation.vector;
    assert!((start.translation.vector - truth).norm() < 1e-3);
    // One start pose without the other is refused, naming both settings.
    let e = open_err(&watch_session(
        &grabbed,
        true,
        Some(&seq),
        Some([true, false]),
    ))?;
    assert!(e.contains("init_femoral / init_tibial"), "{e}");
    Ok(())
}

#[test]
fn watch_takes_new_files_once_in_order_when_complete() -> TestResult {
    let dir = tempfile::tempdir()?;
    let d = dir.path().to_path_buf();
    save(&test_frame(0, 16), &d.join("frame_0.png"))?; // there before the start: not taken
    let mut source = open_source(&watch(&d, false), &OpenOptions::default())?;
    assert!(source.is_live());

    let writer_dir = d.clone();
    let writer = std::thread::spawn(move || -> Result<(), String> {
        let e = |e: Box<dyn Error>| e.to_string();
        // Renamed into place complete, the way most grabbers write.
        for k in [1u16, 2] {
            let tmp = writer_dir.join(format!(".frame_{k}.png.tmp"));
            std::fs::write(&tmp, png_bytes(&test_frame(k, 16)).map_err(e)?)
                .map_err(|x| x.to_string())?;
            std::fs::rename(&tmp, writer_dir.join(format!("frame_{k}.png")))
                .map_err(|x| x.to_string())?;
            std::thread::sleep(Duration::from_millis(30));
        }
        // Written slowly in place, with pauses longer than the polling interval.
        let bytes = png_bytes(&test_frame(3, 16)).map_err(e)?;
        let path = writer_dir.join("frame_3.png");
        let mut file = std::fs::File::create(&path).map_err(|x| x.to_string())?;
        for chunk in bytes.chunks(bytes.len() / 4 + 1) {
            use std::io::Write;
            file.write_all(chunk).map_err(|x| x.to_string())?;
            file.flush().map_err(|x| x.to_string())?;
            std::thread::sleep(Duration::from_millis(40));
        }
        drop(file);
        // Never becomes a frame.
        std::fs::write(writer_dir.join("frame_4.png"), b"garbage").map_err(|x| x.to_string())?;
        save(&test_frame(5, 16), &writer_dir.join("frame_5.png")).map_err(e)?;
        // Not matching the pattern.
        save(&test_frame(6, 16), &writer_dir.join("other_6.png")).map_err(e)?;
        Ok(())
    });
    let items = drain(&mut *source)?;
    writer.join().map_err(|_| "writer panicked")??;

    let names: Vec<String> = items
        .iter()
        .map(|i| {
            Path::new(i.source())
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    assert_eq!(
        names,
        [
            "frame_1.png",
            "frame_2.png",
            "frame_3.png",
            "frame_4.png",
            "frame_5.png"
        ]
    );
    for (k, item) in items.iter().enumerate() {
        assert_eq!(item.frame_index(), k as u64);
        match item {
            CaptureItem::Frame(f) => {
                assert_eq!(
                    f.frame.pixels,
                    test_frame(k as u16 + 1, 16).pixels,
                    "{}",
                    f.source
                )
            }
            CaptureItem::Bad { reason, .. } => {
                assert_eq!(k, 3, "{reason}");
                assert!(reason.contains("unreadable"), "{reason}");
            }
        }
    }
    Ok(())
}

#[test]
fn watch_with_existing_files_and_a_vanishing_folder() -> TestResult {
    let dir = tempfile::tempdir()?;
    let d = dir.path().join("grab");
    std::fs::create_dir(&d)?;
    save(&test_frame(0, 16), &d.join("frame_0.png"))?;
    let mut source = open_source(&watch(&d, true), &OpenOptions::default())?;
    let first = source.next_item()?.ok_or("ended")?;
    assert!(matches!(&first, CaptureItem::Frame(f) if f.frame.pixels == test_frame(0, 16).pixels));
    std::fs::remove_dir_all(&d)?;
    match source.next_item() {
        Err(e) => assert!(e.to_string().contains("grab"), "{e}"),
        Ok(item) => return Err(format!("a vanished folder gave {item:?}").into()),
    }
    let missing = watch(&dir.path().join("nowhere"), false);
    assert!(open_err(&missing)?.contains("nowhere"));
    Ok(())
}
