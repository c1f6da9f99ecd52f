//! `tribod`: tribo's friction-compensation control daemon.
//!
//! It exchanges samples with the plant over iceoryx2 ([`tribo_protocol`]), runs the PD law
//! with a friction-compensation term ([`control`]) whose model is a plugin loaded from a
//! dynamic library ([`tribo_plugin_api::host`]), records a trace off the real-time thread
//! ([`recorder`]) and summarises the run ([`metrics`]). [`config`] reads its TOML file;
//! [`run`] holds start-up, the loop modes and shutdown.
//!
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! let cfg = tribod::config::DaemonConfig::load("configs/demo/pd-stribeck.toml".as_ref()).unwrap();
//! let summary = tribod::run::run(&cfg, &AtomicBool::new(false)).unwrap();
//! println!("{summary}");
//! ```

#![forbid(unsafe_code)]

pub mod config;
pub mod control;
pub mod control_plane;
pub mod crash;
pub mod files;
pub mod installed;
pub mod metrics;
pub mod models;
pub mod notify;
pub mod policy;
pub mod preflight;
pub mod recorder;
pub mod run;
pub mod samples;
pub mod supervisor;
pub mod tick;
