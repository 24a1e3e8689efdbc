//! The nodes' ROS 2 parameters, served here through the six standard `rcl_interfaces` services (`ros2 param
//! list/get/set/describe`, `get_parameter_types`, `set_parameters_atomically`). ros2-client serves them too,
//! but describes every parameter as writable and without a description; a node's settings fixed at start-up
//! must say `read_only` and what they are, so these services replace ros2-client's.

use std::sync::{Arc, Mutex};

use futures::StreamExt;
use ros2_client::parameters::{raw, NumericRange, ParameterDescriptor};
use ros2_client::rcl_interfaces::{
    DescribeParametersRequest, DescribeParametersResponse, GetParameterTypesRequest, GetParameterTypesResponse, GetParametersRequest,
    GetParametersResponse, ListParametersRequest, ListParametersResponse, ListParametersResult, SetParametersAtomicallyResponse,
    SetParametersRequest, SetParametersResponse,
};
use ros2_client::{Name, Node, Parameter, ParameterValue, ServiceMapping, ServiceTypeName};

use super::dds::RosError;

/// Checks a new value of a parameter that may change while the node runs; an error is the reason the set is
/// refused with.
pub type ParameterCheck = Box<dyn Fn(&ParameterValue) -> Result<(), String> + Send + Sync>;

/// An optional path as a string parameter (empty: none).
pub fn path_value(path: &Option<std::path::PathBuf>) -> ParameterValue {
    ParameterValue::String(path.as_ref().map(|p| p.display().to_string()).unwrap_or_default())
}

/// One declared parameter.
pub struct Declared {
    pub name: &'static str,
    pub value: ParameterValue,
    pub description: &'static str,
    /// Checks a new value while the node runs; none: read-only, fixed at start-up from the command line.
    pub check: Option<ParameterCheck>,
}

impl Declared {
    /// A setting fixed at start-up.
    pub fn fixed(name: &'static str, value: ParameterValue, description: &'static str) -> Declared {
        Declared { name, value, description, check: None }
    }
}

/// A node's parameters: their values, descriptions and checks.
pub struct NodeParameters {
    /// The node's fully qualified name, for messages.
    node: String,
    declared: Mutex<Vec<Declared>>,
}

impl NodeParameters {
    pub fn new(node: &str, declared: Vec<Declared>) -> Arc<NodeParameters> {
        Arc::new(NodeParameters { node: node.to_string(), declared: Mutex::new(declared) })
    }

    fn with<R>(&self, f: impl FnOnce(&mut Vec<Declared>) -> R) -> R {
        f(&mut self.declared.lock().unwrap_or_else(|e| e.into_inner()))
    }

    pub fn get(&self, name: &str) -> Option<ParameterValue> {
        self.with(|d| d.iter().find(|p| p.name == name).map(|p| p.value.clone()))
    }

    /// Sets `name` to `value` if [`NodeParameters::check`] accepts it.
    pub fn set(&self, name: &str, value: ParameterValue) -> Result<(), String> {
        self.check(name, &value)?;
        self.store(name, value);
        Ok(())
    }

    /// Sets all or none: the fixed ones are checked first, as their checks have no effect, then the live ones.
    fn set_atomically(&self, params: Vec<Parameter>) -> Result<(), String> {
        let live = |q: &Parameter| self.with(|d| d.iter().any(|p| p.name == q.name && p.check.is_some()));
        let (live, fixed): (Vec<Parameter>, Vec<Parameter>) = params.into_iter().partition(live);
        fixed.iter().chain(&live).try_for_each(|q| self.check(&q.name, &q.value))?;
        fixed.into_iter().chain(live).for_each(|q| self.store(&q.name, q.value));
        Ok(())
    }

    /// Whether `name` may take `value`: a fixed parameter only its own value again, a live one what its check
    /// accepts (the check may act on it: a serving agent's loads the checkpoint).
    fn check(&self, name: &str, value: &ParameterValue) -> Result<(), String> {
        self.with(|d| {
            let p = d.iter().find(|p| p.name == name).ok_or_else(|| format!("{} has no parameter {name}", self.node))?;
            match &p.check {
                None if &p.value == value => Ok(()),
                None => Err(format!("{name} is read-only, fixed at start-up; restart {} with another value", self.node)),
                Some(check) => check(value),
            }
        })
    }

    fn store(&self, name: &str, value: ParameterValue) {
        self.with(|d| d.iter_mut().filter(|p| p.name == name).for_each(|p| p.value = value.clone()));
    }

    fn describe(&self, name: &str) -> ParameterDescriptor {
        self.with(|d| match d.iter().find(|p| p.name == name) {
            Some(p) => ParameterDescriptor {
                name: name.to_string(),
                param_type: p.value.to_parameter_type(),
                description: p.description.to_string(),
                additional_constraints: if p.check.is_none() { "fixed at start-up, from the command line".into() } else { String::new() },
                read_only: p.check.is_none(),
                dynamic_typing: false,
                range: NumericRange::NotSpecified,
            },
            None => ParameterDescriptor::unknown(name),
        })
    }

    /// rclcpp's listing: with no prefixes, names with fewer than `depth` dots (0: any); else names equal to a
    /// prefix or under `prefix.` within `depth` further levels.
    fn list(&self, prefixes: &[String], depth: u64) -> ListParametersResult {
        let dots = |s: &str| s.matches('.').count() as u64;
        let names: Vec<String> = self.with(|d| d.iter().map(|p| p.name.to_string()).collect());
        let names: Vec<String> = names
            .into_iter()
            .filter(|n| match prefixes {
                [] => depth == 0 || dots(n) < depth,
                _ => prefixes.iter().any(|p| n == p || n.strip_prefix(p.as_str()).and_then(|r| r.strip_prefix('.')).is_some_and(|r| depth == 0 || dots(r) < depth)),
            })
            .collect();
        let mut found: Vec<String> = names.iter().filter_map(|n| n.rsplit_once('.').map(|(p, _)| p.to_string())).collect();
        found.dedup();
        ListParametersResult { names, prefixes: found }
    }

    /// Creates the six parameter services on `node` (made with ros2-client's own switched off) and returns
    /// the future that answers them until the node stops.
    pub fn serve(self: Arc<Self>, node: &mut Node) -> Result<impl std::future::Future<Output = ()> + Send + 'static, RosError> {
        let fqn = node.fully_qualified_name();
        let qos = ros2_client::QosProfile::publisher_default().history(ros2_client::qos::History::KeepLast { depth: 1 });
        macro_rules! server {
            ($name:literal, $type_name:literal) => {{
                let name = Name::new(&fqn, $name).map_err(|e| RosError::Dds(format!("service {fqn}/{}: {e:?}", $name)))?;
                node.create_server(ServiceMapping::Enhanced, &name, &ServiceTypeName::new("rcl_interfaces", $type_name), qos.clone(), qos.clone())
                    .map_err(|e| RosError::Dds(format!("service {fqn}/{}: {e:?}", $name)))?
            }};
        }
        let get: ros2_client::Server<GetParametersRequest, GetParametersResponse> = server!("get_parameters", "GetParameters");
        let types: ros2_client::Server<GetParameterTypesRequest, GetParameterTypesResponse> = server!("get_parameter_types", "GetParameterTypes");
        let set: ros2_client::Server<SetParametersRequest, SetParametersResponse> = server!("set_parameters", "SetParameters");
        let atomic: ros2_client::Server<SetParametersRequest, SetParametersAtomicallyResponse> = server!("set_parameters_atomically", "SetParametersAtomically");
        let list: ros2_client::Server<ListParametersRequest, ListParametersResponse> = server!("list_parameters", "ListParameters");
        let describe: ros2_client::Server<DescribeParametersRequest, DescribeParametersResponse> = server!("describe_parameters", "DescribeParameters");
        let p = self;
        Ok(async move {
            let (mut get_s, mut types_s, mut set_s) = (get.receive_request_stream().boxed(), types.receive_request_stream().boxed(), set.receive_request_stream().boxed());
            let (mut atomic_s, mut list_s, mut describe_s) =
                (atomic.receive_request_stream().boxed(), list.receive_request_stream().boxed(), describe.receive_request_stream().boxed());
            let sent = |what: &str, r: Result<(), _>| {
                if let Err(e) = r {
                    tracing::debug!("{what} response not sent: {e:?}");
                }
            };
            loop {
                tokio::select! {
                    Some(Ok((id, req))) = get_s.next() => {
                        let values = req.names.iter().map(|n| raw::ParameterValue::from(p.get(n).unwrap_or(ParameterValue::NotSet))).collect();
                        sent("get_parameters", get.async_send_response(id, GetParametersResponse { values }).await);
                    }
                    Some(Ok((id, req))) = types_s.next() => {
                        let values = req.names.iter().map(|n| p.get(n).map_or(0, |v| ParameterValue::to_parameter_type_raw(&v))).collect();
                        sent("get_parameter_types", types.async_send_response(id, GetParameterTypesResponse { values }).await);
                    }
                    Some(Ok((id, req))) = set_s.next() => {
                        let results = req.parameter.into_iter().map(Parameter::from).map(|q| raw::SetParametersResult::from(p.set(&q.name, q.value))).collect();
                        sent("set_parameters", set.async_send_response(id, SetParametersResponse { results }).await);
                    }
                    Some(Ok((id, req))) = atomic_s.next() => {
                        let result = p.set_atomically(req.parameter.into_iter().map(Parameter::from).collect());
                        sent("set_parameters_atomically", atomic.async_send_response(id, SetParametersAtomicallyResponse { result: result.into() }).await);
                    }
                    Some(Ok((id, req))) = list_s.next() => {
                        let result = p.list(&req.prefixes, req.depth);
                        sent("list_parameters", list.async_send_response(id, ListParametersResponse { result }).await);
                    }
                    Some(Ok((id, req))) = describe_s.next() => {
                        let values = req.names.iter().map(|n| raw::ParameterDescriptor::from(p.describe(n))).collect();
                        sent("describe_parameters", describe.async_send_response(id, DescribeParametersResponse { values }).await);
                    }
                    else => break,
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_settings_are_read_only_and_described_and_live_ones_are_checked() {
        let live: ParameterCheck = Box::new(|v| if matches!(v, ParameterValue::String(s) if s.ends_with("ok")) { Ok(()) } else { Err("not ok".into()) });
        let p = NodeParameters::new("fql_test", vec![
            Declared::fixed("seed", ParameterValue::Integer(3), "the seed"),
            Declared { name: "checkpoint", value: ParameterValue::String("a".into()), description: "what is served", check: Some(live) },
        ]);
        let seed = p.describe("seed");
        assert!(seed.read_only && seed.description == "the seed", "{:?}", seed.description);
        assert!(!p.describe("checkpoint").read_only);
        assert!(p.set("seed", ParameterValue::Integer(4)).unwrap_err().contains("read-only"));
        p.set("seed", ParameterValue::Integer(3)).unwrap();
        assert_eq!(p.set("checkpoint", ParameterValue::String("b".into())).unwrap_err(), "not ok");
        p.set("checkpoint", ParameterValue::String("b-ok".into())).unwrap();
        assert_eq!(p.get("checkpoint"), Some(ParameterValue::String("b-ok".into())));
        assert!(p.set("nope", ParameterValue::Boolean(true)).is_err());
        assert_eq!(p.list(&[], 0).names, ["seed", "checkpoint"]);
        // All or none.
        let both = |seed: i64, ck: &str| vec![Parameter { name: "checkpoint".into(), value: ParameterValue::String(ck.into()) },
                                             Parameter { name: "seed".into(), value: ParameterValue::Integer(seed) }];
        assert!(p.set_atomically(both(4, "c-ok")).is_err());
        assert_eq!(p.get("checkpoint"), Some(ParameterValue::String("b-ok".into())), "nothing set");
        p.set_atomically(both(3, "c-ok")).unwrap();
        assert_eq!(p.get("checkpoint"), Some(ParameterValue::String("c-ok".into())));
        assert_eq!(p.list(&["seed".into()], 0).names, ["seed"]);
    }
}
