//! `fleet`: every rig and instance on the zenoh network, one line each.

use std::collections::BTreeMap;
use std::time::Duration;

use tribo_protocol::control::{StatsAnswer, StatusAnswer};
use tribo_remote::client::{Remote, RemoteError};
use tribo_remote::keys;
use tribo_rt::ExitCode;

use crate::failed::remote_failed;

/// One instance as `fleet` shows it.
#[derive(Debug, serde::Serialize)]
struct FleetLine {
    rig: String,
    instance: String,
    model: Option<String>,
    generation: Option<u64>,
    ticks: Option<u64>,
    deadline_misses: Option<u64>,
    faults: Option<u64>,
    wake_up_p99_us: Option<f64>,
    heartbeat_age_ms: Option<f64>,
    error: Option<String>,
}

fn fleet_lines(session: &Remote, timeout: Duration) -> Result<Vec<FleetLine>, RemoteError> {
    let settle = Duration::from_secs(1);
    let mut lines: BTreeMap<(String, String), FleetLine> = BTreeMap::new();
    let statuses = session.gather("tribo/*/*/status", timeout, settle)?;
    let stats = session.gather("tribo/*/*/stats", timeout, Duration::ZERO)?;
    for (key, answer) in statuses {
        let Some((rig, instance, _)) = keys::split(&key) else {
            continue;
        };
        let entry = fleet_entry(&mut lines, rig, instance);
        match answer.map(|t| serde_json::from_str::<StatusAnswer>(&t)) {
            Ok(Ok(s)) => {
                entry.model = Some(s.model.map_or_else(|| "PD only".to_owned(), |m| m.name));
                entry.generation = Some(s.generation);
                entry.heartbeat_age_ms = Some(s.heartbeat_age_ms);
            }
            Ok(Err(e)) => entry.error = Some(format!("status unreadable: {e}")),
            Err(why) => entry.error = Some(why.reason),
        }
    }
    for (key, answer) in stats {
        let Some((rig, instance, _)) = keys::split(&key) else {
            continue;
        };
        let entry = fleet_entry(&mut lines, rig, instance);
        if let Ok(Ok(s)) = answer.map(|t| serde_json::from_str::<StatsAnswer>(&t)) {
            entry.ticks = Some(s.counted.ticks);
            entry.deadline_misses = Some(s.counted.deadline_misses);
            entry.faults = Some(
                s.counted.sensor_faults
                    + s.counted.model_overruns
                    + u64::from(s.model_fault.is_some()),
            );
            entry.wake_up_p99_us = Some(s.wake_up_p99_ns as f64 * 1e-3);
        }
    }
    Ok(lines.into_values().collect())
}

fn fleet_entry<'a>(
    lines: &'a mut BTreeMap<(String, String), FleetLine>,
    rig: &str,
    instance: &str,
) -> &'a mut FleetLine {
    lines
        .entry((rig.to_owned(), instance.to_owned()))
        .or_insert_with(|| FleetLine {
            rig: rig.to_owned(),
            instance: instance.to_owned(),
            model: None,
            generation: None,
            ticks: None,
            deadline_misses: None,
            faults: None,
            wake_up_p99_us: None,
            heartbeat_age_ms: None,
            error: None,
        })
}

fn fleet_table(lines: &[FleetLine]) -> String {
    let dash = || "-".to_owned();
    let mut out = format!(
        "{:<12} {:<20} {:<14} {:>4} {:>12} {:>8} {:>6} {:>12} {:>10}\n",
        "rig", "instance", "model", "gen", "ticks", "misses", "faults", "wake p99 us", "beat ms"
    );
    for l in lines {
        out.push_str(&format!(
            "{:<12} {:<20} {:<14} {:>4} {:>12} {:>8} {:>6} {:>12} {:>10}",
            l.rig,
            l.instance,
            l.model.clone().unwrap_or_else(dash),
            l.generation.map_or_else(dash, |g| g.to_string()),
            l.ticks.map_or_else(dash, |t| t.to_string()),
            l.deadline_misses.map_or_else(dash, |m| m.to_string()),
            l.faults.map_or_else(dash, |f| f.to_string()),
            l.wake_up_p99_us.map_or_else(dash, |w| format!("{w:.1}")),
            l.heartbeat_age_ms.map_or_else(dash, |h| format!("{h:.0}")),
        ));
        if let Some(e) = &l.error {
            out.push_str(&format!("  ({e})"));
        }
        out.push('\n');
    }
    out
}

pub(crate) fn run(sessions: &[Remote], watch: bool, timeout: Duration, json: bool) -> ExitCode {
    let timeout = timeout.min(Duration::from_secs(5));
    loop {
        let mut lines = Vec::new();
        for session in sessions {
            match fleet_lines(session, timeout) {
                Ok(more) => lines.extend(more),
                Err(e) => return remote_failed(&e),
            }
        }
        let text = if json {
            lines
                .iter()
                .map(|l| serde_json::to_string(l).expect("plain data") + "\n")
                .collect()
        } else {
            fleet_table(&lines)
        };
        if !watch {
            print!("{text}");
            return if lines.is_empty() {
                eprintln!("triboctl: no bridge answered on the network");
                ExitCode::Ipc
            } else {
                ExitCode::Ok
            };
        }
        // In place: home, the table, then clear what an older, longer table left.
        print!("\x1b[H{text}\x1b[J");
        let _ = std::io::Write::flush(&mut std::io::stdout());
        std::thread::sleep(Duration::from_secs(1));
    }
}
