//! tribo's end-to-end tests, one binary: a module per capability. They start real
//! `tribo-plant`, `tribod` and `tribo-bridge` processes over iceoryx2 (and zenoh), load
//! real plugin libraries, and boot the shipped units under a real systemd. Each test has
//! its own instance name (its own iceoryx2 services) and its own directory, so they run
//! in parallel; the shared helpers are the `tribo_tests` library (`harness.rs`).

mod c_abi;
mod config_errors;
mod conformance;
mod control;
mod deployment;
mod end_to_end;
mod fuzz;
mod hot_swap;
mod isolation;
mod latency;
mod live_view;
mod neuro_fuzzy;
mod operations;
mod plugin_loading;
mod preflight;
mod protocol;
mod realtime;
mod recording;
mod release;
mod remote;
mod rt_path;
mod security;
mod supervision;
mod sweep;
mod tuning;
mod units;
