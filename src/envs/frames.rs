//! A floating base's state in odometry's frames, the rotations between them, each body's frame in its
//! parent's (what `/tf` carries), and why a robot's state gives no observation: shared by the tasks (which
//! report their base this way, `gym.rs`) and by the observation rebuilt from a robot's state topics
//! (`state.rs`).

use std::sync::Arc;

use crate::mujoco::{Data, MjError, Model, ObjKind};

/// Why a robot state gives no observation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error("{task}'s observation holds {what}, which no standard state topic carries")]
    Unobservable { task: String, what: String },
    #[error("the joint state has {names} names but {positions} positions and {velocities} velocities")]
    Lengths { names: usize, positions: usize, velocities: usize },
    #[error("the joint state carries no velocities, and the observation needs them")]
    NoVelocities,
    #[error("the joint state lacks joint {0:?}, which the observation needs")]
    MissingJoint(String),
    #[error("joint {joint:?} has {what} {value}, not a finite number")]
    NonFinite { joint: String, what: &'static str, value: f64 },
    #[error("odometry's {what} is not finite")]
    BaseNonFinite { what: &'static str },
    #[error("odometry's orientation has norm {0}, not a unit quaternion")]
    NotUnit(f64),
    #[error("{0} has a floating base: its observation needs odometry too")]
    NoBase(String),
    /// MuJoCo could not compute the kinematics of the state (its own message).
    #[error("the state's kinematics: {0}")]
    Simulation(String),
}

impl StateError {
    /// The kind of fault, one per variant: a node logs each kind the first time it comes, so that a later
    /// fault of another kind is not hidden behind the first.
    pub fn kind(&self) -> &'static str {
        match self {
            StateError::Unobservable { .. } => "unobservable",
            StateError::Lengths { .. } => "lengths",
            StateError::NoVelocities => "no velocities",
            StateError::MissingJoint(_) => "missing joint",
            StateError::NonFinite { .. } => "not finite",
            StateError::BaseNonFinite { .. } => "odometry not finite",
            StateError::NotUnit(_) => "not a unit quaternion",
            StateError::NoBase(_) => "no base",
            StateError::Simulation(_) => "kinematics",
        }
    }
}

/// A floating base's state in odometry's frames: position and orientation (w, x, y, z) of the base body in the
/// world (odometry's `odom` frame), linear and angular velocity in the base body's own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseState {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
    pub linear_velocity: [f64; 3],
    pub angular_velocity: [f64; 3],
}

/// How far a quaternion's norm may be from 1: MuJoCo renormalises its own, a robot's estimator may drift a
/// little; beyond this it is not an orientation.
const UNIT_TOLERANCE: f64 = 1e-3;

impl BaseState {
    pub fn check(&self) -> Result<(), StateError> {
        let parts: [(&'static str, &[f64]); 4] =
            [("position", &self.position), ("orientation", &self.orientation), ("linear velocity", &self.linear_velocity), ("angular velocity", &self.angular_velocity)];
        if let Some((what, _)) = parts.iter().find(|(_, v)| v.iter().any(|x| !x.is_finite())) {
            return Err(StateError::BaseNonFinite { what });
        }
        let norm = self.orientation.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > UNIT_TOLERANCE {
            return Err(StateError::NotUnit(norm));
        }
        Ok(())
    }
}

/// `v` rotated by the unit quaternion `q` (w, x, y, z): `v + 2w (u × v) + 2 u × (u × v)`.
pub fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let u = [q[1], q[2], q[3]];
    let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let t = cross(u, v);
    let t = [2.0 * t[0], 2.0 * t[1], 2.0 * t[2]];
    let ut = cross(u, t);
    [v[0] + q[0] * t[0] + ut[0], v[1] + q[0] * t[1] + ut[1], v[2] + q[0] * t[2] + ut[2]]
}

/// The inverse rotation of a unit quaternion.
pub fn conjugate(q: [f64; 4]) -> [f64; 4] {
    [q[0], -q[1], -q[2], -q[3]]
}

/// The Hamilton product `a ⊗ b` of quaternions (w, x, y, z): the rotation `b`, then `a`.
pub fn multiply(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// A body's frame in its parent body's frame: where its origin is and how it is turned (w, x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativePose {
    /// Index into [`BodyFrames::names`] of the body, and of its parent (0: the world).
    pub body: usize,
    pub parent: usize,
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

/// Each body's pose in its parent's frame for a model's `qpos`, from MuJoCo's own forward kinematics run on a
/// scratch `mjData`, so the task being stepped is never touched (its solver warm-start stays as it was).
pub struct BodyFrames {
    scratch: Data,
    names: Vec<String>,
    parents: Vec<usize>,
}

impl BodyFrames {
    pub fn new(model: &Arc<Model>) -> Result<BodyFrames, MjError> {
        let names = (0..model.nbody())
            .map(|b| match model.name(ObjKind::Body, b) {
                // MJCF allows unnamed bodies (Ant's feet); a frame needs a name, and the index is stable.
                n if n.is_empty() => format!("body{b}"),
                n => n,
            })
            .collect();
        let parents = model.body_parentid().iter().map(|&p| p as usize).collect();
        Ok(BodyFrames { scratch: Data::new(model)?, names, parents })
    }

    /// The bodies' names, the world (MuJoCo's `world`) first; an unnamed body is `body<index>`.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Every body but the world, in the model's order (a parent before its children), posed in its parent.
    pub fn poses(&mut self, qpos: &[f64]) -> Result<Vec<RelativePose>, MjError> {
        self.scratch.qpos_mut().copy_from_slice(qpos);
        self.scratch.kinematics()?;
        let (xpos, xquat) = (self.scratch.xpos(), self.scratch.xquat());
        let at = |b: usize| ([xpos[3 * b], xpos[3 * b + 1], xpos[3 * b + 2]], [xquat[4 * b], xquat[4 * b + 1], xquat[4 * b + 2], xquat[4 * b + 3]]);
        Ok((1..self.names.len())
            .map(|body| {
                let parent = self.parents[body];
                let ((p, q), (pp, pq)) = (at(body), at(parent));
                let inverse = conjugate(pq);
                RelativePose { body, parent, position: rotate(inverse, [p[0] - pp[0], p[1] - pp[1], p[2] - pp[2]]), orientation: multiply(inverse, q) }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::{GymTask, Task, TaskId, TaskOptions};

    /// Composing each body's pose in its parent down from the world gives MuJoCo's own world frames
    /// (`mj_forward`'s `xpos`/`xquat`), and computing them leaves the task's next step unchanged.
    #[test]
    fn parent_frames_compose_to_mujocos_world_frames() {
        for id in [TaskId::Hopper, TaskId::Ant] {
            let mut task = GymTask::new(id, TaskOptions::default()).unwrap();
            let mut twin = GymTask::new(id, TaskOptions::default()).unwrap();
            task.reset(3).unwrap();
            twin.reset(3).unwrap();
            let action = vec![0.3; task.spec().action_dim];
            let mut frames = BodyFrames::new(task.data().model()).unwrap();
            for _ in 0..20 {
                let poses = frames.poses(task.qpos()).unwrap();
                let mut check = Data::new(task.data().model()).unwrap();
                check.qpos_mut().copy_from_slice(task.qpos());
                check.forward().unwrap();
                let mut world = vec![([0.0; 3], [1.0, 0.0, 0.0, 0.0]); frames.names().len()];
                for p in &poses {
                    let (pp, pq) = world[p.parent];
                    let r = rotate(pq, p.position);
                    world[p.body] = ([pp[0] + r[0], pp[1] + r[1], pp[2] + r[2]], multiply(pq, p.orientation));
                }
                for (b, (x, q)) in world.iter().enumerate().skip(1) {
                    for k in 0..3 {
                        assert!((x[k] - check.xpos()[3 * b + k]).abs() < 1e-12, "{id} body {b} position");
                    }
                    // q and -q are one rotation.
                    let dot: f64 = (0..4).map(|k| q[k] * check.xquat()[4 * b + k]).sum();
                    assert!((dot.abs() - 1.0).abs() < 1e-12, "{id} body {b} orientation");
                }
                assert_eq!(task.step(&action).unwrap(), twin.step(&action).unwrap(), "{id}: the frames touched the task");
            }
            assert_eq!(frames.names(), expected_names(id));
        }
    }

    fn expected_names(id: TaskId) -> Vec<String> {
        let names: &[&str] = match id {
            TaskId::Hopper => &["world", "torso", "thigh", "leg", "foot"],
            _ => &["world", "torso", "front_left_leg", "aux_1", "body4", "front_right_leg", "aux_2", "body7", "back_leg", "aux_3", "body10", "right_back_leg", "aux_4", "body13"],
        };
        names.iter().map(|s| s.to_string()).collect()
    }
}
