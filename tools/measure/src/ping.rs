//! The bare iceoryx2 wake-up between the plant's CPU and the daemon's, the floor of a loop
//! released by the sample: a thread on the plant's CPU publishes a stamped sample on the
//! loop's own services and notifies, once a period; a thread on the daemon's CPU, blocked
//! on the listener, records its wake-up from each stamp. Both with the measurement's
//! real-time settings (the daemon's priority and one less). No `tribod`, no tick.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tribo_protocol::SensorSample;
use tribo_rt::clock::{Overrun, Pacer, now_ns};
use tribo_rt::ipc::{DaemonEndpoint, PlantEndpoint};
use tribo_rt::realtime::{Policy, RealtimeConfig};
use tribo_rt::stats::{Latency, Percentiles};

use crate::run::Run;

/// What the ping needs of the measurement's options: its rate and length, and the two
/// sides' real-time settings.
#[derive(Debug, Clone, Copy)]
pub struct Sides {
    /// Pings a second.
    pub rate_hz: f64,
    /// How long, s.
    pub duration_s: f64,
    /// SCHED_FIFO and pinning.
    pub realtime: bool,
    /// The listener's priority (the notifier gets one less).
    pub priority: i32,
    /// The listener's CPU (the daemon's).
    pub daemon_cpu: Option<usize>,
    /// The notifier's CPU (the plant's).
    pub plant_cpu: Option<usize>,
}

/// Samples a slice of the worst-over-time series holds.
const SLICE: usize = 64;

/// The real-time settings of one side: FIFO at `priority` on `cpu` when asked for.
fn settings(opts: &Sides, priority: i32, cpu: Option<usize>) -> RealtimeConfig {
    RealtimeConfig {
        policy: if opts.realtime {
            Policy::Fifo
        } else {
            Policy::Other
        },
        priority,
        cpu,
        lock_memory: false,
        stack_prefault_bytes: 0,
        timer_slack_ns: opts.realtime.then_some(1),
        cpu_dma_latency_us: None,
        require_rt: false,
    }
}

/// A stamped sample, the rest zero.
fn stamped(sequence: u64) -> SensorSample {
    SensorSample {
        sequence,
        timestamp_ns: now_ns(),
        plant_time_s: 0.0,
        position_m: 0.0,
        velocity_m_per_s: 0.0,
        belt_speed_m_per_s: 0.0,
        measured_friction_n: 0.0,
        flags: 0,
        reserved: 0,
    }
}

/// One window of the ping, `name` in round `round`: each wake-up is a "wake-up" of the
/// run, from the stamp to the listener's thread running with the sample in hand.
pub fn event_ping(opts: &Sides, name: &str, round: u32) -> anyhow::Result<Run> {
    let instance = format!("measure-{}-{name}-{round}", std::process::id());
    let samples = (opts.duration_s * opts.rate_hz).round() as u64;
    let (ready, done) = (AtomicBool::new(false), AtomicBool::new(false));
    let (period_ns, plant_cpu) = ((1e9 / opts.rate_hz).round() as u64, opts.plant_cpu);
    let (waked, over_time) =
        std::thread::scope(|scope| -> anyhow::Result<(Latency, Vec<(u64, u64)>)> {
            // Each side's ports live on its thread.
            let listener = scope.spawn(|| -> anyhow::Result<(Latency, Vec<(u64, u64)>)> {
                let daemon = DaemonEndpoint::open_daemon(&instance);
                ready.store(true, Ordering::Release);
                let daemon = daemon?;
                let _rt =
                    tribo_rt::realtime::apply(&settings(opts, opts.priority, opts.daemon_cpu));
                let mut woken = Latency::new();
                // The worst of each slice of SLICE samples, at the slice's first stamp.
                let mut over_time: Vec<(u64, u64)> =
                    Vec::with_capacity(samples as usize / SLICE + 1);
                while !done.load(Ordering::Relaxed) {
                    daemon.wait(Duration::from_millis(10))?;
                    while let Some(sample) = daemon.receive()? {
                        let latency = now_ns().saturating_sub(sample.timestamp_ns);
                        woken.record(latency);
                        if sample.sequence.is_multiple_of(SLICE as u64) {
                            over_time.push((sample.timestamp_ns, latency));
                        } else if let Some(slice) = over_time.last_mut() {
                            slice.1 = slice.1.max(latency);
                        }
                    }
                }
                Ok((woken, over_time))
            });
            let sent = (|| -> anyhow::Result<()> {
                while !ready.load(Ordering::Acquire) {
                    std::thread::sleep(Duration::from_millis(1));
                }
                let plant = PlantEndpoint::open_plant(&instance)?;
                let since = std::time::Instant::now();
                while !plant.peer_connected() {
                    anyhow::ensure!(
                        since.elapsed() < Duration::from_secs(10),
                        "the ping's listener did not connect"
                    );
                    std::thread::sleep(Duration::from_millis(1));
                }
                let _rt = tribo_rt::realtime::apply(&settings(opts, opts.priority - 1, plant_cpu));
                let mut pacer = Pacer::new(period_ns, Overrun::Skip, now_ns());
                for n in 0..samples {
                    pacer.wait();
                    plant.send(stamped(n))?;
                    plant.notify()?;
                }
                std::thread::sleep(Duration::from_millis(20));
                Ok(())
            })();
            done.store(true, Ordering::Relaxed);
            let woken = listener
                .join()
                .map_err(|_| anyhow::anyhow!("the ping's listener panicked"))?;
            sent?;
            woken
        })?;
    let wake_up_ns = waked.percentiles();
    Ok(Run {
        name: name.to_owned(),
        ticks: wake_up_ns.count,
        expected_ticks: samples,
        deadline_misses: 0,
        stale_ticks: 0,
        wake_up_ns,
        period_error_ns: Percentiles::default(),
        compute_ns: Percentiles::default(),
        sensor_age_ns: Percentiles::default(),
        sensor_to_actuator_ns: None,
        sensor_to_actuator_recorded: Vec::new(),
        wake_up_recorded: waked.recorded(),
        wake_up_over_time: over_time,
        over_time_slice_s: SLICE as f64 / opts.rate_hz,
        daemon_config: format!(
            "iceoryx2 event ping on instance {instance}: plant CPU {plant_cpu:?} to daemon CPU {:?}, {} Hz",
            opts.daemon_cpu, opts.rate_hz
        ),
        plant_config: None,
        realtime_granted: serde_json::Value::Null,
    })
}
