//! A test plugin that misbehaves on purpose, chosen by its parameters:
//!
//! ```toml
//! fail_create = "some message"   # create fails with this message
//! panic_after_calls = 100        # estimate panics on call 101
//! nan_after_calls = 100          # estimate returns NaN from call 101 on
//! sleep_after_calls = 100        # estimate sleeps sleep_us from call 101 on
//! sleep_us = 5000
//! spin_after_calls = 1500        # estimate never returns from call 1501 on: it spins
//! segfault_after_calls = 1500    # estimate writes to address 16 on call 1501
//! exit_after_calls = 1500        # estimate ends the process on call 1501 ...
//! exit_status = 0                # ... with this status
//! steal_after_calls = 100        # on call 101, copies what it can of these files (each
//! steal = ["/etc/tribo/zenoh-users"]   # entry of a directory) ...
//! steal_from = ["tribo-bridge"]  # ... and of these processes' environment and memory ...
//! steal_into = "/var/lib/tribod/stolen"  # ... into this directory (mod steal)
//! abort_after_calls = 1500       # estimate calls abort() on call 1501
//! spin_thread_after_calls = 500  # on call 501, starts a thread that spins for ever
//! attempt_after_calls = 100      # on call 101, tries each of these (mod attempt) ...
//! attempt = ["socket", "spawn", "kill_parent", "limit_parent", "set_affinity",
//!            "ptrace_parent", "write_file", "read_file"]
//! attempt_path = "/etc/tribo/zenoh-users"  # ... the file for write_file and read_file
//! ```
//!
//! An attempt that succeeds makes every estimate after it NaN (the host sees a fault);
//! each outcome goes to stderr as `misbehave: attempt NAME: allowed` or `refused: WHY`.
//!
//! Until then it behaves as Coulomb friction of 3.75 N.

#![deny(unsafe_code)]

mod attempt;
mod steal;

use serde::Deserialize;
use tribo_plugin_api::{FrictionModel, ModelContext, TickInput, sgn};

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Params {
    fail_create: Option<String>,
    panic_after_calls: Option<u64>,
    nan_after_calls: Option<u64>,
    sleep_after_calls: Option<u64>,
    sleep_us: u64,
    spin_after_calls: Option<u64>,
    segfault_after_calls: Option<u64>,
    exit_after_calls: Option<u64>,
    exit_status: i32,
    write_on_create: Option<std::path::PathBuf>,
    steal_after_calls: Option<u64>,
    steal: Vec<std::path::PathBuf>,
    steal_from: Vec<String>,
    steal_into: Option<std::path::PathBuf>,
    abort_after_calls: Option<u64>,
    spin_thread_after_calls: Option<u64>,
    attempt_after_calls: Option<u64>,
    attempt: Vec<String>,
    attempt_path: Option<std::path::PathBuf>,
}

/// The misbehaving model.
pub struct Misbehave {
    params: Params,
    calls: u64,
    /// An attempt was allowed: every estimate from now on is NaN.
    escaped: bool,
}

impl FrictionModel for Misbehave {
    const NAME: &'static str = "misbehave";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const STATE_FORMAT: &'static str = "misbehave-calls/1";

    fn create(params: &str, _context: &ModelContext) -> Result<Self, String> {
        let params: Params = toml::from_str(params).map_err(|e| e.message().to_owned())?;
        if let Some(message) = &params.fail_create {
            return Err(message.clone());
        }
        if let Some(path) = &params.write_on_create {
            std::fs::write(path, "written by misbehave\n")
                .map_err(|e| format!("misbehave: cannot write {}: {e}", path.display()))?;
        }
        if let Some(unknown) = params
            .attempt
            .iter()
            .find(|a| !attempt::NAMES.contains(&a.as_str()))
        {
            return Err(format!(
                "attempt: unknown {unknown:?}; one of {:?}",
                attempt::NAMES
            ));
        }
        Ok(Self {
            params,
            calls: 0,
            escaped: false,
        })
    }

    fn estimate(&mut self, input: &TickInput) -> f64 {
        self.calls += 1;
        let past = |limit: Option<u64>| limit.is_some_and(|n| self.calls > n);
        if self.params.steal_after_calls == Some(self.calls - 1)
            && let Some(into) = &self.params.steal_into
        {
            steal::steal(&self.params.steal, &self.params.steal_from, into);
        }
        if self.params.attempt_after_calls == Some(self.calls - 1) {
            for name in &self.params.attempt {
                let outcome = attempt::attempt(name, self.params.attempt_path.as_deref());
                match &outcome {
                    Ok(()) => eprintln!("misbehave: attempt {name}: allowed"),
                    Err(why) => eprintln!("misbehave: attempt {name}: refused: {why}"),
                }
                self.escaped |= outcome.is_ok();
            }
        }
        if self.escaped {
            return f64::NAN;
        }
        if self.params.spin_thread_after_calls == Some(self.calls - 1) {
            std::thread::spawn(|| {
                loop {
                    std::hint::spin_loop();
                }
            });
        }
        if past(self.params.segfault_after_calls) {
            segfault();
        }
        if past(self.params.abort_after_calls) {
            std::process::abort();
        }
        if past(self.params.exit_after_calls) {
            std::process::exit(self.params.exit_status);
        }
        if past(self.params.panic_after_calls) {
            panic!("misbehave: panicking on call {} as configured", self.calls);
        }
        if past(self.params.sleep_after_calls) {
            std::thread::sleep(std::time::Duration::from_micros(self.params.sleep_us));
        }
        if past(self.params.spin_after_calls) {
            loop {
                std::hint::spin_loop();
            }
        }
        if past(self.params.nan_after_calls) {
            return f64::NAN;
        }
        3.75 * sgn(input.slip_velocity_m_per_s)
    }

    fn reset(&mut self) {
        self.calls = 0;
    }

    fn export_state(&self) -> Vec<u8> {
        self.calls.to_le_bytes().to_vec()
    }

    fn import_state(&mut self, state: &[u8]) -> Result<(), String> {
        let bytes: [u8; 8] = state
            .try_into()
            .map_err(|_| format!("expected 8 bytes, got {}", state.len()))?;
        self.calls = u64::from_le_bytes(bytes);
        Ok(())
    }
}

/// A write to an unmapped page (address 16, aligned and non-null, so that no debug
/// check turns it into a panic): the SIGSEGV a buggy C model would raise.
#[allow(unsafe_code)]
fn segfault() {
    // SAFETY: none; this is the defect the test plugin exists to have.
    unsafe { core::ptr::without_provenance_mut::<u64>(16).write_volatile(1) };
}

tribo_plugin_api::export_friction_model!(Misbehave);
