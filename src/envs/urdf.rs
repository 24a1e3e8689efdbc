//! A URDF made a model a task can drive. MuJoCo 2.2.2 compiles URDF itself, but a URDF has no actuators,
//! no ground and no time step; the task file says them (`[[model.actuator]]`, `floor`, `timestep`). The URDF
//! is compiled once as it is (its joints checked against the motors), written back as MJCF
//! (`mj_saveLastXML`), given those elements, and compiled again: the model a run trains on is exactly MuJoCo's own reading of the URDF plus what the file adds.

use std::path::Path;
use std::sync::Arc;

use super::task_file::ModelDef;
use super::EnvError;
use crate::mujoco::{Model, ObjKind};

/// `value` as an XML attribute value.
fn attr(value: &str) -> String {
    value.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Loads the URDF at `path` with what `def` adds to it.
pub fn load(def: &ModelDef, path: &Path) -> Result<Arc<Model>, EnvError> {
    let (bare, mjcf) = Model::load_with_mjcf(path)?;
    for a in &def.actuators {
        let j = bare.id(ObjKind::Joint, &a.joint).map_err(|_| {
            EnvError::Unsupported(format!("model.actuator: the URDF has no joint {:?} (its joints: {}; fixed joints are merged away)", a.joint, bare.names(ObjKind::Joint).join(", ")))
        })?;
        if !bare.joint_is_scalar(j) {
            return Err(EnvError::Unsupported(format!("model.actuator: joint {:?} is not a revolute, continuous or prismatic joint", a.joint)));
        }
    }
    let mjcf = with_additions(&mjcf, def, path.parent().unwrap_or(Path::new(".")));
    let mut file = tempfile::Builder::new().prefix("fql-urdf-").suffix(".xml").tempfile().map_err(|e| EnvError::Unsupported(format!("no temporary file for {}'s MJCF: {e}", path.display())))?;
    std::io::Write::write_all(&mut file, mjcf.as_bytes()).map_err(|e| EnvError::Unsupported(format!("cannot write {}'s MJCF: {e}", path.display())))?;
    Model::load_xml(file.path()).map_err(|e| EnvError::Unsupported(format!("{} with the task file's additions: {e}", path.display())))
}

/// The MJCF text of a URDF with the task file's actuators, floor and time step, and its mesh folder made
/// absolute (the text is compiled from a temporary file elsewhere).
fn with_additions(mjcf: &str, def: &ModelDef, urdf_dir: &Path) -> String {
    let mut text = mjcf.to_string();
    let dir = std::path::absolute(urdf_dir).unwrap_or_else(|_| urdf_dir.to_path_buf());
    if let Some(start) = text.find("<compiler") {
        let end = start + text[start..].find("/>").unwrap_or(0);
        let element = &text[start..end];
        let meshdir = match element.find("meshdir=\"") {
            Some(i) => {
                let value_start = start + i + "meshdir=\"".len();
                let value_end = value_start + text[value_start..].find('"').unwrap_or(0);
                let joined = dir.join(&text[value_start..value_end]);
                text.replace_range(start + i..value_end + 1, "");
                joined
            }
            None => dir,
        };
        text.insert_str(start + "<compiler".len(), &format!(" meshdir=\"{}\"", attr(&meshdir.display().to_string())));
        if let Some(t) = def.timestep {
            let after = start + text[start..].find("/>").map_or(0, |e| e + 2);
            text.insert_str(after, &format!("\n  <option timestep=\"{t}\"/>"));
        }
    }
    if def.floor {
        if let Some(i) = text.find("<worldbody>") {
            text.insert_str(i + "<worldbody>".len(), "\n    <geom name=\"floor\" type=\"plane\" size=\"50 50 0.1\"/>");
        }
    }
    if !def.actuators.is_empty() {
        let motors: String = def
            .actuators
            .iter()
            .map(|a| {
                let j = attr(&a.joint);
                format!("    <motor name=\"{j}\" joint=\"{j}\" gear=\"{}\" ctrllimited=\"true\" ctrlrange=\"{} {}\"/>\n", a.gear, a.ctrl_range[0], a.ctrl_range[1])
            })
            .collect();
        if let Some(i) = text.rfind("</mujoco>") {
            text.insert_str(i, &format!("  <actuator>\n{motors}  </actuator>\n"));
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::task_file::ActuatorDef;

    /// A two-link arm in URDF as a robot description package has it (`tests/models/two_link.urdf`).
    const ARM_URDF: &str = include_str!("../../tests/models/two_link.urdf");

    fn def(actuators: &[(&str, f64)]) -> ModelDef {
        ModelDef {
            file: "arm.urdf".into(),
            frame_skip: 5,
            timestep: Some(0.004),
            floor: true,
            actuators: actuators.iter().map(|(j, g)| ActuatorDef { joint: j.to_string(), gear: *g, ctrl_range: [-1.0, 1.0] }).collect(),
        }
    }

    #[test]
    fn a_urdf_gets_its_motors_floor_and_time_step() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.urdf");
        std::fs::write(&path, ARM_URDF).unwrap();
        let bare = Model::load_xml(&path).unwrap();
        assert_eq!(bare.nu(), 0);
        let m = load(&def(&[("elbow", 2.0), ("shoulder", 10.0)]), &path).unwrap();
        assert_eq!(m.nu(), 2);
        assert_eq!(m.names(ObjKind::Actuator), ["elbow", "shoulder"]);
        assert_eq!(m.actuator_joint(), [m.id(ObjKind::Joint, "elbow").unwrap(), m.id(ObjKind::Joint, "shoulder").unwrap()]);
        assert_eq!(m.actuator_ctrlrange(), [(-1.0, 1.0), (-1.0, 1.0)]);
        assert_eq!(m.timestep(), 0.004);
        assert_eq!(m.names(ObjKind::Geom)[0], "floor");
        // The robot itself is MuJoCo's reading of the URDF: the same joints, bodies and masses.
        assert_eq!(m.names(ObjKind::Joint), bare.names(ObjKind::Joint));
        assert_eq!(m.body_mass(), bare.body_mass());
        let e = load(&def(&[("wrist", 1.0)]), &path).err().unwrap().to_string();
        assert!(e.contains("no joint \"wrist\"") && e.contains("shoulder, elbow"), "{e}");
    }

    /// A binary STL of a tetrahedron (the one mesh format MuJoCo 2.2.2 reads besides OBJ and MSH).
    fn tetrahedron_stl() -> Vec<u8> {
        let v = [[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]];
        let faces = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        let mut stl = vec![0u8; 80];
        stl.extend((faces.len() as u32).to_le_bytes());
        for f in faces {
            stl.extend([0u8; 12]);
            for i in f {
                for x in v[i] {
                    stl.extend(x.to_le_bytes());
                }
            }
            stl.extend([0u8; 2]);
        }
        stl
    }

    #[test]
    fn meshes_are_found_where_mujocos_urdf_reader_finds_them() {
        // A description package: the URDF in urdf/, its meshes in meshes/, MuJoCo told so by the URDF's own
        // <mujoco> element (the ROS package:// prefix is stripped, as MuJoCo strips paths).
        let pkg = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(pkg.path().join("urdf")).unwrap();
        std::fs::create_dir_all(pkg.path().join("meshes")).unwrap();
        std::fs::write(pkg.path().join("meshes/tet.stl"), tetrahedron_stl()).unwrap();
        let urdf = ARM_URDF.replace("<robot name=\"two_link\">", "<robot name=\"two_link\">\n  <mujoco><compiler meshdir=\"../meshes/\"/></mujoco>").replace(
            "<collision><origin xyz=\"0 0 0.1\"/><geometry><cylinder radius=\"0.015\" length=\"0.2\"/></geometry></collision>",
            "<collision><geometry><mesh filename=\"package://arm_description/meshes/tet.stl\"/></geometry></collision>",
        );
        let path = pkg.path().join("urdf/arm.urdf");
        std::fs::write(&path, urdf).unwrap();
        let bare = Model::load_xml(&path).unwrap();
        let m = load(&def(&[("shoulder", 1.0)]), &path).unwrap();
        assert_eq!((m.ngeom(), m.nu()), (bare.ngeom() + 1, 1), "the mesh geom is there, and the floor");
        assert_eq!(m.body_mass(), bare.body_mass());
    }

    #[test]
    fn the_mesh_folder_becomes_absolute() {
        let d = def(&[]);
        let text = with_additions("<mujoco>\n  <compiler angle=\"radian\" meshdir=\"meshes\"/>\n  <worldbody>\n  </worldbody>\n</mujoco>\n", &d, Path::new("/robots/arm/urdf"));
        assert!(text.contains("<compiler meshdir=\"/robots/arm/urdf/meshes\" angle=\"radian\""), "{text}");
        assert_eq!(text.matches("meshdir").count(), 1, "{text}");
        assert!(text.contains("<option timestep=\"0.004\"/>"), "{text}");
    }
}
