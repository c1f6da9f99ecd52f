//! The files a command may name, and how they are written: only names inside the two
//! directories the config gives (`[paths] models` and `[paths] traces`), never a path
//! that leaves them, never through a symbolic link, and never over a file that is not
//! tribod's own.
//!
//! A request (local or remote) says *which* file, never *where*: `model save learnt.toml`,
//! `record start run1.mcap`, a model's `rulebase = "mined.toml"`. The same name as an
//! absolute path inside the directory is taken too (`triboctl` sends absolute paths). A
//! file is written whole: a new temporary beside it (`O_CREAT | O_EXCL | O_NOFOLLOW`),
//! synced, then renamed over the name; a recording is a new file (`O_EXCL`). A plugin's
//! parameters name files the same way, and the host, not the plugin, touches them: see
//! [`ModelFiles`].

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt};
use std::path::{Component, Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Which of the config's directories a name lives in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// `[paths] models`: rulebases read by models, state documents written by them.
    Models,
    /// `[paths] traces`: recordings.
    Traces,
}

impl Place {
    fn key(self) -> &'static str {
        match self {
            Place::Models => "[paths] models",
            Place::Traces => "[paths] traces",
        }
    }
}

/// Why a file a command named, or a directory of `[paths]`, was refused. Each says the
/// name as given and where files of its kind live.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FileError {
    /// A directory of `[paths]` cannot be made or used.
    #[error("{place} {}: {why}", dir.display())]
    Dir {
        /// Its key (`[paths] models`).
        place: &'static str,
        /// The directory as configured.
        dir: PathBuf,
        /// What failed.
        why: String,
    },
    /// The name is no file name inside its directory.
    #[error("{}: {why} (files are names inside {place} = {})", given.display(), dir.display())]
    Name {
        /// The name as given.
        given: PathBuf,
        /// What is wrong with it.
        why: &'static str,
        /// The directory's key.
        place: &'static str,
        /// The directory.
        dir: PathBuf,
    },
    /// A file to read is not there.
    #[error("{}: no such file in {place} = {}", given.display(), dir.display())]
    Missing {
        /// The name as given.
        given: PathBuf,
        /// The directory's key.
        place: &'static str,
        /// The directory.
        dir: PathBuf,
    },
    /// The file to write exists and is another user's.
    #[error(
        "{}: the existing file is not tribod's own (owned by uid {owner}, tribod runs as {me}); remove it or pick a new name",
        path.display()
    )]
    NotOwn {
        /// The file.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// The user tribod runs as.
        me: u32,
    },
    /// The file to write exists with other hard links.
    #[error(
        "{}: the existing file has {links} hard links; remove it or pick a new name",
        path.display()
    )]
    HardLinks {
        /// The file.
        path: PathBuf,
        /// Its links.
        links: u64,
    },
    /// A model's parameters are not TOML.
    #[error("the model's parameters: {0}")]
    Params(String),
    /// A file parameter of a model's.
    #[error("parameter {key}: {source}")]
    Parameter {
        /// The parameter (`rulebase`, `save_to`).
        key: &'static str,
        /// What is wrong with the file it names.
        source: Box<FileError>,
    },
    /// A file parameter that is no string.
    #[error("parameter {key} must be a file name, got {value}")]
    NotAName {
        /// The parameter.
        key: &'static str,
        /// What it holds.
        value: String,
    },
}

/// The two directories, made absolute and free of links once, at start.
#[derive(Debug, Clone, PartialEq)]
pub struct Dirs {
    /// `[paths] models`.
    pub models: PathBuf,
    /// `[paths] traces`.
    pub traces: PathBuf,
}

/// The longest name taken (a Linux file name's limit).
const NAME_MAX: usize = 255;

impl Dirs {
    /// Creates what is missing (mode 0750) and resolves both.
    pub fn open(models: &Path, traces: &Path) -> Result<Self, FileError> {
        let one = |dir: &Path, place: Place| -> Result<PathBuf, FileError> {
            let refused = |why: String| FileError::Dir {
                place: place.key(),
                dir: dir.to_owned(),
                why,
            };
            if !dir.exists() {
                std::fs::DirBuilder::new()
                    .recursive(true)
                    .mode(0o750)
                    .create(dir)
                    .map_err(|e| refused(format!("cannot create it: {e}")))?;
            }
            let real = dir.canonicalize().map_err(|e| refused(e.to_string()))?;
            if !real.is_dir() {
                return Err(refused("not a directory".into()));
            }
            // What the daemon reads from (a rulebase) must be this user's alone.
            if place == Place::Models {
                crate::policy::own_dir(&real).map_err(|e| refused(e.to_string()))?;
            }
            Ok(real)
        };
        Ok(Self {
            models: one(models, Place::Models)?,
            traces: one(traces, Place::Traces)?,
        })
    }

    /// The directory of `place`.
    pub fn dir(&self, place: Place) -> &Path {
        match place {
            Place::Models => &self.models,
            Place::Traces => &self.traces,
        }
    }

    /// The file `given` names in `place`: a bare name, or an absolute path whose
    /// directory is exactly `place`'s. Refused, by name: anything else, a name that starts
    /// with `.`, and an existing entry that is a symbolic link or not a regular file.
    pub fn name(&self, place: Place, given: &Path) -> Result<PathBuf, FileError> {
        let dir = self.dir(place);
        let refuse = |why: &'static str| FileError::Name {
            given: given.to_owned(),
            why,
            place: place.key(),
            dir: dir.to_owned(),
        };
        let mut components = given.components();
        let name = match (components.next_back(), components.as_path()) {
            (Some(Component::Normal(name)), rest) if rest.as_os_str().is_empty() => name,
            (Some(Component::Normal(name)), rest) if given.is_absolute() => {
                // The directory part must be the directory itself, links resolved.
                match rest.canonicalize() {
                    Ok(parent) if parent == dir => name,
                    _ => return Err(refuse("it is outside the directory")),
                }
            }
            _ => return Err(refuse("it is not a file name")),
        };
        let text = name.to_string_lossy();
        if text.starts_with('.') || text.len() > NAME_MAX || text.chars().any(char::is_control) {
            return Err(refuse(
                "a name may not start with '.', hold control characters or pass 255 bytes",
            ));
        }
        let path = dir.join(name);
        match std::fs::symlink_metadata(&path) {
            Ok(m) if m.file_type().is_symlink() => Err(refuse("it is a symbolic link")),
            Ok(m) if !m.is_file() => Err(refuse("it is not a regular file")),
            _ => Ok(path),
        }
    }

    /// The file to read for `given` in `place`: it must exist.
    pub fn to_read(&self, place: Place, given: &Path) -> Result<PathBuf, FileError> {
        let path = self.name(place, given)?;
        if !path.is_file() {
            return Err(FileError::Missing {
                given: given.to_owned(),
                place: place.key(),
                dir: self.dir(place).to_owned(),
            });
        }
        Ok(path)
    }

    /// The file to write for `given` in `place`: new, or tribod's own (owned by this
    /// process's user, with no other hard link).
    pub fn to_write(&self, place: Place, given: &Path) -> Result<PathBuf, FileError> {
        let path = self.name(place, given)?;
        if let Ok(m) = std::fs::symlink_metadata(&path) {
            let me = tribo_rt::realtime::effective_uid();
            if m.uid() != me {
                let owner = m.uid();
                return Err(FileError::NotOwn { path, owner, me });
            }
            if m.nlink() > 1 {
                let links = m.nlink();
                return Err(FileError::HardLinks { path, links });
            }
        }
        Ok(path)
    }
}

/// `O_NOFOLLOW`: the last component is never followed.
const NOFOLLOW: i32 = 0o400_000;

/// Reads `path` (one of [`Dirs::to_read`]) without following a link at its end.
pub fn read(path: &Path) -> std::io::Result<Vec<u8>> {
    let mut file = OpenOptions::new()
        .read(true)
        .custom_flags(NOFOLLOW)
        .open(path)?;
    let mut out = Vec::new();
    std::io::Read::read_to_end(&mut file, &mut out)?;
    Ok(out)
}

/// A new file at `path` (one of [`Dirs::to_write`]), refused when anything exists there.
pub fn create_new(path: &Path) -> std::io::Result<File> {
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .custom_flags(NOFOLLOW)
        .mode(0o640)
        .open(path)
}

/// Writes `bytes` to `path` (one of [`Dirs::to_write`]) whole: a new temporary beside it,
/// synced, renamed over it. A reader sees the old file or the new one, never a part.
pub fn write_whole(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = dir.join(format!(
        ".{name}.{}.{}.tmp",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let written = create_new(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    match written.and_then(|()| std::fs::rename(&tmp, path)) {
        Ok(()) => Ok(()),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// The parameters of a model that name files are the host's: `rulebase` (read) and
/// `save_to` (written). The plugin sees `rulebase` as the absolute path of a file in
/// `[paths] models` that exists; it never sees `save_to`, which the host keeps and writes
/// itself, with the model's state document, when the instance retires (a swap, a
/// rollback, the stop). A pre-flight trial therefore has nothing to write.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelFiles {
    /// The parameters as the plugin gets them.
    pub params: String,
    /// Where the host saves the instance's document when it retires.
    pub save_to: Option<PathBuf>,
}

/// The parameter keys that name files (see [`ModelFiles`]).
pub const READ_PARAMS: [&str; 1] = ["rulebase"];
/// The parameter keys that name files the host writes.
pub const WRITE_PARAMS: [&str; 1] = ["save_to"];

/// The files `params` (resolved by [`ModelFiles::resolve`]) gives the model to read: what
/// a model host may read besides its library.
pub fn read_paths(params: &str) -> Vec<PathBuf> {
    let Ok(table) = params.parse::<toml::Table>() else {
        return Vec::new();
    };
    READ_PARAMS
        .iter()
        .filter_map(|key| table.get(*key)?.as_str().map(PathBuf::from))
        .collect()
}

impl ModelFiles {
    /// Resolves the file parameters of `params` (TOML) against `dirs`.
    pub fn resolve(params: &str, dirs: &Dirs) -> Result<Self, FileError> {
        let mut table: toml::Table = params
            .parse()
            .map_err(|e: toml::de::Error| FileError::Params(e.to_string()))?;
        let parameter = |key| {
            move |e| FileError::Parameter {
                key,
                source: Box::new(e),
            }
        };
        let mut save_to = None;
        for key in WRITE_PARAMS {
            if let Some(value) = table.remove(key) {
                let given = file_value(key, &value)?;
                save_to = Some(
                    dirs.to_write(Place::Models, &given)
                        .map_err(parameter(key))?,
                );
            }
        }
        let mut changed = save_to.is_some();
        for key in READ_PARAMS {
            if let Some(value) = table.get_mut(key) {
                let given = file_value(key, value)?;
                let path = dirs
                    .to_read(Place::Models, &given)
                    .map_err(parameter(key))?;
                *value = toml::Value::String(path.display().to_string());
                changed = true;
            }
        }
        Ok(Self {
            // Unchanged text stays as given, byte for byte.
            params: if changed {
                toml::to_string(&table).map_err(|e| FileError::Params(e.to_string()))?
            } else {
                params.to_owned()
            },
            save_to,
        })
    }
}

fn file_value(key: &'static str, value: &toml::Value) -> Result<PathBuf, FileError> {
    value
        .as_str()
        .map(PathBuf::from)
        .ok_or_else(|| FileError::NotAName {
            key,
            value: value.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dirs(root: &Path) -> Dirs {
        Dirs::open(&root.join("models"), &root.join("traces")).unwrap()
    }

    #[test]
    fn names_stay_inside_their_directory() {
        let root = tempfile::tempdir().unwrap();
        let d = dirs(root.path());
        let models = d.models.clone();
        assert_eq!(
            d.name(Place::Models, Path::new("a.toml")).unwrap(),
            models.join("a.toml")
        );
        assert_eq!(
            d.name(Place::Models, &models.join("a.toml")).unwrap(),
            models.join("a.toml")
        );
        for bad in [
            "../a.toml",
            "sub/a.toml",
            "/etc/passwd",
            ".hidden",
            "",
            "..",
            "/",
        ] {
            let e = d.name(Place::Models, Path::new(bad)).unwrap_err();
            assert!(
                matches!(
                    e,
                    FileError::Name {
                        place: "[paths] models",
                        ..
                    }
                ),
                "{bad}: {e}"
            );
            assert!(e.to_string().contains("[paths] models"), "{bad}: {e}");
        }
        let e = d.name(Place::Traces, &models.join("a.toml")).unwrap_err();
        assert!(
            matches!(
                e,
                FileError::Name {
                    why: "it is outside the directory",
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn links_and_foreign_files_are_refused() {
        let root = tempfile::tempdir().unwrap();
        let d = dirs(root.path());
        std::os::unix::fs::symlink(root.path().join("elsewhere"), d.models.join("link")).unwrap();
        let e = d.to_write(Place::Models, Path::new("link")).unwrap_err();
        assert!(
            matches!(
                e,
                FileError::Name {
                    why: "it is a symbolic link",
                    ..
                }
            ),
            "{e}"
        );
        std::fs::write(root.path().join("outside"), "x").unwrap();
        std::fs::hard_link(root.path().join("outside"), d.models.join("hard")).unwrap();
        let e = d.to_write(Place::Models, Path::new("hard")).unwrap_err();
        assert!(matches!(e, FileError::HardLinks { links: 2, .. }), "{e}");
        let e = d.to_read(Place::Models, Path::new("absent")).unwrap_err();
        assert!(matches!(e, FileError::Missing { .. }), "{e}");
    }

    #[test]
    fn a_whole_write_replaces_and_leaves_no_temporary() {
        let root = tempfile::tempdir().unwrap();
        let d = dirs(root.path());
        let path = d.to_write(Place::Models, Path::new("doc.toml")).unwrap();
        write_whole(&path, b"one").unwrap();
        write_whole(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(&d.models).unwrap().count(), 1);
        assert!(
            create_new(&path).is_err(),
            "a recording never replaces a file"
        );
    }

    #[test]
    fn file_parameters_are_resolved_or_kept_by_the_host() {
        let root = tempfile::tempdir().unwrap();
        let d = dirs(root.path());
        std::fs::write(d.models.join("mined.toml"), "x").unwrap();
        let files = ModelFiles::resolve(
            "rules = 7\nrulebase = \"mined.toml\"\nsave_to = \"out.toml\"\n",
            &d,
        )
        .unwrap();
        let table: toml::Table = files.params.parse().unwrap();
        assert_eq!(
            table["rulebase"].as_str().unwrap(),
            d.models.join("mined.toml").display().to_string()
        );
        assert!(
            !table.contains_key("save_to"),
            "the plugin never sees save_to"
        );
        assert_eq!(files.save_to, Some(d.models.join("out.toml")));
        let e = ModelFiles::resolve("save_to = \"/var/lib/tribod/pwned.txt\"", &d).unwrap_err();
        assert!(
            matches!(&e, FileError::Parameter { key: "save_to", source }
                if matches!(**source, FileError::Name { .. })),
            "{e}"
        );
        assert!(
            e.to_string()
                .starts_with("parameter save_to: /var/lib/tribod/pwned.txt"),
            "{e}"
        );
        let e = ModelFiles::resolve("rulebase = 3", &d).unwrap_err();
        assert!(
            matches!(
                e,
                FileError::NotAName {
                    key: "rulebase",
                    ..
                }
            ),
            "{e}"
        );
        let plain = "rules = 7 # as given\n";
        assert_eq!(ModelFiles::resolve(plain, &d).unwrap().params, plain);
    }
}
