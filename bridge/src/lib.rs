//! tribo beyond one rig PC, over zenoh: `tribo-bridge`, one process per rig PC beside the
//! rig's `tribod` instances.
//!
//! The loop and its machine stay as they are: the bridge reads each instance's local
//! feeds (`tribo/<instance>/telemetry` and `tribo/<instance>/events`, iceoryx2) and talks
//! to its control service like a local `triboctl`; it serves them to the network under
//! the key expressions of [`tribo_remote::keys`]. Nothing the network does reaches the loop's thread:
//! a slow, dead or hostile remote peer meets the bridge, a separate process, whose only
//! ways into `tribod` are the feeds' subscriber queues (which drop what they cannot hold)
//! and the control service's requests (which `tribod` answers between ticks, as it does
//! for a local operator).
//!
//! - [`config`]: the bridge's config file (`[bridge]`, `[zenoh]`, `[metrics]`, `[remote]`).
//! - [`serve`]: what the bridge does for one instance.
//! - [`board`]: what the bridge saw of each instance.
//! - [`metrics`]: the Prometheus text the bridge serves at `/metrics`.
//! - [`live`]: the live view, the instances' signals to the Foxglove app.
//!
//! What the bridge shares with `triboctl --remote` (the keys, the zenoh session, the roles
//! and the client) is `tribo-remote`'s.

#![forbid(unsafe_code)]

pub mod board;
pub mod config;
pub mod daemon;
pub mod live;
pub mod metrics;
pub mod serve;
