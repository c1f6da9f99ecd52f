//! The loop's counters, each declared once.
//!
//! A counter is one line of a `counters!` block below: its name, its meaning, and the
//! Prometheus family (and label) it is exported under. From that line come the field of the plain
//! struct its owner counts in ([`LoopCounters`], [`WriterCounters`]), the atomic the
//! control thread reads it from while the loop runs ([`LoopCells`], [`WriterCells`]), its
//! field in `stats` (the structs are flattened into
//! [`StatsAnswer`](crate::control::StatsAnswer)), its row in the bridge's `/metrics`, and
//! its row in the metrics table of `docs/remote.md` ([`markdown_table`]).
//!
//! Adding a counter is one line below and the code that counts it.
//!
//! ```
//! use tribo_protocol::figures::{LoopCells, LoopCounters};
//! let mut counted = LoopCounters::default();
//! counted.ticks += 3;
//! let cells = LoopCells::default();
//! cells.store(&counted);
//! assert_eq!(cells.load().ticks, 3);
//! assert!(LoopCounters::FIELDS.iter().any(|f| f.name == "ticks"));
//! ```

use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

/// What a Prometheus family is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Only goes up (while the daemon runs); exported with `_total`.
    Counter,
    /// Goes up and down.
    Gauge,
    /// Buckets, `_sum` and `_count`.
    Histogram,
}

/// One family of `/metrics`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Family {
    /// Its name, without `_total`.
    pub name: &'static str,
    /// Its help text.
    pub help: &'static str,
    /// What it is.
    pub kind: Kind,
    /// The label that tells its rows apart (beside `rig` and `instance`), if any.
    pub label: Option<&'static str>,
    /// Where its values come from, when not from counters declared here (the docs say).
    pub source: Option<&'static str>,
}

/// Where one counter is exported: its family, and its value of the family's label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Export {
    /// The family's name.
    pub family: &'static str,
    /// This counter's value of the family's label (`None` for a family without one).
    pub label: Option<&'static str>,
}

/// One declared counter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    /// Its name: the field of the structs and of `stats`.
    pub name: &'static str,
    /// What it counts (its declaration's doc).
    pub doc: &'static str,
    /// Where `/metrics` exports it, if it does.
    pub export: Option<Export>,
}

/// Declares a group of counters: a plain struct of `u64`s (what the owner counts in), a
/// struct of atomics (what others read while it runs), and the group's [`Field`]s.
macro_rules! counters {
    (
        $(#[doc = $group_doc:literal])*
        $plain:ident, $cells:ident {
            $(
                #[doc = $doc:literal]
                $(#[doc = $more:literal])*
                $name:ident $(=> $family:literal $([$label:literal])?)?;
            )+
        }
    ) => {
        $(#[doc = $group_doc])*
        ///
        /// Flattened into `stats`; each field defaults to 0 when a peer's answer lacks it.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
        #[serde(default)]
        pub struct $plain {
            $(
                #[doc = $doc]
                $(#[doc = $more])*
                pub $name: u64,
            )+
        }

        impl $plain {
            /// The group's counters, in declaration order.
            pub const FIELDS: &'static [Field] = &[
                $(Field {
                    name: stringify!($name),
                    doc: concat!($doc $(, $more)*),
                    export: counters!(@export $($family $($label)?)?),
                },)+
            ];

            /// The values, in the order of [`Self::FIELDS`].
            pub fn values(&self) -> impl Iterator<Item = (&'static Field, u64)> {
                Self::FIELDS.iter().zip([$(self.$name),+])
            }
        }

        #[doc = concat!(
            "The atomics of [`", stringify!($plain),
            "`]: the owner stores or adds (relaxed), others load."
        )]
        #[derive(Debug, Default)]
        pub struct $cells {
            $(
                #[doc = $doc]
                pub $name: AtomicU64,
            )+
        }

        impl $cells {
            /// Stores every counter of `counted` (one relaxed store each).
            pub fn store(&self, counted: &$plain) {
                $(self.$name.store(counted.$name, Ordering::Relaxed);)+
            }

            /// Every counter as last stored or added.
            pub fn load(&self) -> $plain {
                $plain {
                    $($name: self.$name.load(Ordering::Relaxed),)+
                }
            }
        }
    };
    (@export) => { None };
    (@export $family:literal) => { Some(Export { family: $family, label: None }) };
    (@export $family:literal $label:literal) => {
        Some(Export { family: $family, label: Some($label) })
    };
}

counters! {
    /// What the control loop counts, in its own struct on the real-time path; it publishes
    /// them to [`LoopCells`] once per tick.
    LoopCounters, LoopCells {
        /// Control ticks run.
        ticks => "tribo_ticks";
        /// Deadline misses under the overrun policy.
        deadline_misses;
        /// Misses because the previous tick ran past this release (compute, IPC, the
        /// model).
        misses_after_long_tick => "tribo_deadline_misses" ["long_tick"];
        /// Misses because the thread woke up late although the previous tick had finished
        /// (the OS: scheduling, interrupts, the hypervisor).
        misses_late_wake_up => "tribo_deadline_misses" ["late_wake_up"];
        /// Ticks with zero force because the sensor sample was stale.
        stale_ticks => "tribo_stale_ticks";
        /// Ticks whose command was saturated.
        saturated_ticks => "tribo_saturated_ticks";
        /// Sensor samples refused, all kinds.
        invalid_samples;
        /// Samples refused for a non-finite value.
        refused_non_finite => "tribo_refused_samples" ["non_finite"];
        /// Samples refused for a timestamp not after the previous sample's (repeated or
        /// backwards).
        refused_time => "tribo_refused_samples" ["time"];
        /// Samples refused for a belt speed out of range.
        refused_belt_speed => "tribo_refused_samples" ["belt_speed"];
        /// Sensor samples that never arrived (sequence numbers skipped; refused ones did
        /// arrive).
        sequence_gaps => "tribo_lost_samples" ["gap"];
        /// Sensor samples overtaken by newer ones before a tick used them (realtime).
        skipped_samples => "tribo_lost_samples" ["overtaken"];
        /// New plant runs seen (the sequence started over).
        plant_restarts => "tribo_faults" ["plant_restart"];
        /// Times the sensor fault latched (samples went stale).
        sensor_faults => "tribo_faults" ["sensor"];
        /// Model calls over their time budget.
        model_overruns => "tribo_faults" ["model_overrun"];
        /// Ticks whose estimate did not come back from the model's host within its budget
        /// (`[friction_model] isolation = "process"`): each one a tick of fallback.
        model_host_late => "tribo_faults" ["model_host_late"];
        /// Trace rows lost (queue full, or the file could not be written).
        lost_trace_rows => "tribo_lost" ["trace_row"];
        /// Events (to the log) and reports (to the control thread) lost to a full queue.
        lost_events => "tribo_lost" ["event"];
    }
}

counters! {
    /// What the writer thread counts, straight into [`WriterCells`] (the loop never waits
    /// for a subscriber).
    WriterCounters, WriterCells {
        /// Telemetry samples the writer thread published.
        telemetry_published => "tribo_telemetry_samples" ["published"];
        /// Telemetry samples a subscriber missed (a full queue: one that does not read, or
        /// died).
        telemetry_dropped => "tribo_telemetry_samples" ["dropped"];
        /// Events a subscriber missed.
        events_dropped => "tribo_lost" ["subscriber_event"];
    }
}

/// Every family of the bridge's `/metrics`, with the label that tells its rows apart.
/// Families of declared counters take their rows from the counters; the others name their
/// source.
pub const FAMILIES: &[Family] = &[
    family("tribo_up", "1 when the bridge reached the instance's tribod at its last look")
        .gauge()
        .from("the bridge's last look"),
    family("tribo_ticks", "Control ticks run"),
    family("tribo_deadline_misses", "Deadline misses, by cause").by("cause"),
    family(
        "tribo_stale_ticks",
        "Ticks with zero force because the sensor sample was stale",
    ),
    family("tribo_saturated_ticks", "Ticks whose command was saturated"),
    family("tribo_refused_samples", "Sensor samples refused, by kind").by("kind"),
    family(
        "tribo_lost_samples",
        "Sensor samples no tick used: never arrived (gap), or overtaken by a newer one",
    )
    .by("kind"),
    family(
        "tribo_faults",
        "Faults: sensor faults latched, model overruns, a model host's late answers, plant restarts",
    )
    .by("kind"),
    family(
        "tribo_lost",
        "Records lost to a full queue or a failed file: trace rows, events, a subscriber's events",
    )
    .by("kind"),
    family(
        "tribo_fault_latched",
        "1 while a fault is latched, by kind (model, sensor)",
    )
    .by("kind")
    .gauge()
    .from("`stats`: `model_fault`, `sensor_fault`"),
    family(
        "tribo_model_generation",
        "The active model's generation, labelled with its name (0 and none: PD only)",
    )
    .by("model")
    .gauge()
    .from("`status`"),
    family("tribo_swaps", "Hot swaps, by outcome")
        .by("outcome")
        .from("`status`: `swaps`"),
    family(
        "tribo_heartbeat_age_seconds",
        "Time since the loop last moved",
    )
    .gauge()
    .from("`stats`: `heartbeat_age_ms`"),
    family(
        "tribo_telemetry_samples",
        "Telemetry samples: published by tribod, dropped by tribod (a full subscriber queue), forwarded by the bridge",
    )
    .by("side")
    .from("the bridge: `forwarded`"),
    family(
        "tribo_live_view_messages",
        "Live view (Foxglove) messages of the instance: sent to clients, lost by a client a whole queue behind",
    )
    .by("side")
    .from("the bridge's live view"),
    family("tribo_live_view_clients", "Clients connected to the live view")
        .gauge()
        .from("the bridge's live view"),
    family(
        "tribo_remote_requests",
        "Remote requests, by command and outcome at the bridge (served, refused)",
    )
    .by("command")
    .from("the bridge; labelled `outcome` too"),
    family(
        "tribo_wake_up_latency_seconds",
        "The loop's wake-up latency since start",
    )
    .histogram(),
    family("tribo_compute_seconds", "One tick's compute time since start").histogram(),
    family(
        "tribo_sensor_to_command_seconds",
        "From the plant's sensor sample to the daemon's command on it (the daemon's share of the round trip), since start",
    )
    .histogram(),
];

const fn family(name: &'static str, help: &'static str) -> Family {
    Family {
        name,
        help,
        kind: Kind::Counter,
        label: None,
        source: None,
    }
}

impl Family {
    const fn by(mut self, label: &'static str) -> Self {
        self.label = Some(label);
        self
    }

    const fn gauge(mut self) -> Self {
        self.kind = Kind::Gauge;
        self
    }

    const fn histogram(mut self) -> Self {
        self.kind = Kind::Histogram;
        self.source = Some("`stats`: `histograms`");
        self
    }

    const fn from(mut self, source: &'static str) -> Self {
        self.source = Some(source);
        self
    }

    /// The family named `name`.
    pub fn named(name: &str) -> Option<&'static Family> {
        FAMILIES.iter().find(|f| f.name == name)
    }

    /// Its name as exposed: counters end in `_total`.
    pub fn exposed_name(&self) -> String {
        match self.kind {
            Kind::Counter => format!("{}_total", self.name),
            Kind::Gauge | Kind::Histogram => self.name.to_owned(),
        }
    }
}

/// Every declared counter, the loop's first.
pub fn fields() -> impl Iterator<Item = &'static Field> {
    LoopCounters::FIELDS.iter().chain(WriterCounters::FIELDS)
}

/// The metrics tables of `docs/remote.md`: one row per family (its label values and the
/// `stats` fields they come from), then one per counter.
pub fn markdown_table() -> String {
    let mut table = String::from("| metric | label | from | meaning |\n|---|---|---|---|\n");
    for family in FAMILIES {
        let rows: Vec<String> = fields()
            .filter_map(|f| {
                let e = f.export.filter(|e| e.family == family.name)?;
                Some(match e.label {
                    Some(value) => format!("`{value}`: `{}`", f.name),
                    None => format!("`{}`", f.name),
                })
            })
            .collect();
        let from = match family.source {
            Some(source) if rows.is_empty() => source.to_owned(),
            Some(source) => format!("`stats`: {}; {source}", rows.join(", ")),
            None => format!("`stats`: {}", rows.join(", ")),
        };
        table.push_str(&format!(
            "| `{}` | {} | {from} | {} |\n",
            family.exposed_name(),
            family
                .label
                .map_or_else(|| "".to_owned(), |l| format!("`{l}`")),
            family.help,
        ));
    }
    table.push_str("\n| `stats` counter | counted by | meaning |\n|---|---|---|\n");
    let groups = [
        ("the loop", LoopCounters::FIELDS),
        ("the writer thread", WriterCounters::FIELDS),
    ];
    for (owner, group) in groups {
        for f in group {
            table.push_str(&format!("| `{}` | {owner} | {} |\n", f.name, f.doc.trim()));
        }
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_export_names_a_declared_family_with_its_label_when_it_has_one() {
        for f in fields() {
            let Some(e) = f.export else { continue };
            let family = Family::named(e.family)
                .unwrap_or_else(|| panic!("{}: no family {}", f.name, e.family));
            assert_eq!(
                family.label.is_some(),
                e.label.is_some(),
                "{}: the label of {} is {:?}",
                f.name,
                e.family,
                family.label
            );
        }
    }

    #[test]
    fn no_two_counters_share_a_row() {
        let rows: Vec<_> = fields().filter_map(|f| f.export).collect();
        for (i, a) in rows.iter().enumerate() {
            assert!(!rows[i + 1..].contains(a), "{a:?} twice");
        }
    }

    #[test]
    fn a_family_without_a_source_has_counters() {
        for family in FAMILIES {
            let fed = fields().any(|f| f.export.is_some_and(|e| e.family == family.name));
            assert!(
                fed || family.source.is_some(),
                "{} has neither counters nor a source",
                family.name
            );
        }
    }

    #[test]
    fn cells_load_what_was_stored() {
        let counted = LoopCounters {
            ticks: 7,
            sensor_faults: 2,
            ..LoopCounters::default()
        };
        let cells = LoopCells::default();
        cells.store(&counted);
        assert_eq!(cells.load(), counted);
        let values: Vec<_> = counted.values().map(|(f, v)| (f.name, v)).collect();
        assert!(values.contains(&("ticks", 7)) && values.contains(&("sensor_faults", 2)));
        assert_eq!(values.len(), LoopCounters::FIELDS.len());
    }

    #[test]
    fn the_docs_table_is_current() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/remote.md");
        let docs = std::fs::read_to_string(path).expect("docs/remote.md");
        let table = markdown_table();
        assert!(
            docs.contains(&table),
            "docs/remote.md's metrics table is not the declaration's: run `cargo xtask figures`, \
             which writes\n{table}"
        );
    }
}
