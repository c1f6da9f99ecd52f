//! Logging: to the journal natively under systemd, to stderr as text everywhere else.
//!
//! systemd connects a unit's stderr to the journal and says so in `JOURNAL_STREAM`
//! (`device:inode` of that stream). A line written there gets the unit's default
//! priority, info, whatever it says; so where `JOURNAL_STREAM` names this process's
//! stderr, each event is sent instead to the journal's socket in its native protocol,
//! with
//!
//! - `PRIORITY`: error 3, warning 4, info 6, debug and trace 7 (journald's own names,
//!   so that `journalctl -p err` shows the errors and `-p warning` the warnings too);
//! - `MESSAGE`: the text a terminal shows, the event's fields after its message;
//! - `TARGET`, `CODE_FILE`, `CODE_LINE` and `SYSLOG_IDENTIFIER` (the binary's name);
//! - `TRIBO_INSTANCE`: the instance this process serves ([`set_instance`]), or the
//!   event's own `instance` field;
//! - each field of the event as `TRIBO_<NAME>`: `journalctl TRIBO_SETTING=memory\ lock`.
//!
//! What a process writes to stderr without `tracing` (a refusal before logging could
//! name its instance, an exit handler's last word) goes through [`error_line`] or carries
//! [`ERROR_PREFIX`]: journald reads a leading `<3>` as the line's priority, error. A
//! panic's report is one error entry.

use std::fmt::Write as _;
use std::os::unix::net::UnixDatagram;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

use tracing::field::{Field, Visit};
use tracing_subscriber::layer::{Context, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;

/// The journal's socket for the native protocol.
const JOURNAL_SOCKET: &str = "/run/systemd/journal/socket";

/// The prefix journald reads as priority 3 (error) on a line of a unit's stderr.
pub const ERROR_PREFIX: &str = "<3>";

/// This process's stderr is the journal's stream: set once by [`init`].
static STDERR_IS_JOURNAL: AtomicBool = AtomicBool::new(false);
/// The instance every journal entry names, once known.
static INSTANCE: OnceLock<String> = OnceLock::new();

/// Logs at `RUST_LOG` (default `info`): to the journal where stderr is the journal's
/// stream (and its socket answers), else to stderr, with colours only on a terminal.
pub fn init() {
    let filter =
        || tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let journal = stderr_is_journal();
    STDERR_IS_JOURNAL.store(journal, Ordering::Relaxed);
    if journal && let Ok(layer) = JournalLayer::new() {
        tracing_subscriber::registry()
            .with(filter())
            .with(layer)
            .init();
        // A panic's report, one error entry instead of lines at info.
        std::panic::set_hook(Box::new(|info| {
            let thread = std::thread::current();
            let name = thread.name().unwrap_or("<unnamed>");
            let backtrace = std::backtrace::Backtrace::capture();
            tracing::error!(thread = name, "thread '{name}' {info}\n{backtrace}");
        }));
        return;
    }
    tracing_subscriber::fmt()
        .with_env_filter(filter())
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// Names the instance this process serves in every journal entry from now on
/// (`TRIBO_INSTANCE`); the first call counts.
pub fn set_instance(instance: &str) {
    let _ = INSTANCE.set(instance.to_owned());
}

/// True when this process's stderr is the journal's stream, as [`init`] found it.
pub fn to_journal() -> bool {
    STDERR_IS_JOURNAL.load(Ordering::Relaxed)
}

/// Writes `line` to stderr as an error: with [`ERROR_PREFIX`] where stderr is the
/// journal's stream, as it is elsewhere (a terminal, a test reading stderr).
pub fn error_line(line: std::fmt::Arguments) {
    let prefix = if to_journal() { ERROR_PREFIX } else { "" };
    eprintln!("{prefix}{line}");
}

/// [`error_line`] with `format!`'s arguments: `tribo_rt::error_line!("tribod: {e}")`.
#[macro_export]
macro_rules! error_line {
    ($($arg:tt)*) => {
        $crate::logging::error_line(format_args!($($arg)*))
    };
}

/// Whether `JOURNAL_STREAM` (`device:inode`) names the file open as fd 2.
fn stderr_is_journal() -> bool {
    let Some(stream) = std::env::var_os("JOURNAL_STREAM") else {
        return false;
    };
    let Some((dev, ino)) = stream.to_str().and_then(|s| s.split_once(':')) else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.parse::<u64>(), ino.parse::<u64>()) else {
        return false;
    };
    use std::os::fd::AsFd;
    use std::os::unix::fs::MetadataExt;
    let Ok(stderr) = std::io::stderr().as_fd().try_clone_to_owned() else {
        return false;
    };
    std::fs::File::from(stderr)
        .metadata()
        .is_ok_and(|m| m.dev() == dev && m.ino() == ino)
}

/// Sends each event to the journal's socket (`systemd.journal-fields(7)`,
/// `JOURNAL_NATIVE_PROTOCOL`).
struct JournalLayer {
    socket: UnixDatagram,
    identifier: String,
}

impl JournalLayer {
    fn new() -> std::io::Result<Self> {
        let socket = UnixDatagram::unbound()?;
        // An empty datagram, which journald discards: is anyone listening?
        socket.send_to(&[], JOURNAL_SOCKET)?;
        let identifier = std::env::args_os()
            .next()
            .and_then(|arg0| {
                std::path::Path::new(&arg0)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
            })
            .unwrap_or_default();
        Ok(Self { socket, identifier })
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for JournalLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        let mut fields = Fields::default();
        event.record(&mut fields);
        let mut entry = Entry::default();
        entry.field("PRIORITY", priority(*meta.level()));
        entry.field("MESSAGE", &fields.text);
        entry.field("SYSLOG_IDENTIFIER", &self.identifier);
        entry.field("TARGET", meta.target());
        if let Some(file) = meta.file() {
            entry.field("CODE_FILE", file);
        }
        if let Some(line) = meta.line() {
            entry.field("CODE_LINE", &line.to_string());
        }
        let own_instance = fields.named.iter().any(|(name, _)| name == "INSTANCE");
        if !own_instance && let Some(instance) = INSTANCE.get() {
            entry.field("TRIBO_INSTANCE", instance);
        }
        for (name, value) in &fields.named {
            entry.field(&format!("TRIBO_{name}"), value);
        }
        if self.socket.send_to(&entry.0, JOURNAL_SOCKET).is_err() {
            // Too large for a datagram, or journald is gone: the line on stderr, which
            // the journal's stream still takes, at its priority.
            eprintln!("<{}>{}", priority(*meta.level()), fields.text);
        }
    }
}

/// journald's priority for a `tracing` level.
fn priority(level: tracing::Level) -> &'static str {
    match level {
        tracing::Level::ERROR => "3",
        tracing::Level::WARN => "4",
        tracing::Level::INFO => "6",
        tracing::Level::DEBUG | tracing::Level::TRACE => "7",
    }
}

/// One journal entry in the native protocol: each field's name, a newline, its length
/// as 8 little-endian bytes, its value and a newline (safe for any value).
#[derive(Default)]
struct Entry(Vec<u8>);

impl Entry {
    fn field(&mut self, name: &str, value: &str) {
        self.0.extend_from_slice(name.as_bytes());
        self.0.push(b'\n');
        self.0
            .extend_from_slice(&(value.len() as u64).to_le_bytes());
        self.0.extend_from_slice(value.as_bytes());
        self.0.push(b'\n');
    }
}

/// An event's fields: the text a terminal shows (the message, then `name=value` for each
/// other field, as `tracing_subscriber::fmt` writes them) and each field by its journal
/// name.
#[derive(Default)]
struct Fields {
    text: String,
    named: Vec<(String, String)>,
}

impl Fields {
    fn add(&mut self, field: &Field, shown: String, raw: String) {
        if field.name() == "message" {
            self.text.insert_str(0, &shown);
            return;
        }
        let _ = write!(self.text, " {}={shown}", field.name());
        self.named.push((journal_name(field.name()), raw));
    }
}

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        let shown = if field.name() == "message" {
            value.to_owned()
        } else {
            format!("{value:?}")
        };
        self.add(field, shown, value.to_owned());
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        let text = format!("{value:?}");
        self.add(field, text.clone(), text);
    }
}

/// A field's name as journald accepts one: upper case letters, digits and `_`, not
/// starting with `_` (which journald keeps for its own trusted fields).
fn journal_name(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_uppercase()
            } else {
                '_'
            }
        })
        .skip_while(|&c| c == '_')
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_names_are_what_journald_accepts() {
        assert_eq!(journal_name("setting"), "SETTING");
        assert_eq!(journal_name("model.name"), "MODEL_NAME");
        assert_eq!(journal_name("_private"), "PRIVATE");
    }

    #[test]
    fn an_entry_frames_every_value_by_its_length() {
        let mut entry = Entry::default();
        entry.field("MESSAGE", "two\nlines");
        let mut expected = b"MESSAGE\n".to_vec();
        expected.extend_from_slice(&9u64.to_le_bytes());
        expected.extend_from_slice(b"two\nlines\n");
        assert_eq!(entry.0, expected);
    }

    #[test]
    fn levels_map_to_journald_priorities() {
        assert_eq!(priority(tracing::Level::ERROR), "3");
        assert_eq!(priority(tracing::Level::WARN), "4");
        assert_eq!(priority(tracing::Level::INFO), "6");
        assert_eq!(priority(tracing::Level::TRACE), "7");
    }
}
