//! A node's command line as ROS 2 starts it: its own flags, then `--ros-args` blocks (what `ros2 run` and
//! launch_ros append) whose parameters are the same settings under the flags' names (`--control-rate` is
//! `control_rate`). One rule where both give a value: a setting comes from one place, so a flag and a
//! parameter for it are refused together (between parameters, rcl's order decides: a later `-p` overrides a
//! file). A parameter the node does not have, or of the wrong type, is refused with its name and where it came
//! from.

use std::any::TypeId;
use std::ffi::OsString;

use clap::parser::ValueSource;
use clap::error::ErrorKind;
use clap::ArgAction;

use super::ros_args::{NodeNames, Param, ParamValue, RosArgs};

/// What a node was started with.
#[derive(Debug)]
pub struct NodeCommandLine<T> {
    pub cli: T,
    pub ros: RosArgs,
    pub names: NodeNames,
    /// rcl's `use_sim_time` (a parameter only, as in every ROS 2 node): stamp from `/clock`.
    pub use_sim_time: bool,
}

impl<T> NodeCommandLine<T> {
    /// The tracing filter `--log-level` gives over [`crate::LOG_FILTER`], if it gave one.
    pub fn log_filter(&self) -> Option<String> {
        (!self.ros.log_levels.is_empty()).then(|| log_filter(&self.ros, &self.names, crate::LOG_FILTER))
    }
}

/// What `--help` of each node says of the ROS arguments.
pub const ROS_ARGS_HELP: &str = "ROS 2 arguments, after the flags above: --ros-args [-r FROM:=TO] [-r __ns:=/NS] [-r __node:=NAME] \
[-p NAME:=VALUE] [--params-file FILE] [--log-level [LOGGER:=]LEVEL] [--]. Every flag is also a parameter of the same name with _ for - \
(-p control_rate:=50); a flag and a parameter for one setting are refused together. See docs/ros2.md, \"In a ROS 2 workspace\".";

/// rcl's standard parameter that every node has.
const USE_SIM_TIME: &str = "use_sim_time";

/// The kind of value a flag takes, from its clap definition.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    /// A switch (`--follow`): true gives it, false leaves it out.
    Bool,
    /// A flag that takes true or false (`--publish-clock false`).
    BoolValue,
    Int,
    Double,
    Str,
    StrList,
}

/// Parses `args` (the program name first) for the node `node` (its default name): the `--ros-args` blocks
/// out, the node's names (`__node`, `__ns`, or `namespace` of the flags when `__ns` is not given), then the
/// parameters for its fully qualified name turned into flags and parsed with the rest. Errors are clap's, so
/// that they print and exit as a usage error does.
pub fn parse<T: clap::Parser>(node: &str, args: impl IntoIterator<Item = OsString>, namespace: impl Fn(&T) -> &str) -> Result<NodeCommandLine<T>, clap::Error> {
    let mut cmd = T::command();
    let usage = |cmd: &mut clap::Command, msg: String| cmd.error(ErrorKind::ValueValidation, msg);
    let (ours, ros) = RosArgs::split(args).map_err(|e| usage(&mut cmd, e.to_string()))?;
    let matches = cmd.try_get_matches_from_mut(ours.clone())?;
    let flags_only = T::from_arg_matches(&matches)?;
    let flag_namespace = namespace(&flags_only);
    if ros.sets_namespace() && !flag_namespace.is_empty() {
        return Err(usage(&mut cmd, format!("--namespace {flag_namespace} and --ros-args -r __ns:=... both name the namespace: give one (__ns is ROS 2's way)")));
    }
    let names = ros.names(node, flag_namespace).map_err(|e| usage(&mut cmd, e.to_string()))?;
    let parameters = ros.parameters(&names.fqn());
    let mut args = ours;
    let mut use_sim_time = false;
    for p in &parameters {
        if p.name == USE_SIM_TIME {
            match p.value {
                ParamValue::Bool(b) => use_sim_time = b,
                _ => return Err(usage(&mut cmd, format!("parameter {USE_SIM_TIME} (from {}) is a bool, not {} {}", p.origin, p.value.type_name(), p.value))),
            }
            continue;
        }
        let (id, flag) = flag_args(&cmd, &names.node, p).map_err(|msg| usage(&mut cmd, msg))?;
        if matches.value_source(id.as_str()) == Some(ValueSource::CommandLine) {
            return Err(usage(&mut cmd, format!("--{} on the command line and the parameter {} (from {}) both set it: give it once (a later -p overrides a parameters file)", long(&p.name), p.name, p.origin)));
        }
        // Each value on its own first, so that a bad one is named as the parameter it is.
        if let Err(e) = T::command().try_get_matches_from(std::iter::once(OsString::from(node)).chain(flag.iter().cloned())) {
            if matches!(e.kind(), ErrorKind::InvalidValue | ErrorKind::ValueValidation) {
                let why = e.to_string();
                let why = why.lines().next().unwrap_or_default().trim_start_matches("error: ");
                return Err(usage(&mut cmd, format!("parameter {}:={} (from {}): {why}", p.name, p.value, p.origin)));
            }
        }
        args.extend(flag);
    }
    let cli = T::try_parse_from(args)?;
    Ok(NodeCommandLine { cli, ros, names, use_sim_time })
}

fn long(param: &str) -> String {
    param.replace('_', "-")
}

/// The flag a parameter stands for (its clap id) and the arguments that give it the parameter's value, after
/// checking the value's type.
fn flag_args(cmd: &clap::Command, node: &str, p: &Param) -> Result<(clap::Id, Vec<OsString>), String> {
    let flag = long(&p.name);
    let Some(arg) = cmd.get_arguments().find(|a| a.get_long() == Some(flag.as_str()) && !["help", "version"].contains(&a.get_id().as_str())) else {
        let mut names: Vec<String> = cmd.get_arguments().filter_map(|a| a.get_long()).filter(|l| !["help", "version"].contains(l)).map(|l| l.replace('-', "_")).collect();
        names.push(USE_SIM_TIME.into());
        return Err(format!("{node} has no parameter {} (from {}); its parameters are {}", p.name, p.origin, names.join(", ")));
    };
    let kind = match arg.get_action() {
        ArgAction::SetTrue => Kind::Bool,
        ArgAction::Append => Kind::StrList,
        _ if arg.get_value_delimiter().is_some() => Kind::StrList,
        _ => {
            let t = arg.get_value_parser().type_id();
            if t == TypeId::of::<bool>() {
                Kind::BoolValue
            } else if [TypeId::of::<u64>(), TypeId::of::<usize>(), TypeId::of::<i64>(), TypeId::of::<u32>()].iter().any(|i| t == *i) {
                Kind::Int
            } else if t == TypeId::of::<f64>() {
                Kind::Double
            } else {
                Kind::Str
            }
        }
    };
    let wrong = || format!("parameter {} (from {}) is {}, not {} {}", p.name, p.origin, kind_name(kind), p.value.type_name(), p.value);
    let flag = OsString::from(format!("--{flag}"));
    let with = |v: String| vec![flag.clone(), OsString::from(v)];
    let args = match (kind, &p.value) {
        (Kind::Bool, ParamValue::Bool(true)) => vec![flag.clone()],
        (Kind::Bool, ParamValue::Bool(false)) => Vec::new(),
        (Kind::BoolValue, ParamValue::Bool(b)) => with(b.to_string()),
        (Kind::Int, ParamValue::Int(i)) => with(i.to_string()),
        // An integer is a double without loss; rclcpp would refuse it, but 50 for 50.0 is what a file says.
        (Kind::Double, ParamValue::Int(i)) => with(i.to_string()),
        (Kind::Double, ParamValue::Double(d)) => with(d.to_string()),
        (Kind::Str, ParamValue::Str(s)) => with(s.clone()),
        (Kind::StrList, ParamValue::Str(s)) => with(s.clone()),
        (Kind::StrList, ParamValue::StrArray(v)) => v.iter().flat_map(|s| with(s.clone())).collect(),
        _ => return Err(wrong()),
    };
    Ok((arg.get_id().clone(), args))
}

fn kind_name(kind: Kind) -> &'static str {
    match kind {
        Kind::Bool | Kind::BoolValue => "a bool",
        Kind::Int => "an integer",
        Kind::Double => "a double",
        Kind::Str => "a string",
        Kind::StrList => "a string array",
    }
}

/// The tracing filter `--log-level` asks for, over `default` (a filter whose first directive is the base
/// level): a level without a logger, or for the node's own logger, is the base level; one for another logger
/// becomes that tracing target's level (`rustdds:=debug`).
pub fn log_filter(ros: &RosArgs, names: &NodeNames, default: &str) -> String {
    let mut directives: Vec<String> = default.split(',').map(str::to_string).collect();
    for l in &ros.log_levels {
        match &l.logger {
            None => directives[0] = l.level.to_string(),
            Some(logger) if *logger == names.logger() || *logger == names.node => directives[0] = l.level.to_string(),
            Some(logger) => {
                let target = logger.replace('.', "::");
                directives.retain(|d| d.split_once('=').is_none_or(|(t, _)| t != target));
                directives.push(format!("{target}={}", l.level));
            }
        }
    }
    directives.join(",")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser, Debug, PartialEq)]
    struct Cli {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true)]
        control_rate: Option<f64>,
        #[arg(long)]
        steps: Option<u64>,
        #[arg(long)]
        follow: bool,
        #[arg(long, value_delimiter = ',')]
        sims: Vec<String>,
        #[arg(long = "set")]
        overrides: Vec<String>,
        #[arg(long, value_enum, default_value_t = Mode::Train)]
        mode: Mode,
        #[arg(long, default_value = "")]
        namespace: String,
        #[arg(long, action = clap::ArgAction::Set, default_value_t = true)]
        publish_clock: bool,
    }

    #[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
    enum Mode {
        Train,
        Serve,
    }

    fn run(args: &[&str]) -> Result<NodeCommandLine<Cli>, String> {
        parse::<Cli>("fql_agent", std::iter::once("fql_agent").chain(args.iter().copied()).map(OsString::from), |c| &c.namespace).map_err(|e| e.to_string())
    }

    #[test]
    fn parameters_set_the_flags_of_the_same_name() {
        let c = run(&["--steps", "5", "--ros-args", "-p", "control_rate:=50", "-p", "follow:=true", "-p", "sims:=[/a, /b]", "-p", "set:=[fql.beta=2.0]", "-p", "mode:=serve", "-p", "use_sim_time:=false"]).unwrap();
        assert_eq!(c.cli, Cli { env: "Hopper-v4".into(), control_rate: Some(50.0), steps: Some(5), follow: true, sims: vec!["/a".into(), "/b".into()], overrides: vec!["fql.beta=2.0".into()], mode: Mode::Serve, namespace: String::new(), publish_clock: true });
        assert_eq!(c.names.fqn(), "/fql_agent");
        assert!(!c.use_sim_time);
        let c = run(&["--ros-args", "-p", "publish_clock:=false", "-p", "use_sim_time:=true"]).unwrap();
        assert!(!c.cli.publish_clock && c.use_sim_time);
        assert!(run(&["--publish-clock", "false"]).is_ok_and(|c| !c.cli.publish_clock));
        let e = run(&["--ros-args", "-p", "publish_clock:=1"]).unwrap_err();
        assert!(e.contains("parameter publish_clock") && e.contains("a bool, not integer 1"), "{e}");
        let c = run(&["--namespace", "/r1", "--ros-args", "-r", "__node:=pilot"]).unwrap();
        assert_eq!(c.names.fqn(), "/r1/pilot");
    }

    #[test]
    fn a_parameter_that_does_not_fit_is_refused_by_name_and_origin() {
        let e = run(&["--ros-args", "-p", "speed:=1"]).unwrap_err();
        assert!(e.contains("fql_agent has no parameter speed (from -p on the command line)") && e.contains("control_rate"), "{e}");
        let e = run(&["--ros-args", "-p", "steps:=1.5"]).unwrap_err();
        assert!(e.contains("parameter steps") && e.contains("an integer, not double 1.5"), "{e}");
        let e = run(&["--ros-args", "-p", "env:=5"]).unwrap_err();
        assert!(e.contains("a string, not integer 5"), "{e}");
        let e = run(&["--ros-args", "-p", "mode:=fly"]).unwrap_err();
        assert!(e.contains("parameter mode:=\"fly\"") && e.contains("fly"), "{e}");
        let e = run(&["--steps", "3", "--ros-args", "-p", "steps:=4"]).unwrap_err();
        assert!(e.contains("--steps on the command line and the parameter steps") && e.contains("give it once"), "{e}");
        let e = run(&["--namespace", "/a", "--ros-args", "-r", "__ns:=/b"]).unwrap_err();
        assert!(e.contains("give one"), "{e}");
        let e = run(&["--ros-args", "-p", "use_sim_time:=yes please"]).unwrap_err();
        assert!(e.contains("use_sim_time") && e.contains("is a bool"), "{e}");
        let e = run(&["--ros-args", "--enclave", "/x"]).unwrap_err();
        assert!(e.contains("--enclave is not supported"), "{e}");
    }

    #[test]
    fn log_levels_map_onto_the_tracing_filter() {
        let c = run(&["--ros-args", "--log-level", "warn", "--log-level", "rustdds:=debug", "--log-level", "r1.fql_agent:=FATAL", "-r", "__ns:=/r1"]).unwrap();
        assert_eq!(log_filter(&c.ros, &c.names, "info,rustdds=error"), "error,rustdds=debug");
    }
}
