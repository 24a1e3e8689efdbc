//! Recordings of the FQL topics as MCAP files that the standard tools read (the `mcap` CLI and Python reader
//! with `mcap-ros2-support`, Foxglove, `ros2 bag` with the MCAP storage plugin): ROS 2 profile, `ros2msg`
//! schemas, CDR messages under their ROS 2 type names.
//!
//! Crash safety: messages go into zstd chunks, and a chunk is closed at least every [`FLUSH_EVERY`], so a
//! killed process loses at most that much; every complete chunk before the cut is readable. The reading side
//! here ([`read`]) keeps everything up to the first damaged record and says where the file ended.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::msgs::{to_cdr, Action, Header, JointState, Observation, RosType, Time, TrainingStatus};

/// The longest a message waits in an open chunk.
pub const FLUSH_EVERY: Duration = Duration::from_secs(1);
/// Bytes of messages per chunk before it is closed anyway.
const CHUNK_SIZE: u64 = 512 * 1024;

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("cannot create recording {path}: {source}")]
    Create { path: PathBuf, source: std::io::Error },
    #[error("recording {path}: {source}")]
    Mcap { path: PathBuf, source: mcap::McapError },
    #[error("cannot read recording {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("recording {path} {message}")]
    Invalid { path: PathBuf, message: String },
}

/// What a recording is of, kept as metadata of its observation channels and as an MCAP metadata record
/// `fql`, so that offline training can refuse a recording of another task.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingInfo {
    pub task: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Which program wrote it (`fql train`, `fql_sim`, `fql_agent`).
    pub writer: String,
}

impl RecordingInfo {
    /// A recording of `spec`'s task written by `writer`.
    pub fn of(spec: &crate::envs::TaskSpec, writer: &str) -> RecordingInfo {
        RecordingInfo { task: spec.name.clone(), obs_dim: spec.obs_dim, action_dim: spec.action_dim, writer: writer.into() }
    }

    fn to_map(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("fql.task".to_string(), self.task.clone()),
            ("fql.obs_dim".to_string(), self.obs_dim.to_string()),
            ("fql.action_dim".to_string(), self.action_dim.to_string()),
            ("fql.writer".to_string(), self.writer.clone()),
            ("fql.version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
        ])
    }

    fn from_map(m: &BTreeMap<String, String>) -> Option<RecordingInfo> {
        Some(RecordingInfo {
            task: m.get("fql.task")?.clone(),
            obs_dim: m.get("fql.obs_dim")?.parse().ok()?,
            action_dim: m.get("fql.action_dim")?.parse().ok()?,
            writer: m.get("fql.writer").cloned().unwrap_or_default(),
        })
    }
}

/// A rosbag2 bag directory being written around the MCAP file: its `metadata.yaml` counts what the file
/// holds, as `ros2 bag info` shows it and `ros2 bag play` and other bag readers need it.
struct Bag {
    dir: PathBuf,
    file_name: String,
    /// Per topic: its type and message count.
    topics: BTreeMap<String, (String, u64)>,
    first_ns: Option<u64>,
    last_ns: u64,
}

/// The name of the metadata file of a rosbag2 bag directory.
pub const BAG_METADATA: &str = "metadata.yaml";

/// The QoS every topic is offered with (ROS 2's default: reliable, volatile, keep-last 10; infinite
/// durations), as rosbag2 writes it: the list `metadata.yaml` gives each topic, and the `offered_qos_profiles`
/// metadata of each MCAP channel (which bag readers match against the metadata).
const OFFERED_QOS: &str = "- history: 1
  depth: 10
  reliability: 1
  durability: 2
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: 1
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false
";

impl Bag {
    fn add(&mut self, topic: &str, type_name: &str, log_time: u64) {
        self.topics.entry(topic.to_string()).or_insert_with(|| (type_name.to_string(), 0)).1 += 1;
        self.first_ns.get_or_insert(log_time);
        self.last_ns = self.last_ns.max(log_time);
    }

    /// `metadata.yaml` in rosbag2's version 9 (Jazzy) layout.
    fn metadata(&self) -> String {
        let start = self.first_ns.unwrap_or(0);
        let duration = self.last_ns.saturating_sub(start);
        let count: u64 = self.topics.values().map(|(_, n)| n).sum();
        let mut y = String::from("rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n");
        y += &format!("  duration:\n    nanoseconds: {duration}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n  message_count: {count}\n");
        y += "  topics_with_message_count:\n";
        for (topic, (type_name, n)) in &self.topics {
            y += &format!("    - topic_metadata:\n        name: \"{topic}\"\n        type: \"{type_name}\"\n        serialization_format: cdr\n");
            y += "        offered_qos_profiles:\n";
            y += &OFFERED_QOS.lines().map(|l| format!("          {l}\n")).collect::<String>();
            y += &format!("        type_description_hash: \"\"\n      message_count: {n}\n");
        }
        y += "  compression_format: \"\"\n  compression_mode: \"\"\n";
        y += &format!("  relative_file_paths:\n    - \"{}\"\n", self.file_name);
        y += &format!("  files:\n    - path: \"{}\"\n      starting_time:\n        nanoseconds_since_epoch: {start}\n      duration:\n        nanoseconds: {duration}\n      message_count: {count}\n", self.file_name);
        y += &format!("  custom_data: ~\n  ros_distro: {}\n", crate::msgs::ROS_DISTRO);
        y
    }

    fn write_metadata(&self) -> std::io::Result<()> {
        crate::atomic_file::write_atomically(&self.dir.join(BAG_METADATA), self.metadata().as_bytes())
    }
}

/// Whether `path` names a rosbag2 bag directory rather than one MCAP file: a recording path ending in `.mcap`
/// is a file, any other is a bag directory.
pub fn is_bag(path: &Path) -> bool {
    path.extension().is_none_or(|e| e != "mcap")
}

/// An MCAP file being written, alone or as the storage of a rosbag2 bag directory.
pub struct Recorder {
    path: PathBuf,
    bag: Option<Bag>,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    info: RecordingInfo,
    channels: HashMap<String, u16>,
    schemas: HashMap<String, u16>,
    sequence: u32,
    last_flush: Instant,
    messages: u64,
}

/// An MCAP writer as every recording here is written: ROS 2 profile, zstd chunks of `chunk_size` bytes.
fn mcap_writer(file: File, library_note: &str, chunk_size: u64) -> Result<mcap::Writer<BufWriter<File>>, mcap::McapError> {
    mcap::WriteOptions::new()
        .profile("ros2")
        .library(format!("fql {}{library_note}", env!("CARGO_PKG_VERSION")))
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(chunk_size))
        .create(BufWriter::new(file))
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos() as u64
}

impl Recorder {
    pub fn create(path: &Path, info: RecordingInfo) -> Result<Recorder, RecordingError> {
        Recorder::create_chunked(path, info, CHUNK_SIZE)
    }

    /// Records to `path`: an MCAP file if it ends in `.mcap`, else a rosbag2 bag directory (which must not
    /// exist yet, as with `ros2 bag record -o`).
    fn create_chunked(path: &Path, info: RecordingInfo, chunk_size: u64) -> Result<Recorder, RecordingError> {
        let create_err = |source| RecordingError::Create { path: path.into(), source };
        let (bag, path) = if is_bag(path) {
            if path.exists() {
                return Err(create_err(std::io::Error::new(std::io::ErrorKind::AlreadyExists, "a bag directory must not exist yet")));
            }
            std::fs::create_dir_all(path).map_err(create_err)?;
            let name = path.file_name().map_or("bag".into(), |n| n.to_string_lossy().into_owned());
            let file_name = format!("{name}_0.mcap");
            let bag = Bag { dir: path.to_path_buf(), file_name: file_name.clone(), topics: BTreeMap::new(), first_ns: None, last_ns: 0 };
            bag.write_metadata().map_err(create_err)?;
            (Some(bag), path.join(file_name))
        } else {
            (None, path.to_path_buf())
        };
        let path = path.as_path();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| RecordingError::Create { path: path.into(), source })?;
        }
        let file = File::create(path).map_err(|source| RecordingError::Create { path: path.into(), source })?;
        let mcap_err = |source| RecordingError::Mcap { path: path.into(), source };
        let mut writer = mcap_writer(file, "", chunk_size).map_err(mcap_err)?;
        writer.write_metadata(&mcap::records::Metadata { name: "fql".into(), metadata: info.to_map() }).map_err(mcap_err)?;
        Ok(Recorder {
            path: path.into(),
            bag,
            writer: Some(writer),
            info,
            channels: HashMap::new(),
            schemas: HashMap::new(),
            sequence: 0,
            last_flush: Instant::now(),
            messages: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn channel<T: RosType>(&mut self, topic: &str) -> Result<u16, RecordingError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let path = self.path.clone();
        let mcap_err = |source| RecordingError::Mcap { path: path.clone(), source };
        let writer = self.writer.as_mut().expect("open until finished");
        let type_name = T::type_name();
        let schema = match self.schemas.get(&type_name) {
            Some(&id) => id,
            None => {
                let id = writer.add_schema(&type_name, "ros2msg", T::ros2msg_schema().as_bytes()).map_err(mcap_err)?;
                self.schemas.insert(type_name.clone(), id);
                id
            }
        };
        let mut metadata = if T::NAME == Observation::NAME { self.info.to_map() } else { BTreeMap::new() };
        metadata.insert("offered_qos_profiles".to_string(), OFFERED_QOS.to_string());
        let id = writer.add_channel(schema, topic, "cdr", &metadata).map_err(mcap_err)?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Records `msg` as published or received on `topic` now; `publish_time` is its header stamp.
    pub fn write<T: RosType + Serialize>(&mut self, topic: &str, msg: &T, publish_time_ns: u64) -> Result<(), RecordingError> {
        let channel_id = self.channel::<T>(topic)?;
        self.sequence = self.sequence.wrapping_add(1);
        let log_time = now_ns();
        let header = mcap::records::MessageHeader { channel_id, sequence: self.sequence, log_time, publish_time: publish_time_ns };
        let path = self.path.clone();
        let mcap_err = |source| RecordingError::Mcap { path: path.clone(), source };
        let writer = self.writer.as_mut().expect("open until finished");
        writer.write_to_known_channel(&header, &to_cdr(msg)).map_err(mcap_err)?;
        self.messages += 1;
        if let Some(bag) = &mut self.bag {
            bag.add(topic, &T::type_name(), log_time);
        }
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            writer.flush().map_err(mcap_err)?;
            // The metadata follows the flushed chunks, so a killed recorder leaves a bag that opens.
            if let Some(bag) = &self.bag {
                bag.write_metadata().map_err(|source| RecordingError::Create { path: bag.dir.clone(), source })?;
            }
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    /// Writes the summary and footer: the file is complete and indexed.
    pub fn finish(mut self) -> Result<(), RecordingError> {
        self.close()
    }

    fn close(&mut self) -> Result<(), RecordingError> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|source| RecordingError::Mcap { path: self.path.clone(), source })?;
            match &self.bag {
                Some(bag) => {
                    bag.write_metadata().map_err(|source| RecordingError::Create { path: bag.dir.clone(), source })?;
                    tracing::info!("recorded {} messages to the bag {}", self.messages, bag.dir.display());
                }
                None => tracing::info!("recorded {} messages to {}", self.messages, self.path.display()),
            }
        }
        Ok(())
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Err(e) = self.close() {
            tracing::warn!("{e}");
        }
    }
}


/// Records an in-process run as the two nodes would publish it on the default topics: each observation
/// with its joint states, each action stamped like the observation it answers, each status.
pub struct StreamRecorder {
    recorder: Recorder,
    topics: RecordedTopics,
    joint_names: Vec<String>,
    session: u64,
    last_stamp: Time,
}

impl StreamRecorder {
    pub fn new(recorder: Recorder, joint_names: Vec<String>, session: u64) -> StreamRecorder {
        StreamRecorder { recorder, topics: RecordedTopics::in_namespace(""), joint_names, session, last_stamp: Time::default() }
    }

    /// Records the observation of `task`'s current state; returns its stamp, for the action that answers it.
    #[allow(clippy::too_many_arguments)]
    pub fn observation(&mut self, task: &dyn crate::envs::Task, obs: &[f64], reward: f64, terminated: bool, truncated: bool,
                       episode: u64, step: u32) -> Result<Time, RecordingError> {
        self.last_stamp = Time::now_after(self.last_stamp);
        let header = Header::at(self.last_stamp);
        let o = Observation { header: header.clone(), observation: obs.to_vec(), reward, terminated, truncated, episode, step, session: self.session };
        self.recorder.write(&self.topics.observation, &o, header.stamp.as_nanos())?;
        let r = task.joint_readings();
        if !r.position.is_empty() {
            let j = JointState { header, name: self.joint_names.clone(), position: r.position, velocity: r.velocity, effort: r.effort };
            self.recorder.write(&self.topics.joint_states, &j, self.last_stamp.as_nanos())?;
        }
        Ok(self.last_stamp)
    }

    pub fn action(&mut self, answers: Time, action: &[f64], q: Option<f32>) -> Result<(), RecordingError> {
        let a = Action { header: Header::at(answers), action: action.to_vec(), q: q.map_or(f64::NAN, f64::from) };
        self.recorder.write(&self.topics.action, &a, answers.as_nanos())
    }

    pub fn status(&mut self, status: &TrainingStatus) -> Result<(), RecordingError> {
        self.recorder.write(&self.topics.status, status, status.header.stamp.as_nanos())
    }

    pub fn finish(self) -> Result<(), RecordingError> {
        self.recorder.finish()
    }
}

/// The topics a namespace's nodes use (`""` for the defaults `/joint_states`, `/fql/...`).
#[derive(Debug, Clone)]
pub struct RecordedTopics {
    pub joint_states: String,
    pub observation: String,
    pub action: String,
    pub status: String,
}

impl RecordedTopics {
    pub fn in_namespace(ns: &str) -> RecordedTopics {
        let ns = ns.trim_end_matches('/');
        RecordedTopics {
            joint_states: format!("{ns}/joint_states"),
            observation: format!("{ns}/fql/observation"),
            action: format!("{ns}/fql/action"),
            status: format!("{ns}/fql/status"),
        }
    }
}

/// The FQL messages of a recording, in file order, grouped by namespace (a recording of several simulators
/// holds one stream per namespace).
#[derive(Debug, Default)]
pub struct Recorded {
    pub info: Option<RecordingInfo>,
    /// Per namespace: observations and actions in the order recorded.
    pub streams: BTreeMap<String, Vec<Recorded1>>,
    pub messages: u64,
    /// Why reading stopped before the end, if it did (a recording cut off by a crash).
    pub cut_short: Option<String>,
}

/// One observation or action of a recording.
#[derive(Debug, Clone)]
pub enum Recorded1 {
    Observation(Observation),
    Action(Action),
}

/// Reads every FQL observation and action of an MCAP file: complete files through their chunks, files of a
/// killed writer up to the last complete chunk. Other topics are skipped; a message that does not decode is
/// an error naming it.
/// A rosbag2 bag directory is read through its MCAP file.
pub fn read(path: &Path) -> Result<Recorded, RecordingError> {
    let path = &bag_storage(path)?;
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Read { path: path.into(), source })?;
    read_bytes(&bytes, path)
}

/// The MCAP file of a recording: the path itself, or the one MCAP file of a bag directory.
fn bag_storage(path: &Path) -> Result<PathBuf, RecordingError> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let read_err = |source| RecordingError::Read { path: path.into(), source };
    let mut files: Vec<PathBuf> = std::fs::read_dir(path).map_err(read_err)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    match files.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(RecordingError::Invalid { path: path.into(), message: "is a directory without an MCAP file (not a bag)".into() }),
        _ => Err(RecordingError::Invalid { path: path.into(), message: format!("holds {} MCAP files; split bags are not read", files.len()) }),
    }
}

/// What [`reindex`] made of a bag.
#[derive(Debug)]
pub struct Reindexed {
    /// The bag's MCAP file, now complete and indexed.
    pub file: PathBuf,
    /// The file as it was, kept beside it.
    pub original: PathBuf,
    pub messages: u64,
    /// Why reading stopped before the end of the original file (a killed recorder's open chunk), if it did.
    pub cut_short: Option<String>,
}

/// Repairs the bag directory `dir` as `ros2 bag reindex` does: its MCAP file, as a killed recorder left it
/// (no summary or footer, perhaps a partial last chunk), is rewritten complete and indexed with every record
/// up to its last complete chunk, and `metadata.yaml` is rewritten to count exactly those messages, so that
/// every rosbag2 reader opens it. The original file is kept beside it as `<file>.before-reindex`.
pub fn reindex(dir: &Path) -> Result<Reindexed, RecordingError> {
    if !dir.is_dir() {
        return Err(RecordingError::Invalid { path: dir.into(), message: "is not a bag directory (rosbag2 bags are directories; a lone MCAP file needs no metadata.yaml)".into() });
    }
    let file = bag_storage(dir)?;
    let bytes = std::fs::read(&file).map_err(|source| RecordingError::Read { path: file.clone(), source })?;
    let invalid = |message: String| RecordingError::Invalid { path: file.clone(), message };
    let file_name = file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{file_name}.reindex-{}", std::process::id()));
    let create_err = |source| RecordingError::Create { path: tmp.clone(), source };
    let mcap_err = |source| RecordingError::Mcap { path: tmp.clone(), source };
    let mut writer = mcap_writer(File::create(&tmp).map_err(create_err)?, " (reindexed)", CHUNK_SIZE).map_err(mcap_err)?;
    let mut bag = Bag { dir: dir.to_path_buf(), file_name: file_name.clone(), topics: BTreeMap::new(), first_ns: None, last_ns: 0 };
    // Old ids to the new file's: schemas by (name, encoding, data), channels with their topic and type.
    let mut schemas: HashMap<u16, (String, String, Vec<u8>, Option<u16>)> = HashMap::new();
    let mut channels: HashMap<u16, (u16, String, String)> = HashMap::new();
    let mut messages = 0u64;
    let mut copy = |record: mcap::records::Record<'_>, writer: &mut mcap::Writer<BufWriter<File>>| -> Result<(), String> {
        use mcap::records::Record;
        match record {
            Record::Schema { header, data } => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned(), None));
            }
            Record::Channel(c) => {
                let schema = schemas.get_mut(&c.schema_id).ok_or_else(|| format!("channel {} names schema {}, which was never defined", c.topic, c.schema_id))?;
                let schema_id = if let Some(id) = schema.3 {
                    id
                } else {
                    let id = writer.add_schema(&schema.0, &schema.1, &schema.2).map_err(|e| e.to_string())?;
                    schema.3 = Some(id);
                    id
                };
                let id = writer.add_channel(schema_id, &c.topic, &c.message_encoding, &c.metadata).map_err(|e| e.to_string())?;
                channels.insert(c.id, (id, c.topic, schema.0.clone()));
            }
            Record::Message { header, data } => {
                let (id, topic, type_name) = channels.get(&header.channel_id).ok_or_else(|| format!("message {} is on channel {}, which was never defined", header.sequence, header.channel_id))?;
                writer.write_to_known_channel(&mcap::records::MessageHeader { channel_id: *id, ..header }, &data).map_err(|e| e.to_string())?;
                bag.add(topic, type_name, header.log_time);
                messages += 1;
            }
            Record::Metadata(m) => writer.write_metadata(&m).map_err(|e| e.to_string())?,
            _ => {}
        }
        Ok(())
    };
    let records = mcap::read::LinearReader::new_with_options(&bytes, enumset::enum_set!(mcap::read::Options::IgnoreEndMagic))
        .map_err(|e| invalid(format!("is not an MCAP file: {e}")))?;
    let mut cut_short = None;
    for record in records {
        let outcome = record.map_err(|e| e.to_string()).and_then(|r| match r {
            mcap::records::Record::Chunk { header, data } => {
                let content = decompress(&header, &data)?;
                mcap::read::LinearReader::sans_magic(&content).try_for_each(|r| copy(r.map_err(|e| e.to_string())?, &mut writer))
            }
            other => copy(other, &mut writer),
        });
        if let Err(e) = outcome {
            cut_short = Some(e);
            break;
        }
    }
    writer.finish().map_err(mcap_err)?;
    drop(writer);
    let original = (0..).map(|n| dir.join(if n == 0 { format!("{file_name}.before-reindex") } else { format!("{file_name}.before-reindex-{n}") }))
        .find(|p| !p.exists()).expect("a free name");
    std::fs::rename(&file, &original).map_err(|source| RecordingError::Create { path: original.clone(), source })?;
    std::fs::rename(&tmp, &file).map_err(|source| RecordingError::Create { path: file.clone(), source })?;
    bag.write_metadata().map_err(|source| RecordingError::Create { path: dir.join(BAG_METADATA), source })?;
    Ok(Reindexed { file, original, messages, cut_short })
}

/// The largest chunk this reader decompresses: a bound on memory that a lying size field cannot move (the
/// writers of ROS 2 recordings use chunks of a few MiB).
const MAX_CHUNK: u64 = 1 << 30;

pub fn read_bytes(bytes: &[u8], path: &Path) -> Result<Recorded, RecordingError> {
    let invalid = |message: String| RecordingError::Invalid { path: path.into(), message };
    // Records are read one by one and each chunk is decompressed here, within its declared size and
    // [`MAX_CHUNK`], so that every length a file states is checked against the bytes really there.
    let records = mcap::read::LinearReader::new_with_options(bytes, enumset::enum_set!(mcap::read::Options::IgnoreEndMagic))
        .map_err(|e| invalid(format!("is not an MCAP file: {e}")))?;
    let mut reader = Reader::default();
    for record in records {
        let outcome = record.map_err(|e| e.to_string()).and_then(|r| match r {
            mcap::records::Record::Chunk { header, data } => {
                let content = decompress(&header, &data)?;
                mcap::read::LinearReader::sans_magic(&content).try_for_each(|r| reader.take(r.map_err(|e| e.to_string())?))
            }
            other => reader.take(other),
        });
        if let Err(e) = outcome {
            reader.out.cut_short = Some(e);
            break;
        }
    }
    let mut out = reader.out;
    if let (0, Some(why)) = (out.messages, &out.cut_short) {
        return Err(invalid(format!("is not an MCAP file, or holds no complete chunk: {why}")));
    }
    let decode_errors = std::mem::take(&mut reader.decode_error);
    if let Some(e) = decode_errors {
        return Err(invalid(e));
    }
    out.streams.retain(|_, v| !v.is_empty());
    Ok(out)
}

fn decompress<'a>(header: &mcap::records::ChunkHeader, data: &'a [u8]) -> Result<std::borrow::Cow<'a, [u8]>, String> {
    if header.uncompressed_size > MAX_CHUNK {
        return Err(format!("a chunk claims {} bytes, more than this reader's limit of {MAX_CHUNK}", header.uncompressed_size));
    }
    match header.compression.as_str() {
        "" => Ok(std::borrow::Cow::Borrowed(data)),
        "zstd" => {
            use std::io::Read;
            let mut out = Vec::new();
            let decoder = zstd::stream::read::Decoder::new(data).map_err(|e| format!("zstd chunk: {e}"))?;
            decoder.take(header.uncompressed_size).read_to_end(&mut out).map_err(|e| format!("zstd chunk: {e}"))?;
            if out.len() as u64 != header.uncompressed_size {
                return Err(format!("a chunk holds {} bytes, its header says {}", out.len(), header.uncompressed_size));
            }
            Ok(std::borrow::Cow::Owned(out))
        }
        other => Err(format!("chunks compressed with {other:?} are not supported (only zstd and none)")),
    }
}

/// Links channels to their schemas and keeps the FQL messages, as records arrive.
#[derive(Default)]
struct Reader {
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, (String, String, BTreeMap<String, String>)>,
    out: Recorded,
    /// The first FQL message that did not decode: the file is not what it says.
    decode_error: Option<String>,
}

impl Reader {
    fn take(&mut self, record: mcap::records::Record<'_>) -> Result<(), String> {
        use mcap::records::Record;
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                self.channels.insert(c.id, (c.topic, schema, c.metadata));
            }
            Record::Message { header, data } => {
                let Some((topic, schema, metadata)) = self.channels.get(&header.channel_id) else {
                    return Err(format!("message {} is on channel {}, which was never defined", header.sequence, header.channel_id));
                };
                self.out.messages += 1;
                let item = if *schema == Observation::type_name() {
                    if self.out.info.is_none() {
                        self.out.info = RecordingInfo::from_map(metadata);
                    }
                    crate::msgs::from_cdr(&data).map(Recorded1::Observation)
                } else if *schema == Action::type_name() {
                    crate::msgs::from_cdr(&data).map(Recorded1::Action)
                } else {
                    return Ok(());
                };
                match item {
                    Ok(item) => {
                        let ns = topic.strip_suffix("/fql/observation").or_else(|| topic.strip_suffix("/fql/action")).unwrap_or(topic);
                        self.out.streams.entry(ns.to_string()).or_default().push(item);
                    }
                    Err(e) => {
                        self.decode_error.get_or_insert_with(|| format!("message {} on {topic}: {e}", header.sequence));
                        return Err(e.to_string());
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// The types recorded, for the tools that list them.
pub fn recorded_types() -> [String; 4] {
    [Observation::type_name(), Action::type_name(), JointState::type_name(), TrainingStatus::type_name()]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> RecordingInfo {
        RecordingInfo { task: "Hopper-v4".into(), obs_dim: 2, action_dim: 1, writer: "test".into() }
    }

    fn write_some(path: &Path, n: u32) {
        let mut r = Recorder::create_chunked(path, info(), 16 * 1024).unwrap();
        let t = RecordedTopics::in_namespace("");
        for i in 0..n {
            let stamp = Time { sec: 1, nanosec: i };
            let o = Observation { header: Header::at(stamp), observation: vec![i as f64, 0.5], step: i, ..Default::default() };
            r.write(&t.observation, &o, stamp.as_nanos()).unwrap();
            r.write(&t.action, &Action { header: o.header.clone(), action: vec![-(i as f64)], q: 1.0 }, stamp.as_nanos()).unwrap();
            r.write(&t.joint_states, &JointState::default(), stamp.as_nanos()).unwrap();
        }
        r.finish().unwrap();
    }

    #[test]
    fn a_recording_reads_back_in_order_with_its_info() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        write_some(&path, 100);
        let rec = read(&path).unwrap();
        assert_eq!(rec.info, Some(info()));
        assert_eq!(rec.messages, 300);
        assert!(rec.cut_short.is_none(), "{:?}", rec.cut_short);
        let s = &rec.streams[""];
        assert_eq!(s.len(), 200);
        match (&s[10], &s[11]) {
            (Recorded1::Observation(o), Recorded1::Action(a)) => {
                assert_eq!(o.step, 5);
                assert_eq!(a.action, vec![-5.0]);
                assert_eq!(a.header.stamp, o.header.stamp);
            }
            other => panic!("{other:?}"),
        }
    }

    /// What a killed writer leaves: the complete chunks read back, the cut is reported, nothing panics.
    #[test]
    fn a_truncated_recording_reads_up_to_its_last_complete_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        write_some(&path, 3000);
        let whole = std::fs::read(&path).unwrap();
        let all = read_bytes(&whole, &path).unwrap().messages;
        let mut last = 0;
        for cut in (0..whole.len()).step_by(whole.len() / 97 + 1) {
            match read_bytes(&whole[..cut], &path) {
                Ok(r) => {
                    assert!(r.messages <= all);
                    assert!(r.messages >= last, "a longer prefix reads no fewer messages");
                    last = r.messages;
                }
                Err(e) => assert!(e.to_string().contains("a.mcap"), "{e}"),
            }
        }
        assert!(last > all / 2, "{last} of {all}");
        // Garbage is refused by name.
        assert!(read_bytes(b"not an mcap at all", &path).unwrap_err().to_string().contains("not an MCAP"));
    }
}
