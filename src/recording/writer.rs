//! [`SessionWriter`]: one recording, written atomically.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::Encode;
use mcap::records::{MessageHeader, Metadata};

use super::convert::{
    check_frame, pose_in_frame_from_pose, raw_image_from_frame, timestamp_from_ns,
};
use super::{GrayFrame, RecordingError, SIGNIFICANT_BITS_KEY};
use crate::imaging::FrameRef;
use crate::pose::Pose;

/// Uncompressed chunk size: large enough that zstd sees several frames' worth of similar data
/// and that a live session (7.5 frames a second of 2 MiB each, flushed once a second) makes few
/// chunks, small enough that a reader seeking to one frame decompresses little (~8 frames).
/// The writer keeps a chunk index (~0.9 KiB) per chunk until the summary is written: at 4 MiB
/// a live session made 4.6 chunks a second and the recorder grew by 2.2 MB (7.6 %) over a
/// 10-minute soak; at 16 MiB, 1.8 a second and 0.04 % (`fluorotrack soak --duration 600`).
const CHUNK_SIZE_BYTES: u64 = 16 << 20;

/// zstd level 1: on the synthetic rise's 12-bit frames it writes a file 4 % larger than level 3
/// (zstd's default) for 40 % less of the recorder's CPU (13 ms per frame instead of 22, on a
/// 2-core machine that also runs the seven other stages; measured replaying 120 frames).
const ZSTD_LEVEL: u32 = 1;

/// Output buffer in front of the file.
const FILE_BUFFER_BYTES: usize = 1 << 20;

/// One registered channel.
struct ChannelState {
    id: u16,
    /// Schema name, so a topic cannot be reused with another schema.
    schema_name: String,
    next_sequence: u32,
    /// Significant bits of a frame topic (stored in the channel metadata, so fixed per topic).
    bits: Option<u8>,
}

/// Writes one session: frames, poses, metadata and attachments, into an MCAP file that appears
/// at its path only once complete.
///
/// The file is written to a hidden temporary sibling (`.NAME.partial-PID`) and renamed into place by
/// [`finish`](Self::finish) after an fsync, so a reader (or a person) never mistakes an
/// interrupted recording for a finished one. Dropping the writer without `finish()` deletes the
/// temporary file. An existing file at the target path is replaced atomically by `finish()`.
///
/// Output is deterministic: the same calls produce byte-identical files (no wall-clock times,
/// single-threaded compression), which is what record → replay → record comparisons rely on.
pub struct SessionWriter {
    path: PathBuf,
    temp_path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<String, ChannelState>,
    metadata_names: BTreeSet<String>,
    attachment_names: BTreeSet<String>,
    /// Reused encode buffer (one encoded message at a time).
    message_buf: Vec<u8>,
    finished: bool,
    /// Keep the temporary file if dropped unfinished ([`keep_when_unfinished`](Self::keep_when_unfinished)).
    keep_unfinished: bool,
}

impl SessionWriter {
    /// Creates `path` atomically: writes to a temporary sibling (`.NAME.partial-PID`), and only
    /// [`finish`](Self::finish) renames it into place.
    ///
    /// Fails with an error naming the path if the directory does not exist or is not writable.
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let Some(file_name) = path.file_name() else {
            return Err(RecordingError::InvalidInput {
                path: path.to_path_buf(),
                detail: "the recording path has no file name".to_owned(),
            });
        };
        if path.is_dir() {
            // Refused now, not at `finish()`, whose rename would fail after the whole session.
            return Err(RecordingError::InvalidInput {
                path: path.to_path_buf(),
                detail: "is a directory; name the recording file itself (e.g. DIR/session.mcap)"
                    .to_owned(),
            });
        }
        let dir = crate::files::directory_of(path);
        // The pid keeps two writers aimed at one path from sharing a temporary file.
        let temp_path = dir.join(format!(
            ".{}.partial-{}",
            file_name.to_string_lossy(),
            std::process::id()
        ));
        if temp_path.exists() {
            tracing::warn!(
                "replacing a leftover temporary recording {} (an earlier writer crashed?)",
                temp_path.display()
            );
        }
        let file = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&temp_path)
            .map_err(|source| RecordingError::Io {
                path: path.to_path_buf(),
                action: if dir.is_dir() {
                    format!("cannot create the temporary file {}", temp_path.display())
                } else {
                    format!("the directory {} does not exist", dir.display())
                },
                source,
            })?;
        // From here on, an early return drops `this`, which deletes the temporary file.
        let mut this = SessionWriter {
            path: path.to_path_buf(),
            temp_path,
            writer: None,
            channels: HashMap::new(),
            metadata_names: BTreeSet::new(),
            attachment_names: BTreeSet::new(),
            message_buf: Vec::new(),
            finished: false,
            keep_unfinished: false,
        };
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            // Single-threaded: deterministic output and no extra threads on a shared machine.
            .compression_threads(0)
            .chunk_size(Some(CHUNK_SIZE_BYTES))
            // An empty profile: ours is not a well-known one (`mcap doctor` warns otherwise).
            .profile("")
            .library(format!(
                "fluorotrack {} ({})",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ));
        let writer = options
            .create(BufWriter::with_capacity(FILE_BUFFER_BYTES, file))
            .map_err(|e| this.mcap_error("cannot start the MCAP file", e))?;
        this.writer = Some(writer);
        Ok(this)
    }

    /// The path the recording will have once finished.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one frame as a `foxglove.RawImage` (`mono16`, little-endian, `step = 2 * width`).
    ///
    /// Log time, publish time and the image's `timestamp` are all `capture_time_ns`, so Foxglove
    /// and our replay order frames by capture. The frame's significant bits are stored once per
    /// topic in the channel metadata ([`SIGNIFICANT_BITS_KEY`]); a later frame on the same topic
    /// with other bits is refused.
    pub fn write_frame(
        &mut self,
        topic: &str,
        capture_time_ns: u64,
        frame_id: &str,
        frame: &GrayFrame,
    ) -> Result<(), RecordingError> {
        self.write_frame_ref(topic, capture_time_ns, frame_id, frame.view())
    }

    /// [`write_frame`](Self::write_frame) for a borrowed frame (e.g. one lying in shared
    /// memory), without copying it into a [`GrayFrame`] first.
    pub fn write_frame_ref(
        &mut self,
        topic: &str,
        capture_time_ns: u64,
        frame_id: &str,
        frame: FrameRef<'_>,
    ) -> Result<(), RecordingError> {
        check_frame(&frame).map_err(|detail| self.invalid(format!("topic {topic}: {detail}")))?;
        let timestamp = self.timestamp(topic, capture_time_ns)?;
        let image = raw_image_from_frame(&frame, frame_id, timestamp);
        self.write_encoded(topic, capture_time_ns, &image, Some(frame.bits))
    }

    /// Writes one pose as a `foxglove.PoseInFrame`: position in metres (the schema requires
    /// metres; the reader converts back to mm), orientation as the quaternion x, y, z, w.
    ///
    /// `pose` is `camera_from_model` with its translation in mm; `frame_id` names the frame it
    /// is expressed in (normally the camera's).
    pub fn write_pose(
        &mut self,
        topic: &str,
        time_ns: u64,
        frame_id: &str,
        pose: &Pose,
    ) -> Result<(), RecordingError> {
        let timestamp = self.timestamp(topic, time_ns)?;
        let Some(msg) = pose_in_frame_from_pose(pose, frame_id, timestamp) else {
            return Err(self.invalid(format!("topic {topic}: pose {pose} is not finite")));
        };
        self.write_encoded(topic, time_ns, &msg, None)
    }

    /// Writes any message with a schema (a Foxglove well-known type from
    /// `foxglove::messages`, or one of our own protobuf messages) on `topic`, with log time =
    /// publish time = `time_ns`. The topic's channel and schema are registered on first use;
    /// a later message of another schema on the same topic is refused.
    ///
    /// Callers stamp the message's own `timestamp` field, if it has one, with the same time.
    pub fn write_message<M: Encode>(
        &mut self,
        topic: &str,
        time_ns: u64,
        message: &M,
    ) -> Result<(), RecordingError> {
        self.write_encoded(topic, time_ns, message, None)
    }

    /// Encodes `message` into the buffer and writes it on its topic's channel.
    fn write_encoded<M: Encode>(
        &mut self,
        topic: &str,
        time_ns: u64,
        message: &M,
        bits: Option<u8>,
    ) -> Result<(), RecordingError> {
        let Some(schema) = M::get_schema() else {
            return Err(self.invalid(format!("topic {topic}: the message type has no schema")));
        };
        let channel = self.channel(topic, &schema, &M::get_message_encoding(), bits)?;
        self.message_buf.clear();
        message.encode(&mut self.message_buf).map_err(|e| {
            self.invalid(format!("topic {topic}: cannot encode {}: {e}", schema.name))
        })?;
        self.write_message_buf(topic, channel, time_ns)
    }

    /// Copies an already-encoded message (e.g. one salvaged from a crashed recording) onto
    /// `topic`, registering the channel with the given schema on first use. Sequence numbers
    /// continue the topic's own count.
    pub(crate) fn write_encoded_bytes(
        &mut self,
        topic: &str,
        schema: &foxglove::Schema,
        message_encoding: &str,
        bits: Option<u8>,
        time_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let channel = self.channel(topic, schema, message_encoding, bits)?;
        self.message_buf.clear();
        self.message_buf.extend_from_slice(data);
        self.write_message_buf(topic, channel, time_ns)
    }

    /// Ends the current chunk and hands everything written so far to the operating system,
    /// so a crash of this process (even `kill -9`) loses nothing written before the call.
    ///
    /// The file is still only a temporary one without summary; a later writer recovers it
    /// (see `recording::track::TrackWriter::create_resuming`).
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        let result = self.writer_mut()?.flush();
        result.map_err(|e| self.mcap_error("cannot flush the recording", e))
    }

    /// The temporary file being written (renamed to [`path`](Self::path) by `finish`).
    pub fn temp_path(&self) -> &Path {
        &self.temp_path
    }

    /// Keeps the temporary file, with what was written up to the last flush, if the writer
    /// is dropped unfinished (a write that failed, a stage that gave up), instead of deleting
    /// it: for a recording whose data must outlive its writer, to be salvaged or recovered.
    pub fn keep_when_unfinished(&mut self) {
        self.keep_unfinished = true;
    }

    /// Whether a metadata record of this name was written already.
    pub(crate) fn has_metadata(&self, name: &str) -> bool {
        self.metadata_names.contains(name)
    }

    /// Whether an attachment of this name was written already.
    pub(crate) fn has_attachment(&self, name: &str) -> bool {
        self.attachment_names.contains(name)
    }

    /// Writes a named metadata record (string key/value pairs), e.g. the run configuration.
    ///
    /// Names are keys: writing the same name twice is refused.
    pub fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), RecordingError> {
        if self.metadata_names.contains(name) {
            return Err(self.invalid(format!("metadata {name:?} was already written")));
        }
        let record = Metadata {
            name: name.to_owned(),
            metadata: entries.clone(),
        };
        let result = self.writer_mut()?.write_metadata(&record);
        result.map_err(|e| self.mcap_error(format!("cannot write metadata {name:?}"), e))?;
        self.metadata_names.insert(name.to_owned());
        Ok(())
    }

    /// Attaches a file (calibration, implant mesh, configuration) so the session is
    /// self-contained. `log_time_ns` is also used as the creation time, which keeps output
    /// deterministic. Names are keys: attaching the same name twice is refused.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        if self.attachment_names.contains(name) {
            return Err(self.invalid(format!("attachment {name:?} was already written")));
        }
        let attachment = mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: name.to_owned(),
            media_type: media_type.to_owned(),
            data: Cow::Borrowed(data),
        };
        let result = self.writer_mut()?.attach(&attachment);
        result.map_err(|e| self.mcap_error(format!("cannot write attachment {name:?}"), e))?;
        self.attachment_names.insert(name.to_owned());
        Ok(())
    }

    /// Completes the file (summary, indexes, CRCs), flushes and fsyncs it, and renames it into
    /// place. Returns the final path.
    ///
    /// On error the temporary file is deleted and nothing appears at the target path.
    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        let mut writer = self.writer.take().ok_or_else(|| self.no_writer())?;
        if let Err(e) = writer.finish() {
            // Do not let the writer's own Drop retry the summary.
            drop(writer.into_inner());
            return Err(self.mcap_error("cannot finish the MCAP file", e));
        }
        let buffered = writer.into_inner();
        let file = buffered
            .into_inner()
            .map_err(|e| self.io_error("cannot write the temporary file", e.into_error()))?;
        file.sync_all()
            .map_err(|e| self.io_error("cannot fsync the temporary file", e))?;
        drop(file);
        std::fs::rename(&self.temp_path, &self.path).map_err(|e| {
            self.io_error(
                format!("cannot rename {} into place", self.temp_path.display()),
                e,
            )
        })?;
        self.finished = true;
        // Make the rename itself durable; a failure here leaves a complete file, so only warn.
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty())
            && let Err(e) = File::open(dir).and_then(|d| d.sync_all())
        {
            tracing::warn!("{}: cannot fsync the directory: {e}", dir.display());
        }
        Ok(self.path.clone())
    }

    /// The channel for `topic`, registering its schema and channel on first use.
    fn channel(
        &mut self,
        topic: &str,
        schema: &foxglove::Schema,
        message_encoding: &str,
        bits: Option<u8>,
    ) -> Result<u16, RecordingError> {
        if let Some(ch) = self.channels.get(topic) {
            if ch.schema_name != schema.name {
                return Err(self.invalid(format!(
                    "topic {topic} carries {}, cannot write {} to it",
                    ch.schema_name, schema.name
                )));
            }
            if ch.bits != bits {
                return Err(self.invalid(format!(
                    "topic {topic}: frame has {} significant bits, earlier frames had {}",
                    bits.unwrap_or(0),
                    ch.bits.unwrap_or(0)
                )));
            }
            return Ok(ch.id);
        }
        let mut channel_metadata = BTreeMap::new();
        if let Some(b) = bits {
            channel_metadata.insert(SIGNIFICANT_BITS_KEY.to_owned(), b.to_string());
        }
        let writer = self.writer_mut()?;
        let registered = writer
            .add_schema(&schema.name, &schema.encoding, &schema.data)
            .and_then(|schema_id| {
                writer.add_channel(schema_id, topic, message_encoding, &channel_metadata)
            });
        let id = registered.map_err(|e| self.mcap_error(format!("cannot add topic {topic}"), e))?;
        self.channels.insert(
            topic.to_owned(),
            ChannelState {
                id,
                schema_name: schema.name.clone(),
                next_sequence: 0,
                bits,
            },
        );
        Ok(id)
    }

    /// Writes `message_buf` on a registered channel with the next sequence number.
    fn write_message_buf(
        &mut self,
        topic: &str,
        channel_id: u16,
        time_ns: u64,
    ) -> Result<(), RecordingError> {
        let sequence = self.channels.get(topic).map_or(0, |c| c.next_sequence);
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        let Some(writer) = self.writer.as_mut() else {
            return Err(self.no_writer());
        };
        let result = writer.write_to_known_channel(&header, &self.message_buf);
        result.map_err(|e| self.mcap_error(format!("cannot write to topic {topic}"), e))?;
        if let Some(c) = self.channels.get_mut(topic) {
            c.next_sequence = c.next_sequence.wrapping_add(1);
        }
        Ok(())
    }

    fn timestamp(
        &self,
        topic: &str,
        time_ns: u64,
    ) -> Result<foxglove::messages::Timestamp, RecordingError> {
        timestamp_from_ns(time_ns).ok_or_else(|| {
            self.invalid(format!(
                "topic {topic}: time {time_ns} ns is beyond what foxglove.Timestamp can hold"
            ))
        })
    }

    fn writer_mut(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, RecordingError> {
        // Only finish() (which consumes self) takes the writer, so this is always Some.
        match self.writer {
            Some(ref mut w) => Ok(w),
            None => Err(RecordingError::InvalidInput {
                path: self.path.clone(),
                detail: "the writer is closed".to_owned(),
            }),
        }
    }

    fn no_writer(&self) -> RecordingError {
        self.invalid("the writer is closed".to_owned())
    }

    fn invalid(&self, detail: String) -> RecordingError {
        RecordingError::InvalidInput {
            path: self.path.clone(),
            detail,
        }
    }

    fn mcap_error(&self, context: impl Into<String>, e: mcap::McapError) -> RecordingError {
        RecordingError::from_mcap(&self.path, context, e)
    }

    fn io_error(&self, action: impl Into<String>, source: std::io::Error) -> RecordingError {
        RecordingError::Io {
            path: self.path.clone(),
            action: action.into(),
            source,
        }
    }
}

impl Drop for SessionWriter {
    /// An unfinished recording is discarded: the temporary file is deleted, so nothing that
    /// looks like a recording is left behind; unless it is to be kept
    /// ([`keep_when_unfinished`](SessionWriter::keep_when_unfinished)).
    fn drop(&mut self) {
        if self.finished {
            return;
        }
        if let Some(writer) = self.writer.take() {
            // into_inner() skips the summary that mcap's own Drop would write; the buffered
            // bytes still go to the temporary file, which is deleted next unless it is kept.
            drop(writer.into_inner());
        }
        if self.keep_unfinished {
            tracing::warn!(
                "the unfinished recording is kept as {}: a restarted recorder salvages it, `fluorotrack recover {}` finishes it",
                self.temp_path.display(),
                self.path.display()
            );
            return;
        }
        match std::fs::remove_file(&self.temp_path) {
            Ok(()) => tracing::debug!(
                "discarded the unfinished recording {}",
                self.temp_path.display()
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => tracing::warn!(
                "cannot delete the unfinished recording {}: {e}",
                self.temp_path.display()
            ),
        }
    }
}
