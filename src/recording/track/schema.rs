//! Our own protobuf messages of a tracking session: `fluorotrack.Kinematics` on
//! [`topics::KINEMATICS`](crate::recording::topics::KINEMATICS) and `fluorotrack.Diagnostics`
//! on [`topics::DIAGNOSTICS`](crate::recording::topics::DIAGNOSTICS).
//!
//! Why hand-written prost messages with an explicit descriptor instead of
//! `#[derive(foxglove::Encode)]`: the derive's wire layout is documented as an implementation
//! detail that may change between SDK versions, and we must read our recordings back (evaluate,
//! replay comparisons). Here the field numbers are fixed in one place, the same struct decodes
//! what it encodes, and the schema embedded in the file (a `FileDescriptorSet`) is built from
//! the same table, so Foxglove and the Python reader decode every field. A unit test checks
//! that the descriptor and the prost attributes agree.

use foxglove::prost_types::field_descriptor_proto::{Label, Type};
use foxglove::prost_types::{
    DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet,
};

/// Protobuf package of our messages.
const PACKAGE: &str = "fluorotrack";

/// Knee kinematics of one frame (Grood–Suntay JCS, [`crate::kinematics`]): degrees and mm
/// because this is an output edge that Foxglove plots directly.
#[derive(Clone, PartialEq, prost::Message)]
pub struct KinematicsMessage {
    /// Frame index of the tracked sequence.
    #[prost(uint64, tag = "1")]
    pub frame_index: u64,
    /// Capture time (ns), also the message's log time.
    #[prost(uint64, tag = "2")]
    pub capture_time_ns: u64,
    /// `right` or `left`: the side the signs refer to.
    #[prost(string, tag = "3")]
    pub side: String,
    /// Flexion (+) / extension (deg).
    #[prost(double, tag = "4")]
    pub flexion_deg: f64,
    /// Varus (+) / valgus (deg).
    #[prost(double, tag = "5")]
    pub varus_deg: f64,
    /// Tibial internal (+) / external rotation (deg).
    #[prost(double, tag = "6")]
    pub internal_rotation_deg: f64,
    /// Lateral (+) shift of the tibia (mm).
    #[prost(double, tag = "7")]
    pub lateral_shift_mm: f64,
    /// Anterior (+) drawer of the tibia (mm).
    #[prost(double, tag = "8")]
    pub anterior_drawer_mm: f64,
    /// Distraction (+) / compression along the tibial axis (mm).
    #[prost(double, tag = "9")]
    pub distraction_mm: f64,
}

/// One component's registration figures in a [`DiagnosticsMessage`].
#[derive(Clone, PartialEq, prost::Message)]
pub struct ComponentDiagnosticsMessage {
    /// Whether the frame has a refined pose of this component.
    #[prost(bool, tag = "1")]
    pub has_refined_pose: bool,
    /// Whether it has a conventional (pre-refinement) pose.
    #[prost(bool, tag = "2")]
    pub has_conventional_pose: bool,
    /// RMSD of the refined fit (mm, Eq. 1); NaN without a fit.
    #[prost(double, tag = "3")]
    pub rmsd_mm: f64,
    /// RMSD of the conventional fit (mm).
    #[prost(double, tag = "4")]
    pub conventional_rmsd_mm: f64,
    /// LM iterations.
    #[prost(uint32, tag = "5")]
    pub iterations: u32,
    /// Contour points the registration used.
    #[prost(uint32, tag = "6")]
    pub points: u32,
    /// Contour points assigned to the component.
    #[prost(uint32, tag = "7")]
    pub contour_points: u32,
    /// Why there is no (refined) pose; empty when there is one.
    #[prost(string, tag = "8")]
    pub failure: String,
    /// Where the fit's start pose came from (motion model, re-centring); empty if unknown.
    #[prost(string, tag = "9")]
    pub start: String,
}

/// Time one pipeline stage spent on the frame.
#[derive(Clone, PartialEq, prost::Message)]
pub struct StageLatencyMessage {
    /// Stage name, e.g. `correction`, `registration/femoral`.
    #[prost(string, tag = "1")]
    pub stage: String,
    /// Time in the stage (ns).
    #[prost(uint64, tag = "2")]
    pub latency_ns: u64,
}

/// Per-frame diagnostics of the tracker.
#[derive(Clone, PartialEq, prost::Message)]
pub struct DiagnosticsMessage {
    /// Frame index of the tracked sequence.
    #[prost(uint64, tag = "1")]
    pub frame_index: u64,
    /// Capture time (ns), also the message's log time.
    #[prost(uint64, tag = "2")]
    pub capture_time_ns: u64,
    /// Femoral component.
    #[prost(message, optional, tag = "3")]
    pub femoral: Option<ComponentDiagnosticsMessage>,
    /// Tibial component.
    #[prost(message, optional, tag = "4")]
    pub tibial: Option<ComponentDiagnosticsMessage>,
    /// Per-stage latency, in pipeline order.
    #[prost(message, repeated, tag = "5")]
    pub stages: Vec<StageLatencyMessage>,
    /// Capture → recorded (ns).
    #[prost(uint64, tag = "6")]
    pub capture_to_record_ns: u64,
    /// Frames the capture adapter dropped so far.
    #[prost(uint64, tag = "7")]
    pub dropped_frames_total: u64,
    /// Frames lost in the pipeline so far.
    #[prost(uint64, tag = "8")]
    pub lost_frames_total: u64,
    /// Free-text note (e.g. a warm-start re-initialisation); empty for none.
    #[prost(string, tag = "9")]
    pub note: String,
    /// Where the frame came from (its file for image sequences); empty when not known.
    #[prost(string, tag = "10")]
    pub source: String,
}

/// One field of a descriptor: name, number, type, repeated, message type name.
type FieldSpec = (&'static str, i32, Type, bool, Option<&'static str>);

const KINEMATICS_FIELDS: &[FieldSpec] = &[
    ("frame_index", 1, Type::Uint64, false, None),
    ("capture_time_ns", 2, Type::Uint64, false, None),
    ("side", 3, Type::String, false, None),
    ("flexion_deg", 4, Type::Double, false, None),
    ("varus_deg", 5, Type::Double, false, None),
    ("internal_rotation_deg", 6, Type::Double, false, None),
    ("lateral_shift_mm", 7, Type::Double, false, None),
    ("anterior_drawer_mm", 8, Type::Double, false, None),
    ("distraction_mm", 9, Type::Double, false, None),
];

const COMPONENT_FIELDS: &[FieldSpec] = &[
    ("has_refined_pose", 1, Type::Bool, false, None),
    ("has_conventional_pose", 2, Type::Bool, false, None),
    ("rmsd_mm", 3, Type::Double, false, None),
    ("conventional_rmsd_mm", 4, Type::Double, false, None),
    ("iterations", 5, Type::Uint32, false, None),
    ("points", 6, Type::Uint32, false, None),
    ("contour_points", 7, Type::Uint32, false, None),
    ("failure", 8, Type::String, false, None),
    ("start", 9, Type::String, false, None),
];

const STAGE_FIELDS: &[FieldSpec] = &[
    ("stage", 1, Type::String, false, None),
    ("latency_ns", 2, Type::Uint64, false, None),
];

const DIAGNOSTICS_FIELDS: &[FieldSpec] = &[
    ("frame_index", 1, Type::Uint64, false, None),
    ("capture_time_ns", 2, Type::Uint64, false, None),
    (
        "femoral",
        3,
        Type::Message,
        false,
        Some(".fluorotrack.ComponentDiagnostics"),
    ),
    (
        "tibial",
        4,
        Type::Message,
        false,
        Some(".fluorotrack.ComponentDiagnostics"),
    ),
    (
        "stages",
        5,
        Type::Message,
        true,
        Some(".fluorotrack.StageLatency"),
    ),
    ("capture_to_record_ns", 6, Type::Uint64, false, None),
    ("dropped_frames_total", 7, Type::Uint64, false, None),
    ("lost_frames_total", 8, Type::Uint64, false, None),
    ("note", 9, Type::String, false, None),
    ("source", 10, Type::String, false, None),
];

fn message_descriptor(name: &str, fields: &[FieldSpec]) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.to_owned()),
        field: fields
            .iter()
            .map(
                |&(field, number, ty, repeated, type_name)| FieldDescriptorProto {
                    name: Some(field.to_owned()),
                    number: Some(number),
                    label: Some(if repeated {
                        Label::Repeated as i32
                    } else {
                        Label::Optional as i32
                    }),
                    r#type: Some(ty as i32),
                    type_name: type_name.map(str::to_owned),
                    json_name: Some(field.to_owned()),
                    ..Default::default()
                },
            )
            .collect(),
        ..Default::default()
    }
}

/// A schema of one file holding `messages`, the first of which is the schema's message.
fn schema(file: &str, messages: Vec<DescriptorProto>) -> Option<foxglove::Schema> {
    let top = messages.first()?.name.clone()?;
    let set = FileDescriptorSet {
        file: vec![FileDescriptorProto {
            name: Some(file.to_owned()),
            package: Some(PACKAGE.to_owned()),
            syntax: Some("proto3".to_owned()),
            message_type: messages,
            ..Default::default()
        }],
    };
    Some(foxglove::Schema::new(
        format!("{PACKAGE}.{top}"),
        "protobuf",
        prost::Message::encode_to_vec(&set),
    ))
}

macro_rules! impl_encode {
    ($ty:ty, $schema:expr) => {
        impl foxglove::Encode for $ty {
            type Error = prost::EncodeError;

            fn get_schema() -> Option<foxglove::Schema> {
                $schema
            }

            fn get_message_encoding() -> String {
                "protobuf".to_owned()
            }

            fn encode(&self, buf: &mut impl foxglove::bytes::BufMut) -> Result<(), Self::Error> {
                prost::Message::encode(self, buf)
            }

            fn encoded_len(&self) -> Option<usize> {
                Some(prost::Message::encoded_len(self))
            }
        }
    };
}

impl_encode!(
    KinematicsMessage,
    schema(
        "fluorotrack/kinematics.proto",
        vec![message_descriptor("Kinematics", KINEMATICS_FIELDS)],
    )
);

impl_encode!(
    DiagnosticsMessage,
    schema(
        "fluorotrack/diagnostics.proto",
        vec![
            message_descriptor("Diagnostics", DIAGNOSTICS_FIELDS),
            message_descriptor("ComponentDiagnostics", COMPONENT_FIELDS),
            message_descriptor("StageLatency", STAGE_FIELDS),
        ],
    )
);

/// Schema name of [`KinematicsMessage`].
pub const KINEMATICS_SCHEMA: &str = "fluorotrack.Kinematics";
/// Schema name of [`DiagnosticsMessage`].
pub const DIAGNOSTICS_SCHEMA: &str = "fluorotrack.Diagnostics";

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Encode;
    use prost::Message;

    /// Encodes one field alone with the descriptor's number and wire type, by hand, and
    /// checks that prost decodes it into the expected field: the descriptor table and the
    /// prost attributes cannot drift apart unnoticed.
    fn tag_bytes(number: i32, ty: Type) -> Vec<u8> {
        let wire = match ty {
            Type::Double => 1,
            Type::String | Type::Message => 2,
            _ => 0,
        };
        let mut out = Vec::new();
        prost::encoding::encode_varint(((number as u64) << 3) | wire, &mut out);
        match ty {
            Type::Double => out.extend_from_slice(&2.5f64.to_le_bytes()),
            Type::String => out.extend_from_slice(&[1, b'x']),
            Type::Message => out.push(0),
            _ => out.push(1),
        }
        out
    }

    #[test]
    fn descriptors_match_the_prost_fields() {
        for &(name, number, ty, _, _) in KINEMATICS_FIELDS {
            let m = KinematicsMessage::decode(tag_bytes(number, ty).as_slice()).expect(name);
            assert_ne!(
                m,
                KinematicsMessage::default(),
                "{name} did not land in a field"
            );
            let text = format!("{m:?}");
            assert!(text.contains(&format!("{name}: ")), "{name}: {text}");
            let expected = match ty {
                Type::Double => format!("{name}: 2.5"),
                Type::String => format!("{name}: \"x\""),
                _ => format!("{name}: 1"),
            };
            assert!(text.contains(&expected), "{name}: {text}");
        }
        for &(name, number, ty, _, _) in COMPONENT_FIELDS {
            let m =
                ComponentDiagnosticsMessage::decode(tag_bytes(number, ty).as_slice()).expect(name);
            let text = format!("{m:?}");
            let expected = match ty {
                Type::Double => format!("{name}: 2.5"),
                Type::String => format!("{name}: \"x\""),
                Type::Bool => format!("{name}: true"),
                _ => format!("{name}: 1"),
            };
            assert!(text.contains(&expected), "{name}: {text}");
        }
        for &(name, number, ty, _, _) in DIAGNOSTICS_FIELDS {
            let m = DiagnosticsMessage::decode(tag_bytes(number, ty).as_slice()).expect(name);
            assert_ne!(
                m,
                DiagnosticsMessage::default(),
                "{name} did not land in a field"
            );
        }
    }

    #[test]
    fn schemas_name_the_messages_and_parse() {
        for (schema, name) in [
            (KinematicsMessage::get_schema(), KINEMATICS_SCHEMA),
            (DiagnosticsMessage::get_schema(), DIAGNOSTICS_SCHEMA),
        ] {
            let schema = schema.expect("schema");
            assert_eq!(schema.name, name);
            assert_eq!(schema.encoding, "protobuf");
            let set = FileDescriptorSet::decode(schema.data.as_ref()).expect("descriptor set");
            assert_eq!(set.file.len(), 1);
        }
    }
}
