//! A recorded session as the tracker and the replay path see it: frames of one topic in
//! capture order, plus whatever the file says about how they were taken (calibration,
//! distortion, implant models) and, for synthetic sessions, the ground truth.
//!
//! Everything except the frames is optional, so an MCAP written by another tool that only
//! carries `foxglove.RawImage` frames on some topic opens too; the caller then supplies the
//! calibration and models from elsewhere.

use std::path::Path;

use crate::imaging::Fluoroscope;
use crate::imaging::distortion::DistortionFile;
use crate::imaging::jointtrack::parse_intcalib;
use crate::model::stl::parse_stl;
use crate::model::{Component, TriMesh};
use crate::recording::{
    Frames, RecordingError, SessionReader, TimedFrame, TimedPose, TopicInfo, names, topics,
};

/// Schema name of the frames a session can be read from.
const RAW_IMAGE_SCHEMA: &str = "foxglove.RawImage";

/// A recording opened for its frames on `frames_topic`.
pub struct RecordedSession {
    reader: SessionReader,
    frames_topic: TopicInfo,
}

/// How many decodable frames [`RecordedSession::frame_size`] looks at.
const SIZE_SAMPLE_FRAMES: usize = 5;

impl RecordedSession {
    /// Opens `path` and checks that `frames_topic` carries `foxglove.RawImage` messages (the
    /// error lists the image topics the file does have).
    pub fn open(path: &Path, frames_topic: &str) -> Result<Self, RecordingError> {
        let reader = SessionReader::open(path)?;
        let all = reader.topics();
        let found = all.iter().find(|t| t.topic == frames_topic).cloned();
        match found {
            Some(t) if t.schema_name == RAW_IMAGE_SCHEMA => Ok(Self {
                reader,
                frames_topic: t,
            }),
            Some(t) => Err(RecordingError::Topic {
                path: path.to_path_buf(),
                topic: frames_topic.to_string(),
                detail: format!(
                    "carries {} messages, not {RAW_IMAGE_SCHEMA} frames",
                    t.schema_name
                ),
            }),
            None => {
                let images: Vec<String> = all
                    .iter()
                    .filter(|t| t.schema_name == RAW_IMAGE_SCHEMA)
                    .map(|t| format!("{} ({} frames)", t.topic, t.message_count))
                    .collect();
                Err(RecordingError::Topic {
                    path: path.to_path_buf(),
                    topic: frames_topic.to_string(),
                    detail: if images.is_empty() {
                        "no such topic, and the file has no foxglove.RawImage topic at all".into()
                    } else {
                        format!("no such topic; image topics: {}", images.join(", "))
                    },
                })
            }
        }
    }

    /// Opens a session recorded by `fluorotrack synth` or the tracker (frames on
    /// [`topics::RAW_FRAMES`]).
    pub fn open_default(path: &Path) -> Result<Self, RecordingError> {
        Self::open(path, topics::RAW_FRAMES)
    }

    /// The underlying reader (topics, metadata, attachments).
    pub fn reader(&self) -> &SessionReader {
        &self.reader
    }

    /// The frames topic.
    pub fn frames_topic(&self) -> &TopicInfo {
        &self.frames_topic
    }

    /// Number of frame messages on the topic (including any that fail to decode).
    pub fn frame_count(&self) -> u64 {
        self.frames_topic.message_count
    }

    /// The frames in capture (log-time) order, decoded one at a time; a bad frame is one
    /// `Err` item and the rest still come.
    pub fn frames(&self) -> Result<Frames<'_>, RecordingError> {
        self.reader.frames(&self.frames_topic.topic)
    }

    /// Frame `index` (0-based, capture order) of the topic; the error says how many there are.
    pub fn frame(&self, index: usize) -> Result<TimedFrame, RecordingError> {
        match self.frames()?.nth(index) {
            Some(f) => f,
            None => Err(RecordingError::Topic {
                path: self.reader.path().to_path_buf(),
                topic: self.frames_topic.topic.clone(),
                detail: format!(
                    "has {} frames, no frame {index}",
                    self.frames_topic.message_count
                ),
            }),
        }
    }

    fn text_attachment(&self, name: &str) -> Result<Option<String>, RecordingError> {
        match self.reader.attachment(name)? {
            None => Ok(None),
            Some(bytes) => {
                String::from_utf8(bytes)
                    .map(Some)
                    .map_err(|_| RecordingError::InvalidInput {
                        path: self.reader.path().to_path_buf(),
                        detail: format!("attachment {name} is not UTF-8 text"),
                    })
            }
        }
    }

    fn invalid(&self, detail: String) -> RecordingError {
        RecordingError::InvalidInput {
            path: self.reader.path().to_path_buf(),
            detail,
        }
    }

    /// The fluoroscope calibration stored with the session (`JT_INTCALIB` attachment), sized
    /// like the first frame; `None` if the file has none.
    pub fn calibration(&self) -> Result<Option<Fluoroscope>, RecordingError> {
        let Some(text) = self.text_attachment(names::CALIBRATION_ATTACHMENT)? else {
            return Ok(None);
        };
        let (w, h) = self.frame_size()?;
        let where_ = self.reader.path().join(names::CALIBRATION_ATTACHMENT);
        parse_intcalib(&text, &where_, w, h)
            .map(Some)
            .map_err(|e| self.invalid(e.to_string()))
    }

    /// The image-intensifier distortion model stored with the session; `None` if the file
    /// has none.
    pub fn distortion(&self) -> Result<Option<DistortionFile>, RecordingError> {
        let Some(text) = self.text_attachment(names::DISTORTION_ATTACHMENT)? else {
            return Ok(None);
        };
        let file: DistortionFile = toml::from_str(&text).map_err(|e| {
            self.invalid(format!("attachment {}: {e}", names::DISTORTION_ATTACHMENT))
        })?;
        file.model
            .validate_for(file.width_px, file.height_px)
            .map_err(|e| {
                self.invalid(format!("attachment {}: {e}", names::DISTORTION_ATTACHMENT))
            })?;
        let (w, h) = self.frame_size()?;
        if (w, h) != (file.width_px, file.height_px) {
            return Err(self.invalid(format!(
                "attachment {} describes {}×{} images but the frames are {w}×{h}",
                names::DISTORTION_ATTACHMENT,
                file.width_px,
                file.height_px,
            )));
        }
        Ok(Some(file))
    }

    /// The session's frame size: the most common among the first `SIZE_SAMPLE_FRAMES`
    /// frames that decode (the first such on a tie). One bad or odd-sized first frame then
    /// neither stops the session nor sizes it: the replay skips it and reports why.
    pub fn frame_size(&self) -> Result<(u32, u32), RecordingError> {
        let mut sizes = Vec::new();
        let mut first_error = None;
        for f in self.frames()? {
            match f {
                Ok(f) => sizes.push((f.frame.width, f.frame.height)),
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
            if sizes.len() == SIZE_SAMPLE_FRAMES {
                break;
            }
        }
        crate::imaging::most_common_size(sizes).ok_or_else(|| {
            first_error.unwrap_or_else(|| {
                self.invalid("there are no frames to size the calibration".into())
            })
        })
    }

    /// The implant model stored with the session; `None` if the file has none.
    pub fn implant(&self, component: Component) -> Result<Option<TriMesh>, RecordingError> {
        let name = match component {
            Component::Femoral => names::FEMORAL_MODEL_ATTACHMENT,
            Component::Tibial => names::TIBIAL_MODEL_ATTACHMENT,
        };
        let Some(bytes) = self.reader.attachment(name)? else {
            return Ok(None);
        };
        let where_ = self.reader.path().join(name);
        let mesh = parse_stl(&bytes, &where_).map_err(|e| self.invalid(e.to_string()))?;
        mesh.validate(&where_.display().to_string())
            .map_err(|e| self.invalid(e.to_string()))?;
        Ok(Some(mesh))
    }

    /// Ground-truth poses of a component (synthetic sessions); empty if the file has none.
    pub fn ground_truth(&self, component: Component) -> Result<Vec<TimedPose>, RecordingError> {
        let topic = match component {
            Component::Femoral => topics::GROUND_TRUTH_FEMORAL_POSE,
            Component::Tibial => topics::GROUND_TRUTH_TIBIAL_POSE,
        };
        if self.reader.topics().iter().any(|t| t.topic == topic) {
            self.reader.poses(topic)
        } else {
            Ok(Vec::new())
        }
    }
}
