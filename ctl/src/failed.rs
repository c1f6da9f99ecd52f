//! How a zenoh link's failure ends `triboctl`, for a command to one rig and for the fleet.

use tribo_remote::client::RemoteError;
use tribo_rt::ExitCode;

/// Says why `e` happened and gives the exit code it ends with: no answer in time or a zenoh
/// error is a failed command, a session that cannot open or an instance nobody serves is
/// an IPC failure.
pub(crate) fn remote_failed(e: &RemoteError) -> ExitCode {
    eprintln!("triboctl: {e}");
    match e {
        RemoteError::Timeout { .. } | RemoteError::Zenoh(_) => ExitCode::Failed,
        RemoteError::Session(_) | RemoteError::Unserved { .. } => ExitCode::Ipc,
    }
}
