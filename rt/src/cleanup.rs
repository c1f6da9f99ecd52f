//! Start-up cleanup of what dead processes left in iceoryx2's state.
//!
//! iceoryx2 removes a dead node's ports and connections itself (its stale-resource cleanup),
//! with one exception seen on this kind of machine: a process killed in the first
//! milliseconds of creating a service leaves the service's static config file unfinished
//! (still writable by its owner; a finished one is read-only), and from then on every open
//! fails with `HangsInCreation` and iceoryx2's own cleanup cannot remove it.
//!
//! A kill a moment later can leave an empty shared-memory segment (created, not yet sized)
//! on which iceoryx2's dead-node cleanup then waits forever, in whichever process runs it
//! (by default every node creation, node destruction and service open does), and so does
//! every open of the service it belongs to: 0.10's open of a segment of size zero retries
//! without ever checking its timeout (`iceoryx2-cal`, `posix_shared_memory.rs`,
//! `MappingSizeIsZero => ()`).
//!
//! [`remove_stale`] runs before a process opens its services. It removes every empty
//! segment no process holds open (its creator is dead: a living one holds it from creating
//! to sizing it), a young one once it is half a second old and still so, has iceoryx2
//! clean up every dead node (all within
//! one deadline of 3 s), then removes an unfinished service file of this instance only when it
//! belongs to no living node: the creating node's service tag (written before the service
//! file) is in a dead node's directory, or in none at all. It returns what it removed, for
//! the caller to log. tribo's nodes use
//! [`crate::ipc::node_config`], without iceoryx2's automatic cleanup.

use std::collections::BTreeSet;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use iceoryx2::config::Config;
use iceoryx2::node::{DeadNodeView, NodeState, NodeView};
use iceoryx2::prelude::*;
use iceoryx2::service::service_hash::ServiceHash;

use tribo_protocol::ServiceNames;

/// Why the start-up cleanup could not look at the instance's services.
#[derive(Debug, thiserror::Error)]
pub enum CleanupError {
    /// The instance cannot name services.
    #[error(transparent)]
    InvalidInstance(#[from] tribo_protocol::InvalidInstance),
    /// A service name iceoryx2 refuses.
    #[error("service {service}: {reason}")]
    ServiceName {
        /// The name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// iceoryx2 could not list the nodes.
    #[error("cannot list iceoryx2 nodes: {0}")]
    ListNodes(String),
}

/// How long start-up waits for iceoryx2's cleanup of every dead node, all together.
const CLEANUP_DEADLINE: Duration = Duration::from_secs(3);

/// Where POSIX shared memory lives on Linux.
const SHM_DIR: &str = "/dev/shm";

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
    /// An empty shared-memory segment a process died creating: opening it waits for an
    /// initialisation that never comes, and iceoryx2's own cleanup with it.
    EmptySegment {
        /// The file removed.
        file: PathBuf,
    },
    /// iceoryx2's cleanup of a dead node did not finish in time and was left behind.
    CleanupHung {
        /// The node's id.
        id: u128,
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
            Self::EmptySegment { file } => write!(
                f,
                "empty shared-memory segment left by a process that died creating it ({})",
                file.display()
            ),
            Self::CleanupHung { id } => write!(
                f,
                "nothing for dead iceoryx2 node {id}: its cleanup hung and was abandoned"
            ),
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
pub fn service_hashes(instance: &str) -> Result<Vec<(String, String)>, CleanupError> {
    let names = ServiceNames::new(instance)?;
    names
        .all()
        .into_iter()
        .map(|(service, pattern)| {
            let name = ServiceName::new(service).map_err(|e| CleanupError::ServiceName {
                service: service.to_owned(),
                reason: format!("{e:?}"),
            })?;
            let hash = ServiceHash::new::<
                <ipc::Service as iceoryx2::service::Service>::ServiceNameHasher,
            >(&name, crate::ipc::messaging(pattern));
            Ok((service.to_owned(), hash.as_str().to_owned()))
        })
        .collect()
}

/// Cleans up what dead nodes left that would stop `instance`'s services from opening.
pub fn remove_stale(instance: &str) -> Result<Vec<Removed>, CleanupError> {
    set_log_level_from_env_or(LogLevel::Error);
    let config = Config::global_config();
    let Nodes { alive, dead } = list_nodes(config)?;
    let global = &config.global;
    // First the empty segments: iceoryx2's dead-node cleanup would wait on them forever,
    // and so would every open of the service they belong to (0.10's open of a segment of
    // size zero retries without its timeout). Empty means its creator died between
    // creating and sizing it, or is between the two this very moment, holding it open:
    // one that no process holds open, still so when half a second old, is a dead
    // creator's.
    let mut removed = remove_empty_segments(Path::new(SHM_DIR), global.prefix.as_str());
    let dead_ids: BTreeSet<u128> = dead.iter().map(|view| view.id().value()).collect();
    removed.extend(remove_dead_nodes(dead));
    removed.extend(remove_unfinished_services(
        instance, config, &alive, &dead_ids,
    )?);
    Ok(removed)
}

/// The nodes of the machine: the ids of the living (and of those not ours to judge), and
/// the dead.
struct Nodes {
    alive: BTreeSet<u128>,
    dead: Vec<DeadNodeView<ipc::Service>>,
}

fn list_nodes(config: &Config) -> Result<Nodes, CleanupError> {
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
    .map_err(|e| CleanupError::ListNodes(format!("{e:?}")))?;
    Ok(Nodes { alive, dead })
}

/// One cleaner thread for every dead node, one after the other (iceoryx2 lets one thread
/// of a process clean at a time), each waiting for a cleanup another process has begun,
/// and all against one deadline: a segment wedged in another way would hold a cleanup
/// forever, and start-up must go on within a bound however many dead nodes (of any
/// instance) the machine holds.
fn remove_dead_nodes(dead: Vec<DeadNodeView<ipc::Service>>) -> Vec<Removed> {
    let deadline = std::time::Instant::now() + CLEANUP_DEADLINE;
    let names: Vec<(u128, String)> = dead
        .iter()
        .map(|view| {
            let name = view
                .details()
                .as_ref()
                .map(|d| d.name().to_string())
                .unwrap_or_default();
            (view.id().value(), name)
        })
        .collect();
    let (done, results) = std::sync::mpsc::channel();
    let spawned = std::thread::Builder::new()
        .name("iox2-cleanup".into())
        .spawn(move || {
            for view in dead {
                let left = deadline.saturating_duration_since(std::time::Instant::now());
                if done
                    .send(view.blocking_remove_stale_resources(left).is_ok())
                    .is_err()
                {
                    return;
                }
            }
        });
    let mut removed = Vec::new();
    if spawned.is_err() {
        return removed;
    }
    for (id, name) in names {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match results.recv_timeout(left) {
            Ok(true) => removed.push(Removed::DeadNode { id, name }),
            Ok(false) => {}
            // This node's cleanup hangs; the ones after it wait for a later start.
            Err(_) => {
                removed.push(Removed::CleanupHung { id });
                break;
            }
        }
    }
    removed
}

/// The static configs of `instance`'s services that their creator never finished, and
/// that no living node claims.
fn remove_unfinished_services(
    instance: &str,
    config: &Config,
    alive: &BTreeSet<u128>,
    dead_ids: &BTreeSet<u128>,
) -> Result<Vec<Removed>, CleanupError> {
    let global = &config.global;
    let node_dir = path(&global.node_dir());
    let service_dir = path(&global.service_dir());
    let service_suffix = global.service.static_config_storage_suffix.to_string();
    let tag_suffix = global.node.service_tag_suffix.to_string();
    let mut removed = Vec::new();
    for (service, hash) in service_hashes(instance)? {
        let stem = format!("{}{hash}", global.prefix);
        let file = service_dir.join(format!("{stem}{service_suffix}"));
        // A finished static config is read-only; its creator makes it so last.
        let unfinished =
            std::fs::metadata(&file).is_ok_and(|meta| meta.permissions().mode() & 0o200 != 0);
        if !unfinished {
            continue;
        }
        // Who claims it: every node directory with this service's tag. The creator writes
        // its tag before the service file, so a creator still at work always claims it
        // (a node that appeared after the listing above counts as living), and nothing
        // needs to wait for it.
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

/// The least age of an empty segment that is removed: a creator sizes its segment within
/// microseconds of creating it, and holds it open in between; the margin covers the
/// instant inside `shm_open` between the file's creation and its descriptor's, which a
/// VM's stall (up to 190 ms measured here) can stretch. A younger empty segment that no
/// process holds is waited for until it is this old, then judged again: a stalled living
/// creator has its descriptor and its size by then, a dead one's file is as it was.
const EMPTY_SEGMENT_MARGIN: Duration = Duration::from_millis(500);

/// Removes the empty files of `dir` named with iceoryx2's `prefix` that no process holds
/// open (see [`held_open`]) and that are older than [`EMPTY_SEGMENT_MARGIN`].
fn remove_empty_segments(dir: &Path, prefix: &str) -> Vec<Removed> {
    let age_of = |meta: &std::fs::Metadata| {
        meta.modified()
            .ok()
            .and_then(|m| SystemTime::now().duration_since(m).ok())
            .unwrap_or_default()
    };
    let mut empty: Vec<(PathBuf, Duration)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|entry| entry.file_name().to_string_lossy().starts_with(prefix))
        .filter_map(|entry| {
            let meta = entry.metadata().ok()?;
            (meta.is_file() && meta.len() == 0).then(|| (entry.path(), age_of(&meta)))
        })
        .collect();
    if empty.is_empty() {
        return Vec::new();
    }
    // The young ones are judged once they are old enough (they were not held: if they
    // still are not, and still empty, their creator is gone).
    let held = held_open(&empty.iter().map(|(f, _)| f.clone()).collect::<Vec<_>>());
    empty.retain(|(file, _)| !held.contains(file));
    let youngest = empty.iter().map(|(_, age)| *age).min().unwrap_or_default();
    if !empty.is_empty() && youngest < EMPTY_SEGMENT_MARGIN {
        std::thread::sleep(EMPTY_SEGMENT_MARGIN - youngest);
    }
    let empty: Vec<PathBuf> = empty.into_iter().map(|(f, _)| f).collect();
    let held = held_open(&empty);
    empty
        .into_iter()
        .filter(|file| !held.contains(file))
        // Still empty: a segment sized meanwhile is in use.
        .filter(|file| std::fs::metadata(file).is_ok_and(|m| m.len() == 0))
        .filter(|file| std::fs::remove_file(file).is_ok())
        .map(|file| Removed::EmptySegment { file })
        .collect()
}

/// Which of `files` some process holds open, by every `/proc/<pid>/fd` this process may
/// read. The processes of one instance run as one user (iceoryx2 makes its files theirs
/// alone), so a process whose descriptors cannot be read holds none of them.
fn held_open(files: &[PathBuf]) -> BTreeSet<PathBuf> {
    let mut held = BTreeSet::new();
    for process in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        if !process
            .file_name()
            .to_string_lossy()
            .bytes()
            .all(|b| b.is_ascii_digit())
        {
            continue;
        }
        for fd in std::fs::read_dir(process.path().join("fd"))
            .into_iter()
            .flatten()
            .flatten()
        {
            if let Ok(target) = std::fs::read_link(fd.path())
                && files.contains(&target)
            {
                held.insert(target);
            }
        }
    }
    held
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_segment_nobody_holds_goes_once_old_enough_one_held_or_sized_stays() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str, bytes: &[u8]| {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap();
            path
        };
        let dead = file("iox2_dead.dynamic", b"");
        let held = file("iox2_held.dynamic", b"");
        let sized = file("iox2_sized.dynamic", b"x");
        let other = file("other.dynamic", b"");
        // A creator between creating and sizing its segment holds it open.
        let _creator = std::fs::File::open(&held).unwrap();
        let fresh = file("iox2_fresh.dynamic", b"");
        // A young one whose creator sizes it while the cleanup waits for it to age.
        let sized_meanwhile = file("iox2_sized_meanwhile.dynamic", b"");
        let sizer = {
            let path = sized_meanwhile.clone();
            std::thread::spawn(move || {
                std::thread::sleep(EMPTY_SEGMENT_MARGIN / 4);
                std::fs::write(&path, b"sized").unwrap();
            })
        };
        let removed = remove_empty_segments(dir.path(), "iox2_");
        sizer.join().unwrap();
        let files: Vec<_> = removed
            .iter()
            .map(|r| match r {
                Removed::EmptySegment { file } => file.clone(),
                other => panic!("{other}"),
            })
            .collect();
        assert_eq!(files.len(), 2, "{files:?}");
        assert!(files.contains(&dead) && files.contains(&fresh), "{files:?}");
        for kept in [held, sized, other, sized_meanwhile] {
            assert!(kept.exists(), "{}", kept.display());
        }
    }
}
