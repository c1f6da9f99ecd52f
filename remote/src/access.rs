//! Who may do what over the network: one role per user of the users file, enforced twice.
//!
//! 1. **In zenoh itself**, by the access control the bridge's session is opened with
//!    ([`Roles::acl`]): a message crossing a link is allowed only by a rule of the user
//!    that link logged in as. A command travels on a key that names it and its sender,
//!    `tribo/<rig>/<instance>/command/<command>/<user>`, and a user's rules allow queries
//!    only on the keys of the commands its role has, with its own name. Nobody but a bridge
//!    may declare a queryable or publish under `tribo/**`, and no remote node at all under
//!    this rig's own keys. Commands are never relayed: a bridge forwards reading queries and
//!    feeds to the rigs it is linked to, and a command must reach the rig's own bridge.
//! 2. **In the bridge**, for each command ([`Roles::refusal`]): the key is exact, the
//!    request is the command the key names, the sender's role has it, and `[remote] allow`
//!    lists it.
//!
//! | role | may |
//! |---|---|
//! | `viewer` | status, stats, the quarantine list, telemetry and events |
//! | `tuner` | as viewer, and `set`, `model adapt` |
//! | `operator` | as tuner, and swap (and its cancel), rollback, fault reset, record start and stop |
//! | `admin` | as operator, and `quarantine clear`, `model save` |
//! | `bridge` | serve its rig's keys and relay the reading ones; no command |

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::path::Path;

use serde_json::{Value, json};

use tribo_protocol::control::{Authority, Request};

use crate::keys;

/// What a user may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Reads.
    Viewer,
    /// Reads and tunes.
    Tuner,
    /// Reads, tunes and operates.
    Operator,
    /// Everything.
    Admin,
    /// A rig's bridge: serves, sends no command.
    Bridge,
}

impl Role {
    /// Every role, in the order of the table above.
    pub const ALL: [Role; 5] = [
        Role::Viewer,
        Role::Tuner,
        Role::Operator,
        Role::Admin,
        Role::Bridge,
    ];

    /// Its name in `[roles]`.
    pub fn name(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Tuner => "tuner",
            Role::Operator => "operator",
            Role::Admin => "admin",
            Role::Bridge => "bridge",
        }
    }

    /// The role named `name`.
    pub fn named(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.name() == name)
    }

    /// The most it may do (None: a bridge, which sends no commands).
    pub fn authority(self) -> Option<Authority> {
        match self {
            Role::Viewer => Some(Authority::Read),
            Role::Tuner => Some(Authority::Tune),
            Role::Operator => Some(Authority::Operate),
            Role::Admin => Some(Authority::Administer),
            Role::Bridge => None,
        }
    }

    /// The commands it may send (the protocol's names): those of its authority and below.
    pub fn commands(self) -> Vec<&'static str> {
        let Some(most) = self.authority() else {
            return Vec::new();
        };
        Request::TABLE
            .into_iter()
            .filter(|&(_, needs)| needs <= most)
            .map(|(name, _)| name)
            .collect()
    }
}

/// The user a command key names when the session did not log in: a bridge without a
/// users file serves such a session reading commands only.
pub const ANONYMOUS: &str = "anonymous";

/// A user name: one key chunk, 1 to 64 characters of `[A-Za-z0-9_.-]`.
pub fn valid_user(user: &str) -> bool {
    keys::valid_name(user)
}

/// Every user's role.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Roles {
    by_user: BTreeMap<String, Role>,
}

impl Roles {
    /// From `[roles]` (role name to users) and the users of the users file: every user
    /// has exactly one role, and every user given a role is in the file.
    pub fn new(
        table: &BTreeMap<String, Vec<String>>,
        users: &[String],
    ) -> Result<Self, Vec<String>> {
        let mut problems = Vec::new();
        let mut by_user = BTreeMap::new();
        for (name, members) in table {
            let Some(role) = Role::named(name) else {
                problems.push(format!(
                    "{name:?} is not a role; they are {}",
                    Role::ALL.map(Role::name).join(", ")
                ));
                continue;
            };
            for user in members {
                if let Some(other) = by_user.insert(user.clone(), role) {
                    problems.push(format!(
                        "user {user:?} has two roles, {} and {name}",
                        other.name()
                    ));
                }
                if !users.contains(user) {
                    problems.push(format!(
                        "user {user:?} has the role {name} but no line in the users file"
                    ));
                }
            }
        }
        for user in users {
            if !by_user.contains_key(user) {
                problems.push(format!(
                    "user {user:?} of the users file has no role: list it under one of {}",
                    Role::ALL.map(Role::name).join(", ")
                ));
            }
        }
        if problems.is_empty() {
            Ok(Self { by_user })
        } else {
            Err(problems)
        }
    }

    /// `user`'s role.
    pub fn of(&self, user: &str) -> Option<Role> {
        self.by_user.get(user).copied()
    }

    /// Why the bridge refuses `command` from `user` (the key named both; zenoh let it
    /// through already), if it does. `allow` is `[remote] allow`.
    pub fn refusal(&self, user: &str, command: &str, allow: &[String]) -> Option<String> {
        let Some(role) = self.of(user) else {
            return Some(format!("user {user:?} has no role on this rig"));
        };
        if !role.commands().contains(&command) {
            return Some(format!(
                "user {user:?} is a {}, which may not {command}",
                role.name()
            ));
        }
        let changing = Request::authority_of(command) != Some(Authority::Read);
        let listed = |c: &str| allow.iter().any(|a| a == c);
        let allowed = listed(command)
            || Request::COMES_WITH
                .iter()
                .any(|&(c, with)| c == command && listed(with));
        (changing && !allowed)
            .then(|| format!("its bridge's [remote] allow does not list {command}"))
    }

    /// zenoh's `access_control` for a bridge of `own_rig`: see the module's text.
    pub fn acl(&self, own_rig: &str) -> Value {
        let reading = [keys::STATUS, keys::STATS].map(|leaf| format!("tribo/*/*/{leaf}"));
        let feeds = [keys::TELEMETRY, keys::EVENTS].map(|leaf| format!("tribo/*/*/{leaf}"));
        let mut rules = vec![
            json!({"id": "read", "messages": ["query"], "flows": ["ingress", "egress"],
                   "permission": "allow", "key_exprs": reading}),
            json!({"id": "follow", "messages": ["declare_subscriber"],
                   "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": feeds}),
            json!({"id": "hear", "messages": ["declare_queryable", "reply", "put"],
                   "flows": ["egress"], "permission": "allow", "key_exprs": ["tribo/**"]}),
            json!({"id": "serve", "messages": ["declare_queryable", "reply", "put"],
                   "flows": ["ingress"], "permission": "allow", "key_exprs": ["tribo/**"]}),
            json!({"id": "not-ours", "messages": ["declare_queryable", "reply", "put", "delete"],
                   "flows": ["ingress"], "permission": "deny",
                   "key_exprs": [format!("tribo/{own_rig}/**")]}),
        ];
        let mut subjects = Vec::new();
        let mut policies = Vec::new();
        for (i, (user, role)) in self.by_user.iter().enumerate() {
            let subject = format!("user-{i}");
            subjects.push(json!({"id": subject, "usernames": [user]}));
            let mut own = vec!["read", "follow", "hear", "not-ours"];
            if *role == Role::Bridge {
                own.push("serve");
            }
            let mut names: Vec<String> = own.into_iter().map(str::to_owned).collect();
            let commands: Vec<String> = role
                .commands()
                .iter()
                .map(|c| keys::command("*", "*", c, user))
                .collect();
            if !commands.is_empty() {
                let id = format!("commands-{i}");
                rules.push(
                    json!({"id": id, "messages": ["query"], "flows": ["ingress"],
                                  "permission": "allow", "key_exprs": commands}),
                );
                names.push(id);
            }
            policies.push(json!({"rules": names, "subjects": [subject]}));
        }
        json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        })
    }
}

/// The user names of a zenoh users file (`user:password` lines).
pub fn users_of(text: &str) -> Result<Vec<String>, String> {
    let mut users = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let Some((user, _)) = line.split_once(':') else {
            return Err(format!("line {}: not user:password", i + 1));
        };
        if !valid_user(user) {
            return Err(format!(
                "line {}: {user:?} is not a user name: use 1 to 64 characters of [A-Za-z0-9_.-]",
                i + 1
            ));
        }
        if users.iter().any(|u| u == user) {
            return Err(format!("line {}: user {user:?} is listed twice", i + 1));
        }
        users.push(user.to_owned());
    }
    Ok(users)
}

/// The roles file: TOML, a role's name to its users (`operator = ["alice"]`), lab-wide
/// like the users file. Refused when its group or others may write it.
pub fn read_roles(file: &Path) -> Result<BTreeMap<String, Vec<String>>, String> {
    let meta =
        std::fs::metadata(file).map_err(|e| format!("cannot read {}: {e}", file.display()))?;
    if meta.mode() & 0o022 != 0 {
        return Err(format!(
            "{} has mode {:04o}: group or others may change who is what; chmod go-w it",
            file.display(),
            meta.mode() & 0o777
        ));
    }
    let text = std::fs::read_to_string(file)
        .map_err(|e| format!("cannot read {}: {e}", file.display()))?;
    toml::from_str(&text).map_err(|e| format!("{}: {e}", file.display()))
}

/// Refuses a file of secrets that its group or others may read or write.
pub fn check_private(file: &Path) -> Result<(), String> {
    let meta =
        std::fs::metadata(file).map_err(|e| format!("cannot read {}: {e}", file.display()))?;
    let mode = meta.mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(format!(
            "{} has mode {mode:04o}: group and others may reach its secrets; chmod 0600 it",
            file.display()
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roles() -> Roles {
        let table = BTreeMap::from([
            ("viewer".to_owned(), vec!["guest".to_owned()]),
            ("operator".to_owned(), vec!["alice".to_owned()]),
            ("bridge".to_owned(), vec!["rig1".to_owned()]),
        ]);
        Roles::new(&table, &["guest".into(), "alice".into(), "rig1".into()]).unwrap()
    }

    #[test]
    fn each_role_adds_to_the_one_below_and_a_bridge_commands_nothing() {
        let viewer = Role::Viewer.commands();
        let tuner = Role::Tuner.commands();
        let operator = Role::Operator.commands();
        let admin = Role::Admin.commands();
        assert!(viewer.iter().all(|c| tuner.contains(c)));
        assert!(tuner.iter().all(|c| operator.contains(c)));
        assert!(operator.iter().all(|c| admin.contains(c)));
        assert!(!viewer.contains(&"swap") && operator.contains(&"swap"));
        assert!(!operator.contains(&"model-save") && admin.contains(&"model-save"));
        assert!(Role::Bridge.commands().is_empty());
        assert_eq!(
            admin.len(),
            Request::TABLE.len(),
            "an admin may send every command"
        );
    }

    #[test]
    fn the_bridge_checks_role_then_allow() {
        let r = roles();
        let allow = vec!["swap".to_owned()];
        assert!(r.refusal("guest", "status", &allow).is_none());
        let e = r.refusal("guest", "swap", &allow).unwrap();
        assert!(e.contains("viewer, which may not swap"), "{e}");
        assert!(r.refusal("alice", "swap", &allow).is_none());
        assert!(r.refusal("alice", "swap-cancel", &allow).is_none());
        assert!(r.refusal("alice", "swap-cancel", &[]).is_some());
        let e = r.refusal("alice", "rollback", &allow).unwrap();
        assert!(e.contains("[remote] allow"), "{e}");
        assert!(r.refusal("rig1", "status", &allow).is_some());
        assert!(r.refusal("mallory", "status", &allow).is_some());
    }

    #[test]
    fn every_user_has_exactly_one_role() {
        let table = BTreeMap::from([
            (
                "viewer".to_owned(),
                vec!["a".to_owned(), "ghost".to_owned()],
            ),
            ("admin".to_owned(), vec!["a".to_owned()]),
            ("boss".to_owned(), vec![]),
        ]);
        let problems = Roles::new(&table, &["a".into(), "b".into()]).unwrap_err();
        let text = problems.join("\n");
        for needle in [
            "two roles",
            "\"ghost\" has the role",
            "\"b\" of the users file",
            "\"boss\" is not a role",
        ] {
            assert!(text.contains(needle), "{needle}: {text}");
        }
    }

    #[test]
    fn the_acl_is_one_zenoh_takes() {
        let acl = roles().acl("rig1");
        let mut config = zenoh::Config::default();
        config
            .insert_json5("access_control", &acl.to_string())
            .unwrap();
        let text = acl.to_string();
        assert!(text.contains("tribo/*/*/command/swap/alice"), "{text}");
        assert!(!text.contains("command/swap/guest"), "{text}");
        assert!(text.contains("tribo/rig1/**"), "{text}");
    }

    #[test]
    fn users_files_are_read_and_checked() {
        assert_eq!(
            users_of("alice:x\n\nbob:y:z\n").unwrap(),
            vec!["alice".to_owned(), "bob".to_owned()]
        );
        assert!(users_of("alice\n").unwrap_err().contains("line 1"));
        assert!(users_of("a/b:x\n").unwrap_err().contains("not a user name"));
        assert!(users_of("a:x\na:y\n").unwrap_err().contains("twice"));
    }
}
