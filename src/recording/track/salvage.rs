//! Salvaging the temporary file of a crashed recorder ([`super::TrackWriter::create_resuming`]).
//!
//! A writer killed after a [`flush`](super::TrackWriter::flush) leaves `.NAME.partial-PID`:
//! the MCAP header, metadata, attachments and every finished chunk, then possibly part of a
//! chunk, and no summary. The linear record reader walks it up to the first record that does
//! not parse (the torn chunk); everything before is complete and CRC-checked.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record;
use memmap2::Mmap;
use prost::Message;

use super::schema::DiagnosticsMessage;
use crate::recording::{RecordingError, SIGNIFICANT_BITS_KEY, SessionWriter, topics};

/// What [`super::TrackWriter::create_resuming`] recovered.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ResumeReport {
    /// The temporary files of earlier writers that were salvaged (and then deleted).
    pub salvaged_files: Vec<PathBuf>,
    /// Frame indices whose results (`/diagnostics`) the salvaged files held: resume after
    /// the largest.
    pub frame_indices: BTreeSet<u64>,
    /// The running lost-frame total of the latest of those frames (its `/diagnostics`): a
    /// resumed recorder continues counting from it.
    pub lost_frames_total: u64,
    /// Of those frames, the ones with both refined poses.
    pub frames_tracked: u64,
    /// Of those frames, the ones written as lost in the pipeline ([`super::is_lost_failure`]).
    /// The rest of `lost_frames_total` are frames an earlier restart lost without writing
    /// them, which count as recorded all the same (the capture's credits).
    pub lost_frames_in_file: u64,
    /// Raw frames (`/fluoro/raw`) recovered.
    pub raw_frames: u64,
    /// Messages copied, all topics.
    pub messages: u64,
    /// Messages left out because an identical one (topic, log time, bytes) was already copied
    /// (a salvage that itself crashed leaves its copy and the original).
    pub duplicates_skipped: u64,
    /// Attachments and metadata records copied (those the new session did not write itself).
    pub attachments_and_metadata: u64,
    /// Latest log time among the recovered messages (ns).
    pub last_log_time_ns: Option<u64>,
    /// Per file, where reading stopped and why (a torn last chunk is the normal case).
    pub notes: Vec<String>,
}

/// A leftover temporary file to salvage.
pub(super) struct Leftover {
    path: PathBuf,
}

/// Finds `.NAME.partial-PID` siblings of `path` whose writer no longer runs (or is this
/// process, whose own temporary name the new writer is about to reuse: that one is moved
/// aside to `.NAME.salvage-PID` first), oldest first. `.NAME.salvage-PID` files of an
/// interrupted earlier salvage are included too.
pub(super) fn claim_leftovers(path: &Path) -> Result<Vec<Leftover>, RecordingError> {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return Err(RecordingError::InvalidInput {
            path: path.to_path_buf(),
            detail: "the recording path has no file name".to_owned(),
        });
    };
    let dir = crate::files::directory_of(path);
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        // A missing directory: create() reports it.
        Err(_) => return Ok(Vec::new()),
    };
    let own_pid = std::process::id();
    let prefixes = [format!(".{name}.partial-"), format!(".{name}.salvage-")];
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().into_owned();
        let Some((kind, pid)) = prefixes.iter().enumerate().find_map(|(kind, prefix)| {
            let pid = file_name
                .strip_prefix(prefix.as_str())?
                .parse::<u32>()
                .ok()?;
            Some((kind, pid))
        }) else {
            continue;
        };
        if pid != own_pid && process_is_running(pid) {
            tracing::warn!(
                "{}: another writer (pid {pid}) is still recording to this path; not touching its file",
                path.display()
            );
            continue;
        }
        let mut p = entry.path();
        if kind == 0 && pid == own_pid {
            let aside = dir.join(format!(".{name}.salvage-{pid}"));
            std::fs::rename(&p, &aside).map_err(|source| RecordingError::Io {
                path: path.to_path_buf(),
                action: format!("cannot move {} aside for salvage", p.display()),
                source,
            })?;
            p = aside;
        }
        let modified = entry.metadata().and_then(|m| m.modified()).ok();
        found.push((modified, p));
    }
    found.sort();
    Ok(found
        .into_iter()
        .map(|(_, path)| Leftover { path })
        .collect())
}

/// Whether a process of this id exists (a zombie counts: its parent has not reaped it).
fn process_is_running(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: kill with signal 0 sends nothing; it only checks that the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Copies every record that decodes from the leftovers into `w` (see
/// [`super::TrackWriter::create_resuming`]), the `/implants` scene only with `copy_scene`
/// (a resuming session writes its own; the old one's would be a second copy).
pub(super) fn copy_into(
    w: &mut SessionWriter,
    target: &Path,
    leftovers: &[Leftover],
    copy_scene: bool,
) -> Result<ResumeReport, RecordingError> {
    let mut report = ResumeReport::default();
    let mut seen: HashSet<u128> = HashSet::new();
    let skip_topics: &[&str] = if copy_scene { &[] } else { &[topics::IMPLANTS] };
    for leftover in leftovers {
        let io = |action: &str, source| RecordingError::Io {
            path: target.to_path_buf(),
            action: format!("{action} {}", leftover.path.display()),
            source,
        };
        let file = File::open(&leftover.path).map_err(|e| io("cannot open", e))?;
        // SAFETY: the file belongs to a writer that no longer runs (or was moved aside by
        // this process), so nothing modifies it while it is mapped.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| io("cannot map", e))?;
        if !map.starts_with(mcap::MAGIC) {
            report.notes.push(format!(
                "{}: not an MCAP file, left in place",
                leftover.path.display()
            ));
            continue;
        }
        let records = ChunkFlattener::new_with_options(
            &map,
            Options::IgnoreEndMagic | Options::ValidateChunkCrcs,
        );
        let mut records = match records {
            Ok(r) => r,
            Err(e) => {
                report
                    .notes
                    .push(format!("{}: {e}", leftover.path.display()));
                continue;
            }
        };
        let mut schemas: HashMap<u16, foxglove::Schema> = HashMap::new();
        let mut channels: HashMap<u16, mcap::records::Channel> = HashMap::new();
        let mut copied = 0u64;
        let stop = loop {
            let record = match records.next() {
                None => break "end of the file".to_owned(),
                Some(Err(e)) => break format!("stopped at an unreadable record ({e})"),
                Some(Ok(r)) => r,
            };
            match record {
                Record::Schema { header, data } => {
                    schemas.insert(
                        header.id,
                        foxglove::Schema::new(header.name, header.encoding, data.into_owned()),
                    );
                }
                Record::Channel(c) => {
                    channels.insert(c.id, c);
                }
                Record::Message { header, data } => {
                    let Some(channel) = channels.get(&header.channel_id) else {
                        break format!(
                            "stopped at a message on unknown channel {}",
                            header.channel_id
                        );
                    };
                    let Some(schema) = schemas.get(&channel.schema_id) else {
                        break format!("stopped at topic {} without a schema", channel.topic);
                    };
                    if skip_topics.contains(&channel.topic.as_str()) {
                        continue;
                    }
                    let key = {
                        let mut h = xxhash_rust::xxh3::Xxh3::new();
                        h.update(channel.topic.as_bytes());
                        h.update(&header.log_time.to_le_bytes());
                        h.update(&data);
                        h.digest128()
                    };
                    if !seen.insert(key) {
                        report.duplicates_skipped += 1;
                        continue;
                    }
                    let bits = channel
                        .metadata
                        .get(SIGNIFICANT_BITS_KEY)
                        .and_then(|b| b.parse::<u8>().ok());
                    w.write_encoded_bytes(
                        &channel.topic,
                        schema,
                        &channel.message_encoding,
                        bits,
                        header.log_time,
                        &data,
                    )?;
                    copied += 1;
                    report.messages += 1;
                    report.last_log_time_ns = report.last_log_time_ns.max(Some(header.log_time));
                    if channel.topic == topics::DIAGNOSTICS {
                        if let Ok(d) = DiagnosticsMessage::decode(data.as_ref()) {
                            // Duplicates were skipped above, so each frame counts once.
                            if report
                                .frame_indices
                                .last()
                                .is_none_or(|&l| d.frame_index > l)
                            {
                                report.lost_frames_total = d.lost_frames_total;
                            }
                            if report.frame_indices.insert(d.frame_index) {
                                let components = [&d.femoral, &d.tibial];
                                if components
                                    .iter()
                                    .all(|c| c.as_ref().is_some_and(|c| c.has_refined_pose))
                                {
                                    report.frames_tracked += 1;
                                }
                                if components.iter().any(|c| {
                                    c.as_ref()
                                        .is_some_and(|c| super::is_lost_failure(&c.failure))
                                }) {
                                    report.lost_frames_in_file += 1;
                                }
                            }
                        }
                    } else if channel.topic == topics::RAW_FRAMES {
                        report.raw_frames += 1;
                    }
                }
                Record::Attachment { header, data, .. } if !w.has_attachment(&header.name) => {
                    w.attach(&header.name, &header.media_type, header.log_time, &data)?;
                    report.attachments_and_metadata += 1;
                }
                Record::Metadata(m) if !w.has_metadata(&m.name) => {
                    w.write_metadata(&m.name, &m.metadata)?;
                    report.attachments_and_metadata += 1;
                }
                Record::DataEnd(_) => break "end of the data section".to_owned(),
                _ => {}
            }
        };
        tracing::info!(
            "{}: salvaged {copied} messages from {} ({stop})",
            target.display(),
            leftover.path.display()
        );
        report.notes.push(format!(
            "{}: {copied} messages, {stop}",
            leftover.path.display()
        ));
        report.salvaged_files.push(leftover.path.clone());
    }
    Ok(report)
}

/// Deletes the salvaged files (a failure only warns: the data is in the new file).
pub(super) fn remove(leftovers: &[Leftover], report: &ResumeReport) {
    for l in leftovers
        .iter()
        .filter(|l| report.salvaged_files.contains(&l.path))
    {
        if let Err(e) = std::fs::remove_file(&l.path) {
            tracing::warn!("cannot delete the salvaged {}: {e}", l.path.display());
        }
    }
}
