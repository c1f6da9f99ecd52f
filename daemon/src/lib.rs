//! `tribod`: tribo's friction-compensation control daemon.
//!
//! It exchanges samples with the plant over iceoryx2 ([`tribo_protocol`]), runs the PD law
//! with a friction-compensation term whose model is a plugin loaded from a dynamic library
//! ([`tribo_plugin_api::host`]), records a trace off the real-time thread and summarises
//! the run. Its modules are grouped by the thread they run on:
//!
//! | module | thread |
//! |---|---|
//! | [`cycle`] | the loop: one tick, the law, the model slots, the sample gate, the figures |
//! | [`control_plane`] | the control thread: `triboctl`'s requests, swaps, live values, reloads |
//! | [`writer`] | the writer thread: the trace, recordings, the observers' feeds, the logging of events |
//! | [`guard`] | the supervisor thread, the pre-flight's child process, the crash memory |
//!
//! and, on the main thread, [`run`] (start-up, the loop modes, shutdown), [`config`] (the
//! TOML file), [`files`] (where commands' files live), [`policy`] (what
//! a plugin library must be before it is mapped), [`installed`] and [`notify`] (the package's version, systemd's
//! readiness).
//!
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! let cfg = tribod::config::DaemonConfig::load("configs/demo/pd-stribeck.toml".as_ref()).unwrap();
//! let summary = tribod::run::run(&cfg, &AtomicBool::new(false)).unwrap();
//! println!("{summary}");
//! ```

#![forbid(unsafe_code)]

pub mod config;
pub mod control_plane;
pub mod cycle;
pub mod files;
pub mod guard;
pub mod installed;
pub mod notify;
pub mod policy;
pub mod run;
pub mod writer;
