//! Observations rebuilt from a robot's own state, as a robot stack publishes it: the joints' positions and
//! velocities by name (`sensor_msgs/JointState`) and, for a floating base, its pose and body-frame twist
//! (`nav_msgs/Odometry`). The observation is the one the task computes from the same MuJoCo state: `qpos` and
//! `qvel` are put back together and passed through the task's own observation code. Parts read from the
//! model's kinematics (a fingertip's offset to a target, the bodies' inertias and velocities) come from a
//! simulation of the task's own model put in that state: exactly what the task observes after setting it,
//! and, against a stepping simulation, the same parts one MuJoCo time step later (MuJoCo, like Gymnasium,
//! reads a step's kinematics before integrating it; the joint states are after).

use std::sync::Mutex;

use super::frames::{rotate, BaseState, StateError};
use super::gym::GymTask;
use super::observation::{needs_kinematics, observation_of_state, unobservable, Part};
use super::Task;
use crate::mujoco::Data;

/// One joint state's positions and velocities, in the task's joint order.
#[derive(Debug, Clone, PartialEq)]
pub struct Joints {
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
}

/// Builds a task's observation from its joints (and base), or says why it cannot.
pub struct StateObserver {
    task: String,
    /// The observation's parts, each determined by the positions and velocities.
    parts: Vec<Part>,
    /// The hinge and slide joints, in `qpos` order.
    joints: Vec<String>,
    floating_base: bool,
    /// A simulation of the task's model, for parts read from its kinematics (none otherwise).
    kinematics: Option<Mutex<Data>>,
}

impl std::fmt::Debug for StateObserver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateObserver").field("task", &self.task).field("joints", &self.joints).field("kinematics", &self.kinematics.is_some()).finish()
    }
}

impl StateObserver {
    /// The observer of `task`'s observation; one with parts no state determines (Humanoid-v4's actuator
    /// forces, Ant-v4's contact forces) is refused, naming them.
    pub fn new(task: &GymTask) -> Result<StateObserver, StateError> {
        let name = task.spec().name.clone();
        let parts = task.observation_parts();
        if let Some(what) = unobservable(parts) {
            return Err(StateError::Unobservable { task: name, what });
        }
        let kinematics = match needs_kinematics(parts) {
            true => Some(Mutex::new(Data::new(task.data().model()).map_err(|e| StateError::Simulation(e.to_string()))?)),
            false => None,
        };
        Ok(StateObserver { task: name, parts: parts.to_vec(), joints: task.spec().joint_names.clone(), floating_base: task.base_body().is_some(), kinematics })
    }

    /// Whether the observation needs a base state (a free joint's pose and twist).
    pub fn floating_base(&self) -> bool {
        self.floating_base
    }

    pub fn joint_names(&self) -> &[String] {
        &self.joints
    }

    /// Picks the task's joints out of a joint state (matched by name, in any order; other joints ignored).
    pub fn joints(&self, name: &[String], position: &[f64], velocity: &[f64]) -> Result<Joints, StateError> {
        if velocity.is_empty() && !name.is_empty() {
            return Err(StateError::NoVelocities);
        }
        if position.len() != name.len() || velocity.len() != name.len() {
            return Err(StateError::Lengths { names: name.len(), positions: position.len(), velocities: velocity.len() });
        }
        let mut joints = Joints { position: Vec::with_capacity(self.joints.len()), velocity: Vec::with_capacity(self.joints.len()) };
        for joint in &self.joints {
            let i = name.iter().position(|n| n == joint).ok_or_else(|| StateError::MissingJoint(joint.clone()))?;
            for (what, value) in [("position", position[i]), ("velocity", velocity[i])] {
                if !value.is_finite() {
                    return Err(StateError::NonFinite { joint: joint.clone(), what, value });
                }
            }
            joints.position.push(position[i]);
            joints.velocity.push(velocity[i]);
        }
        Ok(joints)
    }

    /// The observation of the state `joints` (from [`StateObserver::joints`]) and `base` (checked).
    pub fn observe(&self, joints: &Joints, base: Option<&BaseState>) -> Result<Vec<f64>, StateError> {
        let (mut qpos, mut qvel) = (Vec::with_capacity(joints.position.len() + 7), Vec::with_capacity(joints.velocity.len() + 6));
        if self.floating_base {
            let b = base.ok_or_else(|| StateError::NoBase(self.task.clone()))?;
            b.check()?;
            qpos.extend_from_slice(&b.position);
            qpos.extend_from_slice(&b.orientation);
            qvel.extend_from_slice(&rotate(b.orientation, b.linear_velocity));
            qvel.extend_from_slice(&b.angular_velocity);
        }
        qpos.extend_from_slice(&joints.position);
        qvel.extend_from_slice(&joints.velocity);
        let mut obs = Vec::new();
        match &self.kinematics {
            None => observation_of_state(&self.parts, &qpos, &qvel, None, &mut obs),
            Some(sim) => {
                let mut d = sim.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                d.qpos_mut().copy_from_slice(&qpos);
                d.qvel_mut().copy_from_slice(&qvel);
                d.forward().map_err(|e| StateError::Simulation(e.to_string()))?;
                observation_of_state(&self.parts, &qpos, &qvel, Some(&d), &mut obs);
            }
        }
        Ok(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::{RandomPolicy, TaskId, TaskOptions};

    fn task(id: TaskId) -> GymTask {
        GymTask::new(id, TaskOptions::default()).unwrap()
    }

    /// The observation rebuilt from the joint readings (and base state) a simulator publishes, over whole
    /// episodes of random actions: planar tasks bit for bit in f64; Ant, whose linear velocity goes through
    /// the body frame and back, bit for bit as the f32 a policy reads (and within a few ulp in f64).
    #[test]
    fn the_rebuilt_observation_is_the_tasks_own() {
        for id in [TaskId::Hopper, TaskId::Walker2d, TaskId::HalfCheetah, TaskId::Ant] {
            let mut t = task(id);
            let observer = StateObserver::new(&t).unwrap();
            assert_eq!(observer.floating_base(), id == TaskId::Ant);
            let mut policy = RandomPolicy::new(&t, 1);
            let names = t.spec().joint_names.clone();
            let mut steps = 0;
            for episode in 0..2 {
                let mut obs = t.reset(10 + episode).unwrap();
                loop {
                    let r = t.joint_readings();
                    let joints = observer.joints(&names, &r.position, &r.velocity).unwrap();
                    let rebuilt = observer.observe(&joints, t.base_state().as_ref()).unwrap();
                    if id == TaskId::Ant {
                        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
                        assert_eq!(f32s(&rebuilt), f32s(&obs), "{id} step {steps}");
                        for (a, b) in rebuilt.iter().zip(&obs) {
                            assert!((a - b).abs() <= 8.0 * f64::EPSILON * b.abs().max(1.0), "{id}: {a} vs {b}");
                        }
                    } else {
                        assert_eq!(rebuilt, obs, "{id} step {steps}");
                    }
                    let s = t.step(&policy.act()).unwrap();
                    steps += 1;
                    obs = s.obs;
                    if s.terminated || s.truncated || steps > 1500 {
                        break;
                    }
                }
            }
        }
    }

    /// Reach3-v0 observes its fingertip's offset to the target: rebuilt from its joint states (the target's
    /// slide joints among them) it is exactly what the task observes after being set to that state, and
    /// within one MuJoCo time step's motion of what the stepping task observed.
    #[test]
    fn a_points_offset_is_rebuilt_from_the_models_kinematics() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/robots/reach3/reach3.toml");
        let mut t = GymTask::from_file(&path, TaskOptions::default()).unwrap();
        let mut twin = GymTask::from_file(&path, TaskOptions::default()).unwrap();
        let observer = StateObserver::new(&t).unwrap();
        let names = t.spec().joint_names.clone();
        assert!(names.iter().any(|n| n == "target_x"), "{names:?}");
        let mut policy = RandomPolicy::new(&t, 3);
        let (mut obs, mut largest) = (t.reset(5).unwrap(), 0.0f64);
        for step in 0..150 {
            let r = t.joint_readings();
            let rebuilt = observer.observe(&observer.joints(&names, &r.position, &r.velocity).unwrap(), None).unwrap();
            assert_eq!(rebuilt, twin.set_state(t.qpos(), t.qvel()).unwrap(), "step {step}");
            // The joints' own parts are the same numbers; the offset (the last three) moved by at most the
            // fingertip's speed over a time step (a reach of 0.5 m at a few rad/s: centimetres).
            let n = obs.len();
            assert_eq!(rebuilt[..n - 3], obs[..n - 3], "step {step}");
            for k in n - 3..n {
                largest = largest.max((rebuilt[k] - obs[k]).abs());
            }
            let s = t.step(&policy.act()).unwrap();
            obs = if s.truncated { t.reset(6 + step).unwrap() } else { s.obs };
        }
        assert!(largest > 0.0 && largest < 0.05, "{largest}");
    }

    #[test]
    fn joints_are_matched_by_name_in_any_order_and_bad_states_say_why() {
        let t = task(TaskId::Hopper);
        let observer = StateObserver::new(&t).unwrap();
        let r = t.joint_readings();
        let mut names: Vec<String> = t.spec().joint_names.clone();
        let (mut pos, mut vel) = (r.position.clone(), r.velocity.clone());
        let want = observer.joints(&names, &pos, &vel).unwrap();
        // Reversed, with a joint the task does not have: the same joints.
        names.reverse();
        pos.reverse();
        vel.reverse();
        names.push("gripper".into());
        pos.push(f64::NAN);
        vel.push(1.0);
        assert_eq!(observer.joints(&names, &pos, &vel).unwrap(), want);
        assert_eq!(observer.joints(&names, &pos, &[]).unwrap_err(), StateError::NoVelocities);
        assert!(matches!(observer.joints(&names, &pos[1..], &vel), Err(StateError::Lengths { .. })));
        let missing = observer.joints(&names[1..], &pos[1..], &vel[1..]).unwrap_err();
        assert_eq!(missing, StateError::MissingJoint(names[0].clone()));
        pos[0] = f64::INFINITY;
        assert!(observer.joints(&names, &pos, &vel).unwrap_err().to_string().contains("not a finite number"));
        // Hopper needs no base; Ant does, and checks it.
        let ant = task(TaskId::Ant);
        let ant_observer = StateObserver::new(&ant).unwrap();
        let r = ant.joint_readings();
        let joints = ant_observer.joints(&ant.spec().joint_names, &r.position, &r.velocity).unwrap();
        assert_eq!(ant_observer.observe(&joints, None).unwrap_err(), StateError::NoBase("Ant-v4".into()));
        let mut base = ant.base_state().unwrap();
        base.orientation = [0.9, 0.0, 0.0, 0.0];
        assert!(matches!(ant_observer.observe(&joints, Some(&base)), Err(StateError::NotUnit(_))));
        base.orientation = [1.0, 0.0, 0.0, 0.0];
        base.linear_velocity[1] = f64::NAN;
        assert_eq!(ant_observer.observe(&joints, Some(&base)).unwrap_err(), StateError::BaseNonFinite { what: "linear velocity" });
        assert!(StateObserver::new(&task(TaskId::Humanoid)).unwrap_err().to_string().contains("contact forces"));
        let contact = GymTask::new(TaskId::Ant, TaskOptions { use_contact_forces: true, ..Default::default() }).unwrap();
        assert!(StateObserver::new(&contact).is_err());
    }

    /// MuJoCo's free joint: `qvel`'s linear part is the world-frame velocity of the body origin (the position
    /// moves by it), its angular part is in the body frame (what odometry's twist holds as it is).
    #[test]
    fn the_free_joints_linear_velocity_is_in_the_world_frame() {
        let mut ant = task(TaskId::Ant);
        let mut qvel = vec![0.0; ant.qvel().len()];
        qvel[..6].copy_from_slice(&[0.3, -0.2, 0.1, 0.5, 0.7, -0.4]);
        let mut qpos = ant.qpos().to_vec();
        // Turned 90° about z: a world-frame x velocity is body-frame -y.
        qpos[3..7].copy_from_slice(&[std::f64::consts::FRAC_1_SQRT_2, 0.0, 0.0, std::f64::consts::FRAC_1_SQRT_2]);
        ant.set_state(&qpos, &qvel).unwrap();
        let base = ant.base_state().unwrap();
        assert!((base.linear_velocity[0] - -0.2).abs() < 1e-12 && (base.linear_velocity[1] - -0.3).abs() < 1e-12, "{base:?}");
        let before = ant.qpos()[..3].to_vec();
        ant.step_physics(1).unwrap();
        let dt = ant.spec().dt / TaskId::Ant.frame_skip() as f64;
        // Ant integrates with RK4: the position moves by about the mean velocity over the step. Read as
        // body-frame, the same qvel would move it along (-0.2, -0.3) instead.
        for (k, v) in [0.3, -0.2].into_iter().enumerate() {
            let moved = (ant.qpos()[k] - before[k]) / dt;
            assert!((moved - v).abs() < 0.02, "axis {k}: moved at {moved}, qvel said {v}");
        }
        assert_eq!(ant.base_body().as_deref(), Some("torso"));
        assert_eq!(task(TaskId::Hopper).base_body(), None);
    }
}
