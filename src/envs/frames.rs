//! A floating base's state in odometry's frames, the rotations between them, and why a robot's state gives
//! no observation: shared by the tasks (which report their base this way, `gym.rs`) and by the observation
//! rebuilt from a robot's state topics (`state.rs`).

/// Why a robot state gives no observation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error("{task}'s observation holds {what}, which no standard state topic carries")]
    Unobservable { task: String, what: &'static str },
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
