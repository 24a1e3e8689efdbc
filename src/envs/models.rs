//! Where the Gymnasium MJCF files live, and the check that they are the pinned ones.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// The PyPI requirement the model files come from.
pub const SOURCE: &str = include_str!("../../models/SOURCE");
const SHA256SUMS: &str = include_str!("../../models/SHA256SUMS");

const HOW_TO_FETCH: &str = "run `launch_scripts/setup.sh` (it installs them from the pinned gymnasium wheel), \
                            or point FQL_MODELS at a folder holding them";

#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("model file {path} not found; {HOW_TO_FETCH}")]
    Missing { path: PathBuf },
    #[error("cannot read model file {path}: {source}")]
    Unreadable { path: PathBuf, source: std::io::Error },
    #[error(
        "model file {path} has SHA-256 {found}, but {} ships {expected}; the file was altered or comes from \
         another version: {HOW_TO_FETCH}", SOURCE.trim()
    )]
    Altered { path: PathBuf, found: String, expected: String },
    #[error("{0} is not a model file fql knows")]
    Unknown(String),
}

/// The model folder: `$FQL_MODELS`, else `$XDG_CACHE_HOME/fql/models`, else `~/.cache/fql/models`.
pub fn models_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("FQL_MODELS").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    let cache = std::env::var_os("XDG_CACHE_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"));
    cache.join("fql").join("models")
}

fn expected_sha256(file: &str) -> Option<&'static str> {
    SHA256SUMS.lines().find_map(|line| {
        let (hash, name) = line.split_once(char::is_whitespace)?;
        (name.trim() == file).then_some(hash)
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Checks that `dir/file` is the pinned file and returns its path.
pub fn verified_path_in(dir: &Path, file: &str) -> Result<PathBuf, ModelFileError> {
    let expected = expected_sha256(file).ok_or_else(|| ModelFileError::Unknown(file.to_string()))?;
    let path = dir.join(file);
    let bytes = std::fs::read(&path).map_err(|source| match source.kind() {
        std::io::ErrorKind::NotFound => ModelFileError::Missing { path: path.clone() },
        _ => ModelFileError::Unreadable { path: path.clone(), source },
    })?;
    let found = hex(&Sha256::digest(&bytes));
    if found != expected {
        return Err(ModelFileError::Altered { path, found, expected: expected.to_string() });
    }
    Ok(path)
}

/// [`verified_path_in`] the folder of [`models_dir`].
pub fn verified_path(file: &str) -> Result<PathBuf, ModelFileError> {
    verified_path_in(&models_dir(), file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_file_has_a_pinned_hash() {
        for f in ["hopper.xml", "half_cheetah.xml", "walker2d.xml", "ant.xml", "humanoid.xml"] {
            assert_eq!(expected_sha256(f).map(str::len), Some(64), "{f}");
        }
        assert_eq!(expected_sha256("walker2d_v5.xml").map(str::len), Some(64), "v5's own models are pinned too");
        assert!(expected_sha256("point.xml").is_none());
    }

    #[test]
    fn missing_and_altered_files_say_how_to_fetch() {
        let dir = tempfile::tempdir().unwrap();
        let err = verified_path_in(dir.path(), "hopper.xml").unwrap_err();
        assert!(matches!(err, ModelFileError::Missing { .. }));
        assert!(err.to_string().contains("setup.sh"), "{err}");
        std::fs::write(dir.path().join("hopper.xml"), "<mujoco/>").unwrap();
        let err = verified_path_in(dir.path(), "hopper.xml").unwrap_err();
        assert!(matches!(err, ModelFileError::Altered { .. }));
        assert!(err.to_string().contains("gymnasium==1.4.0"), "{err}");
    }
}
