//! The DDS side of both nodes: a ROS 2 context that honours the ROS environment variables, ROS 2's default
//! QoS, and the nodes' topic names, relative to the node's namespace and remapped as `--ros-args` says.

use std::net::{IpAddr, Ipv4Addr};

use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, QosProfile};
use serde::de::DeserializeOwned;
use serde::Serialize;

use super::ros_args::{NodeNames, RosArgsError};
use crate::msgs::RosType;

#[derive(Debug, thiserror::Error)]
pub enum RosError {
    #[error("ROS_DOMAIN_ID={0:?} is not a domain id (0-232)")]
    DomainId(String),
    #[error(transparent)]
    Name(#[from] RosArgsError),
    #[error("cannot start DDS: {0}")]
    Dds(String),
}

/// Where discovery may reach, from `ROS_AUTOMATIC_DISCOVERY_RANGE` (or the older `ROS_LOCALHOST_ONLY`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiscoveryRange {
    /// Loopback only: nothing leaves the host.
    Localhost,
    /// Every interface (DDS's default).
    Subnet,
}

impl DiscoveryRange {
    pub fn from_env() -> DiscoveryRange {
        let range = std::env::var("ROS_AUTOMATIC_DISCOVERY_RANGE").unwrap_or_default();
        let localhost_only = std::env::var("ROS_LOCALHOST_ONLY").is_ok_and(|v| v == "1");
        match range.as_str() {
            "LOCALHOST" | "OFF" => DiscoveryRange::Localhost,
            "SUBNET" => DiscoveryRange::Subnet,
            _ if localhost_only => DiscoveryRange::Localhost,
            _ => DiscoveryRange::Subnet,
        }
    }
}

/// `ROS_DOMAIN_ID`, default 0.
pub fn domain_id_from_env() -> Result<u16, RosError> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(v) if v.trim().is_empty() => Ok(0),
        Ok(v) => v.trim().parse::<u16>().ok().filter(|d| *d <= 232).ok_or(RosError::DomainId(v)),
    }
}

/// A ROS 2 context on the environment's domain and discovery range.
pub fn context() -> Result<Context, RosError> {
    let domain = domain_id_from_env()?;
    let range = DiscoveryRange::from_env();
    let mut builder = DomainParticipantBuilder::new(domain);
    if range == DiscoveryRange::Localhost {
        builder = builder.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
    }
    let participant = builder.build().map_err(|e| RosError::Dds(e.to_string()))?;
    tracing::info!(domain, ?range, "DDS participant up");
    Context::from_domain_participant(participant).map_err(|e| RosError::Dds(e.to_string()))
}

/// ROS 2's default QoS (`rmw_qos_profile_default`): reliable, volatile, keep-last 10.
pub fn ros_default_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// The names the nodes use by default, relative to the node's namespace: in the root namespace they are
/// `/fql/...`, `/joint_states` and `/odom`; under `__ns:=/robot1`, `/robot1/fql/...` and so on.
pub mod default_names {
    pub const OBSERVATION: &str = "fql/observation";
    pub const ACTION: &str = "fql/action";
    pub const STATUS: &str = "fql/status";
    pub const JOINT_STATES: &str = "joint_states";
    pub const ODOMETRY: &str = "odom";
    pub const GET_ACTION: &str = "fql/get_action";
    pub const UNSURE: &str = "fql/unsure";
    pub const GET_ACTION_UNSURE: &str = "fql/get_action_unsure";
}

/// The topic names of one simulator/agent pair, resolved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    pub observation: String,
    pub action: String,
    pub status: String,
    pub joint_states: String,
    pub odometry: String,
    pub get_action: String,
    pub unsure: String,
    pub get_action_unsure: String,
}

impl Topics {
    /// The default names under `namespace` (`""` or `/` for the root), with no remapping.
    pub fn new(namespace: &str) -> Result<Topics, RosError> {
        Topics::resolved(&NodeNames::plain("fql", namespace)?)
    }

    /// The default names as the node `names` resolves them (its namespace, its remap rules).
    pub fn resolved(names: &NodeNames) -> Result<Topics, RosError> {
        Topics::each(|n| Ok(names.resolve(n)?))
    }

    /// The names of the simulator in namespace `sim` (resolved by `names` first, so it may be relative), as
    /// the node `names` remaps them.
    pub fn of_sim(names: &NodeNames, sim: &str) -> Result<Topics, RosError> {
        let under = NodeNames::plain("fql", &names.resolve(sim)?)?;
        Topics::each(|n| Ok(names.resolve(&under.resolve(n)?)?))
    }

    /// Each default name through `resolve`.
    fn each(resolve: impl Fn(&str) -> Result<String, RosError>) -> Result<Topics, RosError> {
        use default_names::*;
        Ok(Topics {
            observation: resolve(OBSERVATION)?,
            action: resolve(ACTION)?,
            status: resolve(STATUS)?,
            joint_states: resolve(JOINT_STATES)?,
            odometry: resolve(ODOMETRY)?,
            get_action: resolve(GET_ACTION)?,
            unsure: resolve(UNSURE)?,
            get_action_unsure: resolve(GET_ACTION_UNSURE)?,
        })
    }
}

/// The node `names` names, with rosout; its parameters are served by `parameters::NodeParameters`, not by
/// ros2-client.
pub fn named_node(context: &Context, names: &NodeNames, options: NodeOptions) -> Result<Node, RosError> {
    let node_name = NodeName::new(&names.namespace, &names.node).map_err(|e| RosError::Dds(format!("node name {}: {e:?}", names.fqn())))?;
    context
        .new_node(node_name, options.enable_rosout(true).start_parameter_services(false))
        .map_err(|e| RosError::Dds(format!("cannot create node {}: {e:?}", names.fqn())))
}

/// A node named `name` in `namespace` (`""` for the root), with no remapping.
pub fn node(context: &Context, namespace: &str, name: &str, options: NodeOptions) -> Result<Node, RosError> {
    named_node(context, &NodeNames::plain(name, namespace)?, options)
}

/// A service's name and type, checked.
fn service(name: &str, pkg: &str, type_name: &str) -> Result<(Name, ros2_client::ServiceTypeName), RosError> {
    let service_name = Name::parse(name).map_err(|e| RosError::Dds(format!("service {name}: {e:?}")))?;
    Ok((service_name, ros2_client::ServiceTypeName::new(pkg, type_name)))
}

/// A service server for `pkg/srv/Type` at `name`, with ROS 2's default service QoS.
pub fn server<Req, Resp>(node: &mut Node, name: &str, pkg: &str, type_name: &str) -> Result<ros2_client::Server<Req, Resp>, RosError>
where
    Req: ros2_client::Message + Clone + 'static,
    Resp: ros2_client::Message + 'static,
{
    let (service_name, service_type) = service(name, pkg, type_name)?;
    node.create_server(ros2_client::ServiceMapping::Enhanced, &service_name, &service_type, ros_default_qos(), ros_default_qos())
        .map_err(|e| RosError::Dds(format!("service {name}: {e:?}")))
}

/// A client of the service `pkg/srv/Type` at `name` (as [`server`] serves it).
pub fn client<Req, Resp>(node: &mut Node, name: &str, pkg: &str, type_name: &str) -> Result<ros2_client::Client<Req, Resp>, RosError>
where
    Req: ros2_client::Message + Clone + 'static,
    Resp: ros2_client::Message + 'static,
{
    let (service_name, service_type) = service(name, pkg, type_name)?;
    node.create_client(ros2_client::ServiceMapping::Enhanced, &service_name, &service_type, ros_default_qos(), ros_default_qos())
        .map_err(|e| RosError::Dds(format!("service client {name}: {e:?}")))
}

fn topic<T: RosType>(node: &mut Node, name: &str) -> Result<ros2_client::dds::rustdds::Topic, RosError> {
    let topic_name = Name::parse(name).map_err(|e| RosError::Dds(format!("topic {name}: {e:?}")))?;
    node.create_topic(&topic_name, MessageTypeName::new(T::PACKAGE, T::NAME), &ros_default_qos())
        .map_err(|e| RosError::Dds(format!("topic {name}: {e:?}")))
}

pub fn publisher<T: RosType + Serialize>(node: &mut Node, name: &str) -> Result<ros2_client::Publisher<T>, RosError> {
    publisher_with_qos(node, name, ros_default_qos())
}

pub fn publisher_with_qos<T: RosType + Serialize>(node: &mut Node, name: &str, qos: QosProfile) -> Result<ros2_client::Publisher<T>, RosError> {
    let t = topic::<T>(node, name)?;
    node.create_publisher(&t, Some(qos)).map_err(|e| RosError::Dds(format!("publisher {name}: {e:?}")))
}

pub fn subscription<T: RosType + DeserializeOwned + 'static>(node: &mut Node, name: &str) -> Result<ros2_client::Subscription<T>, RosError> {
    subscription_with_qos(node, name, ros_default_qos())
}

pub fn subscription_with_qos<T: RosType + DeserializeOwned + 'static>(node: &mut Node, name: &str, qos: QosProfile) -> Result<ros2_client::Subscription<T>, RosError> {
    let t = topic::<T>(node, name)?;
    node.create_subscription(&t, Some(qos)).map_err(|e| RosError::Dds(format!("subscription {name}: {e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_live_under_the_namespace() {
        assert_eq!(Topics::new("").unwrap().action, "/fql/action");
        assert_eq!(Topics::new("/").unwrap().joint_states, "/joint_states");
        assert_eq!(Topics::new("/sim0").unwrap().observation, "/sim0/fql/observation");
        assert_eq!(Topics::new("/a/b/").unwrap().status, "/a/b/fql/status");
        for bad in ["sim0", "/sim 0", "//x", "/0sim", "/a-b"] {
            assert!(Topics::new(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_simulators_topics_follow_the_agents_remap_rules() {
        let args = ["n", "--ros-args", "-r", "__ns:=/r1", "-r", "/sim0/fql/action:=/hw/act"].map(std::ffi::OsString::from);
        let (_, ros) = crate::nodes::ros_args::RosArgs::split(args).unwrap();
        let names = ros.names("fql_agent", "").unwrap();
        let t = Topics::of_sim(&names, "/sim0").unwrap();
        assert_eq!((t.observation.as_str(), t.action.as_str()), ("/sim0/fql/observation", "/hw/act"));
        assert_eq!(Topics::of_sim(&names, "sim1").unwrap().action, "/r1/sim1/fql/action");
        assert_eq!(Topics::resolved(&names).unwrap().joint_states, "/r1/joint_states");
    }
}
