//! A triboctl built without the `remote` feature: this machine's instances only, and no
//! zenoh linked in.

use tribo_rt::ExitCode;

use crate::Args;

/// Why `fleet` needs more than this build.
pub(crate) const FLEET_NEEDS: &str =
    "this triboctl was built without remote access (cargo feature `remote`)";

/// No zenoh options in this build.
#[derive(Debug, clap::Args)]
pub(crate) struct Net {}

impl Net {
    /// Never: there is no `--remote` to give.
    pub(crate) fn given(&self) -> bool {
        false
    }
}

/// Never called: [`Net::given`] is false.
pub(crate) fn run(_: &Args) -> ExitCode {
    ExitCode::Usage
}
