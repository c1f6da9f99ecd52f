//! MCAP recordings, read back with the `mcap` crate: the daemon's trace (its telemetry
//! channel, with the schema the live view shares) and the plant's ground truth hold one
//! message per tick, with the values of the CSV traces of the same lockstep run (lockstep
//! is deterministic: the same configs give the same run, bit for bit).

use std::collections::BTreeMap;
use std::path::Path;

use tribo_tests::*;

/// The messages of `path` by topic, as JSON, with the schemas' encodings.
fn read_mcap(path: &Path) -> (BTreeMap<String, Vec<String>>, BTreeMap<String, String>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut topics: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut schemas = BTreeMap::new();
    let mut last_time = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        let topic = message.channel.topic.clone();
        assert_eq!(message.channel.message_encoding, "json");
        let schema = message
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        schemas.insert(
            topic.clone(),
            format!("{} {}", schema.name, schema.encoding),
        );
        let previous = last_time.insert(topic.clone(), message.log_time);
        assert!(
            previous.is_none_or(|t| t <= message.log_time),
            "{topic}: log time went back"
        );
        let text = String::from_utf8(message.data.to_vec()).unwrap();
        let _: serde_json::Value = serde_json::from_str(&text).expect("a message is JSON");
        topics.entry(topic).or_default().push(text);
    }
    // The summary is there: the file was finished.
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    assert!(summary.stats.is_some());
    (topics, schemas)
}

/// Field `name` of a flat JSON object, read exactly (Rust's own float parsing, which
/// round-trips the writer's shortest form); JSON's null is a NaN, as in the CSV.
fn num(message: &str, name: &str) -> f64 {
    let key = format!("\"{name}\":");
    let at = message
        .find(&key)
        .unwrap_or_else(|| panic!("no {name} in {message}"))
        + key.len();
    let text = message[at..].split([',', '}']).next().unwrap();
    if text == "null" {
        f64::NAN
    } else {
        text.parse()
            .unwrap_or_else(|e| panic!("{name} = {text}: {e}"))
    }
}

fn same(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

#[test]
fn an_mcap_trace_holds_the_csv_trace_of_the_same_lockstep_run() {
    let instance = unique_instance("mcap");
    // Noise and the force sensor on: NaN-free force readings, seeded noise.
    let plant_toml = plant_config(
        &instance,
        2.0,
        Toml::new()
            .set("sensor.position_noise_m", 1e-5)
            .set("sensor.velocity_noise_m_per_s", 1e-3)
            .set("sensor.force_noise_n", 0.01)
            .set("sensor.seed", 7),
    );
    let daemon_toml = daemon_config(&instance, Toml::new().model("stribeck"));
    let csv_dir = TempDir::new().unwrap();
    let csv = run_pair(csv_dir.path(), &plant_toml, &daemon_toml);

    let dir = TempDir::new().unwrap();
    run_pair_traced(dir.path(), &plant_toml, &daemon_toml, "mcap");
    let ticks = read_json(&dir.path().join("summary.json"))["ticks"]
        .as_u64()
        .expect("the summary counts ticks") as usize;

    let (topics, schemas) = read_mcap(&dir.path().join("daemon.mcap"));
    let topic = "/tribo/telemetry";
    assert_eq!(topics[topic].len(), ticks, "{topic}: one message per tick");
    assert_eq!(schemas[topic], "tribo.Telemetry jsonschema");
    let rows = &csv.daemon_trace;
    assert_eq!(
        rows.column("time_s").len(),
        ticks,
        "the same run, the same ticks"
    );
    for (field, column) in [
        ("time_s", "time_s"),
        ("position_m", "position_m"),
        ("velocity_m_per_s", "velocity_m_per_s"),
        ("belt_speed_m_per_s", "belt_speed_m_per_s"),
        ("measured_friction_n", "measured_friction_n"),
        ("sensor_sequence", "sensor_sequence"),
        ("force_n", "force_n"),
        ("flags", "flags"),
        ("model_generation", "model_generation"),
        ("estimate_n", "friction_estimate_n"),
        ("error_m", "error_m"),
    ] {
        let expected = rows.column(column);
        for (i, (message, want)) in topics[topic].iter().zip(&expected).enumerate() {
            let got = num(message, field);
            assert!(
                same(got, *want),
                "{topic} {field} row {i}: {got} against the CSV's {want}"
            );
        }
    }
    // The model's weights are recorded beside them, under the shared schema too.
    assert_eq!(schemas["/tribo/weights"], "tribo.Weights jsonschema");

    let (truth, _) = read_mcap(&dir.path().join("plant.mcap"));
    let plant_rows = &csv.plant_trace;
    let expected = plant_rows.column("true_friction_n");
    assert_eq!(truth["/plant/truth"].len(), expected.len());
    for field in [
        "time_s",
        "position_m",
        "force_n",
        "true_friction_n",
        "measured_friction_n",
    ] {
        for (i, (message, want)) in truth["/plant/truth"]
            .iter()
            .zip(plant_rows.column(field))
            .enumerate()
        {
            assert!(
                same(num(message, field), want),
                "/plant/truth {field} row {i}"
            );
        }
    }
}
