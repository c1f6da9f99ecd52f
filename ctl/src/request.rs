//! A subcommand as a control [`Request`], its fields within their ranges.

use std::path::{Path, PathBuf};

use tribo_protocol::control::{LiveKey, Request};

use crate::{Command, FaultAction, ModelAction, QuarantineAction, RecordAction};

/// Whose file system a plugin path names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Paths {
    /// This machine's: made absolute here.
    Local,
    /// The rig's (`--remote`): sent as typed, and it must be absolute.
    #[cfg_attr(not(feature = "remote"), allow(dead_code))]
    Rig,
}

impl Paths {
    fn plugin(self, path: &Path) -> Result<PathBuf, String> {
        match self {
            Self::Local => {
                std::path::absolute(path).map_err(|e| format!("plugin {}: {e}", path.display()))
            }
            Self::Rig if path.is_absolute() => Ok(path.to_owned()),
            Self::Rig => Err(format!(
                "plugin {}: with --remote the path is the rig's, and must be absolute",
                path.display()
            )),
        }
    }
}

/// The request of `command`, its fields within their ranges, or why the arguments are
/// wrong. (Recordings and saved models are names in the rig's directories, sent as typed.)
pub(crate) fn of(command: &Command, paths: Paths) -> Result<Request, String> {
    let request = unchecked(command, paths)?;
    request
        .check()
        .map_err(|e| format!("{}: {e}", request.name()))?;
    Ok(request)
}

/// `--params FILE`: its text, once it reads as a TOML table.
fn params_of(file: &std::path::Path) -> Result<String, String> {
    let text =
        std::fs::read_to_string(file).map_err(|e| format!("--params {}: {e}", file.display()))?;
    text.parse::<toml::Table>().map_err(|e| {
        format!(
            "--params {}: not a TOML table: {}",
            file.display(),
            e.message()
        )
    })?;
    Ok(text)
}

/// One `KEY=VALUE` of `set`: a live value, and a finite number.
fn live_value(pair: &str) -> Result<(LiveKey, f64), String> {
    let (key, value) = pair
        .split_once('=')
        .ok_or_else(|| format!("set: {pair:?} is not KEY=VALUE"))?;
    let key = LiveKey::from_name(key.trim()).ok_or_else(|| {
        format!(
            "set: {:?} is not a live value; they are {}",
            key.trim(),
            LiveKey::list()
        )
    })?;
    let value: f64 = value
        .trim()
        .parse()
        .map_err(|_| format!("set: {} = {value:?} is not a number", key.name()))?;
    if !value.is_finite() {
        return Err(format!("set: {} = {value} is not finite", key.name()));
    }
    Ok((key, value))
}

fn unchecked(command: &Command, paths: Paths) -> Result<Request, String> {
    Ok(match command {
        Command::Status { brief: false } => Request::Status,
        Command::Status { brief: true } => Request::Brief,
        Command::Stats => Request::Stats,
        Command::Swap { cancel: true, .. } => Request::SwapCancel,
        Command::Swap { plugin: None, .. } => {
            return Err("swap needs PLUGIN, or --cancel".into());
        }
        Command::Swap {
            plugin: Some(plugin),
            params,
            sha256,
            handover,
            shadow,
            ..
        } => Request::Swap {
            plugin: paths.plugin(plugin)?,
            params: params.as_deref().map(params_of).transpose()?,
            sha256: sha256.clone(),
            handover: *handover,
            shadow_ticks: *shadow,
        },
        Command::Rollback => Request::Rollback,
        Command::Set { values } => Request::Set {
            values: values
                .iter()
                .map(|pair| live_value(pair))
                .collect::<Result<_, _>>()?,
        },
        Command::Fault {
            action: FaultAction::Reset,
        } => Request::FaultReset,
        Command::Record {
            action: RecordAction::Start { path },
        } => Request::RecordStart {
            // A name in the rig's [paths] traces, as typed.
            path: path.clone(),
        },
        Command::Record {
            action: RecordAction::Stop,
        } => Request::RecordStop,
        Command::Quarantine {
            action: QuarantineAction::List,
        } => Request::QuarantineList,
        Command::Quarantine {
            action: QuarantineAction::Clear { sha256 },
        } => Request::QuarantineClear {
            sha256: sha256.clone(),
        },
        Command::Model {
            action: ModelAction::Adapt { state },
        } => Request::ModelAdapt {
            adapt: state == "on",
        },
        Command::Model {
            action: ModelAction::Save { path },
        } => Request::ModelSave {
            // A name in the rig's [paths] models, as typed.
            path: path.clone(),
        },
        Command::Fleet { .. } | Command::Watch { .. } => {
            return Err("fleet and watch are not requests to one tribod".into());
        }
    })
}
