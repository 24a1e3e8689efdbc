//! Live telemetry to the Rerun viewer: learning curves, every loss, the paper's Figure 5 and the moving robot.
//!
//! Training must never wait for a viewer. Everything is logged from one thread of its own, fed through a
//! bounded queue that the training side only ever `try_send`s to: a viewer that is absent, slow or gone fills
//! the queue, and what does not fit is dropped and counted, with one warning. A finished run's logs sent
//! after the fact ([`Viewer::replay`], `fql view`) have nothing to hold up, so they wait for room instead.

use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use rerun::{RecordingStream, RecordingStreamResult};

use crate::envs::{Geom, GeomPose, GeomShape};
use super::ActionHistograms;

/// Where telemetry goes: `save=PATH.rrd`, or `connect[=ADDR]` to a running viewer.
#[derive(Debug, Clone, PartialEq)]
pub enum RerunTarget {
    Save(PathBuf),
    /// A gRPC proxy URL, `rerun+http://HOST:PORT/proxy`.
    Connect(String),
}

impl std::str::FromStr for RerunTarget {
    type Err = String;
    fn from_str(s: &str) -> Result<RerunTarget, String> {
        let (mode, arg) = match s.split_once('=') {
            Some((m, a)) => (m, Some(a)),
            None => (s, None),
        };
        match (mode, arg) {
            ("save", Some(path)) if !path.is_empty() => Ok(RerunTarget::Save(path.into())),
            ("connect", None) => Ok(RerunTarget::Connect(format!("rerun+http://127.0.0.1:{}/proxy", rerun::DEFAULT_SERVER_PORT))),
            ("connect", Some(addr)) if addr.contains("://") => Ok(RerunTarget::Connect(addr.to_string())),
            ("connect", Some(addr)) if !addr.is_empty() => Ok(RerunTarget::Connect(format!("rerun+http://{addr}/proxy"))),
            _ => Err(format!("{s:?}: expected save=PATH.rrd, connect or connect=HOST:PORT")),
        }
    }
}

impl std::fmt::Display for RerunTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RerunTarget::Save(p) => write!(f, "save={}", p.display()),
            RerunTarget::Connect(url) => write!(f, "connect={url}"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("cannot start Rerun telemetry ({target}): {source}")]
pub struct ViewerError {
    target: String,
    source: rerun::RecordingStreamError,
}

type Job = Box<dyn FnOnce(&RecordingStream) -> RecordingStreamResult<()> + Send>;

/// Jobs waiting for the logging thread. Large enough for an evaluation's robot frames to pass a slow
/// moment, small enough that a stalled viewer costs little memory.
const QUEUE: usize = 8192;

/// The viewer connection of one run.
pub struct Viewer {
    tx: Option<SyncSender<Job>>,
    /// Whether the telemetry thread delivered everything (no job failed, the final flush finished).
    done: Receiver<bool>,
    target: RerunTarget,
    dropped: u64,
    /// Evaluation frames drawn so far: the `eval_frame` timeline, on which the robot moves.
    frames: i64,
    /// Live: items carry the wall time and are dropped rather than waited for.
    live: bool,
}

impl Viewer {
    /// Live telemetry of a run going on.
    pub fn start(target: &RerunTarget, application: &'static str) -> Result<Viewer, ViewerError> {
        Self::open(target, application, true)
    }

    /// A finished run's logs, on the `step` timeline only (the logs hold no wall time), every item delivered.
    pub fn replay(target: &RerunTarget, application: &'static str) -> Result<Viewer, ViewerError> {
        Self::open(target, application, false)
    }

    fn open(target: &RerunTarget, application: &'static str, live: bool) -> Result<Viewer, ViewerError> {
        let builder = rerun::RecordingStreamBuilder::new(application);
        let rec = match target {
            RerunTarget::Save(path) => builder.save(path),
            RerunTarget::Connect(url) => builder.connect_grpc_opts(url.clone()),
        }
        .map_err(|source| ViewerError { target: target.to_string(), source })?;
        let (tx, rx) = mpsc::sync_channel::<Job>(QUEUE);
        let (done_tx, done) = mpsc::channel();
        let flush_timeout = flush_timeout(target, live);
        let name = target.to_string();
        std::thread::Builder::new()
            .name("rerun-telemetry".into())
            .spawn(move || {
                let mut failed = false;
                for job in rx {
                    if let Err(e) = job(&rec) {
                        if !std::mem::replace(&mut failed, true) {
                            tracing::warn!("Rerun ({name}): {e} (further errors are not logged)");
                        }
                    }
                }
                let flushed = match rec.flush_with_timeout(flush_timeout) {
                    Ok(()) => {
                        drop(rec);
                        true
                    }
                    Err(e) => {
                        tracing::warn!("Rerun ({name}): telemetry not delivered at the end: {e}");
                        // Dropping the stream would wait for the viewer without a limit.
                        std::mem::forget(rec);
                        false
                    }
                };
                done_tx.send(flushed && !failed).ok();
            })
            .expect("spawn the telemetry thread");
        tracing::info!("Rerun telemetry: {target}");
        Ok(Viewer { tx: Some(tx), done, target: target.clone(), dropped: 0, frames: 0, live })
    }

    /// Queues `job` at environment step `step` (live: and the wall time now, dropped if the queue is full).
    fn log(&mut self, step: u64, job: impl FnOnce(&RecordingStream) -> RecordingStreamResult<()> + Send + 'static) {
        let wall = self.live.then(|| SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_nanos() as i64);
        let job: Job = Box::new(move |rec| {
            rec.set_time_sequence("step", step as i64);
            if let Some(wall) = wall {
                rec.set_timestamp_nanos_since_epoch("wall_time", wall);
            }
            job(rec)
        });
        let Some(tx) = &self.tx else { return };
        let sent = if self.live { tx.try_send(job).is_ok() } else { tx.send(job).is_ok() };
        if !sent {
            self.dropped += 1;
            if self.dropped == 1 {
                tracing::warn!("Rerun ({}) is not taking telemetry; training goes on and drops what does not fit (counted)", self.target);
            }
        }
    }

    /// Telemetry items dropped because the viewer did not keep up.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    pub fn episode(&mut self, step: u64, ret: f64, length: u64) {
        self.log(step, move |rec| {
            rec.log("train/episode_return", &rerun::Scalars::single(ret))?;
            rec.log("train/episode_length", &rerun::Scalars::single(length as f64))
        });
    }

    /// The mean losses since the last call (named as in `losses.jsonl`) and the collection rate.
    pub fn losses(&mut self, step: u64, losses: &[(String, f64)], steps_per_s: f64) {
        let losses = losses.to_vec();
        self.log(step, move |rec| {
            for (name, v) in &losses {
                let path = if name.starts_with("q1") || name.starts_with("q2") { format!("q/{name}") } else { format!("loss/{name}") };
                rec.log(path, &rerun::Scalars::single(*v))?;
            }
            rec.log("train/steps_per_s", &rerun::Scalars::single(steps_per_s))
        });
    }

    pub fn evaluation(&mut self, step: u64, returns: &[f64], friction: Option<crate::telemetry::Friction>, critic: Option<crate::telemetry::CriticError>) {
        let returns = returns.to_vec();
        self.log(step, move |rec| {
            let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
            rec.log("eval/return_mean", &rerun::Scalars::single(mean))?;
            rec.log("eval/returns", &rerun::Scalars::new(returns.iter().copied()))?;
            if let Some(f) = friction {
                rec.log("friction/e_b", &rerun::Scalars::single(f.e_b))?;
                rec.log("friction/e_h", &rerun::Scalars::single(f.e_h))?;
                rec.log("friction/theta", &rerun::Scalars::single(f.theta))?;
            }
            if let Some(c) = critic {
                rec.log("critic_error/bias", &rerun::Scalars::single(c.bias))?;
                rec.log("critic_error/abs", &rerun::Scalars::single(c.abs))?;
                rec.log("critic_error/true_return", &rerun::Scalars::single(c.true_return))?;
            }
            Ok(())
        });
    }

    /// The paper's Figure 5: per action dimension, the histograms `counts` of buffer actions and of their
    /// critic-chosen background vectors, and both sets as point clouds of their first (up to) three dims
    /// (none without the actions themselves, which the logs do not keep).
    pub fn action_distributions(&mut self, counts: ActionHistograms, dim: usize, buffer: Vec<f32>, background: Vec<f32>) {
        let bins = counts.bins;
        self.log(counts.step, move |rec| {
            let centres: Vec<f64> = (0..bins).map(|b| -1.0 + (b as f64 + 0.5) * 2.0 / bins as f64).collect();
            for (set, per_dim, values) in [("buffer", &counts.buffer, &buffer), ("background", &counts.background, &background)] {
                for (d, c) in per_dim.iter().enumerate() {
                    let c: Vec<f64> = c.iter().map(|&n| n as f64).collect();
                    rec.log(
                        format!("actions/{set}/dim_{d}"),
                        &rerun::BarChart::new(c).with_abscissa(centres.clone()).with_widths(vec![2.0 / bins as f32; bins]).with_color(set_color(set)),
                    )?;
                }
                if values.is_empty() {
                    continue;
                }
                let points: Vec<[f32; 3]> =
                    values.chunks_exact(dim).map(|a| [a[0], a.get(1).copied().unwrap_or(0.0), a.get(2).copied().unwrap_or(0.0)]).collect();
                rec.log(format!("actions/cloud/{set}"), &rerun::Points3D::new(points).with_colors([set_color(set)]).with_radii([0.01]))?;
            }
            Ok(())
        });
    }

    /// The robot's shapes, once (static): each geom an entity under `robot/`, moved by [`Viewer::robot_frame`].
    pub fn robot(&mut self, geoms: &[Geom]) {
        let geoms = geoms.to_vec();
        self.log(0, move |rec| {
            rec.log_static("robot", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
            for (i, g) in geoms.iter().enumerate() {
                let path = geom_path(i, g);
                let color = rerun::Color::from_unmultiplied_rgba(
                    (g.rgba[0] * 255.0) as u8, (g.rgba[1] * 255.0) as u8, (g.rgba[2] * 255.0) as u8, (g.rgba[3].max(0.3) * 255.0) as u8);
                match g.shape {
                    // The floor is the 3-D view's own ground grid: a drawn plane would dwarf the robot.
                    GeomShape::Plane { .. } => {}
                    GeomShape::Sphere { radius } => {
                        rec.log_static(path, &rerun::Ellipsoids3D::from_radii([radius as f32]).with_colors([color]).with_fill_mode(rerun::FillMode::Solid))?
                    }
                    GeomShape::Ellipsoid { radii } => rec.log_static(
                        path,
                        &rerun::Ellipsoids3D::from_half_sizes([(radii[0] as f32, radii[1] as f32, radii[2] as f32)]).with_colors([color]).with_fill_mode(rerun::FillMode::Solid),
                    )?,
                    GeomShape::Capsule { radius, half_length } => rec.log_static(
                        path,
                        // Rerun's capsules run from the origin along +z; MuJoCo's are centred.
                        &rerun::Capsules3D::from_lengths_and_radii([2.0 * half_length as f32], [radius as f32])
                            .with_translations([(0.0, 0.0, -half_length as f32)])
                            .with_colors([color])
                            .with_fill_mode(rerun::FillMode::Solid),
                    )?,
                    GeomShape::Cylinder { radius, half_length } => rec.log_static(
                        path,
                        &rerun::Cylinders3D::from_lengths_and_radii([2.0 * half_length as f32], [radius as f32]).with_colors([color]).with_fill_mode(rerun::FillMode::Solid),
                    )?,
                    GeomShape::Box { half } => rec.log_static(
                        path,
                        &rerun::Boxes3D::from_half_sizes([(half[0] as f32, half[1] as f32, half[2] as f32)]).with_colors([color]).with_fill_mode(rerun::FillMode::Solid),
                    )?,
                }
            }
            Ok(())
        });
    }

    /// One simulation frame of an evaluation episode: where each geom of [`Viewer::robot`] is.
    pub fn robot_frame(&mut self, step: u64, geoms: &[Geom], poses: Vec<GeomPose>) {
        self.frames += 1;
        let frame = self.frames;
        let paths: Vec<String> = geoms.iter().enumerate().map(|(i, g)| geom_path(i, g)).collect();
        self.log(step, move |rec| {
            rec.set_time_sequence("eval_frame", frame);
            for (path, p) in paths.iter().zip(&poses) {
                let m = |i: usize| p.mat[i] as f32;
                // MuJoCo's matrices are row-major, Rerun's columns are given one by one.
                let cols = [[m(0), m(3), m(6)], [m(1), m(4), m(7)], [m(2), m(5), m(8)]];
                let pos = [p.pos[0] as f32, p.pos[1] as f32, p.pos[2] as f32];
                rec.log(path.as_str(), &rerun::Transform3D::from_translation_mat3x3(pos, cols))?;
            }
            rec.disable_timeline("eval_frame");
            Ok(())
        });
    }

    /// Delivers what is queued: waits for a file to be complete, and at most a few seconds for a viewer.
    pub fn close(self) {
        drop(self)
    }

    /// [`Viewer::close`], saying whether everything logged was delivered (nothing dropped or failed).
    pub fn finish(mut self) -> bool {
        self.deliver()
    }

    fn deliver(&mut self) -> bool {
        if self.tx.take().is_none() {
            return true;
        }
        // The thread's last flush, and a margin for the jobs still queued before it.
        let wait = flush_timeout(&self.target, self.live) + Duration::from_secs(5);
        let delivered = match self.done.recv_timeout(wait) {
            Ok(delivered) => delivered,
            Err(_) => {
                tracing::warn!("Rerun ({}): gave up delivering telemetry at the end", self.target);
                false
            }
        };
        if self.dropped > 0 {
            tracing::warn!("Rerun ({}): {} telemetry items were dropped", self.target, self.dropped);
        }
        delivered && self.dropped == 0
    }
}

/// How long the telemetry thread's last flush may take: a live run's end must not wait long for a viewer,
/// while a replay is only its delivery and a file is written locally.
fn flush_timeout(target: &RerunTarget, live: bool) -> Duration {
    match target {
        RerunTarget::Save(_) => Duration::from_secs(600),
        RerunTarget::Connect(_) if live => Duration::from_secs(2),
        RerunTarget::Connect(_) => Duration::from_secs(30),
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        self.deliver();
    }
}

fn geom_path(i: usize, g: &Geom) -> String {
    let name = if g.name.is_empty() { format!("geom_{i}") } else { g.name.clone() };
    format!("robot/{name}")
}

fn set_color(set: &str) -> rerun::Color {
    if set == "buffer" { rerun::Color::from_rgb(66, 133, 244) } else { rerun::Color::from_rgb(244, 140, 40) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_parse_and_bad_ones_say_what_is_expected() {
        assert_eq!("save=a/b.rrd".parse::<RerunTarget>().unwrap(), RerunTarget::Save("a/b.rrd".into()));
        assert_eq!("connect".parse::<RerunTarget>().unwrap(), RerunTarget::Connect("rerun+http://127.0.0.1:9876/proxy".into()));
        assert_eq!("connect=10.0.0.2:9000".parse::<RerunTarget>().unwrap(), RerunTarget::Connect("rerun+http://10.0.0.2:9000/proxy".into()));
        assert_eq!("connect=rerun+http://h:1/proxy".parse::<RerunTarget>().unwrap(), RerunTarget::Connect("rerun+http://h:1/proxy".into()));
        for bad in ["save", "save=", "view", "connect="] {
            assert!(bad.parse::<RerunTarget>().unwrap_err().contains("save=PATH.rrd"), "{bad}");
        }
    }

    /// A viewer that is not there costs the trainer nothing: every call returns at once, the overflow is
    /// counted, and closing gives up after its few seconds.
    #[test]
    fn an_absent_viewer_never_blocks_logging() {
        // A port on loopback that nothing listens on.
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let target: RerunTarget = format!("connect=127.0.0.1:{port}").parse().unwrap();
        let mut v = Viewer::start(&target, "fql-test").unwrap();
        let start = std::time::Instant::now();
        for i in 0..(QUEUE as u64 * 3) {
            v.losses(i, &[("critic".to_string(), 1.0)], 100.0);
        }
        let logging = start.elapsed();
        assert!(logging < Duration::from_secs(20), "{logging:?}");
        let start = std::time::Instant::now();
        v.close();
        assert!(start.elapsed() < Duration::from_secs(15), "{:?}", start.elapsed());
    }
}
