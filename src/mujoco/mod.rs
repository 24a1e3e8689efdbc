//! Safe access to MuJoCo 2.2.2 (Debian's `libmujoco-dev`).
//!
//! This is the only module with `unsafe` code. [`Model`] and [`Data`] own the C objects and free them on drop;
//! every MuJoCo call that can raise a fatal error goes through `guard.c`, so a MuJoCo error becomes
//! [`MjError::Fatal`] instead of `exit()`, and MuJoCo's warnings become `tracing` log lines instead of
//! `MUJOCO_LOG.TXT` files.

use std::ffi::{c_char, c_int, CStr, CString};
use std::path::Path;
use std::ptr::NonNull;
use std::sync::{Arc, OnceLock};

#[allow(non_upper_case_globals, non_camel_case_types, non_snake_case, dead_code, clippy::all)]
pub mod ffi {
    include!(concat!(env!("OUT_DIR"), "/mujoco_bindings.rs"));
}

extern "C" {
    fn fql_install_error_handler();
    fn fql_last_error() -> *const c_char;
    fn fql_step(m: *const ffi::mjModel, d: *mut ffi::mjData, nstep: c_int) -> c_int;
    fn fql_forward(m: *const ffi::mjModel, d: *mut ffi::mjData) -> c_int;
    fn fql_kinematics(m: *const ffi::mjModel, d: *mut ffi::mjData) -> c_int;
    fn fql_rne_post_constraint(m: *const ffi::mjModel, d: *mut ffi::mjData) -> c_int;
    fn fql_reset_data(m: *const ffi::mjModel, d: *mut ffi::mjData) -> c_int;
    fn fql_make_data(m: *const ffi::mjModel, out: *mut *mut ffi::mjData) -> c_int;
    fn fql_copy_model(m: *const ffi::mjModel, out: *mut *mut ffi::mjModel) -> c_int;
    fn fql_load_xml(filename: *const c_char, error: *mut c_char, error_sz: c_int, out: *mut *mut ffi::mjModel) -> c_int;
    fn fql_load_and_save_xml(filename: *const c_char, mjcf: *const c_char, error: *mut c_char, error_sz: c_int, saved: *mut c_int, out: *mut *mut ffi::mjModel) -> c_int;
}

/// Held across a load and `mj_saveLastXML`, which writes whatever model was loaded last.
static LAST_XML: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The MuJoCo version (as `mj_version()` reports it) these bindings were generated for.
pub const EXPECTED_VERSION: i32 = ffi::mjVERSION_HEADER as i32;

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum MjError {
    #[error(
        "the MuJoCo library loaded at run time is version {found}, but fql was built against headers of version \
         {expected}; install Debian's libmujoco-dev 2.2.2 and rebuild"
    )]
    Version { found: i32, expected: i32 },
    #[error("cannot load MuJoCo model {path}: {message}")]
    Load { path: String, message: String },
    #[error("MuJoCo error: {0}")]
    Fatal(String),
    #[error("this simulation hit a MuJoCo error earlier and must be reset before it is used again")]
    Poisoned,
    #[error("the model has no {kind} named {name:?}")]
    UnknownName { kind: &'static str, name: String },
}

static INIT: OnceLock<Result<(), MjError>> = OnceLock::new();

extern "C" fn log_warning(msg: *const c_char) {
    let text = if msg.is_null() { "(no message)".into() } else { unsafe { CStr::from_ptr(msg) }.to_string_lossy() };
    tracing::warn!(target: "mujoco", "{text}");
}

/// Checks the library version and installs the error and warning handlers; idempotent.
pub fn init() -> Result<(), MjError> {
    INIT.get_or_init(|| {
        let found = unsafe { ffi::mj_version() };
        if found != EXPECTED_VERSION {
            return Err(MjError::Version { found, expected: EXPECTED_VERSION });
        }
        unsafe {
            fql_install_error_handler();
            ffi::mju_user_warning = Some(log_warning);
        }
        Ok(())
    })
    .clone()
}

fn last_error() -> String {
    unsafe { CStr::from_ptr(fql_last_error()) }.to_string_lossy().into_owned()
}

fn check(rc: c_int) -> Result<(), MjError> {
    if rc == 0 { Ok(()) } else { Err(MjError::Fatal(last_error())) }
}

/// MuJoCo object kinds used for name look-ups.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjKind {
    Body,
    Joint,
    Geom,
    Actuator,
    Site,
}

impl ObjKind {
    fn raw(self) -> c_int {
        (match self {
            ObjKind::Body => ffi::mjOBJ_BODY,
            ObjKind::Joint => ffi::mjOBJ_JOINT,
            ObjKind::Geom => ffi::mjOBJ_GEOM,
            ObjKind::Actuator => ffi::mjOBJ_ACTUATOR,
            ObjKind::Site => ffi::mjOBJ_SITE,
        }) as c_int
    }
    fn label(self) -> &'static str {
        match self {
            ObjKind::Body => "body",
            ObjKind::Joint => "joint",
            ObjKind::Geom => "geom",
            ObjKind::Actuator => "actuator",
            ObjKind::Site => "site",
        }
    }
}

/// A compiled MuJoCo model (`mjModel`). Read-only while shared between simulations; only a model held
/// alone (`&mut Model`, e.g. through `Arc::get_mut`) has its physical parameters changed.
pub struct Model {
    ptr: NonNull<ffi::mjModel>,
}

// SAFETY: an mjModel is mutated only through `&mut Model`, so never while another thread reads it; MuJoCo
// reads it from any thread.
unsafe impl Send for Model {}
unsafe impl Sync for Model {}

impl Drop for Model {
    fn drop(&mut self) {
        unsafe { ffi::mj_deleteModel(self.ptr.as_ptr()) }
    }
}

/// A slice of `len` values behind a MuJoCo array pointer (which is null for zero-sized arrays).
unsafe fn view<'a, T>(ptr: *const T, len: usize) -> &'a [T] {
    if len == 0 || ptr.is_null() { &[] } else { std::slice::from_raw_parts(ptr, len) }
}

unsafe fn view_mut<'a, T>(ptr: *mut T, len: usize) -> &'a mut [T] {
    if len == 0 || ptr.is_null() { &mut [] } else { std::slice::from_raw_parts_mut(ptr, len) }
}

/// The physical parameters of a model held alone, as mutable slices in MuJoCo's layout.
pub struct PhysicalParams<'a> {
    pub body_mass: &'a mut [f64],
    pub body_subtreemass: &'a mut [f64],
    pub body_inertia: &'a mut [f64],
    pub geom_friction: &'a mut [f64],
    pub actuator_gear: &'a mut [f64],
}

impl Model {
    /// Loads and compiles an MJCF (or URDF) file.
    pub fn load_xml(path: &Path) -> Result<Arc<Model>, MjError> {
        init()?;
        let _last = LAST_XML.lock().unwrap_or_else(|p| p.into_inner());
        let shown = path.display().to_string();
        let cpath = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| MjError::Load { path: shown.clone(), message: "path contains a NUL byte".into() })?;
        let mut error = vec![0 as c_char; 1024];
        let mut raw: *mut ffi::mjModel = std::ptr::null_mut();
        check(unsafe { fql_load_xml(cpath.as_ptr(), error.as_mut_ptr(), error.len() as c_int, &mut raw) })
            .map_err(|e| MjError::Load { path: shown.clone(), message: e.to_string() })?;
        match NonNull::new(raw) {
            Some(ptr) => Ok(Arc::new(Model { ptr })),
            None => {
                let message = unsafe { CStr::from_ptr(error.as_ptr()) }.to_string_lossy().into_owned();
                Err(MjError::Load { path: shown, message })
            }
        }
    }

    /// A URDF (or MJCF) file as MuJoCo 2.2.2 reads it: the compiled model, and that model written back as
    /// MJCF text (`mj_saveLastXML`), the form a URDF takes to have actuators, a floor or a time step added.
    pub fn load_with_mjcf(path: &Path) -> Result<(Arc<Model>, String), MjError> {
        init()?;
        let shown = path.display().to_string();
        let load = |message: String| MjError::Load { path: shown.clone(), message };
        let cpath = CString::new(path.as_os_str().as_encoded_bytes()).map_err(|_| load("path contains a NUL byte".into()))?;
        let out = tempfile::Builder::new().suffix(".xml").tempfile().map_err(|e| load(format!("no temporary file for its MJCF: {e}")))?;
        let cout = CString::new(out.path().as_os_str().as_encoded_bytes()).map_err(|_| load("temporary path contains a NUL byte".into()))?;
        let mut error = vec![0 as c_char; 1024];
        let mut saved: c_int = 0;
        let mut raw: *mut ffi::mjModel = std::ptr::null_mut();
        let rc = {
            let _last = LAST_XML.lock().unwrap_or_else(|p| p.into_inner());
            check(unsafe { fql_load_and_save_xml(cpath.as_ptr(), cout.as_ptr(), error.as_mut_ptr(), error.len() as c_int, &mut saved, &mut raw) })
        };
        // Owned from here on, so that every way out below deletes it.
        let model = NonNull::new(raw).map(|ptr| Arc::new(Model { ptr }));
        rc.map_err(|e| load(e.to_string()))?;
        let message = || unsafe { CStr::from_ptr(error.as_ptr()) }.to_string_lossy().into_owned();
        let model = model.ok_or_else(|| load(message()))?;
        if saved == 0 {
            return Err(load(message()));
        }
        let text = std::fs::read_to_string(out.path()).map_err(|e| load(format!("cannot read its MJCF back: {e}")))?;
        Ok((model, text))
    }

    /// The compiled model in MuJoCo's binary MJB format: the same bytes for the same model compiled by the
    /// same MuJoCo, so its hash tells whether a model file still compiles to what a policy was trained on.
    pub fn to_mjb(&self) -> Vec<u8> {
        // SAFETY: `mj_sizeModel` is the size `mj_saveModel` writes; a null file name writes to the buffer.
        let size = unsafe { ffi::mj_sizeModel(self.ptr.as_ptr()) };
        let mut bytes = vec![0u8; size.max(0) as usize];
        unsafe { ffi::mj_saveModel(self.ptr.as_ptr(), std::ptr::null(), bytes.as_mut_ptr().cast(), size) };
        bytes
    }

    pub(crate) fn raw(&self) -> &ffi::mjModel {
        unsafe { self.ptr.as_ref() }
    }

    /// A copy of its own (`mj_copyModel`), whose parameters can be changed without touching this one's.
    pub fn private_copy(&self) -> Result<Model, MjError> {
        let mut raw: *mut ffi::mjModel = std::ptr::null_mut();
        check(unsafe { fql_copy_model(self.ptr.as_ptr(), &mut raw) })?;
        NonNull::new(raw).map(|ptr| Model { ptr }).ok_or_else(|| MjError::Fatal("mj_copyModel returned no model".into()))
    }

    /// Each body's mass (kg), its subtree's mass (which `mj_comPos` divides by), its diagonal inertia
    /// (`nbody x 3`), each geom's friction (sliding, torsional, rolling; `ngeom x 3`) and each actuator's
    /// gear (`nu x 6`), for changing them.
    pub fn physical_params_mut(&mut self) -> PhysicalParams<'_> {
        let (nbody, ngeom, nu) = (self.nbody(), self.ngeom(), self.nu());
        let m = unsafe { self.ptr.as_mut() };
        unsafe {
            PhysicalParams {
                body_mass: view_mut(m.body_mass, nbody),
                body_subtreemass: view_mut(m.body_subtreemass, nbody),
                body_inertia: view_mut(m.body_inertia, 3 * nbody),
                geom_friction: view_mut(m.geom_friction, 3 * ngeom),
                actuator_gear: view_mut(m.actuator_gear, 6 * nu),
            }
        }
    }

    /// The parameters [`Model::physical_params_mut`] changes, read-only.
    pub fn body_subtreemass(&self) -> &[f64] { unsafe { view(self.raw().body_subtreemass, self.nbody()) } }
    pub fn body_inertia(&self) -> &[f64] { unsafe { view(self.raw().body_inertia, 3 * self.nbody()) } }
    pub fn geom_friction(&self) -> &[f64] { unsafe { view(self.raw().geom_friction, 3 * self.ngeom()) } }
    pub fn actuator_gear(&self) -> &[f64] { unsafe { view(self.raw().actuator_gear, 6 * self.nu()) } }

    pub fn nq(&self) -> usize { self.raw().nq as usize }
    pub fn nv(&self) -> usize { self.raw().nv as usize }
    pub fn nu(&self) -> usize { self.raw().nu as usize }
    pub fn na(&self) -> usize { self.raw().na as usize }
    pub fn nbody(&self) -> usize { self.raw().nbody as usize }
    pub fn njnt(&self) -> usize { self.raw().njnt as usize }
    pub fn ngeom(&self) -> usize { self.raw().ngeom as usize }
    pub fn nsite(&self) -> usize { self.raw().nsite as usize }
    pub fn timestep(&self) -> f64 { self.raw().opt.timestep }

    /// Default joint positions (`qpos0`), the state `mj_resetData` starts from.
    pub fn qpos0(&self) -> &[f64] { unsafe { view(self.raw().qpos0, self.nq()) } }
    pub fn body_mass(&self) -> &[f64] { unsafe { view(self.raw().body_mass, self.nbody()) } }
    /// Actuator control ranges as (lo, hi) pairs, and whether each actuator's control is limited.
    pub fn actuator_ctrlrange(&self) -> Vec<(f64, f64)> {
        let r = unsafe { view(self.raw().actuator_ctrlrange, 2 * self.nu()) };
        r.chunks_exact(2).map(|c| (c[0], c[1])).collect()
    }
    pub fn actuator_ctrllimited(&self) -> Vec<bool> {
        unsafe { view(self.raw().actuator_ctrllimited, self.nu()) }.iter().map(|&b| b != 0).collect()
    }
    /// Index of each actuator's joint (`actuator_trnid[i][0]`), for joint-transmission actuators.
    pub fn actuator_joint(&self) -> Vec<usize> {
        unsafe { view(self.raw().actuator_trnid, 2 * self.nu()) }.chunks_exact(2).map(|c| c[0] as usize).collect()
    }
    /// Whether joint `j` moves one degree of freedom (hinge or slide), as ROS `JointState` entries do.
    pub fn joint_is_scalar(&self, j: usize) -> bool {
        let t = unsafe { view(self.raw().jnt_type, self.njnt()) }[j] as u32;
        t == ffi::mjJNT_HINGE || t == ffi::mjJNT_SLIDE
    }
    pub fn jnt_qposadr(&self) -> &[c_int] { unsafe { view(self.raw().jnt_qposadr, self.njnt()) } }
    /// Each body's parent (the world, body 0, is its own).
    pub fn body_parentid(&self) -> &[c_int] { unsafe { view(self.raw().body_parentid, self.nbody()) } }
    pub fn jnt_bodyid(&self) -> &[c_int] { unsafe { view(self.raw().jnt_bodyid, self.njnt()) } }
    pub fn jnt_dofadr(&self) -> &[c_int] { unsafe { view(self.raw().jnt_dofadr, self.njnt()) } }
    pub fn geom_type(&self) -> &[c_int] { unsafe { view(self.raw().geom_type, self.ngeom()) } }
    pub fn geom_bodyid(&self) -> &[c_int] { unsafe { view(self.raw().geom_bodyid, self.ngeom()) } }
    pub fn geom_size(&self) -> &[f64] { unsafe { view(self.raw().geom_size, 3 * self.ngeom()) } }
    pub fn geom_rgba(&self) -> &[f32] { unsafe { std::slice::from_raw_parts(self.raw().geom_rgba, 4 * self.ngeom()) } }

    /// Name of object `id` of a kind, or "" for an unnamed one.
    pub fn name(&self, kind: ObjKind, id: usize) -> String {
        let p = unsafe { ffi::mj_id2name(self.ptr.as_ptr(), kind.raw(), id as c_int) };
        if p.is_null() { String::new() } else { unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned() }
    }

    pub fn names(&self, kind: ObjKind) -> Vec<String> {
        let n = match kind {
            ObjKind::Body => self.nbody(),
            ObjKind::Joint => self.njnt(),
            ObjKind::Geom => self.ngeom(),
            ObjKind::Actuator => self.nu(),
            ObjKind::Site => self.nsite(),
        };
        (0..n).map(|i| self.name(kind, i)).collect()
    }

    /// Joint `j`'s first entries in `qpos` and in `qvel` (one each for a hinge or slide joint).
    pub fn joint_address(&self, j: usize) -> (usize, usize) {
        (self.jnt_qposadr()[j] as usize, self.jnt_dofadr()[j] as usize)
    }

    /// The named joint's first entries in `qpos` and in `qvel`.
    pub fn joint_address_of(&self, name: &str) -> Result<(usize, usize), MjError> {
        Ok(self.joint_address(self.id(ObjKind::Joint, name)?))
    }

    pub fn id(&self, kind: ObjKind, name: &str) -> Result<usize, MjError> {
        let unknown = || MjError::UnknownName { kind: kind.label(), name: name.to_string() };
        let c = CString::new(name).map_err(|_| unknown())?;
        let id = unsafe { ffi::mj_name2id(self.ptr.as_ptr(), kind.raw(), c.as_ptr()) };
        if id < 0 { Err(unknown()) } else { Ok(id as usize) }
    }
}

/// The simulation state of one model (`mjData`).
///
/// After a MuJoCo error the data is *poisoned*: MuJoCo may have stopped half-way through a computation, so
/// every stepping call fails with [`MjError::Poisoned`] until [`Data::reset`] succeeds.
pub struct Data {
    ptr: NonNull<ffi::mjData>,
    model: Arc<Model>,
    poisoned: bool,
}

// SAFETY: an mjData is owned by exactly one `Data`; moving it between threads is fine, sharing is not (no Sync).
unsafe impl Send for Data {}

impl Drop for Data {
    fn drop(&mut self) {
        unsafe { ffi::mj_deleteData(self.ptr.as_ptr()) }
    }
}

macro_rules! arrays {
    ($($(#[$doc:meta])* $get:ident, $get_mut:ident, $field:ident, $len:expr;)*) => {$(
        $(#[$doc])*
        pub fn $get(&self) -> &[f64] {
            let m = self.model.raw();
            let len = ($len)(m);
            unsafe { view(self.raw().$field, len) }
        }
        $(#[$doc])*
        pub fn $get_mut(&mut self) -> &mut [f64] {
            let len = ($len)(self.model.raw());
            unsafe { view_mut(self.ptr.as_mut().$field, len) }
        }
    )*};
}

fn n(x: c_int) -> usize {
    x as usize
}

impl Data {
    pub fn new(model: &Arc<Model>) -> Result<Data, MjError> {
        init()?;
        let mut raw: *mut ffi::mjData = std::ptr::null_mut();
        check(unsafe { fql_make_data(model.ptr.as_ptr(), &mut raw) })?;
        let ptr = NonNull::new(raw).ok_or_else(|| MjError::Fatal("mj_makeData returned no data".into()))?;
        Ok(Data { ptr, model: Arc::clone(model), poisoned: false })
    }

    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    /// The model, to change its parameters, if this simulation alone holds it.
    pub fn model_mut(&mut self) -> Option<&mut Model> {
        Arc::get_mut(&mut self.model)
    }

    fn raw(&self) -> &ffi::mjData {
        unsafe { self.ptr.as_ref() }
    }

    fn guard(&mut self, rc: c_int) -> Result<(), MjError> {
        let r = check(rc);
        if r.is_err() {
            self.poisoned = true;
        }
        r
    }

    fn usable(&self) -> Result<(), MjError> {
        if self.poisoned { Err(MjError::Poisoned) } else { Ok(()) }
    }

    /// `mj_step`, `nstep` times.
    pub fn step(&mut self, nstep: usize) -> Result<(), MjError> {
        self.usable()?;
        let rc = unsafe { fql_step(self.model.ptr.as_ptr(), self.ptr.as_ptr(), nstep as c_int) };
        self.guard(rc)
    }

    /// `mj_forward`: recomputes everything derived from the state. In MuJoCo 2.2.2 it also overwrites the
    /// solver warm-start (`qacc_warmstart`).
    pub fn forward(&mut self) -> Result<(), MjError> {
        self.usable()?;
        let rc = unsafe { fql_forward(self.model.ptr.as_ptr(), self.ptr.as_ptr()) };
        self.guard(rc)
    }

    /// `mj_kinematics`: body and geom frames (`xpos`, `xquat`, ...) from `qpos` alone; unlike
    /// [`Data::forward`] it leaves the solver's warm-start as it was.
    pub fn kinematics(&mut self) -> Result<(), MjError> {
        self.usable()?;
        let rc = unsafe { fql_kinematics(self.model.ptr.as_ptr(), self.ptr.as_ptr()) };
        self.guard(rc)
    }

    /// `mj_rnePostConstraint`: fills `cacc`, `cfrc_int` and `cfrc_ext`, which `mj_step` leaves stale.
    pub fn rne_post_constraint(&mut self) -> Result<(), MjError> {
        self.usable()?;
        let rc = unsafe { fql_rne_post_constraint(self.model.ptr.as_ptr(), self.ptr.as_ptr()) };
        self.guard(rc)
    }

    /// `mj_resetData`: back to the model's default state; clears a poisoned state.
    pub fn reset(&mut self) -> Result<(), MjError> {
        let rc = unsafe { fql_reset_data(self.model.ptr.as_ptr(), self.ptr.as_ptr()) };
        self.poisoned = false;
        self.guard(rc)
    }

    pub fn time(&self) -> f64 { self.raw().time }
    pub fn set_time(&mut self, t: f64) { unsafe { self.ptr.as_mut().time = t } }

    /// How often MuJoCo raised each warning kind (`mjtWarning`) since the last reset.
    pub fn warning_counts(&self) -> Vec<i32> {
        self.raw().warning.iter().map(|w| w.number).collect()
    }

    /// Number of times MuJoCo found a bad acceleration and reset the simulation by itself.
    pub fn bad_qacc_count(&self) -> i32 {
        self.raw().warning[ffi::mjWARN_BADQACC as usize].number
    }

    arrays! {
        qpos, qpos_mut, qpos, |m: &ffi::mjModel| n(m.nq);
        qvel, qvel_mut, qvel, |m: &ffi::mjModel| n(m.nv);
        act, act_mut, act, |m: &ffi::mjModel| n(m.na);
        ctrl, ctrl_mut, ctrl, |m: &ffi::mjModel| n(m.nu);
        /// The solver's warm-start acceleration: part of the state needed to re-simulate exactly.
        qacc_warmstart, qacc_warmstart_mut, qacc_warmstart, |m: &ffi::mjModel| n(m.nv);
        qfrc_actuator, qfrc_actuator_mut, qfrc_actuator, |m: &ffi::mjModel| n(m.nv);
        /// The constraint forces (contacts, joint limits, equality constraints) on each degree of freedom.
        qfrc_constraint, qfrc_constraint_mut, qfrc_constraint, |m: &ffi::mjModel| n(m.nv);
        /// Per-body com-based inertia, `nbody x 10`.
        cinert, cinert_mut, cinert, |m: &ffi::mjModel| 10 * n(m.nbody);
        /// Per-body com-based velocity, `nbody x 6`.
        cvel, cvel_mut, cvel, |m: &ffi::mjModel| 6 * n(m.nbody);
        /// Per-body external contact force, `nbody x 6`, valid after [`Data::rne_post_constraint`].
        cfrc_ext, cfrc_ext_mut, cfrc_ext, |m: &ffi::mjModel| 6 * n(m.nbody);
        /// Per-body force and torque applied from outside (world frame, at the body's centre of mass),
        /// `nbody x 6`: a push.
        xfrc_applied, xfrc_applied_mut, xfrc_applied, |m: &ffi::mjModel| 6 * n(m.nbody);
        /// Body frame positions, `nbody x 3`.
        xpos, xpos_mut, xpos, |m: &ffi::mjModel| 3 * n(m.nbody);
        /// Body frame orientations (w, x, y, z), `nbody x 4`.
        xquat, xquat_mut, xquat, |m: &ffi::mjModel| 4 * n(m.nbody);
        /// Body centres of mass, `nbody x 3`.
        xipos, xipos_mut, xipos, |m: &ffi::mjModel| 3 * n(m.nbody);
        /// Site positions, `nsite x 3`.
        site_xpos, site_xpos_mut, site_xpos, |m: &ffi::mjModel| 3 * n(m.nsite);
        /// Geom positions, `ngeom x 3`.
        geom_xpos, geom_xpos_mut, geom_xpos, |m: &ffi::mjModel| 3 * n(m.ngeom);
        /// Geom orientations as row-major rotation matrices, `ngeom x 9`.
        geom_xmat, geom_xmat_mut, geom_xmat, |m: &ffi::mjModel| 9 * n(m.ngeom);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    const PENDULUM: &str = r#"<mujoco><worldbody><body name="pole"><joint name="hinge" type="hinge" axis="0 1 0"/>
        <geom type="capsule" size="0.05" fromto="0 0 0 0 0 1"/></body></worldbody>
        <actuator><motor name="m" joint="hinge" ctrlrange="-1 1" ctrllimited="true"/></actuator></mujoco>"#;

    fn write_model(text: &str) -> tempfile::NamedTempFile {
        let mut f = tempfile::Builder::new().suffix(".xml").tempfile().unwrap();
        f.write_all(text.as_bytes()).unwrap();
        f
    }

    #[test]
    fn version_matches_headers() {
        init().unwrap();
        assert_eq!(unsafe { ffi::mj_version() }, 222);
    }

    #[test]
    fn loads_and_steps_a_model() {
        let f = write_model(PENDULUM);
        let m = Model::load_xml(f.path()).unwrap();
        assert_eq!((m.nq(), m.nv(), m.nu()), (1, 1, 1));
        assert_eq!(m.names(ObjKind::Joint), vec!["hinge"]);
        assert_eq!(m.id(ObjKind::Actuator, "m").unwrap(), 0);
        assert!(matches!(m.id(ObjKind::Body, "nope"), Err(MjError::UnknownName { .. })));
        let mut d = Data::new(&m).unwrap();
        d.qpos_mut()[0] = 0.3;
        d.step(10).unwrap();
        assert!(d.qpos()[0] != 0.3);
        assert!((d.time() - 10.0 * m.timestep()).abs() < 1e-12);
    }

    #[test]
    fn bad_model_is_an_error_not_an_exit() {
        let f = write_model("<mujoco><worldbody><geom type=\"nonsense\"/></worldbody></mujoco>");
        let err = Model::load_xml(f.path()).err().expect("must fail");
        assert!(matches!(err, MjError::Load { .. }), "{err}");
        let missing = Model::load_xml(Path::new("/nonexistent/model.xml")).err().unwrap();
        assert!(missing.to_string().contains("/nonexistent/model.xml"));
    }

    #[test]
    fn fatal_error_poisons_until_reset() {
        let f = write_model(PENDULUM);
        let m = Model::load_xml(f.path()).unwrap();
        let mut d = Data::new(&m).unwrap();
        // Shrinking MuJoCo's arena makes mj_step's first stack allocation raise mju_error.
        let nstack = d.raw().nstack;
        unsafe { d.ptr.as_mut().nstack = 1 };
        let err = d.step(1).unwrap_err();
        assert!(matches!(err, MjError::Fatal(ref s) if s.to_lowercase().contains("stack")), "{err}");
        assert_eq!(d.step(1).unwrap_err(), MjError::Poisoned);
        assert_eq!(d.forward().unwrap_err(), MjError::Poisoned);
        unsafe { d.ptr.as_mut().nstack = nstack };
        d.reset().unwrap();
        d.step(2).unwrap();
    }
}
