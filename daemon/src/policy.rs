//! What a plugin library must be before `tribod` maps it: a regular file in one of the
//! configured plugin directories, neither it nor a directory above it (up to the configured
//! one) writable by group or others, each owned by root or by the user `tribod` runs as,
//! and, when the config pins it, with the pinned SHA-256.
//!
//! Loading a library runs its code, so a file that someone else could have replaced is
//! refused before it is read, let alone mapped.

use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// Why a plugin file is refused before it is read.
#[derive(Debug, thiserror::Error)]
pub enum PolicyRefusal {
    /// The path cannot be resolved or read.
    #[error("cannot read the file: {0}")]
    Unreadable(std::io::Error),
    /// Its metadata cannot be read.
    #[error("cannot inspect {path}: {source}")]
    Uninspectable {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Not a regular file.
    #[error("{0} is not a regular file")]
    NotAFile(PathBuf),
    /// Outside every plugin directory.
    #[error("{file} is not in a plugin directory ([security] plugin_dirs: {dirs})")]
    OutsideDirs {
        /// The file.
        file: PathBuf,
        /// The directories, listed.
        dirs: String,
    },
    /// Someone besides its owner could replace it.
    #[error("{what} {path} is writable by {by} (mode {mode:04o}); refused")]
    Writable {
        /// "the file" or "the directory".
        what: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// "others" or "its group".
        by: &'static str,
        /// Its permission bits.
        mode: u32,
    },
    /// Owned by someone untrusted.
    #[error(
        "{what} {path} is owned by uid {uid}, neither root nor the service user (uid {service_uid}); refused"
    )]
    Owner {
        /// "the file" or "the directory".
        what: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// Its owner.
        uid: u32,
        /// The service user.
        service_uid: u32,
    },
}

/// The plugin directories and the owners trusted.
#[derive(Debug, Clone, PartialEq)]
pub struct PluginPolicy {
    /// Canonical directories a plugin may come from (or from below).
    pub dirs: Vec<PathBuf>,
    /// Owners trusted besides root: the effective user.
    pub service_uid: u32,
}

impl PluginPolicy {
    /// A policy for `dirs` (those that exist; canonicalised).
    pub fn new(dirs: &[PathBuf]) -> Self {
        let mut canonical: Vec<PathBuf> =
            dirs.iter().filter_map(|d| d.canonicalize().ok()).collect();
        canonical.sort();
        canonical.dedup();
        Self {
            dirs: canonical,
            service_uid: tribo_rt::realtime::effective_uid(),
        }
    }

    fn owner_and_mode(&self, path: &Path, what: &'static str) -> Result<(), PolicyRefusal> {
        owner_and_mode(path, what, self.service_uid)
    }

    /// Checks `path`; returns its canonical form, the file to load.
    pub fn check(&self, path: &Path) -> Result<PathBuf, PolicyRefusal> {
        let file = path.canonicalize().map_err(PolicyRefusal::Unreadable)?;
        if !file.is_file() {
            return Err(PolicyRefusal::NotAFile(file));
        }
        let Some(dir) = self.dirs.iter().find(|d| file.starts_with(d)) else {
            let dirs: Vec<String> = self.dirs.iter().map(|d| d.display().to_string()).collect();
            return Err(PolicyRefusal::OutsideDirs {
                file,
                dirs: dirs.join(", "),
            });
        };
        self.owner_and_mode(&file, "the file")?;
        let mut at = file.parent();
        while let Some(d) = at {
            self.owner_and_mode(d, "the directory")?;
            if d == dir.as_path() {
                break;
            }
            at = d.parent();
        }
        Ok(file)
    }
}

/// Refuses `path` when its group or others may write it, or when neither root nor
/// `service_uid` owns it: what someone else could replace or add to.
fn owner_and_mode(path: &Path, what: &'static str, service_uid: u32) -> Result<(), PolicyRefusal> {
    let meta = std::fs::metadata(path).map_err(|source| PolicyRefusal::Uninspectable {
        path: path.to_owned(),
        source,
    })?;
    let mode = meta.mode() & 0o7777;
    if mode & 0o022 != 0 {
        return Err(PolicyRefusal::Writable {
            what,
            path: path.to_owned(),
            by: if mode & 0o002 != 0 {
                "others"
            } else {
                "its group"
            },
            mode,
        });
    }
    let uid = meta.uid();
    if uid != 0 && uid != service_uid {
        return Err(PolicyRefusal::Owner {
            what,
            path: path.to_owned(),
            uid,
            service_uid,
        });
    }
    Ok(())
}

/// Refuses a directory that is not this user's own by the plugins' rule (owned by root or
/// the user `tribod` runs as, written by nobody else): a state, stage or models directory
/// that another user made first, or may add files to, would hand that user what the
/// daemon reads from it (a rulebase, a staged library, the crash memory).
pub fn own_dir(dir: &Path) -> Result<(), PolicyRefusal> {
    owner_and_mode(dir, "the directory", tribo_rt::realtime::effective_uid())
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use super::*;

    #[test]
    fn files_outside_or_writable_by_others_are_refused() {
        let root = std::env::temp_dir().join(format!("tribo-policy-{}", std::process::id()));
        let dir = root.join("plugins");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o755)).unwrap();
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        let lib = dir.join("libx.so");
        std::fs::write(&lib, b"x").unwrap();
        std::fs::set_permissions(&lib, std::fs::Permissions::from_mode(0o644)).unwrap();
        let outside = root.join("liby.so");
        std::fs::write(&outside, b"y").unwrap();
        let policy = PluginPolicy::new(std::slice::from_ref(&dir));
        assert_eq!(policy.check(&lib).unwrap(), lib.canonicalize().unwrap());
        assert!(
            policy
                .check(&outside)
                .unwrap_err()
                .to_string()
                .contains("not in a plugin directory")
        );
        assert!(
            policy
                .check(&dir.join("nope.so"))
                .unwrap_err()
                .to_string()
                .contains("cannot read")
        );
        std::fs::set_permissions(&lib, std::fs::Permissions::from_mode(0o666)).unwrap();
        assert!(
            policy
                .check(&lib)
                .unwrap_err()
                .to_string()
                .contains("writable by others")
        );
        std::fs::set_permissions(&lib, std::fs::Permissions::from_mode(0o644)).unwrap();
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o775)).unwrap();
        assert!(
            policy
                .check(&lib)
                .unwrap_err()
                .to_string()
                .contains("the directory")
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
