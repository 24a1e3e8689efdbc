//! The messages on the wire: serde structs whose fields follow the `.msg` files in order, so that they encode
//! as the CDR that rclpy, rclcpp and every DDS peer of those types read and write.

use serde::{Deserialize, Serialize};

/// The ROS 2 distribution whose interfaces these types are (ros2-client's `jazzy` feature): recordings say so,
/// and the nodes set it for ros2-client where the environment does not.
pub const ROS_DISTRO: &str = "jazzy";

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn now() -> Time {
        let d = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        Time { sec: d.as_secs() as i32, nanosec: d.subsec_nanos() }
    }

    /// Now, or a nanosecond after `last` if the clock has not passed it: stamps that tell each
    /// observation apart by the stamp alone.
    pub fn now_after(last: Time) -> Time {
        Time::now().later_than(last)
    }

    /// This time, or a nanosecond after `last` if it is not later.
    pub fn later_than(self, last: Time) -> Time {
        if (self.sec, self.nanosec) > (last.sec, last.nanosec) {
            return self;
        }
        if last.nanosec + 1 >= 1_000_000_000 { Time { sec: last.sec + 1, nanosec: 0 } } else { Time { nanosec: last.nanosec + 1, ..last } }
    }

    pub fn from_nanos(nanos: u64) -> Time {
        Time { sec: (nanos / 1_000_000_000) as i32, nanosec: (nanos % 1_000_000_000) as u32 }
    }

    /// Nanoseconds since the epoch.
    pub fn as_nanos(self) -> u64 {
        (self.sec.max(0) as u64) * 1_000_000_000 + self.nanosec as u64
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    /// A header without a frame, for what is not a pose: observations, actions, joint states, status.
    pub fn at(stamp: Time) -> Self {
        Self { stamp, frame_id: String::new() }
    }
}

/// `fql_msgs/msg/Observation`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub header: Header,
    pub observation: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub episode: u64,
    pub step: u32,
    pub session: u64,
}

/// `fql_msgs/msg/Action`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Action {
    pub header: Header,
    pub action: Vec<f64>,
    pub q: f64,
}

/// `fql_msgs/msg/TrainingStatus`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingStatus {
    pub header: Header,
    pub step: u64,
    pub episode: u64,
    pub episode_returns: Vec<f64>,
    pub loss_names: Vec<String>,
    pub loss_values: Vec<f64>,
    pub evaluation_step: u64,
    pub evaluation_returns: Vec<f64>,
    pub steps_per_second: f64,
    pub dropped_transitions: u64,
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// `std_msgs/msg/MultiArrayDimension`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}

/// `std_msgs/msg/MultiArrayLayout`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
}

/// `std_msgs/msg/Float64MultiArray`: what a ros2_control `forward_command_controller` takes on its
/// `commands` topic, one value per joint it commands.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64MultiArray {
    pub layout: MultiArrayLayout,
    pub data: Vec<f64>,
}

impl Float64MultiArray {
    /// A vector: one dimension of `label`, as long as `data`.
    pub fn vector(label: &str, data: Vec<f64>) -> Float64MultiArray {
        let n = data.len() as u32;
        let dim = vec![MultiArrayDimension { label: label.into(), size: n, stride: n }];
        Float64MultiArray { layout: MultiArrayLayout { dim, data_offset: 0 }, data }
    }
}

/// `geometry_msgs/msg/Point` (and `Vector3`, which has the same fields).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`: x, y, z, w (MuJoCo orders w first).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `rosgraph_msgs/msg/Clock`: simulated time, as simulators publish it on `/clock`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}

/// `geometry_msgs/msg/Transform`: a child frame's origin and orientation in its parent's frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` is the parent frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`, what `/tf` carries.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// A `float64[36]` row-major 6×6 covariance: a fixed array, so CDR carries its 36 values without a length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Covariance([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Values;
        impl<'de> serde::de::Visitor<'de> for Values {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Covariance, A::Error> {
                let mut c = [0.0; 36];
                for (i, v) in c.iter_mut().enumerate() {
                    *v = seq.next_element()?.ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(c))
            }
        }
        d.deserialize_tuple(36, Values)
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/msg/Odometry`: the pose in `header.frame_id` (the world, `odom`), the twist in `child_frame_id`
/// (the base body's own frame).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `lifecycle_msgs/msg/State`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LifecycleState {
    pub id: u8,
    pub label: String,
}

/// `lifecycle_msgs/msg/Transition`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LifecycleTransition {
    pub id: u8,
    pub label: String,
}

/// `lifecycle_msgs/msg/TransitionDescription`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionDescription {
    pub transition: LifecycleTransition,
    pub start_state: LifecycleState,
    pub goal_state: LifecycleState,
}

/// `lifecycle_msgs/msg/TransitionEvent`, published on `~/transition_event` at each state change.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionEvent {
    /// Nanoseconds since the epoch.
    pub timestamp: u64,
    pub transition: LifecycleTransition,
    pub start_state: LifecycleState,
    pub goal_state: LifecycleState,
}

/// The request of a service whose request has no fields: ROS 2 gives such a message one placeholder byte.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EmptyRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// `lifecycle_msgs/srv/GetState`'s response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetStateResponse {
    pub current_state: LifecycleState,
}

/// `lifecycle_msgs/srv/ChangeState`'s request.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateRequest {
    pub transition: LifecycleTransition,
}

/// `lifecycle_msgs/srv/ChangeState`'s response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateResponse {
    pub success: bool,
}

/// `lifecycle_msgs/srv/GetAvailableStates`'s response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetAvailableStatesResponse {
    pub available_states: Vec<LifecycleState>,
}

/// `lifecycle_msgs/srv/GetAvailableTransitions`'s response (also `~/get_transition_graph`'s).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetAvailableTransitionsResponse {
    pub available_transitions: Vec<TransitionDescription>,
}

impl ros2_client::Message for EmptyRequest {}
impl ros2_client::Message for GetStateResponse {}
impl ros2_client::Message for ChangeStateRequest {}
impl ros2_client::Message for ChangeStateResponse {}
impl ros2_client::Message for GetAvailableStatesResponse {}
impl ros2_client::Message for GetAvailableTransitionsResponse {}

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// [`DiagnosticStatus::OK`], `WARN`, `ERROR` or `STALE`.
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// `diagnostic_msgs/msg/DiagnosticArray`, as robot monitors read it on `/diagnostics`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// `fql_msgs/msg/Unsure`: one served action's unsure scores and what was done about them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Unsure {
    pub header: Header,
    pub action_surprise: f64,
    pub critic_gap: f64,
    pub state_distance: f64,
    pub action_surprise_quantile: f64,
    pub critic_gap_quantile: f64,
    pub state_distance_quantile: f64,
    pub quantile: f64,
    pub threshold: f64,
    pub unsure: bool,
    pub consecutive: u32,
    pub fallback: bool,
    pub model_step: u64,
}

/// `fql_msgs/srv/GetAction`'s request.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GetActionRequest {
    pub observation: Vec<f64>,
}

/// `fql_msgs/srv/GetAction`'s response.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GetActionResponse {
    pub success: bool,
    pub message: String,
    pub action: Vec<f64>,
    pub q: f64,
    pub model_step: u64,
}

impl ros2_client::Message for GetActionRequest {}
impl ros2_client::Message for GetActionResponse {}

/// `fql_msgs/srv/GetActionUnsure`'s response (its request is [`GetActionRequest`]'s layout).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GetActionUnsureResponse {
    pub success: bool,
    pub message: String,
    pub action: Vec<f64>,
    pub q: f64,
    pub model_step: u64,
    pub unsure: Unsure,
}

impl ros2_client::Message for GetActionUnsureResponse {}

/// The `.srv` text of `fql_msgs/srv/GetAction`.
pub const GET_ACTION_SRV: &str = include_str!("../msg/srv/GetAction.srv");
/// The `.srv` text of `fql_msgs/srv/GetActionUnsure`.
pub const GET_ACTION_UNSURE_SRV: &str = include_str!("../msg/srv/GetActionUnsure.srv");

/// A ROS 2 message type: its package, name and `.msg` definition.
pub trait RosType {
    const PACKAGE: &'static str;
    const NAME: &'static str;
    /// The `.msg` text of the type itself.
    const DEFINITION: &'static str;
    /// The types it uses, each once, depth first (`pkg/Name`, definition).
    const DEPENDENCIES: &'static [(&'static str, &'static str)] = &[HEADER, TIME];

    /// `pkg/msg/Name`, as ROS 2 tools and bag files name it.
    fn type_name() -> String {
        format!("{}/msg/{}", Self::PACKAGE, Self::NAME)
    }

    /// The `ros2msg` schema of MCAP and ros2 bag: the definition, then each dependency under a line of 80
    /// `=` and `MSG: pkg/Name`.
    fn ros2msg_schema() -> String {
        let mut text = Self::DEFINITION.trim_end().to_string();
        for (name, definition) in Self::DEPENDENCIES {
            text.push_str(&format!("\n{}\nMSG: {name}\n{}", "=".repeat(80), definition.trim_end()));
        }
        text.push('\n');
        text
    }
}

const HEADER: (&str, &str) = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n");
const TIME: (&str, &str) = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n");

macro_rules! ros_type {
    ($t:ty, $pkg:literal, $name:literal, $definition:expr) => {
        impl RosType for $t {
            const PACKAGE: &'static str = $pkg;
            const NAME: &'static str = $name;
            const DEFINITION: &'static str = $definition;
        }
    };
}
ros_type!(Observation, "fql_msgs", "Observation", include_str!("../msg/msg/Observation.msg"));
ros_type!(Action, "fql_msgs", "Action", include_str!("../msg/msg/Action.msg"));
ros_type!(TrainingStatus, "fql_msgs", "TrainingStatus", include_str!("../msg/msg/TrainingStatus.msg"));
ros_type!(Unsure, "fql_msgs", "Unsure", include_str!("../msg/msg/Unsure.msg"));
ros_type!(JointState, "sensor_msgs", "JointState", "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n");

const MULTI_ARRAY_LAYOUT: (&str, &str) = ("std_msgs/MultiArrayLayout", "MultiArrayDimension[] dim\nuint32 data_offset\n");
const MULTI_ARRAY_DIMENSION: (&str, &str) = ("std_msgs/MultiArrayDimension", "string label\nuint32 size\nuint32 stride\n");
impl RosType for Float64MultiArray {
    const PACKAGE: &'static str = "std_msgs";
    const NAME: &'static str = "Float64MultiArray";
    const DEFINITION: &'static str = "MultiArrayLayout layout\nfloat64[] data\n";
    const DEPENDENCIES: &'static [(&'static str, &'static str)] = &[MULTI_ARRAY_LAYOUT, MULTI_ARRAY_DIMENSION];
}

const POSE_WITH_COVARIANCE: (&str, &str) = ("geometry_msgs/PoseWithCovariance", "Pose pose\nfloat64[36] covariance\n");
const POSE: (&str, &str) = ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n");
const POINT: (&str, &str) = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n");
const QUATERNION: (&str, &str) = ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n");
const TWIST_WITH_COVARIANCE: (&str, &str) = ("geometry_msgs/TwistWithCovariance", "Twist twist\nfloat64[36] covariance\n");
const TWIST: (&str, &str) = ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n");
const VECTOR3: (&str, &str) = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n");
impl RosType for Odometry {
    const PACKAGE: &'static str = "nav_msgs";
    const NAME: &'static str = "Odometry";
    const DEFINITION: &'static str = "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n";
    const DEPENDENCIES: &'static [(&'static str, &'static str)] =
        &[HEADER, TIME, POSE_WITH_COVARIANCE, POSE, POINT, QUATERNION, TWIST_WITH_COVARIANCE, TWIST, VECTOR3];
}

impl RosType for Clock {
    const PACKAGE: &'static str = "rosgraph_msgs";
    const NAME: &'static str = "Clock";
    const DEFINITION: &'static str = "builtin_interfaces/Time clock\n";
    const DEPENDENCIES: &'static [(&'static str, &'static str)] = &[TIME];
}

const TRANSFORM_STAMPED: (&str, &str) = ("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n");
const TRANSFORM: (&str, &str) = ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n");
impl RosType for TFMessage {
    const PACKAGE: &'static str = "tf2_msgs";
    const NAME: &'static str = "TFMessage";
    const DEFINITION: &'static str = "geometry_msgs/TransformStamped[] transforms\n";
    const DEPENDENCIES: &'static [(&'static str, &'static str)] = &[TRANSFORM_STAMPED, HEADER, TIME, TRANSFORM, VECTOR3, QUATERNION];
}

const LIFECYCLE_TRANSITION: (&str, &str) = ("lifecycle_msgs/Transition", "uint8 id\nstring label\n");
const LIFECYCLE_STATE: (&str, &str) = ("lifecycle_msgs/State", "uint8 id\nstring label\n");
impl RosType for TransitionEvent {
    const PACKAGE: &'static str = "lifecycle_msgs";
    const NAME: &'static str = "TransitionEvent";
    const DEFINITION: &'static str = "uint64 timestamp\nTransition transition\nState start_state\nState goal_state\n";
    const DEPENDENCIES: &'static [(&'static str, &'static str)] = &[LIFECYCLE_TRANSITION, LIFECYCLE_STATE];
}

const DIAGNOSTIC_STATUS: (&str, &str) = ("diagnostic_msgs/DiagnosticStatus",
    "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n");
const KEY_VALUE: (&str, &str) = ("diagnostic_msgs/KeyValue", "string key\nstring value\n");
impl RosType for DiagnosticArray {
    const PACKAGE: &'static str = "diagnostic_msgs";
    const NAME: &'static str = "DiagnosticArray";
    const DEFINITION: &'static str = "std_msgs/Header header\nDiagnosticStatus[] status\n";
    const DEPENDENCIES: &'static [(&'static str, &'static str)] = &[HEADER, TIME, DIAGNOSTIC_STATUS, KEY_VALUE];
}

/// The CDR encapsulation header of little-endian plain CDR, which starts every serialized ROS 2 message.
const CDR_LE: [u8; 4] = [0, 1, 0, 0];

/// A message as ROS 2 serializes it: the encapsulation header, then the little-endian CDR body.
pub fn to_cdr<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut bytes = CDR_LE.to_vec();
    bytes.extend(cdr_encoding::to_vec::<_, byteorder::LittleEndian>(msg).expect("the message types serialize infallibly"));
    bytes
}

/// A serialized ROS 2 message (either byte order) that could not be decoded.
#[derive(Debug, thiserror::Error)]
#[error("not a valid {type_name} message: {reason}")]
pub struct DecodeError {
    pub type_name: String,
    pub reason: String,
}

/// Decodes what [`to_cdr`] (or any ROS 2 peer) serialized.
pub fn from_cdr<T: RosType + serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, DecodeError> {
    let fail = |reason: String| DecodeError { type_name: T::type_name(), reason };
    if bytes.len() < 4 {
        return Err(fail(format!("{} bytes, shorter than the encapsulation header", bytes.len())));
    }
    let decoded = match bytes[..2] {
        [0, 1] => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(&bytes[4..]),
        [0, 0] => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(&bytes[4..]),
        _ => return Err(fail(format!("encapsulation {:02x}{:02x} is not plain CDR", bytes[0], bytes[1]))),
    };
    decoded.map(|(m, _)| m).map_err(|e| fail(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use byteorder::LittleEndian;

    fn msg_fields(name: &str) -> Vec<String> {
        let text = std::fs::read_to_string(format!("{}/msg/msg/{name}.msg", env!("CARGO_MANIFEST_DIR"))).unwrap();
        text.lines()
            .map(|l| l.split('#').next().unwrap().trim())
            .filter(|l| !l.is_empty())
            .map(|l| l.to_string())
            .collect()
    }

    /// The CDR of an Action, byte by byte as the `.msg` file lays it out (rclpy produces the same body).
    #[test]
    fn schemas_carry_the_definition_then_each_dependency() {
        let schema = Observation::ros2msg_schema();
        assert!(schema.starts_with("# One observation"), "{schema}");
        let sep = format!("\n{}\n", "=".repeat(80));
        let parts: Vec<&str> = schema.split(&sep).collect();
        assert_eq!(parts.len(), 3);
        assert!(parts[1].starts_with("MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp"));
        assert_eq!(parts[2], "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n");
        assert_eq!(JointState::type_name(), "sensor_msgs/msg/JointState");
        let a = Action { action: vec![1.5, -2.0], q: 3.0, ..Default::default() };
        let bytes = to_cdr(&a);
        assert_eq!(bytes[..4], [0, 1, 0, 0]);
        assert_eq!(from_cdr::<Action>(&bytes).unwrap(), a);
        assert!(from_cdr::<Action>(&bytes[..2]).is_err());
        assert!(from_cdr::<Action>(&[7, 7, 0, 0, 1]).unwrap_err().to_string().contains("fql_msgs/msg/Action"));
    }

    #[test]
    fn action_encodes_as_the_msg_file_says() {
        assert_eq!(msg_fields("Action"), ["std_msgs/Header header", "float64[] action", "float64 q"]);
        let a = Action { header: Header { stamp: Time { sec: 7, nanosec: 9 }, frame_id: "ab".into() }, action: vec![0.5], q: -2.0 };
        let bytes = cdr_encoding::to_vec::<_, LittleEndian>(&a).unwrap();
        let mut want = Vec::new();
        want.extend(7i32.to_le_bytes());
        want.extend(9u32.to_le_bytes());
        want.extend(3u32.to_le_bytes()); // string length with its NUL
        want.extend(b"ab\0");
        want.push(0); // pad to 4
        want.extend(1u32.to_le_bytes()); // sequence length
        want.extend([0; 4]); // pad to 8 for the float64
        want.extend(0.5f64.to_le_bytes());
        want.extend((-2.0f64).to_le_bytes());
        assert_eq!(bytes, want);
        let (back, _) = cdr_encoding::from_bytes::<Action, LittleEndian>(&bytes).unwrap();
        assert_eq!(back, a);
    }

    /// Odometry's covariances are fixed arrays: 36 values each, no length, so the whole message is the header,
    /// the child frame and 85 float64s.
    #[test]
    fn odometry_encodes_fixed_arrays_without_a_length() {
        let mut o = Odometry { child_frame_id: "torso".into(), ..Default::default() };
        o.pose.pose.position.z = 0.75;
        o.pose.covariance.0[35] = 2.5;
        o.twist.twist.angular.x = -1.0;
        let bytes = cdr_encoding::to_vec::<_, LittleEndian>(&o).unwrap();
        // header: stamp 8 + "" (4 + 1, pad 3) = 16; "torso" 4 + 6 = 26, pad to 32; 85 float64s.
        assert_eq!(bytes.len(), 32 + 85 * 8);
        assert_eq!(bytes[32 + 2 * 8..32 + 3 * 8], 0.75f64.to_le_bytes());
        assert_eq!(bytes[32 + 3 * 8..32 + 6 * 8], [0u8; 24], "quaternion x, y, z");
        assert_eq!(bytes[32 + 6 * 8..32 + 7 * 8], 1.0f64.to_le_bytes(), "w");
        let (back, _) = cdr_encoding::from_bytes::<Odometry, LittleEndian>(&bytes).unwrap();
        assert_eq!(back, o);
        assert!(cdr_encoding::from_bytes::<Odometry, LittleEndian>(&bytes[..bytes.len() - 8]).is_err());
        assert!(Odometry::ros2msg_schema().contains("MSG: geometry_msgs/Quaternion"));
        let e = EmptyRequest::default();
        assert_eq!(cdr_encoding::to_vec::<_, LittleEndian>(&e).unwrap(), [0]);
    }

    /// A TFMessage is a sequence of transforms, each a header, the child frame and seven float64s aligned to 8;
    /// a Clock is a bare Time.
    #[test]
    fn tf_and_clock_encode_as_tf2_and_rosgraph_define_them() {
        let t = TransformStamped {
            header: Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "odom".into() },
            child_frame_id: "torso".into(),
            transform: Transform { translation: Vector3 { x: 0.5, y: 0.0, z: 1.25 }, rotation: Quaternion::default() },
        };
        let bytes = cdr_encoding::to_vec::<_, LittleEndian>(&TFMessage { transforms: vec![t.clone(), t.clone()] }).unwrap();
        // 4 (length) + stamp 8 + "odom" 4 + 5 = 21, pad to 24; "torso" 4 + 6 = 34, pad to 40; 7 float64s = 96.
        assert_eq!(&bytes[..4], &2u32.to_le_bytes());
        assert_eq!(bytes[40..48], 0.5f64.to_le_bytes());
        assert_eq!(bytes[88..96], 1.0f64.to_le_bytes(), "w last");
        let (back, _) = cdr_encoding::from_bytes::<TFMessage, LittleEndian>(&bytes).unwrap();
        assert_eq!(back.transforms, vec![t.clone(), t]);
        assert!(TFMessage::ros2msg_schema().starts_with("geometry_msgs/TransformStamped[] transforms\n"));
        assert!(TFMessage::ros2msg_schema().contains("MSG: geometry_msgs/Transform\nVector3 translation"));
        let c = Clock { clock: Time { sec: 3, nanosec: 8_000_000 } };
        assert_eq!(cdr_encoding::to_vec::<_, LittleEndian>(&c).unwrap(), cdr_encoding::to_vec::<_, LittleEndian>(&c.clock).unwrap());
        assert_eq!(Clock::type_name(), "rosgraph_msgs/msg/Clock");
    }

    #[test]
    fn observation_and_status_follow_the_msg_files() {
        assert_eq!(
            msg_fields("Observation"),
            ["std_msgs/Header header", "float64[] observation", "float64 reward", "bool terminated", "bool truncated",
             "uint64 episode", "uint32 step", "uint64 session"]
        );
        assert_eq!(
            msg_fields("TrainingStatus"),
            ["std_msgs/Header header", "uint64 step", "uint64 episode", "float64[] episode_returns", "string[] loss_names",
             "float64[] loss_values", "uint64 evaluation_step", "float64[] evaluation_returns", "float64 steps_per_second",
             "uint64 dropped_transitions"]
        );
        assert_eq!(
            msg_fields("Unsure"),
            ["std_msgs/Header header", "float64 action_surprise", "float64 critic_gap", "float64 state_distance", "float64 action_surprise_quantile",
             "float64 critic_gap_quantile", "float64 state_distance_quantile", "float64 quantile", "float64 threshold", "bool unsure",
             "uint32 consecutive", "bool fallback", "uint64 model_step"]
        );
        let u = Unsure { quantile: 0.5, unsure: true, consecutive: 7, fallback: true, model_step: 9, ..Default::default() };
        let bytes = cdr_encoding::to_vec::<_, LittleEndian>(&u).unwrap();
        // header 16, 8 float64s 64, bool, pad 3, u32, bool, pad 7, u64.
        assert_eq!(bytes.len(), 16 + 64 + 1 + 3 + 4 + 1 + 7 + 8);
        assert_eq!(bytes[84..88], 7u32.to_le_bytes());
        assert_eq!(cdr_encoding::from_bytes::<Unsure, LittleEndian>(&bytes).unwrap().0, u);
        let o = Observation { observation: vec![1.0, 2.0], reward: 0.5, terminated: true, episode: 3, step: 4, session: 5, ..Default::default() };
        let bytes = cdr_encoding::to_vec::<_, LittleEndian>(&o).unwrap();
        // header (4 + 4 + 4 + "\0" + pad 3) = 16, len 4 + pad 4, 2 f64 = 16, reward 8, 2 bools, pad 6, u64, u32,
        // pad 4, u64.
        assert_eq!(bytes.len(), 16 + 8 + 16 + 8 + 2 + 6 + 8 + 4 + 4 + 8);
        let (back, _) = cdr_encoding::from_bytes::<Observation, LittleEndian>(&bytes).unwrap();
        assert_eq!(back, o);
        // A truncated message is an error, not a panic.
        assert!(cdr_encoding::from_bytes::<Observation, LittleEndian>(&bytes[..bytes.len() - 3]).is_err());
        // A sequence length claiming 4 billion values is an error at the end of the input, not an allocation
        // of 32 GB (serde preallocates at most a cautious size hint).
        let mut lying = bytes.clone();
        lying[16..20].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(cdr_encoding::from_bytes::<Observation, LittleEndian>(&lying).is_err());
        // Every truncation and every single-byte corruption decodes or fails; none panics.
        for cut in 0..bytes.len() {
            let _ = cdr_encoding::from_bytes::<Observation, LittleEndian>(&bytes[..cut]);
        }
        for i in 0..bytes.len() {
            for v in [0u8, 0x7F, 0xFF] {
                let mut b = bytes.clone();
                b[i] = v;
                let _ = cdr_encoding::from_bytes::<Observation, LittleEndian>(&b);
            }
        }
    }
}
