//! Whole-file writes that survive a crash mid-write: a temporary file of the write's own,
//! renamed over the old one, the file and its directory `fsync`ed (now, or soon on a
//! thread of its own); and reads that set an unreadable file aside instead of failing.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

pub(super) fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// When a write reaches the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Durable {
    /// Before the write returns: the file and its directory are `fsync`ed.
    Now,
    /// Soon after, on a thread of its own: the write is whole and visible to the next
    /// process at once (a crash of this process loses nothing of it), and only a power cut
    /// in the next moments can find the previous record instead. The control thread's
    /// writes are of this kind: an `fsync` waits for the file system's journal, which a
    /// busy disk holds for seconds, and the control plane must answer meanwhile.
    Soon,
}

/// Writes `value` as JSON to `path`, whole: a temporary file of this write's own (so two
/// writers never share one), `fsync`ed with its directory (see [`Durable`]) around the
/// rename over `path`.
pub(super) fn write_json(
    path: &Path,
    value: &impl Serialize,
    durable: Durable,
) -> std::io::Result<()> {
    static WRITES: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .map_or_else(Default::default, |n| n.to_string_lossy());
    let tmp = path.with_file_name(format!(
        "{name}.{}.{}.tmp",
        std::process::id(),
        WRITES.fetch_add(1, Ordering::Relaxed)
    ));
    let text = serde_json::to_string_pretty(value).expect("records are plain data");
    let written = (|| {
        let mut file = File::options().write(true).create_new(true).open(&tmp)?;
        file.write_all(text.as_bytes())?;
        if durable == Durable::Now {
            file.sync_all()?;
        }
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    match durable {
        Durable::Now => sync_file_and_dir(path),
        Durable::Soon => {
            sync_soon(path);
            Ok(())
        }
    }
}

pub(super) fn sync_file_and_dir(path: &Path) -> std::io::Result<()> {
    File::open(path)?.sync_all()?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)?.sync_all()
}

/// Hands `path` to the syncing thread (started on first use; a failure is logged there).
pub(super) fn sync_soon(path: &Path) {
    static SYNCER: Mutex<Option<std::sync::mpsc::Sender<PathBuf>>> = Mutex::new(None);
    let mut syncer = SYNCER.lock().unwrap_or_else(|p| p.into_inner());
    if syncer.is_none() {
        let (tx, rx) = std::sync::mpsc::channel::<PathBuf>();
        let started = std::thread::Builder::new()
            .name("tribod-sync".into())
            .spawn(move || {
                for path in rx {
                    if let Err(e) = sync_file_and_dir(&path) {
                        tracing::warn!("crash memory: cannot sync {}: {e}", path.display());
                    }
                }
            });
        if started.is_ok() {
            *syncer = Some(tx);
        }
    }
    let sent = syncer
        .as_ref()
        .is_some_and(|tx| tx.send(path.to_owned()).is_ok());
    if !sent {
        let _ = sync_file_and_dir(path);
    }
}

/// Removes the temporary files of `path`'s writes that no living process is writing: what
/// a writer killed mid-write left.
pub(super) fn remove_abandoned_writes(path: &Path) {
    let (Some(dir), Some(name)) = (path.parent(), path.file_name()) else {
        return;
    };
    let prefix = format!("{}.", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let file = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = file
            .strip_prefix(&prefix)
            .and_then(|rest| rest.strip_suffix(".tmp"))
            .and_then(|rest| rest.split('.').next())
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == std::process::id() || !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

pub(super) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<T>, String> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| format!("{}: {e}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(format!("{}: {e}", path.display())),
    }
}

/// Reads `path`; a file that cannot be read as JSON is renamed aside, and the error says
/// where it went. `Ok(None)`: no file.
pub(super) fn read_or_set_aside<T: for<'de> Deserialize<'de>>(
    path: &Path,
) -> Result<Option<T>, String> {
    read_json(path).map_err(|e| {
        let aside = path.with_file_name(format!(
            "{}.unreadable-{}",
            path.file_name()
                .map_or_else(Default::default, |n| n.to_string_lossy()),
            unix_now()
        ));
        match std::fs::rename(path, &aside) {
            Ok(()) => format!("{e}; set aside as {}", aside.display()),
            Err(rename) => format!("{e}; cannot set it aside: {rename}"),
        }
    })
}
