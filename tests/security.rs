//! What `tribod` refuses for safety, through the real binary: plugins from outside the
//! plugin directories, replaceable by others, owned by a stranger, or not matching their
//! pinned SHA-256; a config file others may write; and shared memory that only the
//! service user can reach.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;
use std::time::Duration;

use tribo_tests::*;

fn chmod(path: &Path, mode: u32) {
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
}

/// A plugin directory of this test's own holding a copy of the Stribeck plugin.
fn plugin_dir(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let plugins = dir.join("plugins");
    std::fs::create_dir(&plugins).unwrap();
    chmod(dir, 0o755);
    chmod(&plugins, 0o755);
    let so = plugins.join("libtribo_plugin_stribeck.so");
    std::fs::copy(plugin("stribeck"), &so).unwrap();
    chmod(&so, 0o755);
    (plugins, so)
}

fn check(dir: &Path, body: Toml) -> Finished {
    let cfg = write(
        dir,
        "daemon.toml",
        &daemon_config(&unique_instance("sec"), body),
    );
    chmod(Path::new(&cfg), 0o644);
    run(dir, "tribod", &tribod(), &["--check", &cfg])
}

fn model(so: &Path, plugins: &Path) -> Toml {
    Toml::new()
        .set("friction_model.plugin", so)
        .set("security.plugin_dirs", [plugins])
}

#[test]
fn a_plugin_from_a_plugin_directory_is_loaded() {
    let dir = TempDir::new().unwrap();
    let (plugins, so) = plugin_dir(dir.path());
    let out = check(dir.path(), model(&so, &plugins));
    assert!(out.status.success(), "{}", out.stderr);
}

#[test]
fn plugins_outside_the_plugin_directories_are_refused() {
    let dir = TempDir::new().unwrap();
    let (plugins, _) = plugin_dir(dir.path());
    let elsewhere = dir.path().join("libtribo_plugin_stribeck.so");
    std::fs::copy(plugin("stribeck"), &elsewhere).unwrap();
    let out = check(dir.path(), model(&elsewhere, &plugins));
    out.refused(ExitCode::Plugin, "is not in a plugin directory");
    // A symbolic link from inside to outside is judged by where it leads.
    let link = plugins.join("liblink.so");
    std::os::unix::fs::symlink(&elsewhere, &link).unwrap();
    let out = check(dir.path(), model(&link, &plugins));
    out.refused(ExitCode::Plugin, "is not in a plugin directory");
}

#[test]
fn plugins_that_others_could_replace_are_refused() {
    let dir = TempDir::new().unwrap();
    let (plugins, so) = plugin_dir(dir.path());
    chmod(&so, 0o777);
    let out = check(dir.path(), model(&so, &plugins));
    out.ended(ExitCode::Plugin);
    assert!(
        out.stderr.contains("the file") && out.stderr.contains("writable by others"),
        "{}",
        out.stderr
    );
    chmod(&so, 0o775);
    let out = check(dir.path(), model(&so, &plugins));
    assert!(
        out.stderr.contains("writable by its group"),
        "{}",
        out.stderr
    );
    chmod(&so, 0o755);
    chmod(&plugins, 0o777);
    let out = check(dir.path(), model(&so, &plugins));
    out.refused(ExitCode::Plugin, "the directory");
    chmod(&plugins, 0o755);
    // Owned by another user (only root can give a file away).
    if std::fs::metadata(&so).unwrap().uid() == 0 {
        assert!(
            std::process::Command::new("chown")
                .args(["65534", so.to_str().unwrap()])
                .status()
                .unwrap()
                .success()
        );
        let out = check(dir.path(), model(&so, &plugins));
        out.refused(ExitCode::Plugin, "owned by uid 65534");
    } else {
        eprintln!("not root: the owner check is left to the unit test");
    }
}

#[test]
fn a_pinned_sha256_must_match() {
    let dir = TempDir::new().unwrap();
    let (plugins, so) = plugin_dir(dir.path());
    let hash = std::process::Command::new("sha256sum")
        .arg(&so)
        .output()
        .unwrap();
    let hash = String::from_utf8(hash.stdout).unwrap()[..64].to_owned();
    let out = check(
        dir.path(),
        model(&so, &plugins).set("friction_model.sha256", &hash),
    );
    assert!(out.status.success(), "{}", out.stderr);
    // The same hash with its last digit changed.
    let last = if hash.ends_with('0') { '1' } else { '0' };
    let wrong = format!("{}{last}", &hash[..63]);
    let out = check(
        dir.path(),
        model(&so, &plugins).set("friction_model.sha256", &wrong),
    );
    out.refused(ExitCode::Plugin, "is not the pinned");
    let out = check(
        dir.path(),
        model(&so, &plugins).set("friction_model.sha256", "abc"),
    );
    out.refused(
        ExitCode::Usage,
        "friction_model.sha256: must be 64 hex digits",
    );
}

#[test]
fn a_config_file_others_may_write_is_refused() {
    let dir = TempDir::new().unwrap();
    let body = Toml::new().set("loop.mode", "realtime");
    let cfg = write(dir.path(), "daemon.toml", &body.text());
    chmod(Path::new(&cfg), 0o666);
    for program in [tribod(), tribo_plant()] {
        let out = run(dir.path(), "p", &program, &["--check", &cfg]);
        out.refused(ExitCode::Usage, "writable by others (mode 0666)");
    }
}

#[test]
fn shared_memory_and_the_control_service_are_the_service_users_alone() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("sec-shm");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("loop.startup_timeout_ms", 60000),
        ),
    );
    let daemon = Proc::spawn(dir.path(), "daemon", &tribod(), &[&cfg]);
    Client::wait_for(&instance);
    let hashes = tribo_rt::cleanup::service_hashes(&instance).unwrap();
    let mut seen = 0;
    for dir in ["/dev/shm", "/tmp/iceoryx2/services"] {
        for entry in std::fs::read_dir(dir).unwrap().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if hashes.iter().any(|(_, h)| name.contains(h.as_str())) {
                seen += 1;
                let mode = entry.metadata().unwrap().mode() & 0o777;
                assert_eq!(mode & 0o077, 0, "{dir}/{name} has mode {mode:04o}");
            }
        }
    }
    assert!(seen >= 5, "only {seen} files of the instance found");
    daemon.signal("TERM");
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}

/// A command names files, never places: `save_to`, `record start` and `model save` write
/// only inside `[paths]`, through no link and over no file of another's, and a pre-flight
/// trial writes nothing at all (the host keeps `save_to`; Landlock refuses the rest).
#[test]
fn commands_write_only_inside_the_configured_directories_and_a_trial_writes_nothing() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("sec-files");
    let models = dir.path().join("models");
    let traces = dir.path().join("traces");
    let paths = Toml::new()
        .set("paths.models", &models)
        .set("paths.traces", &traces)
        .calm();
    let (_plant, daemon) = lockstep_pair(dir.path(), &instance, paths, 100);
    let nf = so("neuro_fuzzy");
    let swap_with = |name: &str, library: &str, params: &str| {
        let file = write(dir.path(), name, params);
        ctl(dir.path(), &instance, &["swap", library, "--params", &file])
    };
    let refused = |out: &Finished, needles: &[&str]| {
        out.ended(ExitCode::Refused);
        for needle in needles {
            assert!(out.stderr.contains(needle), "{needle:?}: {}", out.stderr);
        }
    };
    let outside = dir.path().join("pwned.txt");
    let out = swap_with(
        "evil.toml",
        &nf,
        &format!("save_to = {:?}", outside.display().to_string()),
    );
    refused(
        &out,
        &[
            "parameter save_to",
            "outside the directory",
            "[paths] models",
        ],
    );
    let out = swap_with("up.toml", &nf, "save_to = \"../pwned.txt\"");
    refused(&out, &["parameter save_to", "not a file name"]);
    let target = dir.path().join("target.txt");
    std::os::unix::fs::symlink(&target, models.join("link.toml")).unwrap();
    let out = swap_with("link.toml", &nf, "save_to = \"link.toml\"");
    refused(&out, &["parameter save_to", "symbolic link"]);
    let out = swap_with("read.toml", &nf, &format!("rulebase = {:?}", "/etc/passwd"));
    refused(&out, &["parameter rulebase", "outside the directory"]);
    // A library that writes during its trial is refused, by what it tried.
    let written = dir.path().join("written.txt");
    let out = swap_with(
        "writes.toml",
        &so("test_misbehave"),
        &format!("write_on_create = {:?}", written.display().to_string()),
    );
    refused(&out, &["written.txt", "Permission denied"]);
    assert!(!outside.exists() && !target.exists() && !written.exists());

    // A legitimate save_to: the trial leaves it alone, the retirement writes it.
    let out = swap_with("learn.toml", &nf, "save_to = \"learnt.toml\"");
    assert!(out.status.success(), "{}", out.stderr);
    assert!(
        !models.join("learnt.toml").exists(),
        "the swap's trial wrote the save_to file"
    );
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 500);
    // Replaced, it stays the rollback target; replaced again, it retires.
    for next in ["stribeck", "coulomb"] {
        let out = ctl(dir.path(), &instance, &["swap", &so(next)]);
        assert!(out.status.success(), "{}", out.stderr);
    }
    eventually(
        "the retired model's state saved",
        Duration::from_secs(60),
        || models.join("learnt.toml").exists(),
    );
    let saved = std::fs::read_to_string(models.join("learnt.toml")).unwrap();
    assert!(saved.contains("tribo-rulebase/1"), "{saved}");

    // Recordings and saves: names inside their directory, nothing else.
    for (args, needle) in [
        (vec!["record", "start", "../escape.csv"], "not a file name"),
        (
            vec!["record", "start", "/etc/escape.csv"],
            "outside the directory",
        ),
        (
            vec!["model", "save", "/tmp/escape.toml"],
            "outside the directory",
        ),
        (vec!["model", "save", ".hidden"], "may not start with '.'"),
    ] {
        let out = ctl(dir.path(), &instance, &args);
        refused(&out, &[needle]);
    }
    let out = ctl(dir.path(), &instance, &["record", "start", "run.csv"]);
    assert!(out.status.success(), "{}", out.stderr);
    assert!(traces.join("run.csv").exists());
    let out = ctl(dir.path(), &instance, &["record", "stop"]);
    assert!(out.status.success(), "{}", out.stderr);
    let again = ctl(dir.path(), &instance, &["record", "start", "run.csv"]);
    refused(&again, &["run.csv"]);
    stop(daemon);
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".txt"))
        .collect();
    assert!(left.is_empty(), "files written outside [paths]: {left:?}");
}

/// `tribod --check` on `body`, outside systemd: no `STATE_DIRECTORY`, no runtime
/// directory, the user's state home `state_home`.
fn check_as_a_user(dir: &Path, state_home: &Path, body: Toml) -> Finished {
    let cfg = write(
        dir,
        "user.toml",
        &daemon_config(&unique_instance("sec-user"), body),
    );
    chmod(Path::new(&cfg), 0o644);
    let out = std::process::Command::new(tribod())
        .args(["--check", &cfg])
        .env_remove("STATE_DIRECTORY")
        .env_remove("RUNTIME_DIRECTORY")
        .env_remove("XDG_RUNTIME_DIR")
        .env("XDG_STATE_HOME", state_home)
        .output()
        .unwrap();
    Finished {
        status: out.status,
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        command: format!("tribod --check {cfg}"),
    }
}

#[test]
fn outside_systemd_the_directories_are_the_users_own_and_shared_ones_are_refused() {
    let dir = TempDir::new().unwrap();
    let home = dir.path().join("state");
    // The defaults: the user's state home, made private; the stage and models in it.
    check_as_a_user(dir.path(), &home, Toml::new()).succeeded();
    // (the state and stage directories for the user alone, models and traces for the
    // user and the group's readers, as `[paths]` makes them)
    for (made, closed) in [
        ("tribod", 0o077),
        ("tribod/stage", 0o077),
        ("tribod/models", 0o027),
    ] {
        let meta = std::fs::metadata(home.join(made)).unwrap();
        assert!(meta.is_dir(), "{made}");
        assert_eq!(meta.mode() & closed, 0, "{made}: {:o}", meta.mode());
    }
    // A directory others may write, or another user's, is refused by its key.
    let shared = dir.path().join("shared");
    std::fs::create_dir(&shared).unwrap();
    chmod(&shared, 0o1777);
    let stranger = dir.path().join("stranger");
    std::fs::create_dir(&stranger).unwrap();
    std::os::unix::fs::chown(&stranger, Some(65534), Some(65534)).unwrap();
    for (key, dir_of, needle) in [
        ("faults.state_dir", &shared, "mode 1777"),
        ("swap.stage_dir", &shared, "mode 1777"),
        ("faults.state_dir", &stranger, "owned by uid 65534"),
    ] {
        let out = check_as_a_user(dir.path(), &home, Toml::new().set(key, dir_of));
        out.refused(ExitCode::Usage, key).says(needle);
    }
    let out = check_as_a_user(dir.path(), &home, Toml::new().set("paths.models", &shared));
    assert!(!out.status.success(), "{}", out.stderr);
    assert!(
        out.stderr.contains("[paths] models") && out.stderr.contains("mode 1777"),
        "{}",
        out.stderr
    );
}

/// The bridge's secrets as systemd hands them over (`LoadCredential=`, read from
/// `$CREDENTIALS_DIRECTORY`): taken there, and refused by key, saying why, where the
/// process was given none, where a name is no credential's, and where a secret is named
/// twice.
#[test]
fn the_bridge_takes_its_secrets_as_credentials_and_says_when_it_was_given_none() {
    let dir = TempDir::new().unwrap();
    let credentials = dir.path().join("credentials");
    std::fs::create_dir(&credentials).unwrap();
    secret_file(
        &credentials,
        "zenoh-users",
        "rig1:rig-secret\nalice:alice-secret\n",
    );
    secret_file(&credentials, "zenoh-password", "rig-secret\n");
    let roles = write(
        dir.path(),
        "zenoh-roles.toml",
        "viewer = [\"alice\"]\nbridge = [\"rig1\"]\n",
    );
    let config = |auth: Toml| {
        let body = Toml::new()
            .set("bridge.rig", "rig1")
            .set("bridge.instances", ["rig1"])
            .set("zenoh.auth.roles_file", &roles)
            .set("zenoh.auth.user", "rig1")
            .set("metrics.listen", "")
            .set("foxglove.listen", "")
            .with(auth);
        write(dir.path(), "bridge.toml", &body.text());
    };
    let check = |given: Option<&Path>| {
        let mut env = vec![];
        if let Some(d) = given {
            env.push(("CREDENTIALS_DIRECTORY", d.to_str().unwrap()));
        }
        Proc::spawn_env(
            dir.path(),
            "check",
            &bin_dir().join("tribo-bridge"),
            &["bridge.toml", "--check"],
            &env,
        )
        .wait(Duration::from_secs(60))
    };
    let both = Toml::new()
        .set("zenoh.auth.users_credential", "zenoh-users")
        .set("zenoh.auth.password_credential", "zenoh-password");
    config(both.clone());
    check(Some(&credentials)).succeeded();
    let out = check(None);
    out.ended(ExitCode::Usage);
    for key in [
        "zenoh.auth.users_credential",
        "zenoh.auth.password_credential",
    ] {
        let line = out
            .stderr
            .lines()
            .find(|l| l.contains(key))
            .unwrap_or_else(|| panic!("{key}: {}", out.stderr));
        assert!(line.contains("CREDENTIALS_DIRECTORY is not set"), "{line}");
    }

    // A credential that is not there, a name that is no credential's, a secret named twice.
    for (auth, key, needle) in [
        (
            both.clone()
                .set("zenoh.auth.users_credential", "zenoh-others"),
            "zenoh.auth.users_credential",
            "zenoh-others",
        ),
        (
            both.clone()
                .set("zenoh.auth.password_credential", "../zenoh-password"),
            "zenoh.auth.password_credential",
            "is not a credential's name",
        ),
        (
            both.clone()
                .set("zenoh.auth.users_file", credentials.join("zenoh-users")),
            "zenoh.auth.users_credential",
            "twice",
        ),
    ] {
        config(auth);
        let out = check(Some(&credentials));
        out.ended(ExitCode::Usage);
        let line = out
            .stderr
            .lines()
            .find(|l| l.contains(key))
            .unwrap_or_else(|| panic!("{key}: {}", out.stderr));
        assert!(line.contains(needle), "{line}");
    }
}
