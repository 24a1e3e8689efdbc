//! ROS 2's managed-node state machine (the `lifecycle_msgs` interface that `ros2 lifecycle` and lifecycle
//! managers drive), with the ids and labels rcl_lifecycle uses, and its services on a node.
//!
//! A transition goes in two steps, each announced on `~/transition_event`: into its transition state
//! (`configuring`, `activating`, ...), then, by the node's callback's result, into the goal state (or back
//! where it started on failure). A request that is not a transition of the current state is refused and the
//! node stays where it is.

use futures::{Stream, StreamExt};
use ros2_client::{Name, Node, ServiceMapping, ServiceTypeName};

use super::dds::{self, RosError};
use crate::msgs::{
    ChangeStateRequest, ChangeStateResponse, EmptyRequest, GetAvailableStatesResponse, GetAvailableTransitionsResponse, GetStateResponse, LifecycleState,
    LifecycleTransition, TransitionDescription, TransitionEvent,
};

/// The primary and transition states, with `lifecycle_msgs/msg/State`'s ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    Unconfigured = 1,
    Inactive = 2,
    Active = 3,
    Finalized = 4,
    Configuring = 10,
    CleaningUp = 11,
    ShuttingDown = 12,
    Activating = 13,
    Deactivating = 14,
    ErrorProcessing = 15,
}

impl State {
    pub const ALL: [State; 10] = [State::Unconfigured, State::Inactive, State::Active, State::Finalized, State::Configuring, State::CleaningUp,
                                  State::ShuttingDown, State::Activating, State::Deactivating, State::ErrorProcessing];

    pub fn label(self) -> &'static str {
        match self {
            State::Unconfigured => "unconfigured",
            State::Inactive => "inactive",
            State::Active => "active",
            State::Finalized => "finalized",
            State::Configuring => "configuring",
            State::CleaningUp => "cleaningup",
            State::ShuttingDown => "shuttingdown",
            State::Activating => "activating",
            State::Deactivating => "deactivating",
            State::ErrorProcessing => "errorprocessing",
        }
    }

    pub fn msg(self) -> LifecycleState {
        LifecycleState { id: self as u8, label: self.label().into() }
    }
}

/// A transition a client may ask for, with `lifecycle_msgs/msg/Transition`'s ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    Configure = 1,
    Cleanup = 2,
    Activate = 3,
    Deactivate = 4,
    UnconfiguredShutdown = 5,
    InactiveShutdown = 6,
    ActiveShutdown = 7,
}

impl Transition {
    pub fn label(self) -> &'static str {
        match self {
            Transition::Configure => "configure",
            Transition::Cleanup => "cleanup",
            Transition::Activate => "activate",
            Transition::Deactivate => "deactivate",
            Transition::UnconfiguredShutdown | Transition::InactiveShutdown | Transition::ActiveShutdown => "shutdown",
        }
    }

    /// Where it starts, the transition state it passes through, and where it goes when its callback succeeds.
    fn path(self) -> (State, State, State) {
        match self {
            Transition::Configure => (State::Unconfigured, State::Configuring, State::Inactive),
            Transition::Cleanup => (State::Inactive, State::CleaningUp, State::Unconfigured),
            Transition::Activate => (State::Inactive, State::Activating, State::Active),
            Transition::Deactivate => (State::Active, State::Deactivating, State::Inactive),
            Transition::UnconfiguredShutdown => (State::Unconfigured, State::ShuttingDown, State::Finalized),
            Transition::InactiveShutdown => (State::Inactive, State::ShuttingDown, State::Finalized),
            Transition::ActiveShutdown => (State::Active, State::ShuttingDown, State::Finalized),
        }
    }

    const ALL: [Transition; 7] = [Transition::Configure, Transition::Cleanup, Transition::Activate, Transition::Deactivate,
                                  Transition::UnconfiguredShutdown, Transition::InactiveShutdown, Transition::ActiveShutdown];

    pub fn msg(self) -> LifecycleTransition {
        LifecycleTransition { id: self as u8, label: self.label().into() }
    }
}

/// What a transition's callback (the node's own work) came to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    Success,
    /// The work could not be done; the node goes back to the state it started from.
    Failure(String),
}

/// The ids rcl_lifecycle gives the second step of each transition: 10·k + 0 (success) or + 1 (failure).
fn result_transition(via: State, outcome: &Outcome) -> LifecycleTransition {
    let base = match via {
        State::Configuring => 10,
        State::CleaningUp => 20,
        State::Activating => 30,
        State::Deactivating => 40,
        _ => 50,
    };
    match outcome {
        Outcome::Success => LifecycleTransition { id: base, label: "transition_success".into() },
        Outcome::Failure(_) => LifecycleTransition { id: base + 1, label: "transition_failure".into() },
    }
}

/// The state machine: where the node is, and what each request does to it.
#[derive(Debug, Clone)]
pub struct Lifecycle {
    state: State,
}

impl Lifecycle {
    pub fn new() -> Lifecycle {
        Lifecycle { state: State::Unconfigured }
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// The transitions from the current state, as `get_available_transitions` lists them.
    pub fn available(&self) -> Vec<TransitionDescription> {
        Transition::ALL
            .into_iter()
            .filter(|t| t.path().0 == self.state)
            .map(|t| TransitionDescription { transition: t.msg(), start_state: self.state.msg(), goal_state: t.path().1.msg() })
            .collect()
    }

    /// Every transition of the machine (`get_transition_graph`).
    pub fn graph() -> Vec<TransitionDescription> {
        Transition::ALL
            .into_iter()
            .map(|t| TransitionDescription { transition: t.msg(), start_state: t.path().0.msg(), goal_state: t.path().1.msg() })
            .collect()
    }

    /// The transition a `change_state` request asks for from the current state: by label when it has one (as
    /// rclcpp does, since a request by label leaves the id 0), else by id.
    pub fn resolve(&self, request: &LifecycleTransition) -> Result<Transition, String> {
        let from_here = |t: &Transition| t.path().0 == self.state;
        let found = if request.label.is_empty() {
            Transition::ALL.into_iter().filter(from_here).find(|t| *t as u8 == request.id)
        } else {
            Transition::ALL.into_iter().filter(from_here).find(|t| t.label() == request.label)
        };
        found.ok_or_else(|| {
            let asked = if request.label.is_empty() { format!("transition id {}", request.id) } else { format!("transition {:?}", request.label) };
            let valid: Vec<&str> = Transition::ALL.into_iter().filter(from_here).map(|t| t.label()).collect();
            format!("{asked} is not valid from state {} (valid: {})", self.state.label(), if valid.is_empty() { "none".into() } else { valid.join(", ") })
        })
    }

    /// Starts `transition`: the node is in its transition state; returns the event announcing it.
    pub fn begin(&mut self, transition: Transition) -> TransitionEvent {
        let (start, via, _) = transition.path();
        debug_assert_eq!(start, self.state);
        self.state = via;
        event(transition.msg(), start, via)
    }

    /// Ends `transition` with its callback's `outcome`: the goal state on success, the start state on failure;
    /// returns the event announcing it.
    pub fn finish(&mut self, transition: Transition, outcome: &Outcome) -> TransitionEvent {
        let (start, via, goal) = transition.path();
        let to = match outcome {
            Outcome::Success => goal,
            Outcome::Failure(_) => start,
        };
        self.state = to;
        event(result_transition(via, outcome), via, to)
    }
}

impl Default for Lifecycle {
    fn default() -> Self {
        Lifecycle::new()
    }
}

fn event(transition: LifecycleTransition, start: State, goal: State) -> TransitionEvent {
    TransitionEvent { timestamp: crate::msgs::Time::now().as_nanos(), transition, start_state: start.msg(), goal_state: goal.msg() }
}

/// A request to one of the lifecycle services.
pub enum Request {
    GetState(ros2_client::RmwRequestId),
    ChangeState(ros2_client::RmwRequestId, LifecycleTransition),
    AvailableStates(ros2_client::RmwRequestId),
    AvailableTransitions(ros2_client::RmwRequestId),
    TransitionGraph(ros2_client::RmwRequestId),
}

/// The lifecycle services and the `transition_event` topic of one node.
pub struct LifecycleServices {
    get_state: ros2_client::Server<EmptyRequest, GetStateResponse>,
    change_state: ros2_client::Server<ChangeStateRequest, ChangeStateResponse>,
    available_states: ros2_client::Server<EmptyRequest, GetAvailableStatesResponse>,
    available_transitions: ros2_client::Server<EmptyRequest, GetAvailableTransitionsResponse>,
    transition_graph: ros2_client::Server<EmptyRequest, GetAvailableTransitionsResponse>,
    events: ros2_client::Publisher<TransitionEvent>,
}

impl LifecycleServices {
    pub fn new(node: &mut Node) -> Result<LifecycleServices, RosError> {
        let fqn = node.fully_qualified_name();
        let qos = dds::ros_default_qos();
        macro_rules! server {
            ($name:literal, $type_name:literal) => {{
                let name = Name::new(&fqn, $name).map_err(|e| RosError::Dds(format!("service {fqn}/{}: {e:?}", $name)))?;
                node.create_server(ServiceMapping::Enhanced, &name, &ServiceTypeName::new("lifecycle_msgs", $type_name), qos.clone(), qos.clone())
                    .map_err(|e| RosError::Dds(format!("service {fqn}/{}: {e:?}", $name)))?
            }};
        }
        Ok(LifecycleServices {
            get_state: server!("get_state", "GetState"),
            change_state: server!("change_state", "ChangeState"),
            available_states: server!("get_available_states", "GetAvailableStates"),
            available_transitions: server!("get_available_transitions", "GetAvailableTransitions"),
            transition_graph: server!("get_transition_graph", "GetAvailableTransitions"),
            events: dds::publisher::<TransitionEvent>(node, &format!("{}/transition_event", fqn.trim_end_matches('/')))?,
        })
    }

    /// Every request to the five services, as it comes (undecodable ones are logged and dropped: they carry
    /// no id to answer).
    pub fn requests(&self) -> impl Stream<Item = Request> + '_ {
        fn ok<T>(what: &'static str) -> impl Fn(ros2_client::ReadResult<(ros2_client::RmwRequestId, T)>) -> futures::future::Ready<Option<(ros2_client::RmwRequestId, T)>> {
            move |r| {
                futures::future::ready(match r {
                    Ok(x) => Some(x),
                    Err(e) => {
                        tracing::warn!("an undecodable {what} request: {e:?}");
                        None
                    }
                })
            }
        }
        futures::stream::select_all([
            self.get_state.receive_request_stream().filter_map(ok("get_state")).map(|(id, _)| Request::GetState(id)).boxed(),
            self.change_state.receive_request_stream().filter_map(ok("change_state")).map(|(id, r)| Request::ChangeState(id, r.transition)).boxed(),
            self.available_states.receive_request_stream().filter_map(ok("get_available_states")).map(|(id, _)| Request::AvailableStates(id)).boxed(),
            self.available_transitions.receive_request_stream().filter_map(ok("get_available_transitions")).map(|(id, _)| Request::AvailableTransitions(id)).boxed(),
            self.transition_graph.receive_request_stream().filter_map(ok("get_transition_graph")).map(|(id, _)| Request::TransitionGraph(id)).boxed(),
        ])
    }

    /// Sends `event`, stamped `now` by the node's clock.
    pub fn publish(&self, mut event: TransitionEvent, now: crate::msgs::Time) {
        event.timestamp = now.as_nanos();
        if let Err(e) = self.events.publish(event) {
            tracing::debug!("transition_event not sent: {e:?}");
        }
    }

    /// Answers a request other than `change_state` from `lifecycle`.
    pub fn answer(&self, request: &Request, lifecycle: &Lifecycle) {
        let sent = |what: &str, r: Result<(), _>| {
            if let Err(e) = r {
                tracing::debug!("{what} response not sent: {e:?}");
            }
        };
        match request {
            Request::GetState(id) => sent("get_state", self.get_state.send_response(*id, GetStateResponse { current_state: lifecycle.state().msg() })),
            Request::AvailableStates(id) => sent("get_available_states", self.available_states.send_response(*id,
                GetAvailableStatesResponse { available_states: State::ALL.into_iter().map(State::msg).collect() })),
            Request::AvailableTransitions(id) => sent("get_available_transitions", self.available_transitions.send_response(*id,
                GetAvailableTransitionsResponse { available_transitions: lifecycle.available() })),
            Request::TransitionGraph(id) => sent("get_transition_graph", self.transition_graph.send_response(*id,
                GetAvailableTransitionsResponse { available_transitions: Lifecycle::graph() })),
            Request::ChangeState(..) => {}
        }
    }

    pub fn answer_change(&self, id: ros2_client::RmwRequestId, success: bool) {
        if let Err(e) = self.change_state.send_response(id, ChangeStateResponse { success }) {
            tracing::debug!("change_state response not sent: {e:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn by_label(label: &str) -> LifecycleTransition {
        LifecycleTransition { id: 0, label: label.into() }
    }

    #[test]
    fn transitions_follow_ros2s_state_machine() {
        let mut l = Lifecycle::new();
        assert_eq!(l.state(), State::Unconfigured);
        let labels = |l: &Lifecycle| l.available().into_iter().map(|d| (d.transition.id, d.transition.label)).collect::<Vec<_>>();
        assert_eq!(labels(&l), [(1, "configure".to_string()), (5, "shutdown".to_string())]);
        // Not valid here: refused, nothing changes.
        assert!(l.resolve(&by_label("activate")).unwrap_err().contains("not valid from state unconfigured"));
        assert!(l.resolve(&LifecycleTransition { id: 3, label: String::new() }).is_err());
        // A failed configure goes back to unconfigured, announced as rcl does.
        let t = l.resolve(&by_label("configure")).unwrap();
        let e1 = l.begin(t);
        assert_eq!((e1.transition.id, e1.start_state.id, e1.goal_state.id), (1, 1, 10));
        let e2 = l.finish(t, &Outcome::Failure("corrupt".into()));
        assert_eq!((e2.transition.id, e2.transition.label.as_str(), e2.start_state.id, e2.goal_state.id), (11, "transition_failure", 10, 1));
        assert_eq!(l.state(), State::Unconfigured);
        // By id, then through activate, deactivate, cleanup and shutdown.
        for (request, goal) in [(LifecycleTransition { id: 1, label: String::new() }, State::Inactive), (by_label("activate"), State::Active),
                                (by_label("deactivate"), State::Inactive), (by_label("cleanup"), State::Unconfigured), (by_label("shutdown"), State::Finalized)] {
            let t = l.resolve(&request).unwrap();
            l.begin(t);
            let e = l.finish(t, &Outcome::Success);
            assert_eq!((e.goal_state.id, e.transition.label.as_str()), (goal as u8, "transition_success"));
            assert_eq!(l.state(), goal);
        }
        assert!(l.available().is_empty());
        assert!(l.resolve(&by_label("configure")).unwrap_err().contains("valid: none"));
        assert_eq!(Lifecycle::graph().len(), 7);
        // Shutdown's id depends on where it starts.
        let mut active = Lifecycle { state: State::Active };
        assert_eq!(active.resolve(&by_label("shutdown")).unwrap(), Transition::ActiveShutdown);
        let t = active.resolve(&LifecycleTransition { id: 7, label: String::new() }).unwrap();
        assert_eq!(active.begin(t).goal_state.label, "shuttingdown");
    }
}
