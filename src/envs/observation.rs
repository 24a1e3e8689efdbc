//! A task file's observation parts, resolved on their model: which entries of `qpos` and `qvel` each reads,
//! which bodies or sites. Resolving once at start-up keeps a step's observation a copy of numbers (no name
//! look-ups), and the state topics' observer rebuilds observations through these same lines.

use super::task_file::{axis_indices, Angle, ObsPart, PointKind};
use super::EnvError;
use crate::mujoco::{Data, Model};

/// A point of the model whose world position is read: a body's frame or a site.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Point {
    Body(usize),
    Site(usize),
}

impl Point {
    pub(crate) fn resolve(kind: PointKind, name: &str, model: &Model) -> Result<Point, EnvError> {
        let id = model.id(kind.obj(), name)?;
        Ok(match kind {
            PointKind::Body => Point::Body(id),
            PointKind::Site => Point::Site(id),
        })
    }

    pub(crate) fn position(self, d: &Data) -> [f64; 3] {
        let (all, i) = match self {
            Point::Body(b) => (d.xpos(), b),
            Point::Site(s) => (d.site_xpos(), s),
        };
        [all[3 * i], all[3 * i + 1], all[3 * i + 2]]
    }

    /// The world-frame position of `self` minus that of `to`.
    pub(crate) fn offset_to(self, to: Point, d: &Data) -> [f64; 3] {
        let (a, b) = (self.position(d), to.position(d));
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }
}

/// One part of the observation, resolved.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Part {
    Qpos { entries: Vec<usize>, angle: Option<Angle> },
    Qvel { entries: Vec<usize>, clip: Option<f64> },
    /// The world axes kept, in order.
    Offset { from: Point, to: Point, axes: Vec<usize> },
    /// The parts read per body start at body `skip` (10 or 6 entries per body), `qfrc_actuator` at entry `skip`.
    Cinert { skip: usize },
    Cvel { skip: usize },
    QfrcActuator { skip: usize },
    /// Clipped to `clip` = (min, max) if given (where `[contact_forces]` is on: ±its clip, which its cost
    /// reads too).
    CfrcExt { skip: usize, clip: Option<(f64, f64)> },
    /// The first `take` entries (all if none), each clipped to ±`clip` if given.
    QfrcConstraint { clip: Option<f64>, take: Option<usize> },
}

/// The `qpos` (or `qvel`) entries of the named scalar joints, or every entry from `skip` on.
fn entries(joints: &[String], skip: usize, len: usize, model: &Model, velocity: bool) -> Result<Vec<usize>, EnvError> {
    if joints.is_empty() {
        return Ok((skip..len).collect());
    }
    joints
        .iter()
        .map(|j| {
            let (q, v) = model.joint_address_of(j)?;
            Ok(if velocity { v } else { q })
        })
        .collect()
}

impl Part {
    /// `part` on `model` (its names checked by `TaskDef::check` before).
    pub(crate) fn resolve(part: &ObsPart, model: &Model, contact_clip: Option<f64>) -> Result<Part, EnvError> {
        Ok(match part {
            ObsPart::Qpos { skip, joints, function } => Part::Qpos { entries: entries(joints, *skip, model.nq(), model, false)?, angle: *function },
            ObsPart::Qvel { clip, joints } => Part::Qvel { entries: entries(joints, 0, model.nv(), model, true)?, clip: *clip },
            ObsPart::Offset { from, to, kind, axes } => Part::Offset {
                from: Point::resolve(*kind, from, model)?,
                to: Point::resolve(*kind, to, model)?,
                axes: match axes {
                    Some(a) => axis_indices(a).map_err(EnvError::Unsupported)?,
                    None => vec![0, 1, 2],
                },
            },
            ObsPart::Cinert { skip } => Part::Cinert { skip: *skip },
            ObsPart::Cvel { skip } => Part::Cvel { skip: *skip },
            ObsPart::QfrcActuator { skip } => Part::QfrcActuator { skip: *skip },
            ObsPart::QfrcConstraint { clip, take } => Part::QfrcConstraint { clip: *clip, take: *take },
            ObsPart::CfrcExt { skip, clip } => Part::CfrcExt { skip: *skip, clip: clip.map(|[l, h]| (l, h)).or(contact_clip.map(|c| (-c, c))) },
        })
    }

    /// The part's name as a task file writes it.
    pub(crate) fn name(&self) -> &'static str {
        match self {
            Part::Qpos { .. } => "qpos",
            Part::Qvel { .. } => "qvel",
            Part::Offset { .. } => "offset",
            Part::Cinert { .. } => "cinert",
            Part::Cvel { .. } => "cvel",
            Part::QfrcActuator { .. } => "qfrc_actuator",
            Part::CfrcExt { .. } => "cfrc_ext",
            Part::QfrcConstraint { .. } => "qfrc_constraint",
        }
    }

    /// Appends this part of the observation of the simulation `d`.
    pub(crate) fn observe(&self, d: &Data, obs: &mut Vec<f64>) {
        match self {
            Part::Qpos { .. } | Part::Qvel { .. } => self.kinematic(d.qpos(), d.qvel(), obs),
            Part::Offset { from, to, axes } => {
                let o = from.offset_to(*to, d);
                obs.extend(axes.iter().map(|&i| o[i]));
            }
            Part::Cinert { skip } => obs.extend_from_slice(&d.cinert()[10 * skip..]),
            Part::Cvel { skip } => obs.extend_from_slice(&d.cvel()[6 * skip..]),
            Part::QfrcActuator { skip } => obs.extend_from_slice(&d.qfrc_actuator()[*skip..]),
            Part::CfrcExt { skip, clip: Some((low, high)) } => obs.extend(d.cfrc_ext()[6 * skip..].iter().map(|f| f.clamp(*low, *high))),
            Part::CfrcExt { skip, clip: None } => obs.extend_from_slice(&d.cfrc_ext()[6 * skip..]),
            Part::QfrcConstraint { clip, take } => {
                let all = d.qfrc_constraint();
                let forces = &all[..take.unwrap_or(all.len())];
                match clip {
                    Some(c) => obs.extend(forces.iter().map(|f| f.clamp(-c, *c))),
                    None => obs.extend_from_slice(forces),
                }
            }
        }
    }

    /// A part that reads only `qpos` and `qvel`, in Gymnasium v4's order and clipping (nothing for others).
    fn kinematic(&self, qpos: &[f64], qvel: &[f64], obs: &mut Vec<f64>) {
        match self {
            Part::Qpos { entries, angle: None } => obs.extend(entries.iter().map(|&i| qpos[i])),
            Part::Qpos { entries, angle: Some(Angle::Cos) } => obs.extend(entries.iter().map(|&i| qpos[i].cos())),
            Part::Qpos { entries, angle: Some(Angle::Sin) } => obs.extend(entries.iter().map(|&i| qpos[i].sin())),
            Part::Qvel { entries, clip: Some(c) } => obs.extend(entries.iter().map(|&i| qvel[i].clamp(-c, *c))),
            Part::Qvel { entries, clip: None } => obs.extend(entries.iter().map(|&i| qvel[i])),
            _ => {}
        }
    }
}

/// The observation of `qpos` and `qvel`. Parts that read the model's kinematics (a point's offset, the
/// bodies' inertias and velocities) read them from `state`, a simulation already put in that position and
/// velocity (`None` where no part needs one: see [`needs_kinematics`]); those no state determines are
/// refused before (see [`unobservable`]).
pub(crate) fn observation_of_state(parts: &[Part], qpos: &[f64], qvel: &[f64], state: Option<&Data>, obs: &mut Vec<f64>) {
    for part in parts {
        match (part, state) {
            (Part::Qpos { .. } | Part::Qvel { .. }, _) => part.kinematic(qpos, qvel, obs),
            (_, Some(d)) => part.observe(d, obs),
            (_, None) => {}
        }
    }
}

/// Whether a part reads the model's kinematics at the state (positions of points, inertias, velocities of
/// bodies), which `mj_forward` computes from `qpos` and `qvel` alone.
pub(crate) fn needs_kinematics(parts: &[Part]) -> bool {
    parts.iter().any(|p| matches!(p, Part::Offset { .. } | Part::Cinert { .. } | Part::Cvel { .. }))
}

/// What of an observation no joint state or odometry determines, if anything: the forces depend on the
/// commands and contacts of the step before, which no state topic carries.
pub(crate) fn unobservable(parts: &[Part]) -> Option<String> {
    let what: Vec<&str> = parts
        .iter()
        .filter_map(|p| match p {
            Part::Qpos { .. } | Part::Qvel { .. } | Part::Offset { .. } | Part::Cinert { .. } | Part::Cvel { .. } => None,
            Part::QfrcActuator { .. } => Some("actuator forces"),
            Part::CfrcExt { .. } => Some("external contact forces"),
            Part::QfrcConstraint { .. } => Some("constraint forces"),
        })
        .collect();
    (!what.is_empty()).then(|| what.join(", "))
}
