//! `watch telemetry|events` on this machine: the instance's own feed (iceoryx2).

use std::time::{Duration, Instant};

use tribo_protocol::{EventJson, EventSample, TelemetrySample};
use tribo_rt::ExitCode;
use tribo_rt::feed::{Feed, FeedSubscriber};

/// Latency figures of `watch --latency`, ns.
#[derive(Default)]
pub(crate) struct Latency(Vec<u64>);

impl Latency {
    pub(crate) fn add(&mut self, sample: &TelemetrySample) {
        self.0
            .push(tribo_rt::clock::now_ns().saturating_sub(sample.loop_timestamp_ns));
    }

    pub(crate) fn print(mut self) {
        if self.0.is_empty() {
            println!("latency: no samples");
            return;
        }
        self.0.sort_unstable();
        let at = |q: f64| self.0[((self.0.len() - 1) as f64 * q).round() as usize] as f64 * 1e-3;
        println!(
            "latency from the loop's send to this reader: {} samples, median {:.1} us, p99 {:.1} us, max {:.1} us",
            self.0.len(),
            at(0.5),
            at(0.99),
            at(1.0)
        );
    }
}

/// `watch` on this machine: the instance's own feed (iceoryx2).
pub(crate) fn local(
    instance: &str,
    feed: &str,
    count: Option<u64>,
    duration: Option<f64>,
    latency: bool,
) -> ExitCode {
    let deadline = duration.map(|s| Instant::now() + Duration::from_secs_f64(s));
    let done =
        |n: u64| count.is_some_and(|c| n >= c) || deadline.is_some_and(|d| Instant::now() > d);
    let mut n = 0;
    let mut figures = Latency::default();
    let failed = |e: &dyn std::fmt::Display| {
        eprintln!("triboctl: watch {feed} on instance {instance:?}: {e}");
        ExitCode::Ipc
    };
    if feed == "telemetry" {
        let sub =
            match FeedSubscriber::<TelemetrySample>::open(instance, Feed::Telemetry, "triboctl") {
                Ok(s) => s,
                Err(e) => return failed(&e),
            };
        while !done(n) {
            match sub.receive() {
                Ok(Some(sample)) => {
                    n += 1;
                    if latency {
                        figures.add(&sample);
                    } else {
                        println!("{}", serde_json::to_string(&sample).expect("plain data"));
                    }
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(1)),
                Err(e) => return failed(&e),
            }
        }
    } else {
        let sub = match FeedSubscriber::<EventSample>::open(instance, Feed::Events, "triboctl") {
            Ok(s) => s,
            Err(e) => return failed(&e),
        };
        while !done(n) {
            match sub.receive() {
                Ok(Some(event)) => {
                    n += 1;
                    let json = EventJson::of(&event);
                    println!("{}", serde_json::to_string(&json).expect("plain data"));
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                Err(e) => return failed(&e),
            }
        }
    }
    if latency {
        figures.print();
    }
    ExitCode::Ok
}
