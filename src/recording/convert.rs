//! Conversions between the library's types and the Foxglove messages stored in a recording:
//! [`GrayFrame`] ↔ `foxglove.RawImage`, [`Pose`] (mm) ↔ `foxglove.PoseInFrame` (m), nanosecond
//! times ↔ `foxglove.Timestamp`, for both protobuf and JSON message encodings.
//!
//! Decoding errors are plain strings: the reader wraps them with the file, topic, sequence and
//! log time of the message.

use foxglove::messages::{
    Pose as FoxglovePose, PoseInFrame, Quaternion as FoxgloveQuaternion, RawImage, Timestamp,
    Vector3 as FoxgloveVector3,
};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use super::GrayFrame;
use crate::imaging::FrameRef;
use crate::pose::Pose;

/// Millimetres per metre: the API speaks mm, `PoseInFrame` requires m.
const MM_PER_M: f64 = 1000.0;

/// How far a stored quaternion's norm may stray from 1 before it is refused rather than
/// renormalised (other tools write single-precision rounding; a zero quaternion is an error).
const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Nanoseconds per second.
const NS_PER_S: u64 = 1_000_000_000;

/// How a channel's messages are serialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum WireEncoding {
    /// `message_encoding = "protobuf"` with a protobuf schema (what we write).
    Protobuf,
    /// `message_encoding = "json"`, `bytes` fields base64 (some tools' debug channels).
    Json,
}

impl WireEncoding {
    /// The encoding of a channel, or `None` if we cannot decode it.
    pub(crate) fn of_channel(message_encoding: &str) -> Option<Self> {
        match message_encoding {
            "protobuf" => Some(Self::Protobuf),
            "json" => Some(Self::Json),
            _ => None,
        }
    }
}

/// `foxglove.Timestamp` for a nanosecond time; `None` past the year 2106 (u32 seconds).
pub(crate) fn timestamp_from_ns(time_ns: u64) -> Option<Timestamp> {
    let sec = u32::try_from(time_ns / NS_PER_S).ok()?;
    // The remainder is below 1e9, so it fits and the timestamp is already normalised.
    let nsec = (time_ns % NS_PER_S) as u32;
    Timestamp::new_checked(sec, nsec)
}

/// Nanoseconds of a (possibly unnormalised) timestamp read from a file.
fn ns_from_sec_nsec(sec: u64, nsec: u64) -> Option<u64> {
    sec.checked_mul(NS_PER_S)?.checked_add(nsec)
}

/// Checks a frame before it is written: size, bit depth, and that no sample exceeds the bits.
pub(crate) fn check_frame(frame: &FrameRef<'_>) -> Result<(), String> {
    if frame.bits == 0 || frame.bits > 16 {
        return Err(format!(
            "frame has {} significant bits; 1 to 16 are supported",
            frame.bits
        ));
    }
    let expected = u64::from(frame.width) * u64::from(frame.height);
    if frame.pixels.len() as u64 != expected {
        return Err(format!(
            "frame of {}×{} has {} samples, expected {expected}",
            frame.width,
            frame.height,
            frame.pixels.len()
        ));
    }
    if frame.width.checked_mul(2).is_none() {
        return Err(format!("frame width {} is too large", frame.width));
    }
    let max = frame.pixels.iter().copied().max().unwrap_or(0);
    if frame.bits < 16 && u32::from(max) >= 1u32 << frame.bits {
        return Err(format!(
            "sample value {max} does not fit the frame's {} significant bits",
            frame.bits
        ));
    }
    Ok(())
}

/// Builds the `mono16` RawImage of a checked frame (little-endian samples, `step = 2 * width`).
pub(crate) fn raw_image_from_frame(
    frame: &FrameRef<'_>,
    frame_id: &str,
    timestamp: Timestamp,
) -> RawImage {
    let mut data = Vec::with_capacity(frame.pixels.len() * 2);
    for &p in frame.pixels {
        data.extend_from_slice(&p.to_le_bytes());
    }
    RawImage {
        timestamp: Some(timestamp),
        frame_id: frame_id.to_owned(),
        width: frame.width,
        height: frame.height,
        encoding: "mono16".to_owned(),
        // check_frame() has verified that 2 * width fits.
        step: frame.width.saturating_mul(2),
        data: data.into(),
    }
}

/// The fields of a RawImage the reader needs, whichever encoding it came in.
pub(crate) struct DecodedImage {
    /// Message timestamp (ns), if present.
    pub timestamp_ns: Option<u64>,
    /// `frame_id`.
    pub frame_id: String,
    /// Decoded samples.
    pub frame: GrayFrame,
}

/// The JSON form of `foxglove.Time` (`{"sec": .., "nsec": ..}`).
#[derive(Deserialize)]
struct JsonTime {
    #[serde(default)]
    sec: u64,
    #[serde(default)]
    nsec: u64,
}

impl JsonTime {
    fn ns(&self) -> Result<u64, String> {
        ns_from_sec_nsec(self.sec, self.nsec)
            .ok_or_else(|| format!("timestamp {}.{:09} s is out of range", self.sec, self.nsec))
    }
}

/// The JSON form of `foxglove.RawImage` (`data` base64, as Foxglove's JSON schema says).
#[derive(Deserialize)]
struct JsonRawImage {
    timestamp: Option<JsonTime>,
    #[serde(default)]
    frame_id: String,
    #[serde(default)]
    width: u32,
    #[serde(default)]
    height: u32,
    #[serde(default)]
    encoding: String,
    #[serde(default)]
    step: u32,
    #[serde(default)]
    data: String,
}

/// Decodes one RawImage message into a frame.
///
/// `significant_bits` is the channel's [`super::SIGNIFICANT_BITS_KEY`] value, if any.
pub(crate) fn decode_raw_image(
    encoding: WireEncoding,
    message: &[u8],
    significant_bits: Option<u8>,
) -> Result<DecodedImage, String> {
    match encoding {
        WireEncoding::Protobuf => {
            let img = <RawImage as prost::Message>::decode(message)
                .map_err(|e| format!("not a valid protobuf foxglove.RawImage: {e}"))?;
            let frame = gray_from_raw(
                img.width,
                img.height,
                &img.encoding,
                img.step,
                &img.data,
                significant_bits,
            )?;
            let timestamp_ns = img.timestamp.map(|t| t.total_nanos());
            Ok(DecodedImage {
                timestamp_ns,
                frame_id: img.frame_id,
                frame,
            })
        }
        WireEncoding::Json => {
            let img: JsonRawImage = serde_json::from_slice(message)
                .map_err(|e| format!("not a valid JSON foxglove.RawImage: {e}"))?;
            let data = decode_base64(img.data.as_bytes())
                .map_err(|e| format!("RawImage data is not valid base64: {e}"))?;
            let frame = gray_from_raw(
                img.width,
                img.height,
                &img.encoding,
                img.step,
                &data,
                significant_bits,
            )?;
            let timestamp_ns = img.timestamp.as_ref().map(JsonTime::ns).transpose()?;
            Ok(DecodedImage {
                timestamp_ns,
                frame_id: img.frame_id,
                frame,
            })
        }
    }
}

/// Samples of a grey RawImage, honouring `step` (row padding).
fn gray_from_raw(
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
    significant_bits: Option<u8>,
) -> Result<GrayFrame, String> {
    let (bytes_per_sample, native_bits): (usize, u8) = match encoding {
        "mono8" | "8UC1" => (1, 8),
        "mono16" | "16UC1" => (2, 16),
        other => {
            return Err(format!(
                "RawImage encoding {other:?} is not a grey format (mono8, 8UC1, mono16, 16UC1)"
            ));
        }
    };
    if width == 0 || height == 0 {
        return Err(format!("RawImage is {width}×{height}: empty"));
    }
    let (width_px, height_px) = (width as usize, height as usize);
    let step_bytes = step as usize;
    let row_bytes = width_px
        .checked_mul(bytes_per_sample)
        .ok_or_else(|| format!("RawImage width {width} is too large"))?;
    if step_bytes < row_bytes {
        return Err(format!(
            "RawImage step {step} is less than width × bytes per sample = {row_bytes}"
        ));
    }
    let expected = step_bytes
        .checked_mul(height_px)
        .ok_or_else(|| format!("RawImage of {height} rows of {step} bytes is too large"))?;
    if data.len() != expected {
        return Err(format!(
            "RawImage data has {} bytes, expected step × height = {step} × {height} = {expected}",
            data.len()
        ));
    }
    let bits = match significant_bits {
        Some(b) if (1..=native_bits).contains(&b) => b,
        _ => native_bits,
    };
    let mut pixels = Vec::with_capacity(width_px * height_px);
    for row in data.chunks_exact(step_bytes) {
        let row = &row[..row_bytes];
        if bytes_per_sample == 1 {
            pixels.extend(row.iter().map(|&v| u16::from(v)));
        } else {
            pixels.extend(
                row.chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]])),
            );
        }
    }
    if bits < native_bits {
        let max = pixels.iter().copied().max().unwrap_or(0);
        if u32::from(max) >= 1u32 << bits {
            return Err(format!(
                "sample value {max} exceeds the topic's {bits} significant bits"
            ));
        }
    }
    Ok(GrayFrame {
        width,
        height,
        bits,
        pixels,
    })
}

/// Builds a PoseInFrame (metres) from a pose (millimetres); `None` if it is not finite.
pub(crate) fn pose_in_frame_from_pose(
    pose: &Pose,
    frame_id: &str,
    timestamp: Timestamp,
) -> Option<PoseInFrame> {
    let t_mm = pose.translation.vector;
    let q = pose.rotation.quaternion();
    if !t_mm.iter().all(|v| v.is_finite()) || !q.coords.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(PoseInFrame {
        timestamp: Some(timestamp),
        frame_id: frame_id.to_owned(),
        pose: Some(FoxglovePose {
            position: Some(FoxgloveVector3 {
                x: t_mm.x / MM_PER_M,
                y: t_mm.y / MM_PER_M,
                z: t_mm.z / MM_PER_M,
            }),
            orientation: Some(FoxgloveQuaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            }),
        }),
    })
}

/// The fields of a PoseInFrame the reader needs, whichever encoding it came in.
pub(crate) struct DecodedPose {
    /// Message timestamp (ns), if present.
    pub timestamp_ns: Option<u64>,
    /// `frame_id`.
    pub frame_id: String,
    /// `camera_from_model`, mm.
    pub pose: Pose,
}

#[derive(Deserialize)]
struct JsonVector3 {
    #[serde(default)]
    x: f64,
    #[serde(default)]
    y: f64,
    #[serde(default)]
    z: f64,
}

#[derive(Deserialize)]
struct JsonQuaternion {
    #[serde(default)]
    x: f64,
    #[serde(default)]
    y: f64,
    #[serde(default)]
    z: f64,
    #[serde(default = "one")]
    w: f64,
}

fn one() -> f64 {
    1.0
}

#[derive(Deserialize)]
struct JsonPose {
    position: Option<JsonVector3>,
    orientation: Option<JsonQuaternion>,
}

#[derive(Deserialize)]
struct JsonPoseInFrame {
    timestamp: Option<JsonTime>,
    #[serde(default)]
    frame_id: String,
    pose: Option<JsonPose>,
}

/// Decodes one PoseInFrame message back to millimetres.
///
/// A missing orientation is the identity (Foxglove's default); a quaternion whose norm is not
/// close to 1 (e.g. all zeros) is refused rather than guessed at.
pub(crate) fn decode_pose_in_frame(
    encoding: WireEncoding,
    message: &[u8],
) -> Result<DecodedPose, String> {
    let (timestamp_ns, frame_id, position_m, orientation) = match encoding {
        WireEncoding::Protobuf => {
            let msg = <PoseInFrame as prost::Message>::decode(message)
                .map_err(|e| format!("not a valid protobuf foxglove.PoseInFrame: {e}"))?;
            let pose = msg.pose.unwrap_or_default();
            let p = pose.position.unwrap_or_default();
            let q = pose.orientation.map(|q| (q.x, q.y, q.z, q.w));
            (
                msg.timestamp.map(|t| t.total_nanos()),
                msg.frame_id,
                Vector3::new(p.x, p.y, p.z),
                q,
            )
        }
        WireEncoding::Json => {
            let msg: JsonPoseInFrame = serde_json::from_slice(message)
                .map_err(|e| format!("not a valid JSON foxglove.PoseInFrame: {e}"))?;
            let (p, q) = match msg.pose {
                Some(pose) => (pose.position, pose.orientation),
                None => (None, None),
            };
            let p = p.map_or(Vector3::zeros(), |p| Vector3::new(p.x, p.y, p.z));
            (
                msg.timestamp.as_ref().map(JsonTime::ns).transpose()?,
                msg.frame_id,
                p,
                q.map(|q| (q.x, q.y, q.z, q.w)),
            )
        }
    };
    if !position_m.iter().all(|v| v.is_finite()) {
        return Err(format!("pose position {position_m:?} m is not finite"));
    }
    let rotation = match orientation {
        None => UnitQuaternion::identity(),
        Some((x, y, z, w)) => {
            let q = Quaternion::new(w, x, y, z);
            let norm = q.norm();
            if !norm.is_finite() || (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                return Err(format!(
                    "orientation (x {x}, y {y}, z {z}, w {w}) is not a unit quaternion (norm {norm})"
                ));
            }
            UnitQuaternion::from_quaternion(q)
        }
    };
    let pose = Isometry3::from_parts(Translation3::from(position_m * MM_PER_M), rotation);
    Ok(DecodedPose {
        timestamp_ns,
        frame_id,
        pose,
    })
}

/// Standard base64 (RFC 4648, with or without `=` padding), as JSON-encoded `bytes` fields use.
///
/// Small and local rather than a dependency: only JSON-encoded debug channels need it.
pub(crate) fn decode_base64(text: &[u8]) -> Result<Vec<u8>, String> {
    fn value(c: u8) -> Option<u32> {
        match c {
            b'A'..=b'Z' => Some(u32::from(c - b'A')),
            b'a'..=b'z' => Some(u32::from(c - b'a') + 26),
            b'0'..=b'9' => Some(u32::from(c - b'0') + 52),
            b'+' => Some(62),
            b'/' => Some(63),
            _ => None,
        }
    }
    let unpadded = {
        let mut end = text.len();
        while end > 0 && text[end - 1] == b'=' {
            end -= 1;
        }
        if text.len() - end > 2 {
            return Err("too much '=' padding".to_owned());
        }
        &text[..end]
    };
    if unpadded.len() % 4 == 1 {
        return Err(format!("length {} is impossible", text.len()));
    }
    let mut out = Vec::with_capacity(unpadded.len() / 4 * 3 + 2);
    for (group_index, group) in unpadded.chunks(4).enumerate() {
        let mut acc = 0u32;
        for (i, &c) in group.iter().enumerate() {
            let v = value(c).ok_or_else(|| {
                format!(
                    "character {:?} at offset {}",
                    char::from(c),
                    group_index * 4 + i
                )
            })?;
            acc |= v << (18 - 6 * i);
        }
        let bytes = acc.to_be_bytes();
        // 4 characters → 3 bytes, 3 → 2, 2 → 1.
        out.extend_from_slice(&bytes[1..group.len()]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_known_vectors() {
        let cases: [(&str, &[u8]); 7] = [
            ("", b""),
            ("Zg==", b"f"),
            ("Zm8=", b"fo"),
            ("Zm9v", b"foo"),
            ("Zm9vYg", b"foob"),
            ("Zm9vYmE=", b"fooba"),
            ("Zm9vYmFy", b"foobar"),
        ];
        for (text, bytes) in cases {
            assert_eq!(
                decode_base64(text.as_bytes()).as_deref(),
                Ok(bytes),
                "{text}"
            );
        }
        assert_eq!(
            decode_base64(b"//79").as_deref(),
            Ok(&[0xff, 0xfe, 0xfd][..])
        );
        assert!(decode_base64(b"Zm9v!").is_err());
        assert!(decode_base64(b"Z").is_err());
        assert!(decode_base64(b"Zg===").is_err());
    }

    #[test]
    fn timestamps_split_into_seconds_and_nanoseconds() {
        let t = timestamp_from_ns(12_345_678_901).expect("in range");
        assert_eq!((t.sec(), t.nsec()), (12, 345_678_901));
        assert_eq!(t.total_nanos(), 12_345_678_901);
        assert!(timestamp_from_ns(u64::MAX).is_none());
    }

    #[test]
    fn padded_mono8_rows_are_unpacked() {
        // 3×2 mono8 with step 5: two padding bytes per row that must be skipped.
        let data = [1u8, 2, 3, 99, 99, 4, 5, 6, 99, 99];
        let f = gray_from_raw(3, 2, "mono8", 5, &data, None).expect("valid");
        assert_eq!(f.pixels, vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(f.bits, 8);
        // One byte short of step × height.
        let err = gray_from_raw(3, 2, "mono8", 5, &data[..9], None).expect_err("short");
        assert!(err.contains("expected step × height"), "{err}");
        let err = gray_from_raw(3, 2, "mono8", 2, &data[..4], None).expect_err("step");
        assert!(err.contains("less than width"), "{err}");
        let err = gray_from_raw(3, 2, "rgb8", 9, &[0; 18], None).expect_err("colour");
        assert!(err.contains("not a grey format"), "{err}");
    }

    #[test]
    fn mono16_is_little_endian_and_bits_are_enforced() {
        let data = [0x34u8, 0x02, 0xff, 0x0f];
        let f = gray_from_raw(2, 1, "16UC1", 4, &data, Some(12)).expect("valid");
        assert_eq!(f.pixels, vec![0x0234, 0x0fff]);
        assert_eq!(f.bits, 12);
        // 0x1234 = 4660 needs 13 bits: refused under a 12-bit declaration.
        let err = gray_from_raw(2, 1, "mono16", 4, &[0x34, 0x12, 0, 0], Some(12));
        assert!(err.is_err());
        // A nonsensical declaration falls back to the encoding's depth.
        let f = gray_from_raw(2, 1, "mono16", 4, &data, Some(40)).expect("valid");
        assert_eq!(f.bits, 16);
    }

    #[test]
    fn json_raw_image_and_pose_decode() {
        let img = br#"{"timestamp":{"sec":2,"nsec":5},"frame_id":"det","width":2,"height":1,
                       "encoding":"mono8","step":2,"data":"AQI="}"#;
        let d = decode_raw_image(WireEncoding::Json, img, None).expect("valid");
        assert_eq!(d.frame.pixels, vec![1, 2]);
        assert_eq!(d.timestamp_ns, Some(2_000_000_005));
        assert_eq!(d.frame_id, "det");

        let pose = br#"{"frame_id":"camera","pose":{"position":{"x":0.001,"y":0,"z":-0.9},
                        "orientation":{"x":0,"y":0,"z":0,"w":1}}}"#;
        let p = decode_pose_in_frame(WireEncoding::Json, pose).expect("valid");
        assert!((p.pose.translation.vector - Vector3::new(1.0, 0.0, -900.0)).norm() < 1e-9);
        assert_eq!(p.timestamp_ns, None);

        let zero_q = br#"{"pose":{"orientation":{"x":0,"y":0,"z":0,"w":0}}}"#;
        let err = decode_pose_in_frame(WireEncoding::Json, zero_q)
            .err()
            .unwrap_or_default();
        assert!(err.contains("not a unit quaternion"), "{err}");
    }

    #[test]
    fn frame_checks_catch_size_and_bit_errors() {
        let mut f = GrayFrame {
            width: 2,
            height: 2,
            bits: 12,
            pixels: vec![0, 1, 2, 4095],
        };
        assert!(check_frame(&f.view()).is_ok());
        f.pixels[0] = 4096;
        assert!(check_frame(&f.view()).is_err());
        f.pixels.pop();
        assert!(check_frame(&f.view()).is_err());
        f.bits = 0;
        assert!(check_frame(&f.view()).is_err());
    }
}
