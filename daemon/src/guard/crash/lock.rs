//! The one daemon of an instance: taken before anything of the instance is touched.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The one daemon of an instance: an exclusive `flock` on `<state_dir>/tribod-<instance>.lock`,
/// held until the process ends (the kernel releases it however the process ends).
#[derive(Debug)]
pub struct InstanceLock {
    pub(super) _file: File,
}

/// Another daemon holds the instance.
#[derive(Debug, thiserror::Error)]
#[error(
    "another tribod serves instance {instance:?}{}: it holds {}; this one changes nothing",
    .holder.map_or_else(String::new, |pid| format!(" (pid {pid})")),
    .path.display()
)]
pub(super) struct Busy {
    pub(super) instance: String,
    pub(super) path: PathBuf,
    pub(super) holder: Option<u32>,
}

impl InstanceLock {
    /// Takes the lock of `instance` in `dir`, or says who holds it.
    pub fn take(dir: &Path, instance: &str) -> Result<Self, String> {
        let path = dir.join(format!("tribod-{instance}.lock"));
        let mut file = File::options()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path)
                    .ok()
                    .and_then(|t| t.trim().parse().ok());
                return Err(Busy {
                    instance: instance.to_owned(),
                    path,
                    holder,
                }
                .to_string());
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(format!("{}: cannot lock: {e}", path.display()));
            }
        }
        // Ours now: who holds it, for the message a second daemon prints.
        file.set_len(0)
            .and_then(|()| file.write_all(format!("{}\n", std::process::id()).as_bytes()))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self { _file: file })
    }
}
