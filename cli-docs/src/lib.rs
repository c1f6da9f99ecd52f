//! Every tribo command's manual page and shell completions, generated from the clap
//! definition that parses its arguments: the two cannot disagree.
//!
//! Each binary parses its arguments with [`parse`]. With [`GENERATE`] set in its
//! environment it writes one of these to stdout instead, and exits 0:
//!
//! - `man`: its manual page (roff), in the section it was given;
//! - `bash`, `zsh`, `fish`: its completion script for that shell.
//!
//! `cargo xtask deb` runs each binary so and packages what it wrote. The environment,
//! rather than a flag, keeps the hook out of the pages it writes (the same way as
//! `clap_complete`'s own `COMPLETE=`), and it works before any required argument is
//! checked.

use std::io::Write;

/// The environment variable that asks a binary for its page or a completion script.
pub const GENERATE: &str = "TRIBO_GENERATE";

/// What [`GENERATE`] may name.
pub const KINDS: [&str; 4] = ["man", "bash", "zsh", "fish"];

/// A manual page's section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Section {
    /// 1: a user command (`triboctl`, `tribo-plant`, `tribo-measure`, `tribo-mine`).
    Command,
    /// 8: a system administration command, a daemon (`tribod`, `tribo-bridge`).
    Daemon,
}

impl Section {
    /// The section's number, as `man` names it.
    pub fn number(self) -> &'static str {
        match self {
            Self::Command => "1",
            Self::Daemon => "8",
        }
    }
}

/// The arguments of this process, parsed as `C` (clap's `parse`: a usage error ends the
/// process with exit 2). With [`GENERATE`] set, writes what it names to stdout and exits
/// instead: 0 when written, 2 for a kind it does not know.
pub fn parse<C: clap::Parser>(section: Section) -> C {
    if let Some(kind) = std::env::var_os(GENERATE) {
        let name = bin_name();
        let kind = kind.to_string_lossy();
        let mut out = std::io::stdout().lock();
        let code = match generate(C::command(), &name, section, &kind, &mut out) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("{name}: {GENERATE}={kind}: {e}");
                2
            }
        };
        let _ = out.flush();
        std::process::exit(code);
    }
    C::parse()
}

/// The name this binary was run by, without its directory: the name of its page and the
/// word its completions complete.
fn bin_name() -> String {
    std::env::args_os()
        .next()
        .and_then(|arg0| {
            std::path::Path::new(&arg0)
                .file_name()
                .map(|name| name.to_string_lossy().into_owned())
        })
        .unwrap_or_else(|| "tribo".to_owned())
}

/// Writes `command`'s manual page or completion script (`kind`, one of [`KINDS`]) to `out`.
pub fn generate(
    command: clap::Command,
    name: &str,
    section: Section,
    kind: &str,
    out: &mut dyn Write,
) -> Result<(), String> {
    let mut command = command.name(name.to_owned()).bin_name(name.to_owned());
    let shell = match kind {
        "man" => {
            let version = command.get_version().unwrap_or_default().to_owned();
            return clap_mangen::Man::new(command)
                .title(name.to_uppercase())
                .section(section.number())
                .source(format!("tribo {version}"))
                .manual("tribo")
                .render(out)
                .map_err(|e| format!("cannot write the page: {e}"));
        }
        "bash" => clap_complete::Shell::Bash,
        "zsh" => clap_complete::Shell::Zsh,
        "fish" => clap_complete::Shell::Fish,
        other => {
            return Err(format!(
                "unknown kind {other:?}: expected one of {}",
                KINDS.join(", ")
            ));
        }
    };
    clap_complete::generate(shell, &mut command, name, out);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command() -> clap::Command {
        clap::Command::new("package-name")
            .version("1.2.3")
            .about("Does one thing")
            .arg(clap::Arg::new("config").help("Config file (TOML)"))
            .arg(
                clap::Arg::new("check")
                    .long("check")
                    .action(clap::ArgAction::SetTrue),
            )
    }

    fn text(kind: &str) -> Result<String, String> {
        let mut out = Vec::new();
        generate(command(), "tool", Section::Daemon, kind, &mut out)?;
        Ok(String::from_utf8(out).unwrap())
    }

    #[test]
    fn the_page_is_named_by_the_binary_in_its_section() {
        let page = text("man").unwrap();
        assert!(page.starts_with(".ie"), "{page}");
        assert!(page.contains(".TH TOOL 8"), "{page}");
        assert!(page.contains("tribo 1.2.3"), "{page}");
        assert!(page.contains("Does one thing"), "{page}");
        assert!(page.contains("\\-\\-check"), "{page}");
        assert!(!page.contains("package-name"), "{page}");
    }

    #[test]
    fn each_shell_completes_the_binary_and_its_flags() {
        assert!(text("bash").unwrap().contains("complete -F _tool"));
        assert!(text("zsh").unwrap().starts_with("#compdef tool"));
        let fish = text("fish").unwrap();
        assert!(
            fish.contains("complete -c tool") && fish.contains("-l check"),
            "{fish}"
        );
    }

    #[test]
    fn an_unknown_kind_is_named() {
        let e = text("powershell").unwrap_err();
        assert!(
            e.contains("\"powershell\"") && e.contains("man, bash, zsh, fish"),
            "{e}"
        );
    }
}
