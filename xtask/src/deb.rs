//! `cargo xtask deb`: tribo as a Debian package, `tribo_<version>_<arch>.deb`, with its
//! debug symbols beside it in `tribo-dbgsym_<version>_<arch>.deb`.
//!
//! Built with `dpkg-deb` (from dpkg, on every Debian and Ubuntu machine) over a tree laid
//! out here, rather than with `cargo-deb`: a fresh CI machine would compile cargo-deb on
//! every run, and the maintainer scripts, the debug-symbol split and the man pages are
//! ours to write either way. `dpkg-shlibdeps` computes the shared-library dependencies
//! and `lintian` checks the result (`tests/deployment.rs`).
//!
//! The layout follows Debian's policy: everything under `/usr`, the configs as conffiles
//! under `/etc/tribo`, the units under `/usr/lib/systemd/system`. `docs/operations.md`
//! describes what the maintainer scripts (`configs/debian/`) do.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

use crate::{cargo, root, status};

/// The binaries: each with its manual page's section.
const BINARIES: [(&str, &str); 6] = [
    ("tribod", "8"),
    ("tribo-bridge", "8"),
    ("tribo-plant", "1"),
    ("triboctl", "1"),
    ("tribo-measure", "1"),
    ("tribo-mine", "1"),
];

/// The friction models shipped, as built.
const PLUGINS: [&str; 3] = [
    "libtribo_plugin_coulomb.so",
    "libtribo_plugin_stribeck.so",
    "libtribo_plugin_neuro_fuzzy.so",
];

/// The rig's configs, installed as conffiles: dpkg keeps an engineer's edits at upgrade.
const CONFFILES: [&str; 4] = [
    "tribod.toml",
    "tribo-plant.toml",
    "tribo-bridge.toml",
    "zenoh-roles.toml",
];

const UNITS: [&str; 3] = [
    "tribod.service",
    "tribo-plant.service",
    "tribo-bridge.service",
];

/// The other files from the checkout, and where the package installs each.
const FILES: [(&str, &str); 4] = [
    (
        "configs/systemd/tribo-tmpfiles.conf",
        "usr/lib/tmpfiles.d/tribo.conf",
    ),
    (
        "configs/systemd/tribo-sysusers.conf",
        "usr/lib/sysusers.d/tribo.conf",
    ),
    (
        "configs/foxglove/tribo-rig1.json",
        "usr/share/tribo/foxglove/tribo-rig1.json",
    ),
    (
        "plugins/api/include/tribo_plugin.h",
        "usr/include/tribo_plugin.h",
    ),
];

/// The maintainer named in the control files and the changelog: Debian's
/// `DEBFULLNAME` and `DEBEMAIL` when set.
fn maintainer() -> String {
    let name = std::env::var("DEBFULLNAME").unwrap_or_else(|_| "tribo developers".to_owned());
    let email = std::env::var("DEBEMAIL").unwrap_or_else(|_| "tribo@example.org".to_owned());
    format!("{name} <{email}>")
}

/// What `cargo xtask deb` was asked for.
#[derive(Debug)]
pub struct Args {
    /// The package's version (default: the workspace's).
    pub version: String,
    /// The built binaries and plugins (default: a release build, `target/release`).
    pub bin_dir: Option<PathBuf>,
    /// Where the packages go.
    pub out: PathBuf,
}

impl Args {
    /// `[--version V] [--bin-dir DIR] [--out DIR]`.
    pub fn parse(args: &[String]) -> Result<Self> {
        let mut parsed = Self {
            version: env!("CARGO_PKG_VERSION").to_owned(),
            bin_dir: None,
            out: root().join("target/debian"),
        };
        let mut args = args.iter();
        while let Some(flag) = args.next() {
            let mut value = || {
                args.next()
                    .with_context(|| format!("xtask deb: {flag} needs a value"))
            };
            match flag.as_str() {
                "--version" => parsed.version = value()?.clone(),
                "--bin-dir" => parsed.bin_dir = Some(PathBuf::from(value()?)),
                "--out" => parsed.out = PathBuf::from(value()?),
                other => bail!(
                    "xtask deb: unknown argument {other:?} (expected --version, --bin-dir, --out)"
                ),
            }
        }
        if !parsed
            .version
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_digit())
            || !parsed
                .version
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || ".+~".contains(c))
        {
            bail!(
                "xtask deb: --version {:?}: a native package's version is digits first, then letters, digits and . + ~",
                parsed.version
            );
        }
        Ok(parsed)
    }
}

/// `cargo xtask deb`: builds the release binaries unless given a directory of them, then
/// the two packages; prints their paths.
pub fn run(args: &[String]) -> Result<()> {
    let args = Args::parse(args)?;
    let bin_dir = match &args.bin_dir {
        Some(dir) => dir.clone(),
        None => {
            println!("building the workspace (release)...");
            let mut build = cargo();
            build.args(["build", "--release", "--workspace", "--quiet"]);
            status(build)?;
            root().join("target/release")
        }
    };
    for deb in build(&bin_dir, &args.version, &args.out)? {
        println!("{}", deb.display());
    }
    Ok(())
}

/// Lays out and builds the package and its `-dbgsym` companion from `bin_dir`'s binaries
/// and plugins, into `out`; returns both paths.
pub fn build(bin_dir: &Path, version: &str, out: &Path) -> Result<[PathBuf; 2]> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let out = &out.canonicalize()?;
    let arch = output(Command::new("dpkg").arg("--print-architecture"))?;
    let arch = arch.trim();
    let stage = out.join(format!("stage-{version}"));
    let _ = std::fs::remove_dir_all(&stage);
    let main = stage.join("tribo");
    let dbg = stage.join("tribo-dbgsym");
    let mut build_ids = Vec::new();

    for (name, section) in BINARIES {
        let built = bin_dir.join(name);
        let installed = main.join("usr/bin").join(name);
        build_ids.push(split_debug(&built, &installed, &dbg, false)?);
        generated_docs(&built, name, section, &main)?;
    }
    for plugin in PLUGINS {
        let installed = main.join("usr/lib/tribo/plugins").join(plugin);
        build_ids.push(split_debug(&bin_dir.join(plugin), &installed, &dbg, true)?);
    }
    lay_out_files(&main, version)?;
    write_changelog(&main.join("usr/share/doc/tribo"), version)?;

    let depends = shlib_depends(&main, &stage)?;
    control_files(&main, version, arch, &depends)?;
    let deb = out.join(format!("tribo_{version}_{arch}.deb"));
    dpkg_deb(&main, &deb)?;

    std::fs::create_dir_all(dbg.join("usr/share/doc"))?;
    std::os::unix::fs::symlink("tribo", dbg.join("usr/share/doc/tribo-dbgsym"))?;
    build_ids.retain(|id| !id.is_empty());
    dbgsym_control(&dbg, version, arch, &build_ids)?;
    let dbgsym = out.join(format!("tribo-dbgsym_{version}_{arch}.deb"));
    dpkg_deb(&dbg, &dbgsym)?;
    let _ = std::fs::remove_dir_all(&stage);
    Ok([deb, dbgsym])
}

/// Installs `built` at `installed` without its debug information, which goes into the
/// `-dbgsym` tree under `/usr/lib/debug/.build-id/`, as `dh_strip` puts it: a crash
/// record's addresses are symbolised from there (`gdb`, `addr2line -e`). A file built
/// without debug information (the release plugins) has nothing to split. Returns the
/// build ID of what was split ("" when nothing was).
fn split_debug(built: &Path, installed: &Path, dbg: &Path, library: bool) -> Result<String> {
    if !built.is_file() {
        bail!(
            "{} is not built (cargo build --workspace, or --release)",
            built.display()
        );
    }
    std::fs::create_dir_all(installed.parent().expect("a file in a directory"))?;
    let id = build_id(built)?;
    let mode = if library { "0644" } else { "0755" };
    let mut copy = Command::new("install");
    copy.args(["-m", mode]).arg(built).arg(installed);
    status(copy)?;
    let split = id.len() > 2 && has_debug_info(built)?;
    if split {
        let debug = dbg
            .join("usr/lib/debug/.build-id")
            .join(&id[..2])
            .join(format!("{}.debug", &id[2..]));
        std::fs::create_dir_all(debug.parent().expect("a file in a directory"))?;
        let mut keep = Command::new("objcopy");
        keep.args(["--only-keep-debug", "--compress-debug-sections"])
            .arg(built)
            .arg(&debug);
        status(keep)?;
        let mut mode = Command::new("chmod");
        mode.arg("0644").arg(&debug);
        status(mode)?;
    }
    let mut strip = Command::new("strip");
    strip.args(["--remove-section=.comment", "--remove-section=.note"]);
    if library {
        strip.arg("--strip-unneeded");
    }
    strip.arg(installed);
    status(strip)?;
    Ok(if split { id } else { String::new() })
}

/// Whether the ELF file has DWARF sections.
fn has_debug_info(file: &Path) -> Result<bool> {
    let sections = output(Command::new("readelf").args(["-S", "-W"]).arg(file))?;
    Ok(sections.contains(".debug_info") || sections.contains(".debug_line"))
}

/// The ELF file's GNU build ID, in hex ("" when it has none).
fn build_id(file: &Path) -> Result<String> {
    let notes = output(Command::new("readelf").arg("-n").arg(file))?;
    Ok(notes
        .lines()
        .find_map(|l| l.trim().strip_prefix("Build ID: "))
        .unwrap_or_default()
        .trim()
        .to_owned())
}

/// `name`'s manual page (section `section`, gzipped) and its bash, zsh and fish
/// completions, written by the binary itself (`tribo-cli-docs`).
fn generated_docs(built: &Path, name: &str, section: &str, main: &Path) -> Result<()> {
    let generate = |kind: &str| -> Result<Vec<u8>> {
        let out = Command::new(built)
            .env("TRIBO_GENERATE", kind)
            .output()
            .with_context(|| format!("cannot run {}", built.display()))?;
        if !out.status.success() || out.stdout.is_empty() {
            bail!(
                "TRIBO_GENERATE={kind} {}: {}\n{}",
                built.display(),
                out.status,
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Ok(out.stdout)
    };
    let man = main.join(format!("usr/share/man/man{section}/{name}.{section}"));
    write(&man, &generate("man")?)?;
    gzip(&man)?;
    for (kind, path) in [
        (
            "bash",
            format!("usr/share/bash-completion/completions/{name}"),
        ),
        ("zsh", format!("usr/share/zsh/vendor-completions/_{name}")),
        (
            "fish",
            format!("usr/share/fish/vendor_completions.d/{name}.fish"),
        ),
    ] {
        write(&main.join(path), &generate(kind)?)?;
    }
    Ok(())
}

/// Everything else the package holds, from the checkout.
fn lay_out_files(main: &Path, version: &str) -> Result<()> {
    let repo = root();
    let configs = repo.join("configs");
    for file in CONFFILES {
        copy(
            &configs.join("rig").join(file),
            &main.join("etc/tribo").join(file),
        )?;
    }
    for unit in UNITS {
        copy(
            &configs.join("systemd").join(unit),
            &main.join("usr/lib/systemd/system").join(unit),
        )?;
    }
    for (from, to) in FILES {
        copy(&repo.join(from), &main.join(to))?;
    }
    let pc = std::fs::read_to_string(configs.join("debian/tribo-plugin.pc.in"))?
        .replace("@VERSION@", version);
    write(
        &main.join("usr/share/pkgconfig/tribo-plugin.pc"),
        pc.as_bytes(),
    )?;
    // The version a running tribod compares with its own (`status`: installed_version).
    write(
        &main.join("usr/lib/tribo/version"),
        format!("{version}\n").as_bytes(),
    )?;
    let doc = main.join("usr/share/doc/tribo");
    copy(&configs.join("debian/copyright"), &doc.join("copyright"))?;
    copy(&repo.join("README.md"), &doc.join("README.md"))?;
    for entry in std::fs::read_dir(repo.join("docs"))? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "md") {
            copy(&path, &doc.join(path.file_name().expect("a file")))?;
        }
    }
    Ok(())
}

/// A native package's changelog, `/usr/share/doc/tribo/changelog.gz`: one entry, this
/// version, dated by the commit it was built from.
fn write_changelog(doc: &Path, version: &str) -> Result<()> {
    let date = output(
        Command::new("git")
            .current_dir(root())
            .args(["log", "-1", "--format=%aD"]),
    )
    .map(|d| d.trim().to_owned())
    .ok()
    .filter(|d| !d.is_empty())
    .map_or_else(|| output(Command::new("date").arg("-R")), Ok)?;
    let commit =
        output(
            Command::new("git")
                .current_dir(root())
                .args(["rev-parse", "--short=12", "HEAD"]),
        )
        .unwrap_or_default();
    let text = format!(
        "tribo ({version}) unstable; urgency=medium\n\n  * tribo {version}, built from commit {}.\n\n -- {}  {}\n",
        commit.trim(),
        maintainer(),
        date.trim()
    );
    let path = doc.join("changelog");
    write(&path, text.as_bytes())?;
    gzip(&path)
}

/// `Depends:` of the binaries and plugins, from the shared libraries they link
/// (`dpkg-shlibdeps`, which asks the packages that provide them), and systemd, whose
/// `systemd-sysusers` and `systemd-tmpfiles` the maintainer scripts run
/// (`deb-systemd-invoke` is essential's).
fn shlib_depends(main: &Path, stage: &Path) -> Result<String> {
    let work = stage.join("shlibdeps");
    write(
        &work.join("debian/control"),
        b"Source: tribo\n\nPackage: tribo\nArchitecture: any\n",
    )?;
    let mut cmd = Command::new("dpkg-shlibdeps");
    cmd.current_dir(&work).arg("-O");
    for (name, _) in BINARIES {
        cmd.arg(format!("-e{}", main.join("usr/bin").join(name).display()));
    }
    for plugin in PLUGINS {
        cmd.arg(format!(
            "-e{}",
            main.join("usr/lib/tribo/plugins").join(plugin).display()
        ));
    }
    let found = output(&mut cmd)?;
    let shlibs = found
        .lines()
        .find_map(|l| l.strip_prefix("shlibs:Depends="))
        .with_context(|| format!("dpkg-shlibdeps said no shlibs:Depends: {found}"))?;
    Ok(format!("{shlibs}, systemd"))
}

/// `DEBIAN/`: control, conffiles, the maintainer scripts and md5sums.
fn control_files(main: &Path, version: &str, arch: &str, depends: &str) -> Result<()> {
    let size = installed_size_kib(main)?;
    let maintainer = maintainer();
    let control = format!(
        "Package: tribo
Version: {version}
Architecture: {arch}
Maintainer: {maintainer}
Installed-Size: {size}
Depends: {depends}
Section: science
Priority: optional
Description: real-time friction-compensation control service
 tribod holds a block on a moving belt with PD control plus a friction
 compensation term whose friction model is a plugin (Coulomb, Stribeck or an
 adaptive neuro-fuzzy model), exchanging samples with the plant over iceoryx2
 shared memory at a fixed rate. The package holds the daemon, the plant
 simulator, the zenoh bridge, triboctl, the measurement run and the rule
 miner, the three plugins, the C header for plugin authors, the systemd units
 and the rig's configs. Nothing starts at install: enable the units.
"
    );
    let debian = main.join("DEBIAN");
    write(&debian.join("control"), control.as_bytes())?;
    let conffiles: String = CONFFILES
        .iter()
        .map(|f| format!("/etc/tribo/{f}\n"))
        .collect();
    write(&debian.join("conffiles"), conffiles.as_bytes())?;
    for script in ["postinst", "prerm", "postrm"] {
        let mut install = Command::new("install");
        install
            .args(["-m", "0755"])
            .arg(root().join("configs/debian").join(script))
            .arg(debian.join(script));
        status(install)?;
    }
    md5sums(main)
}

/// `DEBIAN/control` of the debug symbols' package.
fn dbgsym_control(dbg: &Path, version: &str, arch: &str, build_ids: &[String]) -> Result<()> {
    let size = installed_size_kib(dbg)?;
    let maintainer = maintainer();
    let control = format!(
        "Package: tribo-dbgsym
Source: tribo
Version: {version}
Architecture: {arch}
Maintainer: {maintainer}
Installed-Size: {size}
Depends: tribo (= {version})
Section: debug
Priority: optional
Auto-Built-Package: debug-symbols
Description: debug symbols for tribo
Build-Ids: {}
",
        build_ids.join(" ")
    );
    write(&dbg.join("DEBIAN/control"), control.as_bytes())?;
    md5sums(dbg)
}

fn installed_size_kib(tree: &Path) -> Result<u64> {
    let du = output(
        Command::new("du")
            .args(["-sk", "--apparent-size", "--exclude=DEBIAN"])
            .arg(tree),
    )?;
    du.split_whitespace()
        .next()
        .and_then(|n| n.parse().ok())
        .with_context(|| format!("du said {du:?}"))
}

/// `DEBIAN/md5sums`: every file but the conffiles, which dpkg sums itself.
fn md5sums(tree: &Path) -> Result<()> {
    let list = output(Command::new("sh").current_dir(tree).args([
        "-c",
        "find usr -type f -print0 | sort -z | xargs -0 -r md5sum",
    ]))?;
    write(&tree.join("DEBIAN/md5sums"), list.as_bytes())
}

fn dpkg_deb(tree: &Path, deb: &Path) -> Result<()> {
    // Directories 0755 and files as laid out, whatever this process's umask made them.
    let mut dirs = Command::new("find");
    dirs.arg(tree)
        .args(["-type", "d", "-exec", "chmod", "0755", "{}", "+"]);
    status(dirs)?;
    let mut build = Command::new("dpkg-deb");
    build
        .args(["--root-owner-group", "-Zgzip", "-z6", "--build"])
        .arg(tree)
        .arg(deb)
        .stdout(std::process::Stdio::null());
    status(build)
}

fn gzip(path: &Path) -> Result<()> {
    let mut gzip = Command::new("gzip");
    gzip.args(["-9n", "--force"]).arg(path);
    status(gzip)
}

fn copy(from: &Path, to: &Path) -> Result<()> {
    let bytes = std::fs::read(from).with_context(|| format!("cannot read {}", from.display()))?;
    write(to, &bytes)
}

/// Writes `bytes` at `path` (mode 0644), making its directories.
fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::create_dir_all(path.parent().expect("a file in a directory"))?;
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644))?;
    Ok(())
}

/// A command's stdout, when it succeeds.
fn output(cmd: &mut Command) -> Result<String> {
    let out = cmd
        .output()
        .with_context(|| format!("cannot run {cmd:?}"))?;
    if !out.status.success() {
        bail!(
            "{cmd:?} failed: {}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}
