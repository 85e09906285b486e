//! [`SessionReader`]: a finished recording, memory-mapped, checked on open, read lazily.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::read::{ChannelAccumulator, ChunkFlattener, Options};
use mcap::records::{AttachmentIndex, MessageHeader, Metadata, MetadataIndex, Record, op};
use mcap::sans_io::indexed_reader::ReadOrder;
use mcap::sans_io::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::{MAGIC, Summary};
use memmap2::Mmap;

use super::convert::{WireEncoding, decode_pose_in_frame, decode_raw_image};
use super::{RecordingError, SIGNIFICANT_BITS_KEY, TimedFrame, TimedPose};

/// Footer record: opcode, length, summary_start, summary_offset_start, summary_crc.
const FOOTER_RECORD_BYTES: usize = 1 + 8 + 8 + 8 + 4;
/// Data End record: opcode, length, data_section_crc.
const DATA_END_RECORD_BYTES: usize = 1 + 8 + 4;
/// Largest chunk or record we agree to decompress or hold: far above any frame we record
/// (a 1024² mono16 frame is 2 MiB) but bounded, so a corrupt length cannot exhaust memory.
const RECORD_LENGTH_LIMIT_BYTES: usize = 1 << 30;

/// One channel of a recording, as [`SessionReader::topics`] lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name.
    pub topic: String,
    /// Schema name, e.g. `foxglove.RawImage` (empty for a channel without a schema).
    pub schema_name: String,
    /// Schema encoding, e.g. `protobuf`, `jsonschema`.
    pub schema_encoding: String,
    /// Message encoding, e.g. `protobuf`, `json`.
    pub message_encoding: String,
    /// Number of messages on the channel.
    pub message_count: u64,
}

/// One attachment of a recording (without its bytes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttachmentInfo {
    /// Attachment name (e.g. `calibration/jt_intcalib.txt`).
    pub name: String,
    /// Media type (e.g. `model/stl`).
    pub media_type: String,
    /// Log time (ns).
    pub log_time_ns: u64,
    /// Size of the attached data.
    pub size_bytes: u64,
}

/// Where the message index comes from.
enum Layout {
    /// A summary with chunk indexes: lazy, log-time ordered reads through mcap's IndexedReader.
    Indexed(Box<Summary>),
    /// No usable index (no summary, or unchunked messages): messages are found by scanning the
    /// file, and come in file order.
    Linear,
}

enum AttachmentSource {
    Indexed(AttachmentIndex),
    Owned(Vec<u8>),
}

enum MetadataSource {
    Indexed(MetadataIndex),
    Owned(Metadata),
}

/// A finished recording opened for reading.
///
/// Opening maps the file and checks it (MCAP magic at both ends, footer, data-section and
/// summary CRCs), so a truncated or corrupt file is refused up front with an error naming the
/// file. Frames are then decoded lazily, one at a time, in log-time order.
///
/// The file is memory-mapped: it must not be modified while the reader is alive (recordings
/// are written once, through a temporary name, and never rewritten in place).
pub struct SessionReader {
    path: PathBuf,
    mmap: Mmap,
    layout: Layout,
    channels: BTreeMap<u16, Arc<mcap::Channel<'static>>>,
    counts: BTreeMap<u16, u64>,
    attachments: Vec<(AttachmentInfo, AttachmentSource)>,
    metadata: Vec<MetadataSource>,
}

impl SessionReader {
    /// Opens and checks a recording. Errors name the file and say what is wrong: not an MCAP,
    /// truncated (unfinished), CRC mismatch, corrupt structure.
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let io = |action: &str, source| RecordingError::Io {
            path: path.to_path_buf(),
            action: action.to_owned(),
            source,
        };
        let file = File::open(path).map_err(|e| io("cannot open the recording", e))?;
        let meta = file
            .metadata()
            .map_err(|e| io("cannot read the file size", e))?;
        if !meta.is_file() {
            return Err(RecordingError::NotMcap {
                path: path.to_path_buf(),
                detail: if meta.is_dir() {
                    "it is a directory".to_owned()
                } else {
                    "it is not a regular file".to_owned()
                },
            });
        }
        let len = meta.len();
        if len == 0 {
            return Err(RecordingError::NotMcap {
                path: path.to_path_buf(),
                detail: "the file is empty".to_owned(),
            });
        }
        // SAFETY: the map is read-only and recordings are never modified in place (they are
        // written through a temporary name and renamed); a concurrent truncation by another
        // process is outside what this reader supports, as documented on the type.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|e| io("cannot map the recording", e))?;
        let summary = check_container(path, &mmap)?;
        let mut reader = SessionReader {
            path: path.to_path_buf(),
            mmap,
            layout: Layout::Linear,
            channels: BTreeMap::new(),
            counts: BTreeMap::new(),
            attachments: Vec::new(),
            metadata: Vec::new(),
        };
        match summary {
            Some(summary) if is_indexable(&summary) => reader.load_summary(summary)?,
            _ => {
                tracing::debug!(
                    "{}: no usable chunk index; scanning the file",
                    path.display()
                );
                reader.scan()?;
            }
        }
        Ok(reader)
    }

    /// Whether messages are read through the chunk index (else by scanning the file).
    #[cfg(test)]
    pub(super) fn is_indexed(&self) -> bool {
        matches!(self.layout, Layout::Indexed(_))
    }

    /// The file this reader reads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The channels of the recording (normally one per topic), sorted by topic.
    pub fn topics(&self) -> Vec<TopicInfo> {
        let mut topics: Vec<TopicInfo> = self
            .channels
            .values()
            .map(|c| TopicInfo {
                topic: c.topic.clone(),
                schema_name: c
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                schema_encoding: c
                    .schema
                    .as_ref()
                    .map(|s| s.encoding.clone())
                    .unwrap_or_default(),
                message_encoding: c.message_encoding.clone(),
                message_count: self.counts.get(&c.id).copied().unwrap_or(0),
            })
            .collect();
        topics.sort_by(|a, b| a.topic.cmp(&b.topic));
        topics
    }

    /// The frames of one topic in log-time order, decoded lazily one at a time.
    ///
    /// Accepts `foxglove.RawImage` (protobuf or JSON) with encodings `mono8`, `8UC1`, `mono16`,
    /// `16UC1`, honouring `step` (row padding). A frame that cannot be decoded (e.g. its data
    /// length does not match `step × height`) yields one `Err` naming the topic, sequence and
    /// log time, and the iteration goes on with the next frame. A structural error in the file
    /// (a chunk that cannot be decompressed) yields one `Err` and ends the iteration.
    ///
    /// Files without a chunk index are read in file order instead.
    pub fn frames(&self, topic: &str) -> Result<Frames<'_>, RecordingError> {
        let channels = self.channels_of(topic, "foxglove.RawImage")?;
        let decoders = channels
            .iter()
            .map(|&(id, wire, channel)| {
                let bits = channel
                    .metadata
                    .get(SIGNIFICANT_BITS_KEY)
                    .and_then(|v| v.parse::<u8>().ok());
                (id, (wire, bits))
            })
            .collect();
        Ok(Frames {
            cursor: self.cursor(topic, channels.iter().map(|c| c.0).collect())?,
            decoders,
            path: &self.path,
            topic: topic.to_owned(),
        })
    }

    /// All poses of one topic (`foxglove.PoseInFrame`, protobuf or JSON) in log-time order,
    /// converted back to the library's `camera_from_model` in mm.
    ///
    /// Poses are small, so they are read at once; any undecodable pose is an error.
    pub fn poses(&self, topic: &str) -> Result<Vec<TimedPose>, RecordingError> {
        self.decode_all(topic, POSE_SCHEMA, timed_pose)
    }

    /// The messages of `topics`, read in one pass over the file: each chunk is decompressed
    /// once however many of its topics are wanted. A tracking session's chunks also hold
    /// the frame images, so one pass per topic (eight for an evaluation) made reading the
    /// results of a 120-frame replay take 2.4 s.
    pub(crate) fn read_topics(&self, topics: &[&str]) -> Result<TopicBatch, RecordingError> {
        let ids: BTreeSet<u16> = self
            .channels
            .values()
            .filter(|c| topics.contains(&c.topic.as_str()))
            .map(|c| c.id)
            .collect();
        let mut batch = TopicBatch::default();
        if ids.is_empty() {
            return Ok(batch);
        }
        let mut cursor = self.cursor(&topics.join(", "), ids)?;
        while let Some(item) = cursor.next_with(|header, data| (*header, data.to_vec())) {
            let (header, data) = item?;
            batch
                .messages
                .entry(header.channel_id)
                .or_default()
                .push((header, data));
        }
        Ok(batch)
    }

    /// [`decode_all`](Self::decode_all) of `topic` from messages read by
    /// [`read_topics`](Self::read_topics).
    pub(crate) fn decode_batch<T>(
        &self,
        batch: &TopicBatch,
        topic: &str,
        schema_name: &str,
        mut decode: impl FnMut(WireEncoding, &MessageHeader, &[u8]) -> Result<T, String>,
    ) -> Result<Vec<T>, RecordingError> {
        let mut out = Vec::new();
        for (id, wire, _) in self.channels_of(topic, schema_name)? {
            for (header, data) in batch.messages.get(&id).into_iter().flatten() {
                let value = decode(wire, header, data)
                    .map_err(|detail| bad_message(&self.path, topic, header, detail))?;
                out.push((header.log_time, value));
            }
        }
        // Stable: messages of one log time keep their file order.
        out.sort_by_key(|(t, _)| *t);
        Ok(out.into_iter().map(|(_, v)| v).collect())
    }

    /// Every message of `topic` (whose channels must carry `schema_name`) decoded by `decode`,
    /// in log-time order (stable: messages of one log time keep their file order). Any
    /// undecodable message is an error naming the topic, sequence and log time.
    ///
    /// For small per-frame messages (poses, kinematics, diagnostics) that are read at once.
    pub(crate) fn decode_all<T>(
        &self,
        topic: &str,
        schema_name: &str,
        mut decode: impl FnMut(WireEncoding, &MessageHeader, &[u8]) -> Result<T, String>,
    ) -> Result<Vec<T>, RecordingError> {
        let channels = self.channels_of(topic, schema_name)?;
        let wires: HashMap<u16, WireEncoding> =
            channels.iter().map(|&(id, wire, _)| (id, wire)).collect();
        let mut cursor = self.cursor(topic, wires.keys().copied().collect())?;
        let mut out = Vec::new();
        while let Some(item) = cursor.next_with(|header, data| {
            let wire = wires
                .get(&header.channel_id)
                .copied()
                .unwrap_or(WireEncoding::Protobuf);
            decode(wire, header, data)
                .map(|v| (header.log_time, v))
                .map_err(|detail| bad_message(&self.path, topic, header, detail))
        }) {
            out.push(item??);
        }
        // Already in log-time order when indexed; a scanned file is in file order.
        out.sort_by_key(|(t, _)| *t);
        Ok(out.into_iter().map(|(_, v)| v).collect())
    }

    /// All metadata records, by name. If a name appears twice (not written by us), the last
    /// record wins.
    pub fn metadata(&self) -> Result<BTreeMap<String, BTreeMap<String, String>>, RecordingError> {
        let mut out = BTreeMap::new();
        for source in &self.metadata {
            let record = match source {
                MetadataSource::Owned(m) => m.clone(),
                MetadataSource::Indexed(index) => {
                    self.check_range(index.offset, index.length, "metadata")?;
                    mcap::read::metadata(&self.mmap, index).map_err(|e| {
                        RecordingError::from_mcap(
                            &self.path,
                            format!("cannot read metadata {:?}", index.name),
                            e,
                        )
                    })?
                }
            };
            if out.insert(record.name.clone(), record.metadata).is_some() {
                tracing::warn!(
                    "{}: metadata {:?} appears more than once; using the last",
                    self.path.display(),
                    record.name
                );
            }
        }
        Ok(out)
    }

    /// The attachments, in file order (name, media type, time, size; no data).
    pub fn attachments(&self) -> Vec<AttachmentInfo> {
        self.attachments
            .iter()
            .map(|(info, _)| info.clone())
            .collect()
    }

    /// Names of the attachments, in file order.
    pub fn attachment_names(&self) -> Vec<String> {
        self.attachments
            .iter()
            .map(|(info, _)| info.name.clone())
            .collect()
    }

    /// The data of the first attachment called `name`, CRC-checked; `None` if there is none.
    pub fn attachment(&self, name: &str) -> Result<Option<Vec<u8>>, RecordingError> {
        let Some((_, source)) = self.attachments.iter().find(|(info, _)| info.name == name) else {
            return Ok(None);
        };
        match source {
            AttachmentSource::Owned(data) => Ok(Some(data.clone())),
            AttachmentSource::Indexed(index) => {
                self.check_range(index.offset, index.length, "attachment")?;
                let attachment = mcap::read::attachment(&self.mmap, index).map_err(|e| {
                    RecordingError::from_mcap(
                        &self.path,
                        format!("cannot read attachment {name:?}"),
                        e,
                    )
                })?;
                Ok(Some(attachment.data.into_owned()))
            }
        }
    }

    /// Takes channels, counts, attachments and metadata from the summary.
    fn load_summary(&mut self, summary: Summary) -> Result<(), RecordingError> {
        self.channels = summary
            .channels
            .iter()
            .map(|(&id, c)| (id, Arc::clone(c)))
            .collect();
        self.attachments = summary
            .attachment_indexes
            .iter()
            .map(|i| {
                (
                    AttachmentInfo {
                        name: i.name.clone(),
                        media_type: i.media_type.clone(),
                        log_time_ns: i.log_time,
                        size_bytes: i.data_size,
                    },
                    AttachmentSource::Indexed(i.clone()),
                )
            })
            .collect();
        self.metadata = summary
            .metadata_indexes
            .iter()
            .cloned()
            .map(MetadataSource::Indexed)
            .collect();
        let stats = summary.stats.clone();
        self.layout = Layout::Indexed(Box::new(summary));
        match stats {
            Some(stats) => {
                self.counts = stats.channel_message_counts;
            }
            None => {
                // No statistics record: count by reading every message once.
                let mut cursor = self.cursor("", self.channels.keys().copied().collect())?;
                let mut counts = BTreeMap::new();
                while let Some(item) = cursor.next_with(|h, _| h.channel_id) {
                    *counts.entry(item?).or_insert(0u64) += 1;
                }
                self.counts = counts;
            }
        }
        Ok(())
    }

    /// Reads channels, counts, attachments and metadata by scanning every record (files without
    /// a usable summary). Chunk CRCs are checked on the way.
    fn scan(&mut self) -> Result<(), RecordingError> {
        let path = self.path.clone();
        let corrupt = |e| RecordingError::from_mcap(&path, "cannot read the records", e);
        let records =
            ChunkFlattener::new_with_options(&self.mmap, Options::ValidateChunkCrcs.into())
                .map_err(corrupt)?;
        let mut accumulator = ChannelAccumulator::<'static>::default();
        let mut channel_ids = BTreeSet::new();
        let mut counts = BTreeMap::new();
        let mut attachments = Vec::new();
        let mut metadata = Vec::new();
        for record in records {
            match record.map_err(corrupt)? {
                Record::Schema { header, data } => accumulator
                    .add_schema(header, Cow::Owned(data.into_owned()))
                    .map_err(corrupt)?,
                Record::Channel(channel) => {
                    channel_ids.insert(channel.id);
                    accumulator.add_channel(channel).map_err(corrupt)?;
                }
                Record::Message { header, .. } => {
                    if !channel_ids.contains(&header.channel_id) {
                        return Err(corrupt(mcap::McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        )));
                    }
                    *counts.entry(header.channel_id).or_insert(0u64) += 1;
                }
                Record::Attachment { header, data, .. } => attachments.push((
                    AttachmentInfo {
                        name: header.name,
                        media_type: header.media_type,
                        log_time_ns: header.log_time,
                        size_bytes: data.len() as u64,
                    },
                    AttachmentSource::Owned(data.into_owned()),
                )),
                Record::Metadata(m) => metadata.push(MetadataSource::Owned(m)),
                Record::DataEnd(_) => break,
                _ => {}
            }
        }
        self.channels = channel_ids
            .iter()
            .filter_map(|&id| accumulator.get(id).map(|c| (id, c)))
            .collect();
        self.counts = counts;
        self.attachments = attachments;
        self.metadata = metadata;
        self.layout = Layout::Linear;
        Ok(())
    }

    /// The channels carrying `topic`, checked to hold `schema_name` in an encoding we decode.
    fn channels_of(
        &self,
        topic: &str,
        schema_name: &str,
    ) -> Result<Vec<(u16, WireEncoding, &mcap::Channel<'static>)>, RecordingError> {
        let topic_error = |detail: String| RecordingError::Topic {
            path: self.path.clone(),
            topic: topic.to_owned(),
            detail,
        };
        let mut out = Vec::new();
        for channel in self.channels.values().filter(|c| c.topic == topic) {
            let (name, schema_encoding) = channel
                .schema
                .as_ref()
                .map_or(("", ""), |s| (s.name.as_str(), s.encoding.as_str()));
            let wire = WireEncoding::of_channel(&channel.message_encoding);
            let decodable = match wire {
                Some(WireEncoding::Protobuf) => schema_encoding == "protobuf",
                Some(WireEncoding::Json) => true,
                None => false,
            };
            match wire {
                Some(wire) if name == schema_name && decodable => {
                    out.push((channel.id, wire, channel.as_ref()));
                }
                _ => {
                    return Err(topic_error(format!(
                        "carries schema {name:?} ({schema_encoding}) with {} messages; expected {schema_name} as protobuf or json",
                        channel.message_encoding
                    )));
                }
            }
        }
        if out.is_empty() {
            let mut names: Vec<&str> = self.channels.values().map(|c| c.topic.as_str()).collect();
            names.sort_unstable();
            names.dedup();
            return Err(topic_error(format!(
                "not in the recording (topics: {})",
                if names.is_empty() {
                    "none".to_owned()
                } else {
                    names.join(", ")
                }
            )));
        }
        Ok(out)
    }

    /// A cursor over the messages of the given channels (`topic` is for messages only).
    fn cursor(
        &self,
        topic: &str,
        channel_ids: BTreeSet<u16>,
    ) -> Result<MessageCursor<'_>, RecordingError> {
        let source = match &self.layout {
            Layout::Indexed(summary) => {
                let topics: BTreeSet<String> = channel_ids
                    .iter()
                    .filter_map(|id| self.channels.get(id).map(|c| c.topic.clone()))
                    .collect();
                let options = IndexedReaderOptions::new()
                    .with_order(ReadOrder::LogTime)
                    .include_topics(topics)
                    .with_record_length_limit(RECORD_LENGTH_LIMIT_BYTES);
                let reader = IndexedReader::new_with_options(summary, options).map_err(|e| {
                    RecordingError::from_mcap(&self.path, format!("cannot index topic {topic}"), e)
                })?;
                Source::Indexed(reader)
            }
            Layout::Linear => Source::Linear(
                ChunkFlattener::new_with_options(&self.mmap, Options::ValidateChunkCrcs.into())
                    .map_err(|e| {
                        RecordingError::from_mcap(&self.path, "cannot read the records", e)
                    })?,
            ),
        };
        Ok(MessageCursor {
            source,
            file: &self.mmap,
            path: &self.path,
            channel_ids,
            done: false,
        })
    }

    /// Refuses an index entry that points outside the file (mcap would panic on overflow).
    fn check_range(&self, offset: u64, length: u64, what: &str) -> Result<(), RecordingError> {
        match offset.checked_add(length) {
            Some(end) if end <= self.mmap.len() as u64 => Ok(()),
            _ => Err(RecordingError::Mcap {
                path: self.path.clone(),
                context: format!("{what} index points outside the file"),
                source: mcap::McapError::BadIndex,
            }),
        }
    }
}

/// Whether the summary lets us read messages through the chunk index: it has chunk indexes and
/// the channels they refer to (or says the file has no messages at all).
fn is_indexable(summary: &Summary) -> bool {
    let no_messages = summary.stats.as_ref().is_some_and(|s| s.message_count == 0);
    no_messages || (!summary.chunk_indexes.is_empty() && !summary.channels.is_empty())
}

/// Checks the file's frame: magic at both ends, footer record, data-section and summary CRCs.
/// Returns the summary, if the file has one.
fn check_container(path: &Path, buf: &[u8]) -> Result<Option<Summary>, RecordingError> {
    let not_mcap = |detail: &str| RecordingError::NotMcap {
        path: path.to_path_buf(),
        detail: detail.to_owned(),
    };
    let truncated = |detail: String| RecordingError::Truncated {
        path: path.to_path_buf(),
        detail,
    };
    let corrupt = |context: &str, source| RecordingError::Mcap {
        path: path.to_path_buf(),
        context: context.to_owned(),
        source,
    };
    if !buf.starts_with(MAGIC) {
        if buf.len() < MAGIC.len() && MAGIC.starts_with(buf) {
            return Err(truncated(format!("only {} bytes", buf.len())));
        }
        return Err(not_mcap("it does not start with the MCAP magic bytes"));
    }
    let min_len = 2 * MAGIC.len() + FOOTER_RECORD_BYTES;
    if buf.len() < min_len || !buf.ends_with(MAGIC) {
        return Err(truncated(format!(
            "{} bytes and no footer/end magic",
            buf.len()
        )));
    }
    let footer_start = buf.len() - MAGIC.len() - FOOTER_RECORD_BYTES;
    let footer_record = &buf[footer_start..buf.len() - MAGIC.len()];
    if footer_record[0] != op::FOOTER || footer_record[1..9] != 20u64.to_le_bytes() {
        return Err(corrupt(
            "no footer record before the end magic",
            mcap::McapError::BadFooter,
        ));
    }
    let footer = mcap::read::footer(buf).map_err(|e| corrupt("cannot read the footer", e))?;
    let data_end_end = if footer.summary_start == 0 {
        footer_start
    } else {
        match usize::try_from(footer.summary_start) {
            Ok(s) if s >= MAGIC.len() && s <= footer_start => s,
            _ => {
                return Err(corrupt(
                    "footer's summary offset lies outside the file",
                    mcap::McapError::BadFooter,
                ));
            }
        }
    };
    // Data-section CRC: every byte from the start of the file up to the Data End record.
    match data_end_end.checked_sub(DATA_END_RECORD_BYTES) {
        Some(data_end)
            if data_end >= MAGIC.len()
                && buf[data_end] == op::DATA_END
                && buf[data_end + 1..data_end + 9] == 4u64.to_le_bytes() =>
        {
            let mut stored = [0u8; 4];
            stored.copy_from_slice(&buf[data_end + 9..data_end + 13]);
            let stored = u32::from_le_bytes(stored);
            if stored != 0 {
                let computed = crc32fast::hash(&buf[..data_end]);
                if computed != stored {
                    return Err(RecordingError::CrcMismatch {
                        path: path.to_path_buf(),
                        what: "data section",
                        stored,
                        computed,
                    });
                }
            }
        }
        _ => tracing::debug!(
            "{}: no Data End record where expected; data CRC not checked",
            path.display()
        ),
    }
    // Summary CRC: from the summary start through the footer's summary_offset_start field.
    if footer.summary_start != 0 && footer.summary_crc != 0 {
        let covered_end = footer_start + 1 + 8 + 8 + 8;
        let computed = crc32fast::hash(&buf[data_end_end..covered_end]);
        if computed != footer.summary_crc {
            return Err(RecordingError::CrcMismatch {
                path: path.to_path_buf(),
                what: "summary section",
                stored: footer.summary_crc,
                computed,
            });
        }
    }
    Summary::read(buf).map_err(|e| RecordingError::from_mcap(path, "cannot read the summary", e))
}

/// Where a cursor gets its messages.
enum Source<'a> {
    Indexed(IndexedReader),
    Linear(ChunkFlattener<'a>),
}

/// Walks the messages of some channels, handing each to a closure (messages borrow the
/// reader's decompressed chunk, so they cannot be returned by an ordinary iterator).
/// Schema of pose topics.
pub(crate) const POSE_SCHEMA: &str = "foxglove.PoseInFrame";

/// A `foxglove.PoseInFrame` message with its log time and sequence.
pub(crate) fn timed_pose(
    wire: WireEncoding,
    header: &MessageHeader,
    data: &[u8],
) -> Result<TimedPose, String> {
    decode_pose_in_frame(wire, data).map(|p| TimedPose {
        log_time_ns: header.log_time,
        sequence: header.sequence,
        timestamp_ns: p.timestamp_ns,
        frame_id: p.frame_id,
        pose: p.pose,
    })
}

/// Messages of some topics, by channel, in log-time order ([`SessionReader::read_topics`]).
#[derive(Debug, Default)]
pub(crate) struct TopicBatch {
    messages: HashMap<u16, Vec<(MessageHeader, Vec<u8>)>>,
}

struct MessageCursor<'a> {
    source: Source<'a>,
    file: &'a [u8],
    path: &'a Path,
    channel_ids: BTreeSet<u16>,
    done: bool,
}

impl MessageCursor<'_> {
    /// Calls `f` on the next message; `None` at the end. An `Err` is a structural problem
    /// (after which the cursor is finished), not a problem with one message.
    fn next_with<T>(
        &mut self,
        f: impl FnOnce(&MessageHeader, &[u8]) -> T,
    ) -> Option<Result<T, RecordingError>> {
        if self.done {
            return None;
        }
        let path = self.path;
        let fail = |done: &mut bool, context: String, e| {
            *done = true;
            Some(Err(RecordingError::from_mcap(path, context, e)))
        };
        match &mut self.source {
            Source::Indexed(reader) => loop {
                let event = match reader.next_event() {
                    None => {
                        self.done = true;
                        return None;
                    }
                    Some(Err(e)) => return fail(&mut self.done, "cannot read messages".into(), e),
                    Some(Ok(event)) => event,
                };
                match event {
                    IndexedReadEvent::ReadChunkRequest { offset, length } => {
                        let chunk = usize::try_from(offset)
                            .ok()
                            .and_then(|start| Some(start..start.checked_add(length)?))
                            .and_then(|range| self.file.get(range));
                        let Some(chunk) = chunk else {
                            return fail(
                                &mut self.done,
                                format!(
                                    "chunk at offset {offset} ({length} bytes) lies outside the file"
                                ),
                                mcap::McapError::BadIndex,
                            );
                        };
                        if let Err(e) = reader.insert_chunk_record_data(offset, chunk) {
                            return fail(
                                &mut self.done,
                                format!("cannot decompress the chunk at offset {offset}"),
                                e,
                            );
                        }
                    }
                    IndexedReadEvent::Message { header, data } => {
                        return Some(Ok(f(&header, data)));
                    }
                }
            },
            Source::Linear(records) => loop {
                match records.next() {
                    None | Some(Ok(Record::DataEnd(_))) => {
                        self.done = true;
                        return None;
                    }
                    Some(Err(e)) => return fail(&mut self.done, "cannot read messages".into(), e),
                    Some(Ok(Record::Message { header, data }))
                        if self.channel_ids.contains(&header.channel_id) =>
                    {
                        return Some(Ok(f(&header, &data)));
                    }
                    Some(Ok(_)) => {}
                }
            },
        }
    }
}

/// An error about one message, naming the file, topic, sequence and log time.
fn bad_message(path: &Path, topic: &str, header: &MessageHeader, detail: String) -> RecordingError {
    RecordingError::BadMessage {
        path: path.to_path_buf(),
        topic: topic.to_owned(),
        sequence: header.sequence,
        log_time_ns: header.log_time,
        detail,
    }
}

/// The frames of one topic, decoded one at a time; see [`SessionReader::frames`].
///
/// Each item is one frame or the error that frame raised; an error on one frame does not end
/// the iteration.
pub struct Frames<'a> {
    cursor: MessageCursor<'a>,
    /// Per channel: wire encoding and declared significant bits.
    decoders: HashMap<u16, (WireEncoding, Option<u8>)>,
    path: &'a Path,
    topic: String,
}

impl Iterator for Frames<'_> {
    type Item = Result<TimedFrame, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        let (decoders, path, topic) = (&self.decoders, self.path, self.topic.as_str());
        let item = self.cursor.next_with(|header, data| {
            let Some(&(wire, bits)) = decoders.get(&header.channel_id) else {
                return Err(bad_message(
                    path,
                    topic,
                    header,
                    format!("message on unexpected channel {}", header.channel_id),
                ));
            };
            decode_raw_image(wire, data, bits)
                .map(|img| TimedFrame {
                    log_time_ns: header.log_time,
                    sequence: header.sequence,
                    timestamp_ns: img.timestamp_ns,
                    frame_id: img.frame_id,
                    frame: img.frame,
                })
                .map_err(|detail| bad_message(path, topic, header, detail))
        })?;
        Some(item.and_then(|frame| frame))
    }
}
