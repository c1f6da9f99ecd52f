//! Start-up cleanup of what dead processes left in iceoryx2's state.
//!
//! iceoryx2 removes a dead node's ports and connections itself (its stale-resource cleanup),
//! with one exception seen on this kind of machine: a process killed in the first
//! milliseconds of creating a service leaves the service's static config file unfinished
//! (still writable by its owner; a finished one is read-only), and from then on every open
//! fails with `HangsInCreation` and iceoryx2's own cleanup cannot remove it.
//!
//! [`remove_stale`] runs before a process opens its services. It has iceoryx2 clean up every
//! dead node, then removes an unfinished service file of this instance only when it belongs
//! to no living node: the creating node's service tag (written before the service file) is
//! in a dead node's directory, or in none at all, and the file is older than iceoryx2's
//! creation timeout. It returns what it removed, for the caller to log.

use std::collections::BTreeSet;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::time::{Duration, SystemTime};

use iceoryx2::config::Config;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;
use iceoryx2::service::messaging_pattern::MessagingPattern;
use iceoryx2::service::service_hash::ServiceHash;

use crate::ServiceNames;

/// Something [`remove_stale`] removed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Removed {
    /// iceoryx2 cleaned up a dead node's resources.
    DeadNode {
        /// The node's id.
        id: u128,
        /// Its name, when its details were readable.
        name: String,
    },
    /// An unfinished service file no living node was creating.
    UnfinishedService {
        /// The service's name.
        service: String,
        /// The file removed.
        file: PathBuf,
    },
}

impl std::fmt::Display for Removed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::DeadNode { id, name } => {
                write!(f, "resources of dead iceoryx2 node {name:?} ({id})")
            }
            Self::UnfinishedService { service, file } => write!(
                f,
                "unfinished service {service:?} left by a process that died creating it ({})",
                file.display()
            ),
        }
    }
}

fn path(p: &impl std::fmt::Display) -> PathBuf {
    PathBuf::from(p.to_string())
}

/// The services of `instance` with the hash iceoryx2 names their files by (the static
/// config `iox2_<hash>.service`, shared-memory segments `iox2_<hash>_...`).
pub fn service_hashes(instance: &str) -> Result<Vec<(String, String)>, String> {
    let names = ServiceNames::new(instance).map_err(|e| e.to_string())?;
    [
        (names.sensor, MessagingPattern::PublishSubscribe),
        (names.actuator, MessagingPattern::PublishSubscribe),
        (names.sensor_ready, MessagingPattern::Event),
        (names.actuator_ready, MessagingPattern::Event),
        (names.control, MessagingPattern::RequestResponse),
    ]
    .into_iter()
    .map(|(service, pattern)| {
        let name = ServiceName::new(&service).map_err(|e| format!("{service}: {e:?}"))?;
        let hash = ServiceHash::new::<
            <ipc::Service as iceoryx2::service::Service>::ServiceNameHasher,
        >(&name, pattern);
        Ok((service, hash.as_str().to_owned()))
    })
    .collect()
}

/// Cleans up what dead nodes left that would stop `instance`'s services from opening.
pub fn remove_stale(instance: &str) -> Result<Vec<Removed>, String> {
    set_log_level_from_env_or(LogLevel::Error);
    let config = Config::global_config();
    let mut removed = Vec::new();
    let mut alive = BTreeSet::new();
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        match state {
            NodeState::Alive(view) => {
                alive.insert(view.id().value());
            }
            NodeState::Dead(view) => dead.push(view),
            // Not ours to judge: treat as alive.
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                alive.insert(id.value());
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| format!("cannot list iceoryx2 nodes: {e:?}"))?;
    let mut dead_ids = BTreeSet::new();
    for view in dead {
        let id = view.id().value();
        dead_ids.insert(id);
        let name = view
            .details()
            .as_ref()
            .map(|d| d.name().to_string())
            .unwrap_or_default();
        if view.try_remove_stale_resources().is_ok() {
            removed.push(Removed::DeadNode { id, name });
        }
    }

    let global = &config.global;
    let node_dir = path(&global.node_dir());
    let service_dir = path(&global.service_dir());
    let service_suffix = global.service.static_config_storage_suffix.to_string();
    let tag_suffix = global.node.service_tag_suffix.to_string();
    let timeout = global.creation_timeout.max(Duration::from_millis(500));
    for (service, hash) in service_hashes(instance)? {
        let stem = format!("{}{hash}", global.prefix);
        let file = service_dir.join(format!("{stem}{service_suffix}"));
        // A finished static config is read-only; its creator makes it so last. One that
        // is still writable is given the creation timeout to finish.
        let unfinished = |file: &PathBuf| {
            let meta = std::fs::metadata(file).ok()?;
            let age = meta
                .modified()
                .ok()
                .and_then(|m| SystemTime::now().duration_since(m).ok())
                .unwrap_or_default();
            (meta.permissions().mode() & 0o200 != 0).then_some(age)
        };
        match unfinished(&file) {
            None => continue,
            Some(age) if age < timeout => {
                std::thread::sleep(timeout - age);
                if unfinished(&file).is_none() {
                    continue;
                }
            }
            Some(_) => {}
        }
        // Who claims it: every node directory with this service's tag.
        let tag = format!("{stem}{tag_suffix}");
        let claimed_by_living = std::fs::read_dir(&node_dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|n| n.path().join(&tag).exists())
            .filter_map(|n| n.file_name().to_str()?.parse::<u128>().ok())
            .any(|id| !dead_ids.contains(&id) || alive.contains(&id));
        if claimed_by_living {
            continue;
        }
        if std::fs::remove_file(&file).is_ok() {
            removed.push(Removed::UnfinishedService { service, file });
        }
    }
    Ok(removed)
}

/// [`remove_stale`], logging what it removed (and a failure) with `tracing`.
pub fn remove_stale_and_log(instance: &str) {
    match remove_stale(instance) {
        Ok(removed) => {
            for r in removed {
                tracing::warn!(instance, "start-up cleanup removed {r}");
            }
        }
        Err(e) => tracing::warn!(instance, "start-up cleanup: {e}"),
    }
}
