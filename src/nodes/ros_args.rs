//! The rcl command line, read as rcl reads it: everything between `--ros-args` and `--` (or the end; several
//! blocks allowed) is taken out of a node's arguments before its own flags are parsed. What it holds:
//!
//! - remap rules (`-r/--remap [node:]from:=to`, `__node:=`, `__ns:=`): the node's name first, then its
//!   namespace, then every topic and service name; the first matching rule wins;
//! - parameters (`-p/--param [node:]name:=VALUE`, `--params-file FILE`), typed as rcl types YAML, gathered in
//!   rcl's own structure (one entry per node key in order of first appearance, later values replacing earlier
//!   ones in place) and resolved for one node as rclcpp resolves them: every matching key's values in the
//!   entries' order, later winning;
//! - log levels (`--log-level [logger:=]LEVEL`).
//!
//! rcl's other options (enclaves, log files, the logging switches) are refused by name, never ignored, and so
//! is anything else inside a block, as rclcpp refuses unknown ROS arguments.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use yaml_rust2::parser::{Event, Parser};
use yaml_rust2::scanner::TScalarStyle;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RosArgsError {
    #[error("{flag} needs a value after it (in --ros-args)")]
    MissingValue { flag: &'static str },
    #[error("--ros-args {flag} {value:?}: {why}")]
    Malformed { flag: &'static str, value: String, why: String },
    #[error("--ros-args {0} is not supported by fql's nodes ({1})")]
    Unsupported(String, &'static str),
    #[error("unknown ROS argument {0:?} inside --ros-args (rcl takes -r/--remap, -p/--param, --params-file, --log-level)")]
    Unknown(String),
    #[error("{0:?} outside --ros-args looks like a remap rule: ROS 2 takes it as `--ros-args -r {0}`")]
    BareRemap(String),
    #[error("cannot read the parameters file {}: {why}", file.display())]
    File { file: PathBuf, why: String },
    #[error("{name:?} is not a valid ROS name: {why}")]
    Name { name: String, why: String },
}

/// A parameter's value, as rcl types it.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamValue {
    Bool(bool),
    Int(i64),
    Double(f64),
    Str(String),
    BoolArray(Vec<bool>),
    IntArray(Vec<i64>),
    DoubleArray(Vec<f64>),
    StrArray(Vec<String>),
}

impl ParamValue {
    /// rcl's name of the type, for messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            ParamValue::Bool(_) => "bool",
            ParamValue::Int(_) => "integer",
            ParamValue::Double(_) => "double",
            ParamValue::Str(_) => "string",
            ParamValue::BoolArray(_) => "bool array",
            ParamValue::IntArray(_) => "integer array",
            ParamValue::DoubleArray(_) => "double array",
            ParamValue::StrArray(_) => "string array",
        }
    }
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        fn list<T: std::fmt::Display>(f: &mut std::fmt::Formatter<'_>, v: &[T]) -> std::fmt::Result {
            write!(f, "[{}]", v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", "))
        }
        match self {
            ParamValue::Bool(v) => write!(f, "{v}"),
            ParamValue::Int(v) => write!(f, "{v}"),
            ParamValue::Double(v) => write!(f, "{v:?}"),
            ParamValue::Str(v) => write!(f, "{v:?}"),
            ParamValue::BoolArray(v) => list(f, v),
            ParamValue::IntArray(v) => list(f, v),
            ParamValue::DoubleArray(v) => list(f, v),
            ParamValue::StrArray(v) => write!(f, "[{}]", v.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ")),
        }
    }
}

/// Where a parameter's value came from, for the messages that refuse it.
#[derive(Debug, Clone, PartialEq)]
pub enum Origin {
    CommandLine,
    File(PathBuf),
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Origin::CommandLine => write!(f, "-p on the command line"),
            Origin::File(p) => write!(f, "the parameters file {}", p.display()),
        }
    }
}

/// One parameter for one node: its dotted name, value and origin.
#[derive(Debug, Clone, PartialEq)]
pub struct Param {
    pub name: String,
    pub value: ParamValue,
    pub origin: Origin,
}

#[derive(Debug, Clone, PartialEq)]
enum Rule {
    NodeName(String),
    Namespace(String),
    /// A topic or service name (rcl's untyped rule applies to both).
    Name { from: String, to: String },
}

#[derive(Debug, Clone, PartialEq)]
struct Remap {
    node: Option<String>,
    rule: Rule,
}

impl Remap {
    /// Whether the rule is for the node called `node`: it names no node, or that one.
    fn applies_to(&self, node: &str) -> bool {
        self.node.as_deref().is_none_or(|n| n == node)
    }
}

/// One level for one logger (`None`: the default level).
#[derive(Debug, Clone, PartialEq)]
pub struct LogLevel {
    pub logger: Option<String>,
    /// A tracing level: error, warn, info or debug.
    pub level: &'static str,
}

/// What the `--ros-args` blocks of a command line hold.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosArgs {
    remaps: Vec<Remap>,
    /// rcl's parameter structure: node keys (with a leading `/`) in order of first appearance.
    params: Vec<(String, Vec<Param>)>,
    pub log_levels: Vec<LogLevel>,
}

impl RosArgs {
    /// Splits `args` (the program name first) into the node's own arguments and the ROS arguments.
    pub fn split(args: impl IntoIterator<Item = OsString>) -> Result<(Vec<OsString>, RosArgs), RosArgsError> {
        let mut ours = Vec::new();
        let mut ros = RosArgs::default();
        let mut args = args.into_iter();
        ours.extend(args.next());
        let mut inside = false;
        while let Some(arg) = args.next() {
            let text = arg.to_string_lossy().into_owned();
            if text == "--ros-args" {
                inside = true;
                continue;
            }
            if !inside {
                if text.contains(":=") && !text.starts_with('-') {
                    return Err(RosArgsError::BareRemap(text));
                }
                ours.push(arg);
                continue;
            }
            let mut value = |flag: &'static str| args.next().map(|v| v.to_string_lossy().into_owned()).ok_or(RosArgsError::MissingValue { flag });
            match text.as_str() {
                "--" => inside = false,
                "-r" | "--remap" => ros.remaps.push(parse_remap(&value("--remap")?)?),
                "-p" | "--param" => {
                    let rule = value("--param")?;
                    ros.param_rule(&rule)?;
                }
                "--params-file" => {
                    let file = PathBuf::from(value("--params-file")?);
                    ros.params_file(&file)?;
                }
                "--log-level" => ros.log_levels.push(parse_log_level(&value("--log-level")?)?),
                "-e" | "--enclave" => return Err(RosArgsError::Unsupported(text.clone(), "no SROS 2 security: the nodes use DDS without it")),
                "--log-file-name" | "--log-config-file" => return Err(RosArgsError::Unsupported(text.clone(), "the nodes log to stderr through tracing; redirect it, or set RUST_LOG")),
                s if ["--enable-", "--disable-"].iter().any(|p| s.starts_with(p)) && ["stdout-logs", "rosout-logs", "external-lib-logs"].iter().any(|x| s.ends_with(x)) => {
                    return Err(RosArgsError::Unsupported(text.clone(), "the nodes always log to stderr and to /rosout"));
                }
                _ => return Err(RosArgsError::Unknown(text.clone())),
            }
        }
        Ok((ours, ros))
    }

    /// The node's name: the first `__node` rule for it (or for any node), else `default`.
    pub fn node_name(&self, default: &str) -> String {
        self.remaps.iter().find_map(|r| match &r.rule {
            Rule::NodeName(n) if r.applies_to(default) => Some(n.clone()),
            _ => None,
        }).unwrap_or_else(|| default.to_string())
    }

    /// The namespace the first `__ns` rule for the node `name` (already renamed) gives, if any.
    pub fn namespace(&self, name: &str) -> Option<String> {
        self.remaps.iter().find_map(|r| match &r.rule {
            Rule::Namespace(ns) if r.applies_to(name) => Some(ns.clone()),
            _ => None,
        })
    }

    /// The names of a node called `default_name` whose namespace is `__ns`'s, else `namespace` (`""` or `/`
    /// for the root).
    pub fn names(&self, default_name: &str, namespace: &str) -> Result<NodeNames, RosArgsError> {
        let node = self.node_name(default_name);
        let namespace = self.namespace(&node).unwrap_or_else(|| namespace.to_string());
        let namespace = normalise_namespace(&namespace)?;
        let rules = self.remaps.iter().filter_map(|r| match &r.rule {
            Rule::Name { from, to } if r.applies_to(&node) => Some((from.clone(), to.clone())),
            _ => None,
        }).collect();
        Ok(NodeNames { node, namespace, rules })
    }

    /// Whether any `__ns` rule was given (for any node).
    pub fn sets_namespace(&self) -> bool {
        self.remaps.iter().any(|r| matches!(r.rule, Rule::Namespace(_)))
    }

    /// The parameters of the node whose fully qualified name is `fqn`, as rclcpp resolves them: the values of
    /// every key that matches `fqn`, in the order of the keys' first appearance, later ones replacing earlier
    /// ones; in the order the names first appear.
    pub fn parameters(&self, fqn: &str) -> Vec<Param> {
        let mut out: Vec<Param> = Vec::new();
        for (_, params) in self.params.iter().filter(|(key, _)| key_matches(key, fqn)) {
            for p in params {
                match out.iter_mut().find(|q| q.name == p.name) {
                    Some(q) => *q = p.clone(),
                    None => out.push(p.clone()),
                }
            }
        }
        out
    }

    /// Stores `value` under `node_key` as rcl does: an existing entry's value replaced in place, a new one
    /// appended.
    fn store(&mut self, node_key: &str, param: Param) {
        let key = if node_key.starts_with('/') { node_key.to_string() } else { format!("/{node_key}") };
        let entry = match self.params.iter().position(|(k, _)| *k == key) {
            Some(i) => &mut self.params[i].1,
            None => {
                self.params.push((key, Vec::new()));
                &mut self.params.last_mut().expect("just pushed").1
            }
        };
        match entry.iter_mut().find(|p| p.name == param.name) {
            Some(p) => *p = param,
            None => entry.push(param),
        }
    }

    /// `[node:]name:=VALUE`, the value read as one YAML document.
    fn param_rule(&mut self, rule: &str) -> Result<(), RosArgsError> {
        let bad = |why: &str| RosArgsError::Malformed { flag: "-p", value: rule.to_string(), why: why.to_string() };
        let (head, yaml) = rule.split_once(":=").ok_or_else(|| bad("a parameter is given as name:=value"))?;
        let (node, name) = match head.split_once(':') {
            Some((node, name)) => (node, name),
            None => ("/**", head),
        };
        if node != "/**" {
            check_token(node).map_err(|why| bad(&format!("the node name {node:?} {why}")))?;
        }
        check_param_name(name).map_err(|why| bad(&why))?;
        let events = yaml_events(yaml).map_err(|why| bad(&why))?;
        let mut cursor = Cursor { events: &events, at: 0 };
        let value = cursor.value().map_err(|why| bad(&why))?.ok_or_else(|| bad("a mapping is not a parameter value"))?;
        self.store(node, Param { name: name.to_string(), value, origin: Origin::CommandLine });
        Ok(())
    }

    /// A parameters file in rcl's layout: node keys (`node`, `/ns/node`, nested `ns: node:`, wildcards `/**`,
    /// `/*`), each holding `ros__parameters:` whose nested maps become dotted names.
    fn params_file(&mut self, file: &Path) -> Result<(), RosArgsError> {
        let err = |why: String| RosArgsError::File { file: file.to_path_buf(), why };
        let text = std::fs::read_to_string(file).map_err(|e| err(e.to_string()))?;
        let events = yaml_events(&text).map_err(err)?;
        let mut cursor = Cursor { events: &events, at: 0 };
        let mut found = Vec::new();
        match cursor.peek() {
            None => return Ok(()),
            Some(Event::MappingStart(..)) => cursor.node_keys(&mut Vec::new(), &mut found).map_err(err)?,
            Some(_) => return Err(err("the top level is not a mapping of node names".into())),
        }
        for (node, name, value) in found {
            self.store(&node, Param { name, value, origin: Origin::File(file.to_path_buf()) });
        }
        Ok(())
    }
}

/// A node's resolved names: its name, namespace and the name rules that apply to it.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeNames {
    pub node: String,
    /// `/` or `/a/b`.
    pub namespace: String,
    rules: Vec<(String, String)>,
}

impl NodeNames {
    /// Names without any remap rule.
    pub fn plain(node: &str, namespace: &str) -> Result<NodeNames, RosArgsError> {
        Ok(NodeNames { node: node.to_string(), namespace: normalise_namespace(namespace)?, rules: Vec::new() })
    }

    pub fn fqn(&self) -> String {
        if self.namespace == "/" { format!("/{}", self.node) } else { format!("{}/{}", self.namespace, self.node) }
    }

    /// The namespace as a prefix (`""` for the root, else `/a/b`).
    pub fn prefix(&self) -> &str {
        if self.namespace == "/" { "" } else { &self.namespace }
    }

    /// rcl's logger name of the node (`ns.node`, dots for slashes, no leading dot).
    pub fn logger(&self) -> String {
        self.fqn().trim_start_matches('/').replace('/', ".")
    }

    /// A topic or service name as the node uses it: expanded (`~`, `{node}`, `{ns}`, relative to the
    /// namespace), checked, then remapped by the first rule whose expanded match equals it.
    pub fn resolve(&self, name: &str) -> Result<String, RosArgsError> {
        let expanded = self.expand(name)?;
        for (from, to) in &self.rules {
            if self.expand(from)? == expanded {
                return self.expand(to);
            }
        }
        Ok(expanded)
    }

    /// [`NodeNames::resolve`] of a name given as an option, if one was given.
    pub fn resolve_given(&self, name: Option<&str>) -> Result<Option<String>, RosArgsError> {
        name.map(|n| self.resolve(n)).transpose()
    }

    fn expand(&self, name: &str) -> Result<String, RosArgsError> {
        let bad = |why: &str| RosArgsError::Name { name: name.to_string(), why: why.to_string() };
        let mut s = name.replace("{node}", &self.node).replace("{ns}", self.prefix()).replace("{namespace}", self.prefix());
        if let Some(rest) = s.strip_prefix('~') {
            if !(rest.is_empty() || rest.starts_with('/')) {
                return Err(bad("`~` must be followed by `/` or end the name"));
            }
            s = format!("{}/{}{rest}", self.prefix(), self.node);
        } else if !s.starts_with('/') {
            s = format!("{}/{s}", self.prefix());
        }
        check_full_name(&s).map_err(|why| bad(&why))?;
        Ok(s)
    }
}

/// `namespace` as rcl stores it: `/` for the root, else absolute without a trailing slash.
pub fn normalise_namespace(namespace: &str) -> Result<String, RosArgsError> {
    let ns = namespace.trim_end_matches('/');
    if ns.is_empty() {
        return Ok("/".into());
    }
    let bad = |why: String| RosArgsError::Name { name: namespace.to_string(), why };
    if !ns.starts_with('/') {
        return Err(bad("a namespace is absolute, like /robot1".into()));
    }
    check_full_name(ns).map_err(bad)?;
    Ok(ns.to_string())
}

/// One token of a name: letters, digits and `_`, not starting with a digit.
fn check_token(token: &str) -> Result<(), String> {
    if token.is_empty() {
        return Err("is empty".into());
    }
    if !token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err("holds characters other than letters, digits and _".into());
    }
    if token.starts_with(|c: char| c.is_ascii_digit()) {
        return Err("starts with a digit".into());
    }
    Ok(())
}

/// A fully qualified topic, service or namespace name (rmw's rules).
fn check_full_name(name: &str) -> Result<(), String> {
    if !name.starts_with('/') {
        return Err("is not absolute".into());
    }
    if name.len() > 1 && name.ends_with('/') {
        return Err("ends with /".into());
    }
    for token in name[1..].split('/') {
        check_token(token).map_err(|why| format!("its part {token:?} {why}"))?;
    }
    Ok(())
}

fn check_param_name(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("the parameter name is empty".into());
    }
    for part in name.split('.') {
        check_token(part).map_err(|why| format!("the parameter name {name:?}: its part {part:?} {why}"))?;
    }
    Ok(())
}

/// `[node:]from:=to`, `__node:=name`, `__ns:=/ns`.
fn parse_remap(rule: &str) -> Result<Remap, RosArgsError> {
    let bad = |why: &str| RosArgsError::Malformed { flag: "-r", value: rule.to_string(), why: why.to_string() };
    let (head, to) = rule.split_once(":=").ok_or_else(|| bad("a remap rule is from:=to"))?;
    // A node prefix is `token:` before the match; `rostopic://` and `rosservice://` are kinds, not nodes.
    let (node, from) = match head.split_once(':') {
        Some((n, rest)) if !rest.starts_with("//") => (Some(n), rest),
        _ => (None, head),
    };
    if let Some(n) = node {
        check_token(n).map_err(|why| bad(&format!("the node name {n:?} {why}")))?;
    }
    let node = node.map(str::to_string);
    let rule = match from {
        "__node" | "__name" => {
            check_token(to).map_err(|why| bad(&format!("the node name {to:?} {why}")))?;
            Rule::NodeName(to.to_string())
        }
        "__ns" => {
            if !to.starts_with('/') {
                return Err(bad("__ns takes an absolute namespace, like /robot1"));
            }
            Rule::Namespace(normalise_namespace(to).map_err(|e| bad(&e.to_string()))?)
        }
        from if from.starts_with("__") => return Err(bad("the special names are __node and __ns")),
        from => {
            let strip = |s: &str| s.strip_prefix("rostopic://").or_else(|| s.strip_prefix("rosservice://")).unwrap_or(s).to_string();
            let (from, to) = (strip(from), to.to_string());
            if from.contains('*') {
                return Err(bad("wildcards in remap rules are not implemented (as in rcl)"));
            }
            for name in [&from, &to] {
                let probe = NodeNames { node: "n".into(), namespace: "/".into(), rules: Vec::new() };
                probe.expand(name).map_err(|e| bad(&e.to_string()))?;
            }
            Rule::Name { from, to }
        }
    };
    Ok(Remap { node, rule })
}

/// `[logger:=]LEVEL`, LEVEL one of rcutils' (any case).
fn parse_log_level(rule: &str) -> Result<LogLevel, RosArgsError> {
    let (logger, level) = match rule.split_once(":=") {
        Some((l, v)) => (Some(l.to_string()), v),
        None => (None, rule),
    };
    let level = match level.to_ascii_lowercase().as_str() {
        "debug" => "debug",
        "info" | "unset" => "info",
        "warn" => "warn",
        "error" | "fatal" => "error",
        _ => return Err(RosArgsError::Malformed { flag: "--log-level", value: rule.into(), why: "the levels are debug, info, warn, error, fatal, unset".into() }),
    };
    if logger.as_deref().is_some_and(str::is_empty) {
        return Err(RosArgsError::Malformed { flag: "--log-level", value: rule.into(), why: "the logger name is empty".into() });
    }
    Ok(LogLevel { logger, level })
}

/// Whether the node key `key` (leading `/`) names the node `fqn`: `/*` one namespace level or name, `/**`
/// any number of them (rclcpp turns them into `(/\w+)` and `(/\w+)*`).
fn key_matches(key: &str, fqn: &str) -> bool {
    fn go(key: &[&str], name: &[&str]) -> bool {
        match key.split_first() {
            None => name.is_empty(),
            Some((&"**", rest)) => (0..=name.len()).any(|k| go(rest, &name[k..])),
            Some((&"*", rest)) => !name.is_empty() && go(rest, &name[1..]),
            Some((part, rest)) => name.first() == Some(part) && go(rest, &name[1..]),
        }
    }
    let key: Vec<&str> = key.trim_start_matches('/').split('/').collect();
    let name: Vec<&str> = fqn.trim_start_matches('/').split('/').collect();
    go(&key, &name)
}

fn yaml_events(text: &str) -> Result<Vec<Event>, String> {
    let mut parser = Parser::new_from_str(text);
    let mut events = Vec::new();
    loop {
        let (event, _) = parser.next_token().map_err(|e| e.to_string())?;
        match event {
            Event::StreamEnd => return Ok(events),
            Event::StreamStart | Event::DocumentStart | Event::DocumentEnd | Event::Nothing => {}
            Event::Alias(_) => return Err("YAML aliases are not taken in parameters".into()),
            e => events.push(e),
        }
    }
}

/// A walk over a document's events.
struct Cursor<'a> {
    events: &'a [Event],
    at: usize,
}

impl Cursor<'_> {
    fn peek(&self) -> Option<&Event> {
        self.events.get(self.at)
    }

    fn next(&mut self) -> Result<&Event, String> {
        let e = self.events.get(self.at).ok_or("the YAML ends early")?;
        self.at += 1;
        Ok(e)
    }

    fn key(&mut self) -> Result<Option<String>, String> {
        match self.next()? {
            Event::MappingEnd => Ok(None),
            Event::Scalar(k, ..) if !k.is_empty() => Ok(Some(k.clone())),
            _ => Err("a mapping's key is not a plain name".into()),
        }
    }

    /// Node keys down to `ros__parameters`, whose contents go into `found` under the joined node name.
    fn node_keys(&mut self, path: &mut Vec<String>, found: &mut Vec<(String, String, ParamValue)>) -> Result<(), String> {
        let Event::MappingStart(..) = self.next()? else { return Err(format!("under {:?}: a mapping of node names or ros__parameters", path.join("/"))) };
        while let Some(key) = self.key()? {
            if key == "ros__parameters" {
                if path.is_empty() {
                    return Err("ros__parameters with no node name above it".into());
                }
                let node = path.join("/");
                let mut names = Vec::new();
                self.parameters(&node, &mut names, found)?;
            } else {
                path.push(key);
                self.node_keys(path, found)?;
                path.pop();
            }
        }
        Ok(())
    }

    /// A mapping of parameters (nested mappings give dotted names).
    fn parameters(&mut self, node: &str, prefix: &mut Vec<String>, found: &mut Vec<(String, String, ParamValue)>) -> Result<(), String> {
        let Event::MappingStart(..) = self.next()? else { return Err(format!("{node}: ros__parameters holds a mapping of names to values")) };
        while let Some(key) = self.key()? {
            prefix.push(key);
            let name = prefix.join(".");
            check_param_name(&name).map_err(|why| format!("{node}: {why}"))?;
            if let Some(Event::MappingStart(..)) = self.peek() {
                self.parameters(node, prefix, found)?;
            } else {
                let value = self.value().map_err(|why| format!("{node}: parameter {name}: {why}"))?.expect("not a mapping");
                found.push((node.to_string(), name, value));
            }
            prefix.pop();
        }
        Ok(())
    }

    /// A scalar or a sequence of scalars of one type; `None` for a mapping (not consumed).
    fn value(&mut self) -> Result<Option<ParamValue>, String> {
        match self.peek() {
            Some(Event::MappingStart(..)) => return Ok(None),
            None => return Err("no value".into()),
            _ => {}
        }
        match self.next()?.clone() {
            Event::Scalar(v, style, _, tag) => Ok(Some(scalar(&v, style, tag.as_ref()))),
            Event::SequenceStart(..) => {
                let mut items = Vec::new();
                loop {
                    match self.next()?.clone() {
                        Event::SequenceEnd => break,
                        Event::Scalar(v, style, _, tag) => items.push(scalar(&v, style, tag.as_ref())),
                        _ => return Err("a list holds plain values only".into()),
                    }
                }
                array(items).map(Some)
            }
            _ => Err("not a value".into()),
        }
    }
}

/// rcl's typing of one scalar: a `!!str` tag or quotes make a string; otherwise YAML 1.1's booleans, then an
/// integer (C's `strtoll` base 0: decimal, 0x hex, 0 octal), then a double (with `.inf`, `.nan`), else a
/// string.
fn scalar(v: &str, style: TScalarStyle, tag: Option<&yaml_rust2::parser::Tag>) -> ParamValue {
    if tag.is_some_and(|t| t.handle == "tag:yaml.org,2002:" && t.suffix == "str") {
        return ParamValue::Str(v.to_string());
    }
    if matches!(style, TScalarStyle::SingleQuoted | TScalarStyle::DoubleQuoted) {
        return ParamValue::Str(v.to_string());
    }
    const TRUE: [&str; 11] = ["Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"];
    const FALSE: [&str; 11] = ["N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF"];
    if TRUE.contains(&v) {
        return ParamValue::Bool(true);
    }
    if FALSE.contains(&v) {
        return ParamValue::Bool(false);
    }
    if let Some(i) = c_integer(v) {
        return ParamValue::Int(i);
    }
    match v {
        ".nan" | ".NaN" | ".NAN" => return ParamValue::Double(f64::NAN),
        ".inf" | ".Inf" | ".INF" | "+.inf" | "+.Inf" | "+.INF" => return ParamValue::Double(f64::INFINITY),
        "-.inf" | "-.Inf" | "-.INF" => return ParamValue::Double(f64::NEG_INFINITY),
        _ => {}
    }
    // strtod also takes what Rust's parser takes but for the words below; it rejects neither.
    let t = v.trim_start();
    if !t.is_empty() && !["inf", "infinity", "nan"].iter().any(|w| t.trim_start_matches(['+', '-']).eq_ignore_ascii_case(w)) {
        if let Ok(d) = t.parse::<f64>() {
            return ParamValue::Double(d);
        }
    }
    ParamValue::Str(v.to_string())
}

/// `strtoll(v, &end, 0)` consuming all of `v`, without overflow.
fn c_integer(v: &str) -> Option<i64> {
    let t = v.trim_start();
    let (neg, digits) = match t.as_bytes().first()? {
        b'-' => (true, &t[1..]),
        b'+' => (false, &t[1..]),
        _ => (false, t),
    };
    let (radix, body) = if let Some(h) = digits.strip_prefix("0x").or_else(|| digits.strip_prefix("0X")) {
        (16, h)
    } else if digits.len() > 1 && digits.starts_with('0') {
        (8, &digits[1..])
    } else {
        (10, digits)
    };
    if body.is_empty() || !body.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    let magnitude = i128::from_str_radix(body, radix).ok()?;
    i64::try_from(if neg { -magnitude } else { magnitude }).ok()
}

/// A list of one type (rcl refuses mixed lists; an empty one has no type).
fn array(items: Vec<ParamValue>) -> Result<ParamValue, String> {
    macro_rules! all {
        ($variant:ident, $array:ident) => {
            if items.iter().all(|i| matches!(i, ParamValue::$variant(_))) {
                return Ok(ParamValue::$array(items.into_iter().map(|i| match i { ParamValue::$variant(v) => v, _ => unreachable!() }).collect()));
            }
        };
    }
    if items.is_empty() {
        return Err("an empty list has no type (rcl refuses it)".into());
    }
    all!(Bool, BoolArray);
    all!(Int, IntArray);
    all!(Double, DoubleArray);
    all!(Str, StrArray);
    Err(format!("a list holds values of one type, not {}", items.iter().map(ParamValue::type_name).collect::<Vec<_>>().join(", ")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn split(args: &[&str]) -> Result<(Vec<String>, RosArgs), RosArgsError> {
        RosArgs::split(std::iter::once("node").chain(args.iter().copied()).map(OsString::from))
            .map(|(ours, ros)| (ours.into_iter().skip(1).map(|s| s.into_string().unwrap()).collect(), ros))
    }

    #[test]
    fn ros_arguments_leave_the_nodes_own_and_blocks_end_at_a_double_dash() {
        let (ours, ros) = split(&["--mode", "serve", "--ros-args", "-r", "__ns:=/r1", "--", "--json", "--ros-args", "--log-level", "debug"]).unwrap();
        assert_eq!(ours, ["--mode", "serve", "--json"]);
        assert_eq!(ros.namespace("fql_agent").as_deref(), Some("/r1"));
        assert_eq!(ros.log_levels, [LogLevel { logger: None, level: "debug" }]);
        // launch_ros appends --ros-args even with nothing after it.
        let (ours, ros) = split(&["--json", "--ros-args"]).unwrap();
        assert_eq!((ours, ros), (vec!["--json".to_string()], RosArgs::default()));
    }

    #[test]
    fn unknown_unsupported_and_malformed_ros_arguments_are_refused_by_name() {
        assert_eq!(split(&["--ros-args", "--mode"]).unwrap_err(), RosArgsError::Unknown("--mode".into()));
        assert!(matches!(split(&["--ros-args", "-e", "/x"]).unwrap_err(), RosArgsError::Unsupported(f, _) if f == "-e"));
        assert!(matches!(split(&["--ros-args", "--disable-rosout-logs"]).unwrap_err(), RosArgsError::Unsupported(..)));
        assert!(matches!(split(&["--ros-args", "--log-file-name", "x"]).unwrap_err(), RosArgsError::Unsupported(..)));
        assert_eq!(split(&["--ros-args", "-r"]).unwrap_err(), RosArgsError::MissingValue { flag: "--remap" });
        for bad in ["a", "a:=", "__ns:=r1", "__node:=1x", "a*:=b", "__foo:=x", "n-1:a:=b"] {
            assert!(matches!(split(&["--ros-args", "-r", bad]), Err(RosArgsError::Malformed { .. })), "{bad}");
        }
        for bad in ["x", "x:=[1, a: 2]", "1x:=2", "a..b:=1", "x:=[1, 2.5]", "x:=[]"] {
            assert!(matches!(split(&["--ros-args", "-p", bad]), Err(RosArgsError::Malformed { .. })), "{bad}");
        }
        assert!(matches!(split(&["--ros-args", "--log-level", "loud"]), Err(RosArgsError::Malformed { .. })));
        assert_eq!(split(&["a:=b"]).unwrap_err(), RosArgsError::BareRemap("a:=b".into()));
    }

    #[test]
    fn values_are_typed_as_rcl_types_yaml() {
        let (_, ros) = split(&[
            "--ros-args", "-p", "i:=50", "-p", "d:=50.0", "-p", "s:='50'", "-p", "b:=yes", "-p", "h:=0x10", "-p", "o:=010", "-p", "e:=1e3",
            "-p", "inf:=-.inf", "-p", "t:=hello world", "-p", "l:=[1, 2]", "-p", "ls:=[a, 'b']", "-p", "tag:=!!str 5", "-p", "neg:=-3",
        ]).unwrap();
        let got: Vec<(String, ParamValue)> = ros.parameters("/n").into_iter().map(|p| (p.name, p.value)).collect();
        use ParamValue::*;
        let want = [
            ("i", Int(50)), ("d", Double(50.0)), ("s", Str("50".into())), ("b", Bool(true)), ("h", Int(16)), ("o", Int(8)), ("e", Double(1000.0)),
            ("inf", Double(f64::NEG_INFINITY)), ("t", Str("hello world".into())), ("l", IntArray(vec![1, 2])), ("ls", StrArray(vec!["a".into(), "b".into()])),
            ("tag", Str("5".into())), ("neg", Int(-3)),
        ];
        assert_eq!(got, want.map(|(n, v)| (n.to_string(), v)).to_vec());
    }

    #[test]
    fn parameters_resolve_in_rcls_order_with_wildcards_and_node_keys() {
        let dir = std::env::temp_dir().join(format!("fql-ros-args-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let first = dir.join("first.yaml");
        std::fs::write(&first, "/**:\n  ros__parameters:\n    a: 1\n    b: 1\nr1:\n  fql_agent:\n    ros__parameters:\n      b: 2\n      nested:\n        c: x\n/other:\n  ros__parameters:\n    a: 9\n").unwrap();
        let second = dir.join("second.yaml");
        std::fs::write(&second, "/r1/fql_agent:\n  ros__parameters:\n    a: 3\n").unwrap();
        let (_, ros) = split(&["--ros-args", "--params-file", first.to_str().unwrap(), "-p", "b:=7", "--params-file", second.to_str().unwrap(), "-p", "fql_agent:d:=1"]).unwrap();
        let got = |fqn: &str| ros.parameters(fqn).into_iter().map(|p| (p.name, p.value.to_string())).collect::<Vec<_>>();
        let s = |v: &[(&str, &str)]| v.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect::<Vec<_>>();
        // `-p b:=7` replaced b in the wildcard entry in place, which comes before /r1/fql_agent's: its b=2 wins,
        // as in rclcpp; the second file's a=3 goes into /r1/fql_agent's entry; `fql_agent:` is the root node.
        assert_eq!(got("/r1/fql_agent"), s(&[("a", "3"), ("b", "2"), ("nested.c", "\"x\"")]));
        assert_eq!(got("/fql_agent"), s(&[("a", "1"), ("b", "7"), ("d", "1")]));
        assert_eq!(got("/other"), s(&[("a", "9"), ("b", "7")]));
        let origin = ros.parameters("/r1/fql_agent").into_iter().find(|p| p.name == "a").unwrap().origin;
        assert_eq!(origin, Origin::File(second.clone()));

        std::fs::write(&first, "fql_agent:\n  ros__parameters:\n    a: [1, x]\n").unwrap();
        let e = split(&["--ros-args", "--params-file", first.to_str().unwrap()]).unwrap_err();
        assert!(e.to_string().contains("first.yaml") && e.to_string().contains("one type"), "{e}");
        std::fs::write(&first, "ros__parameters:\n  a: 1\n").unwrap();
        assert!(split(&["--ros-args", "--params-file", first.to_str().unwrap()]).unwrap_err().to_string().contains("no node name"));
        std::fs::write(&first, "a: [unclosed\n").unwrap();
        assert!(matches!(split(&["--ros-args", "--params-file", first.to_str().unwrap()]), Err(RosArgsError::File { .. })));
        assert!(matches!(split(&["--ros-args", "--params-file", dir.join("none.yaml").to_str().unwrap()]), Err(RosArgsError::File { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn wildcard_keys_match_as_in_rclcpp() {
        for (key, fqn, yes) in [
            ("/**", "/a", true), ("/**", "/ns/a", true), ("/*", "/a", true), ("/*", "/ns/a", false), ("/*/a", "/ns/a", true),
            ("/**/a", "/a", true), ("/**/a", "/x/y/a", true), ("/**/a", "/x/b", false), ("/a", "/ns/a", false), ("/ns/a", "/ns/a", true),
        ] {
            assert_eq!(key_matches(key, fqn), yes, "{key} {fqn}");
        }
    }

    #[test]
    fn names_resolve_relative_to_the_namespace_then_remap_first_match_wins() {
        let (_, ros) = split(&["--ros-args", "-r", "__node:=pilot", "-r", "__ns:=/r1", "-r", "other:joint_states:=/nope", "-r", "joint_states:=/hw/joints",
                               "-r", "joint_states:=/second", "-r", "pilot:~/status:=status_out", "-r", "/fql/get_action:=/abs"]).unwrap();
        let names = ros.names("fql_agent", "").unwrap();
        assert_eq!((names.node.as_str(), names.namespace.as_str(), names.fqn()), ("pilot", "/r1", "/r1/pilot".to_string()));
        assert_eq!(names.resolve("joint_states").unwrap(), "/hw/joints");
        assert_eq!(names.resolve("/r1/joint_states").unwrap(), "/hw/joints", "the match is compared expanded");
        assert_eq!(names.resolve("fql/action").unwrap(), "/r1/fql/action");
        assert_eq!(names.resolve("~/status").unwrap(), "/r1/status_out");
        assert_eq!(names.resolve("/fql/get_action").unwrap(), "/abs");
        assert_eq!(names.logger(), "r1.pilot");
        // In the root namespace the relative names are today's absolute ones.
        let root = NodeNames::plain("fql_sim", "").unwrap();
        assert_eq!(root.resolve("fql/observation").unwrap(), "/fql/observation");
        assert_eq!(root.resolve("joint_states").unwrap(), "/joint_states");
        for bad in ["a//b", "a/", "1a", "a b", "~x"] {
            assert!(root.resolve(bad).is_err(), "{bad}");
        }
        // `__node` for another node, and `__ns` before a rename, do not apply.
        let (_, ros) = split(&["--ros-args", "-r", "fql_sim:__node:=x", "-r", "fql_agent:__ns:=/a", "-r", "__ns:=/b"]).unwrap();
        let names = ros.names("fql_agent", "/ignored").unwrap();
        assert_eq!((names.node.as_str(), names.namespace.as_str()), ("fql_agent", "/a"));
        assert_eq!(ros.names("fql_sim", "").unwrap().fqn(), "/b/x");
    }
}
