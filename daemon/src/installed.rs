//! Which version of tribo this daemon runs, and whether another has been installed since
//! it started.
//!
//! A package upgrade replaces the files but never restarts a running `tribod` (an
//! experiment may be running): the new version takes effect at the next restart. The
//! package records its version in `lib/tribo/version` beside the binaries' `bin/`
//! (`/usr/lib/tribo/version`); read at start, it is the version this daemon runs, and read
//! again for `status`, a different one is the version a restart would bring. A daemon not
//! installed from a package runs its crate's version and never sees another.

use std::path::PathBuf;
use std::sync::OnceLock;

/// The version file and what it said at start.
struct Started {
    file: Option<PathBuf>,
    version: String,
}

static STARTED: OnceLock<Started> = OnceLock::new();

fn started() -> &'static Started {
    STARTED.get_or_init(|| {
        let file = std::env::current_exe()
            .ok()
            .and_then(|exe| Some(exe.parent()?.parent()?.join("lib/tribo/version")));
        let version = file
            .as_deref()
            .and_then(read)
            .unwrap_or_else(|| env!("CARGO_PKG_VERSION").to_owned());
        Started { file, version }
    })
}

fn read(file: &std::path::Path) -> Option<String> {
    let text = std::fs::read_to_string(file).ok()?;
    let version = text.trim();
    (!version.is_empty()).then(|| version.to_owned())
}

/// Reads the installed version now, as the one this daemon runs: call it first thing at
/// start, before a package upgrade can replace the file.
pub fn record_at_start() {
    started();
}

/// The version this daemon runs.
pub fn running() -> &'static str {
    &started().version
}

/// The version installed now, when it is not the one this daemon runs.
pub fn newer() -> Option<String> {
    let started = started();
    let now = read(started.file.as_deref()?)?;
    (now != started.version).then_some(now)
}
