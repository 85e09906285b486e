//! The stage loops: each wraps a stage's logic in its transport, identical for threads
//! (crossbeam) and processes (iceoryx2). A loop sleeps in its [`Inbox`]
//! until a publisher feeding it sends, drains its subscribers, and ends when the end of the
//! stream has passed through it or its stop flag is set.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::capture::{CaptureItem, FrameSource};
use super::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PoseHeader, PoseWire, ProgressHeader,
    RayWire, Reason, StageId, Status, monotonic_ns,
};
use super::services::{MAX_IN_FLIGHT, Topics};
use super::stages::contours::ContourStage;
use super::stages::correction::CorrectionStage;
use super::stages::depth::DepthStage;
use super::stages::predictor::Predictor;
use super::stages::recorder::RecorderStage;
use super::stages::registration::RegistrationStage;
use super::transport::{Bus, Element, Header, Inbox, Subscriber, TransportError};

/// Longest a restarted contour stage waits for the last refined poses.
const RESTART_HISTORY_WAIT: Duration = Duration::from_secs(5);

/// How long an idle loop sleeps before looking at its stop flag again.
const IDLE_WAIT: Duration = Duration::from_millis(200);

/// Why a stage loop ended with an error.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// Moving a message failed.
    #[error("{stage}: {source}")]
    Transport {
        /// The stage.
        stage: &'static str,
        /// What failed.
        source: TransportError,
    },
    /// The stage's own work failed in a way that ends the session (e.g. the recording
    /// cannot be written, the capture source vanished).
    #[error("{stage}: {detail}")]
    Stage {
        /// The stage.
        stage: &'static str,
        /// What failed.
        detail: String,
    },
}

/// What every loop gets: the bus, the topics, the stop flag.
#[derive(Clone)]
pub struct LoopContext {
    /// Topics of the session.
    pub topics: Topics,
    /// Set to end the loop (SIGTERM in a process, the session ending in threads).
    pub stop: Arc<AtomicBool>,
    /// File to create once the stage's ports exist (processes: the supervisor starts the
    /// capture only when every stage is ready, so no first frame meets a missing subscriber).
    pub ready_file: Option<std::path::PathBuf>,
}

impl LoopContext {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn ready(&self) {
        if let Some(p) = &self.ready_file
            && let Err(e) = std::fs::write(p, b"ready")
        {
            tracing::warn!("cannot write {}: {e}", p.display());
        }
    }
}

fn tr(stage: StageId) -> impl Fn(TransportError) -> StageError {
    move |source| StageError::Transport {
        stage: stage.name(),
        source,
    }
}

/// The loop of a stage with one input: drains `sub`, hands each message to `handle` (which
/// publishes the result and says whether the message was the end of the stream), and sleeps
/// in the inbox when there is nothing to do.
fn single_input_loop<H: Header, E: Element>(
    ctx: &LoopContext,
    me: StageId,
    sub: &mut Subscriber<H, E>,
    inbox: &mut Inbox,
    mut handle: impl FnMut(&H, &[E]) -> Result<bool, TransportError>,
    mut idle: impl FnMut() -> Result<(), TransportError>,
) -> Result<(), StageError> {
    let e = tr(me);
    ctx.ready();
    loop {
        let mut ended = false;
        while let Some(r) = sub.try_recv(&mut handle).map_err(&e)? {
            ended |= r.map_err(&e)?;
        }
        if ended || ctx.stopped() {
            return Ok(());
        }
        if !inbox.wait(IDLE_WAIT).map_err(&e)? {
            idle().map_err(&e)?;
        }
    }
}

/// Nothing to do while idle.
fn no_idle_work() -> Result<(), TransportError> {
    Ok(())
}

/// One subscriber per component on the topics `topic_of` names.
fn per_component<'t>(
    bus: &Bus,
    me: StageId,
    topic_of: impl Fn(crate::model::Component) -> &'t super::services::TopicSpec,
) -> Result<Vec<Subscriber<PoseHeader, RayWire>>, StageError> {
    COMPONENTS
        .iter()
        .map(|&c| bus.subscriber::<PoseHeader, RayWire>(topic_of(c), me))
        .collect::<Result<Vec<_>, _>>()
        .map_err(tr(me))
}

/// Hands every refined pose that has arrived to the predictor.
fn observe_feedback(
    feedback: &mut [Subscriber<PoseHeader, RayWire>],
    predictor: &mut Predictor,
) -> Result<(), TransportError> {
    for sub in feedback.iter_mut() {
        while let Some(h) = sub.try_recv(|h, _| *h)? {
            predictor.observe(&h);
        }
    }
    Ok(())
}

fn elapsed_ns(t: Instant) -> u64 {
    t.elapsed().as_nanos() as u64
}

/// How long a stopping capture (Ctrl-C, SIGTERM) waits for the recorder to finish.
const STOP_LINGER: Duration = Duration::from_secs(1);

/// Keeps the capture's publisher alive after the end of the stream until the recorder has
/// finished the file (its last progress message), at most `stall_timeout` (the recorder may
/// have died): frames the recorder has not taken from its queue yet are gone once their
/// publisher is. Replaying a 2-frame recording hung about one run in three without this — the
/// capture had sent both frames and exited before the recorder read them, and the recorder
/// waited for them until the supervisor gave up after 20 s.
fn linger_until_recorded(
    ctx: &LoopContext,
    progress: &mut Subscriber<ProgressHeader, u8>,
    inbox: &mut Inbox,
    stall_timeout: Duration,
) -> Result<(), TransportError> {
    let since = Instant::now();
    loop {
        while let Some(p) = progress.try_recv(|h, _| *h)? {
            if p.finished != 0 {
                return Ok(());
            }
        }
        let limit = if ctx.stopped() {
            STOP_LINGER
        } else {
            stall_timeout
        };
        if since.elapsed() > limit {
            tracing::debug!(
                "capture: the recorder has not finished {:.1} s after the end of the stream",
                since.elapsed().as_secs_f64()
            );
            return Ok(());
        }
        inbox.wait(Duration::from_millis(50))?;
    }
}

/// The most frames the recorder has said it recorded in the progress messages waiting (0 if
/// none wait).
fn latest_credits(progress: &mut Subscriber<ProgressHeader, u8>) -> Result<u64, TransportError> {
    let mut recorded = 0;
    while let Some(p) = progress.try_recv(|h, _| *h)? {
        recorded = recorded.max(p.frames_recorded);
    }
    Ok(recorded)
}

/// Capture: pulls items from the source and publishes them as raw frames, keeping at most
/// [`MAX_IN_FLIGHT`] frames between capture and recorder. A live source is never blocked:
/// a frame that finds the pipeline full is dropped and counted. A replay source waits for
/// the recorder (back-pressure, nothing dropped) — unless the pipeline stalls for
/// `stall_timeout` (a stage died with frames inside), then the waiting frames count as lost
/// and the stream goes on.
pub fn run_capture(
    bus: &Bus,
    ctx: &LoopContext,
    source: &mut dyn FrameSource,
    width: u32,
    height: u32,
    bits: u32,
    stall_timeout: Duration,
) -> Result<u64, StageError> {
    let me = StageId::Capture;
    let e = tr(me);
    let mut raw = bus
        .publisher::<FrameHeader, u16>(&ctx.topics.raw)
        .map_err(&e)?;
    let mut progress = bus
        .subscriber::<ProgressHeader, u8>(&ctx.topics.progress, me)
        .map_err(&e)?;
    let mut inbox = bus.inbox(me).map_err(&e)?;
    ctx.ready();
    let live = source.is_live();
    let mut published = 0u64;
    let mut recorded = 0u64;
    let mut resume_after: Option<u64> = None;
    let mut dropped_busy = 0u64;
    // Progress history tells a restarted capture stage where the session is.
    while let Some(p) = progress.try_recv(|h, _| *h).map_err(&e)? {
        recorded = p.frames_recorded;
        resume_after = Some(p.frame_index);
    }
    published = published.max(recorded);
    let end_header = |frame_index: u64| FrameHeader {
        frame_index,
        status: Status::End as u32,
        width,
        height,
        bits,
        captured_mono_ns: monotonic_ns(),
        ..Default::default()
    };
    let mut last_index = 0u64;
    loop {
        recorded = recorded.max(latest_credits(&mut progress).map_err(&e)?);
        if ctx.stopped() {
            break;
        }
        if !live {
            let waited = Instant::now();
            while published.saturating_sub(recorded) >= MAX_IN_FLIGHT && !ctx.stopped() {
                if waited.elapsed() > stall_timeout {
                    tracing::warn!(
                        "capture: the pipeline has not finished a frame for {:.1} s; {} frames in flight count as lost",
                        stall_timeout.as_secs_f64(),
                        published - recorded
                    );
                    recorded = published;
                    break;
                }
                inbox.wait(IDLE_WAIT).map_err(&e)?;
                recorded = recorded.max(latest_credits(&mut progress).map_err(&e)?);
            }
        }
        let item = match source.next_item() {
            Ok(Some(item)) => item,
            Ok(None) => break,
            Err(err) => {
                raw.send(&end_header(last_index + 1), &[]).map_err(&e)?;
                return Err(StageError::Stage {
                    stage: me.name(),
                    detail: err.to_string(),
                });
            }
        };
        let index = item.frame_index();
        last_index = index;
        if resume_after.is_some_and(|r| index <= r) {
            continue;
        }
        // A live source returns at the frame's instant, up to a frame period after the credits
        // were last read: read them again, or a frame is dropped for frames that have been
        // recorded meanwhile (frame 5 was, every time the first frame's cold fit took 0.55 s).
        recorded = recorded.max(latest_credits(&mut progress).map_err(&e)?);
        if live && published.saturating_sub(recorded) >= MAX_IN_FLIGHT {
            dropped_busy += 1;
            tracing::debug!("capture: frame {index} dropped, the pipeline is busy");
            continue;
        }
        let dropped_total = source.dropped() + dropped_busy;
        match item {
            CaptureItem::Frame(f) => {
                let t = Instant::now();
                let mut h = FrameHeader {
                    frame_index: f.frame_index,
                    capture_time_ns: f.capture_time_ns,
                    captured_mono_ns: f.arrival_ns,
                    width: f.frame.width,
                    height: f.frame.height,
                    bits: f.frame.bits as u32,
                    status: Status::Ok as u32,
                    dropped_total,
                    reason: Reason::keeping_end(&f.source),
                    ..Default::default()
                };
                if let Some(truth) = &f.truth {
                    h.has_truth = 1;
                    h.truth_femoral = PoseWire::from(&truth.camera_from_femoral);
                    h.truth_tibial = PoseWire::from(&truth.camera_from_tibial);
                }
                let fits = (f.frame.width, f.frame.height) == (width, height)
                    && f.frame.pixels.len() == h.sample_count();
                if !fits {
                    h.status = Status::Skipped as u32;
                    h.reason = Reason::keeping_end(&format!(
                        "{}: {}×{} pixels, the session's frames are {width}×{height}",
                        f.source, f.frame.width, f.frame.height
                    ));
                    h.width = width;
                    h.height = height;
                    raw.send(&h, &[]).map_err(&e)?;
                } else {
                    h.stamps.set(me, elapsed_ns(t));
                    raw.send(&h, &f.frame.pixels).map_err(&e)?;
                }
            }
            CaptureItem::Bad {
                frame_index,
                capture_time_ns,
                source: name,
                reason,
            } => {
                let h = FrameHeader {
                    frame_index,
                    capture_time_ns,
                    captured_mono_ns: monotonic_ns(),
                    width,
                    height,
                    bits,
                    status: Status::Skipped as u32,
                    dropped_total,
                    reason: Reason::new(&format!("{name}: {reason}")),
                    ..Default::default()
                };
                raw.send(&h, &[]).map_err(&e)?;
            }
        }
        published += 1;
    }
    raw.send(&end_header(last_index + 1), &[]).map_err(&e)?;
    linger_until_recorded(ctx, &mut progress, &mut inbox, stall_timeout).map_err(&e)?;
    Ok(published)
}

/// Correction: raw frame → corrected frame, written straight into the outgoing sample.
pub fn run_correction(
    bus: &Bus,
    ctx: &LoopContext,
    stage: &CorrectionStage,
) -> Result<(), StageError> {
    let me = StageId::Correction;
    let e = tr(me);
    let mut sub = bus
        .subscriber::<FrameHeader, u16>(&ctx.topics.raw, me)
        .map_err(&e)?;
    let mut corrected = bus
        .publisher::<FrameHeader, u16>(&ctx.topics.corrected)
        .map_err(&e)?;
    let mut inbox = bus.inbox(me).map_err(&e)?;
    single_input_loop(
        ctx,
        me,
        &mut sub,
        &mut inbox,
        |h, pixels| {
            if h.status() == Status::End {
                corrected.send(h, &[])?;
                return Ok(true);
            }
            let t = Instant::now();
            if stage.check(h, pixels).is_ok() {
                corrected.send_with(stage.output_len(), |out| {
                    let mut out_header = stage.process(h, pixels, out);
                    out_header.stamps.set(me, elapsed_ns(t));
                    out_header
                })?;
            } else {
                let skipped = stage.process(h, pixels, &mut []);
                corrected.send(&skipped, &[])?;
            }
            Ok(false)
        },
        no_idle_work,
    )
}

/// Contours: waits until both components have reported on the previous frame it sent (the
/// warm start of this frame depends on them; at most `result_timeout`, after which it goes on
/// with what it has), then detects around the predictions. `restarted` (a stage restarted
/// mid-session) first waits, as long, for the last poses. Refined poses arrive on the
/// feedback topics (with history, so a restarted stage resumes from the last poses).
pub fn run_contours(
    bus: &Bus,
    ctx: &LoopContext,
    stage: &mut ContourStage,
    predictor: &mut Predictor,
    result_timeout: Duration,
    restarted: bool,
) -> Result<(), StageError> {
    let me = StageId::Contours;
    let e = tr(me);
    let mut frames = bus
        .subscriber::<FrameHeader, u16>(&ctx.topics.corrected, me)
        .map_err(&e)?;
    let mut feedback = per_component(bus, me, |c| ctx.topics.refined_of(c))?;
    let mut out = bus
        .publisher::<ContourHeader, ContourPointWire>(&ctx.topics.contours)
        .map_err(&e)?;
    let mut inbox = bus.inbox(me).map_err(&e)?;
    ctx.ready();
    if restarted {
        // A stage restarted mid-session starts from the last poses (the refined-pose
        // history, handed over by the depth stages when they see this subscriber), not from
        // the configured first-frame pose, which may be many frames of motion away.
        let since = Instant::now();
        // The wait ends as soon as the poses arrive; on a loaded machine the depth stages may
        // take a while to notice the new subscriber.
        let patience = result_timeout.max(RESTART_HISTORY_WAIT);
        while !predictor.has_results_for(0) && since.elapsed() < patience && !ctx.stopped() {
            observe_feedback(&mut feedback, predictor).map_err(&e)?;
            if !predictor.has_results_for(0) {
                inbox.wait(Duration::from_millis(20)).map_err(&e)?;
            }
        }
        tracing::info!(
            "contours: restarted, {} the last poses after {:.0} ms",
            if predictor.has_results_for(0) {
                "resuming from"
            } else {
                "without"
            },
            since.elapsed().as_secs_f64() * 1e3
        );
        predictor.assume_lost();
    }
    let mut last_sent: Option<u64> = None;
    let mut waiting_since: Option<Instant> = None;
    // The frame whose starts were last prepared.
    let mut prepared_for: Option<u64> = None;
    loop {
        observe_feedback(&mut feedback, predictor).map_err(&e)?;
        let ready = match last_sent {
            None => true,
            Some(k) if predictor.has_results_for(k) => true,
            Some(k) => {
                let since = *waiting_since.get_or_insert_with(Instant::now);
                if since.elapsed() > result_timeout {
                    tracing::warn!(
                        "contours: no poses for frame {k} after {:.1} s; going on from the last poses",
                        result_timeout.as_secs_f64()
                    );
                    // Said once: the wait is over until the next frame is sent.
                    last_sent = None;
                    waiting_since = None;
                    true
                } else {
                    false
                }
            }
        };
        if ready {
            let handled = frames
                .try_recv(|h, pixels| -> Result<(u64, bool), TransportError> {
                    if h.status() == Status::End {
                        let end = ContourHeader {
                            frame_index: h.frame_index,
                            status: Status::End as u32,
                            ..Default::default()
                        };
                        out.send(&end, &[])?;
                        return Ok((h.frame_index, true));
                    }
                    let t = Instant::now();
                    let predictions = COMPONENTS.map(|c| predictor.predict(c, h.frame_index));
                    let alternatives = COMPONENTS.map(|c| predictor.alternatives(c, h.frame_index));
                    let (mut header, points) = stage.process(h, pixels, predictions, &alternatives);
                    header.stamps.set(me, elapsed_ns(t));
                    out.send(&header, &points)?;
                    Ok((h.frame_index, false))
                })
                .map_err(&e)?;
            if let Some(r) = handled {
                let (k, ended) = r.map_err(&e)?;
                if ended {
                    return Ok(());
                }
                last_sent = Some(k);
                waiting_since = None;
                continue;
            }
            // The poses are in and the next frame is not: prepare its likely starts now, off
            // that frame's latency (a live camera leaves most of the frame period idle).
            if let Some(k) = last_sent
                && prepared_for != Some(k + 1)
            {
                let next = k + 1;
                let predictions = COMPONENTS.map(|c| predictor.predict(c, next));
                let alternatives = COMPONENTS.map(|c| predictor.alternatives(c, next));
                stage.prepare(next, &predictions, &alternatives);
                prepared_for = Some(next);
                continue;
            }
        }
        if ctx.stopped() {
            return Ok(());
        }
        inbox.wait(IDLE_WAIT).map_err(&e)?;
    }
}

/// Registration of one component: contours → conventional pose (+ its rays).
pub fn run_registration(
    bus: &Bus,
    ctx: &LoopContext,
    stage: &mut RegistrationStage,
) -> Result<(), StageError> {
    let component = stage.component();
    let me = StageId::registration(component);
    let e = tr(me);
    let mut sub = bus
        .subscriber::<ContourHeader, ContourPointWire>(&ctx.topics.contours, me)
        .map_err(&e)?;
    let mut out = bus
        .publisher::<PoseHeader, RayWire>(ctx.topics.conventional_of(component))
        .map_err(&e)?;
    let mut inbox = bus.inbox(me).map_err(&e)?;
    single_input_loop(
        ctx,
        me,
        &mut sub,
        &mut inbox,
        |h, points| {
            if h.status() == Status::End {
                let end = PoseHeader {
                    frame_index: h.frame_index,
                    component: super::messages::component_index(component) as u32,
                    status: Status::End as u32,
                    ..Default::default()
                };
                out.send(&end, &[])?;
                return Ok(true);
            }
            let t = Instant::now();
            let (mut header, rays) = stage.process(h, points);
            header.stamps.set(me, elapsed_ns(t));
            out.send(&header, &rays)?;
            Ok(false)
        },
        no_idle_work,
    )
}

/// Depth refinement of one component: conventional pose → refined pose. A stage with a
/// partner ([`DepthStage::partner`]: the tibia's, reading the femoral refined poses) keeps up
/// with the partner's poses and, when its prior needs the partner's pose of the frame it
/// refines (after the plain refinement, once the prior has a reference), waits for it, at most
/// `partner_timeout` (the partner stage may be restarting).
pub fn run_depth(
    bus: &Bus,
    ctx: &LoopContext,
    stage: &mut DepthStage,
    partner_timeout: Duration,
) -> Result<(), StageError> {
    let component = stage.component();
    let me = StageId::depth(component);
    let e = tr(me);
    let mut sub = bus
        .subscriber::<PoseHeader, RayWire>(ctx.topics.conventional_of(component), me)
        .map_err(&e)?;
    let mut partner = stage
        .partner()
        .map(|c| bus.subscriber::<PoseHeader, RayWire>(ctx.topics.refined_of(c), me))
        .transpose()
        .map_err(&e)?;
    let mut out = bus
        .publisher::<PoseHeader, RayWire>(ctx.topics.refined_of(component))
        .map_err(&e)?;
    let mut inbox = bus.inbox(me).map_err(&e)?;
    ctx.ready();
    loop {
        if let Some(p) = partner.as_mut() {
            while let Some(h) = p.try_recv(|h, _| *h).map_err(&e)? {
                stage.observe_partner(&h);
            }
        }
        let handled = sub
            .try_recv(|h, rays| -> Result<bool, TransportError> {
                if h.status() == Status::End {
                    out.send(h, &[])?;
                    return Ok(true);
                }
                let t = Instant::now();
                let mut failure = None;
                let mut wait = |k: u64| {
                    wait_for_partner(ctx, partner.as_mut(), &mut inbox, k, partner_timeout)
                        .unwrap_or_else(|err| {
                            failure = Some(err);
                            Vec::new()
                        })
                };
                let mut refined = stage.process(h, rays, &mut wait);
                if let Some(err) = failure {
                    return Err(err);
                }
                refined.stamps.set(me, elapsed_ns(t));
                out.send(&refined, &[])?;
                Ok(false)
            })
            .map_err(&e)?;
        match handled {
            Some(r) => {
                if r.map_err(&e)? {
                    return Ok(());
                }
                continue;
            }
            None if ctx.stopped() => return Ok(()),
            None => {}
        }
        if !inbox.wait(IDLE_WAIT).map_err(&e)? {
            // A restarted contour stage waits for these poses (its warm start) before it sends
            // anything this stage could answer.
            out.update_connections().map_err(&e)?;
        }
    }
}

/// The partner's refined-pose messages up to the one of frame `k` (or the end of the stream),
/// waiting at most `timeout`; fewer if it passes or the stage is stopped.
fn wait_for_partner(
    ctx: &LoopContext,
    partner: Option<&mut Subscriber<PoseHeader, RayWire>>,
    inbox: &mut Inbox,
    k: u64,
    timeout: Duration,
) -> Result<Vec<PoseHeader>, TransportError> {
    let mut got = Vec::new();
    let Some(sub) = partner else {
        return Ok(got);
    };
    let since = Instant::now();
    loop {
        while let Some(h) = sub.try_recv(|h, _| *h)? {
            let done = h.frame_index >= k || h.status() == Status::End;
            got.push(h);
            if done {
                return Ok(got);
            }
        }
        let left = timeout.saturating_sub(since.elapsed());
        if left.is_zero() || ctx.stopped() {
            tracing::warn!(
                "depth: no partner pose for frame {k} after {:.0} ms; the mirror choice goes without it",
                since.elapsed().as_secs_f64() * 1e3
            );
            return Ok(got);
        }
        inbox.wait(left.min(IDLE_WAIT))?;
    }
}

/// Recorder: writes raw (and corrected) frames as they come, assembles each frame's results,
/// writes them, and publishes its progress. Ends after the end of the stream has come through
/// the raw frames and both components' refined poses (or on stop), finishing the file.
pub fn run_recorder(
    bus: &Bus,
    ctx: &LoopContext,
    recorder: &mut RecorderStage,
    record_corrected: bool,
) -> Result<(), StageError> {
    let me = StageId::Recorder;
    let e = tr(me);
    let fail = |detail: String| StageError::Stage {
        stage: me.name(),
        detail,
    };
    let mut raw = bus
        .subscriber::<FrameHeader, u16>(&ctx.topics.raw, me)
        .map_err(&e)?;
    let mut corrected = if record_corrected {
        Some(
            bus.subscriber::<FrameHeader, u16>(&ctx.topics.corrected, me)
                .map_err(&e)?,
        )
    } else {
        None
    };
    let mut contours = bus
        .subscriber::<ContourHeader, ContourPointWire>(&ctx.topics.contours, me)
        .map_err(&e)?;
    let mut conventional = per_component(bus, me, |c| ctx.topics.conventional_of(c))?;
    let mut refined = per_component(bus, me, |c| ctx.topics.refined_of(c))?;
    let mut progress = bus
        .publisher::<ProgressHeader, u8>(&ctx.topics.progress)
        .map_err(&e)?;
    let mut inbox = bus.inbox(me).map_err(&e)?;
    ctx.ready();
    let mut last_flush = Instant::now();
    loop {
        while let Some(r) = raw
            .try_recv(|h, px| recorder.raw_frame(h, px))
            .map_err(&e)?
        {
            r.map_err(|x| fail(x.to_string()))?;
        }
        if let Some(sub) = corrected.as_mut() {
            while let Some(r) = sub
                .try_recv(|h, px| recorder.corrected_frame(h, px))
                .map_err(&e)?
            {
                r.map_err(|x| fail(x.to_string()))?;
            }
        }
        while contours
            .try_recv(|h, pts| recorder.contours(h, pts))
            .map_err(&e)?
            .is_some()
        {}
        for sub in conventional.iter_mut() {
            while sub
                .try_recv(|h, _| recorder.conventional(h))
                .map_err(&e)?
                .is_some()
            {}
        }
        for sub in refined.iter_mut() {
            while sub
                .try_recv(|h, _| recorder.refined(h))
                .map_err(&e)?
                .is_some()
            {}
        }
        for p in recorder
            .write_completed()
            .map_err(|x| fail(x.to_string()))?
        {
            progress.send(&p, &[]).map_err(&e)?;
        }
        // A crash loses at most the last second (issue 5, item 6).
        if last_flush.elapsed() >= Duration::from_secs(1) {
            let t = Instant::now();
            recorder.flush().map_err(|x| fail(x.to_string()))?;
            tracing::debug!(
                "recorder: flushed in {:.1} ms",
                t.elapsed().as_secs_f64() * 1e3
            );
            last_flush = Instant::now();
        }
        if recorder.stream_ended() || ctx.stopped() {
            if !recorder.stream_ended() {
                let (raw_end, refined_end) = recorder.ends_seen();
                tracing::warn!(
                    "recorder: stopped before the end of the stream (end seen on raw frames: {raw_end}, refined poses: {refined_end:?})"
                );
            }
            let p = recorder.finish_pending().map_err(|x| fail(x.to_string()))?;
            progress.send(&p, &[]).map_err(&e)?;
            return Ok(());
        }
        inbox.wait(IDLE_WAIT).map_err(&e)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::GrayFrame;
    use crate::pipeline::capture::{CaptureError, CapturedFrame, SourceContext};
    use crate::pipeline::transport::local::LocalBus;

    const PERIOD: Duration = Duration::from_millis(100);
    const FRAMES: u64 = 10;

    /// A live camera: frame k at k periods after the first request.
    struct LiveFrames {
        start: Option<Instant>,
        next: u64,
        context: SourceContext,
    }

    impl FrameSource for LiveFrames {
        fn next_item(&mut self) -> Result<Option<CaptureItem>, CaptureError> {
            let k = self.next;
            if k >= FRAMES {
                return Ok(None);
            }
            let start = *self.start.get_or_insert_with(Instant::now);
            let due = start + PERIOD * k as u32;
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            self.next += 1;
            Ok(Some(CaptureItem::Frame(CapturedFrame {
                frame_index: k,
                capture_time_ns: k * PERIOD.as_nanos() as u64,
                arrival_ns: monotonic_ns(),
                frame: GrayFrame::zeros(4, 4, 12),
                source: format!("live test frame {k}"),
                truth: None,
            })))
        }
        fn is_live(&self) -> bool {
            true
        }
        fn describe(&self) -> String {
            "live test frames".into()
        }
        fn session_context(&self) -> &SourceContext {
            &self.context
        }
    }

    /// A first frame that takes 4.3 frame periods (the cold fit) fills the pipeline with the
    /// four frames behind it, but it is recorded 0.7 periods before the fifth arrives, and
    /// the frames behind it right after: nothing is dropped. The capture once judged the fifth
    /// by the credits it had read before it slept until that frame's instant, and dropped it.
    #[test]
    fn a_slow_first_frame_recorded_before_the_next_arrives_costs_no_frame() {
        let local = LocalBus::new();
        let ctx = LoopContext {
            topics: Topics::new(4, 4, false),
            stop: Arc::new(AtomicBool::new(false)),
            ready_file: None,
        };
        let (raw_topic, progress_topic) = (ctx.topics.raw.clone(), ctx.topics.progress.clone());
        let recorder_bus = Bus::Local(local.clone());
        // Wired before the capture publishes, as a session's stages are.
        let (ready_tx, ready_rx) = crossbeam_channel::bounded(1);
        // The recorder's side: frame 0 is done 4.3 periods after it arrives, each later one
        // 1 ms after it arrives or after the one before.
        let recorder = std::thread::spawn(move || -> Result<u64, TransportError> {
            let bus = recorder_bus;
            let mut raw = bus.subscriber::<FrameHeader, u16>(&raw_topic, StageId::Recorder)?;
            let mut progress = bus.publisher::<ProgressHeader, u8>(&progress_topic)?;
            let mut inbox = bus.inbox(StageId::Recorder)?;
            let _ = ready_tx.send(());
            let mut recorded = 0u64;
            let mut done = Instant::now();
            loop {
                while let Some(h) = raw.try_recv(|h, _| *h)? {
                    let busy = if h.frame_index == 0 {
                        PERIOD.mul_f64(4.3)
                    } else {
                        Duration::from_millis(1)
                    };
                    done = done.max(Instant::now()) + busy;
                    if let Some(wait) = done.checked_duration_since(Instant::now()) {
                        std::thread::sleep(wait);
                    }
                    let end = h.status() == Status::End;
                    recorded += u64::from(!end);
                    progress.send(
                        &ProgressHeader {
                            frame_index: h.frame_index,
                            frames_recorded: recorded,
                            finished: u32::from(end),
                            ..Default::default()
                        },
                        &[],
                    )?;
                    if end {
                        return Ok(recorded);
                    }
                }
                inbox.wait(Duration::from_millis(5))?;
            }
        });
        let _ = ready_rx.recv_timeout(Duration::from_secs(5));
        let bus = Bus::Local(local);
        let mut source = LiveFrames {
            start: None,
            next: 0,
            context: SourceContext::default(),
        };
        let published = run_capture(&bus, &ctx, &mut source, 4, 4, 12, Duration::from_secs(5));
        let recorded = recorder.join().map_err(|_| "the recorder thread panicked");
        assert_eq!(published.ok(), Some(FRAMES), "a frame was dropped");
        assert!(matches!(recorded, Ok(Ok(FRAMES))), "{recorded:?}");
    }
}
