//! The ping-pong both IPC benches run: tribo's protocol (`Endpoint`, 64-byte samples,
//! attribute-checked services) and a bare iceoryx2 publish-subscribe ping-pong of the same
//! payload size, each with an echoing peer thread of its own iceoryx2 node, busy-polling or
//! blocking on wake-ups.

#![allow(missing_docs, dead_code)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use tribo_protocol::{ActuatorSample, SensorSample};
use tribo_rt::ipc::{DaemonEndpoint, PlantEndpoint};

/// A bare payload of the same size as tribo's samples.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("bench::Payload64")]
struct Payload64 {
    words: [u64; 8],
}

/// Stops the echoing peer thread when the measuring closure is dropped, so a spinning
/// peer never competes with the next benchmark, and waits for it: a peer still running
/// when the process exits would leave its iceoryx2 node's files behind.
struct StopOnDrop {
    stop: Arc<AtomicBool>,
    peer: Option<std::thread::JoinHandle<()>>,
}

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(peer) = self.peer.take() {
            let _ = peer.join();
        }
    }
}

#[derive(Clone, Copy, PartialEq)]
pub enum Wait {
    Spin,
    Event,
}

fn sensor(n: u64) -> SensorSample {
    SensorSample {
        sequence: n,
        timestamp_ns: n,
        plant_time_s: 0.0,
        position_m: 0.0,
        velocity_m_per_s: 0.0,
        belt_speed_m_per_s: 0.3,
        measured_friction_n: f64::NAN,
        flags: 0,
        reserved: 0,
    }
}

/// Whether a peer echoes. A resting peer blocks on a condition variable, so that it takes
/// no time from the peer that is measured on the same CPU.
#[derive(Default)]
pub struct Gate {
    on: AtomicBool,
    lock: Mutex<()>,
    changed: Condvar,
}

impl Gate {
    pub fn set(&self, on: bool) {
        let _held = self.lock.lock().unwrap();
        self.on.store(on, Ordering::Relaxed);
        self.changed.notify_all();
    }

    /// Runs `measure` with the gate on, so that its peer echoes for that long only.
    pub fn open_for<T>(&self, measure: impl FnOnce() -> T) -> T {
        self.set(true);
        let out = measure();
        self.set(false);
        out
    }

    fn is_on(&self) -> bool {
        self.on.load(Ordering::Relaxed)
    }
}

/// How a peer runs: pinned to `cpu` when given, echoing only while its gate is on.
#[derive(Clone)]
pub struct Peer {
    pub cpu: Option<usize>,
    pub gate: Arc<Gate>,
}

impl Peer {
    /// Always echoing, wherever the scheduler puts it.
    pub fn always() -> Self {
        let gate = Gate::default();
        gate.set(true);
        Self {
            cpu: None,
            gate: Arc::new(gate),
        }
    }

    /// Pinned to `cpu` when given, echoing once its gate is set.
    pub fn gated(cpu: Option<usize>) -> Self {
        Self {
            cpu,
            gate: Arc::default(),
        }
    }

    fn start(&self) -> Option<tribo_rt::realtime::Guard> {
        pin(self.cpu)
    }

    /// False while the peer should echo; otherwise it blocks until its gate opens (or 10 ms
    /// pass, so that it sees a stop) and returns true.
    fn rest(&self) -> bool {
        if self.gate.is_on() {
            return false;
        }
        let held = self.gate.lock.lock().unwrap();
        let _ = self
            .gate
            .changed
            .wait_timeout_while(held, Duration::from_millis(10), |_| !self.gate.is_on())
            .unwrap();
        true
    }
}

/// Pins the calling thread to `cpu` (nothing else), when given.
pub fn pin(cpu: Option<usize>) -> Option<tribo_rt::realtime::Guard> {
    let cpu = cpu?;
    let request = tribo_rt::realtime::RealtimeConfig {
        policy: tribo_rt::realtime::Policy::Other,
        priority: 0,
        cpu: Some(cpu),
        lock_memory: false,
        stack_prefault_bytes: 0,
        timer_slack_ns: None,
        cpu_dma_latency_us: None,
        require_rt: false,
    };
    tribo_rt::realtime::apply(&request)
        .ok()
        .map(|(guard, _)| guard)
}

pub fn tribo_round_trips(wait: Wait, tag: &str, peer: Peer) -> impl FnMut(u64) -> Duration {
    let instance = format!("bench-{}-{tag}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let peer_stop = Arc::clone(&stop);
    let peer_instance = instance.clone();
    let echo = std::thread::spawn(move || {
        let _pinned = peer.start();
        let ep = DaemonEndpoint::open_daemon(&peer_instance).unwrap();
        while !peer_stop.load(Ordering::Relaxed) {
            if peer.rest() {
                continue;
            }
            match ep.receive().unwrap() {
                Some(s) => {
                    let answer = ActuatorSample {
                        sequence: s.sequence,
                        sensor_sequence: s.sequence,
                        sensor_timestamp_ns: s.timestamp_ns,
                        send_timestamp_ns: 0,
                        force_n: 1.0,
                        friction_estimate_n: 0.0,
                        model_instance: 0,
                        flags: 0,
                        reserved: 0,
                    };
                    ep.send(answer).unwrap();
                    if wait == Wait::Event {
                        ep.notify().unwrap();
                    }
                }
                None if wait == Wait::Event => ep.wait(Duration::from_millis(10)).unwrap(),
                None => std::hint::spin_loop(),
            }
        }
    });
    let ep = PlantEndpoint::open_plant(&instance).unwrap();
    while !ep.peer_connected() {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut n = 0u64;
    let stop = StopOnDrop {
        stop,
        peer: Some(echo),
    };
    move |iters| {
        let _stop = &stop;
        let start = Instant::now();
        for _ in 0..iters {
            n += 1;
            ep.send(sensor(n)).unwrap();
            if wait == Wait::Event {
                ep.notify().unwrap();
            }
            loop {
                if let Some(a) = ep.receive().unwrap()
                    && a.sensor_sequence == n
                {
                    break;
                }
                if wait == Wait::Event {
                    ep.wait(Duration::from_millis(10)).unwrap();
                } else {
                    std::hint::spin_loop();
                }
            }
        }
        start.elapsed()
    }
}

struct Bare {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, Payload64, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, Payload64, ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    _node: Node<ipc::Service>,
}

fn bare(prefix: &str, out: &str, inp: &str) -> Bare {
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let pubsub = |name: &str| {
        node.service_builder(&format!("{prefix}/{name}").as_str().try_into().unwrap())
            .publish_subscribe::<Payload64>()
            .open_or_create()
            .unwrap()
    };
    let event = |name: &str| {
        node.service_builder(
            &format!("{prefix}/{name}-event")
                .as_str()
                .try_into()
                .unwrap(),
        )
        .event()
        .open_or_create()
        .unwrap()
    };
    let listener = event(inp).listener_builder().create().unwrap();
    let subscriber = pubsub(inp).subscriber_builder().create().unwrap();
    let publisher = pubsub(out).publisher_builder().create().unwrap();
    let notifier = event(out).notifier_builder().create().unwrap();
    Bare {
        publisher,
        subscriber,
        notifier,
        listener,
        _node: node,
    }
}

pub fn bare_round_trips(wait: Wait, tag: &str, peer: Peer) -> impl FnMut(u64) -> Duration {
    bare_round_trips_with(wait, tag, peer, || {})
}

/// Bare round trips with `work` done between an answer and the next send, as a lockstep
/// plant steps its period there.
pub fn bare_round_trips_with(
    wait: Wait,
    tag: &str,
    peer: Peer,
    mut work: impl FnMut(),
) -> impl FnMut(u64) -> Duration {
    let prefix = format!("bench-bare-{}-{tag}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let peer_stop = Arc::clone(&stop);
    let peer_prefix = prefix.clone();
    let echo = std::thread::spawn(move || {
        let _pinned = peer.start();
        let b = bare(&peer_prefix, "pong", "ping");
        while !peer_stop.load(Ordering::Relaxed) {
            if peer.rest() {
                continue;
            }
            match b.subscriber.receive().unwrap() {
                Some(s) => {
                    let v = *s;
                    b.publisher
                        .loan_uninit()
                        .unwrap()
                        .write_payload(v)
                        .send()
                        .unwrap();
                    if wait == Wait::Event {
                        b.notifier.notify().unwrap();
                    }
                }
                None if wait == Wait::Event => {
                    b.listener
                        .timed_wait(|_| {}, Duration::from_millis(10))
                        .unwrap();
                }
                None => std::hint::spin_loop(),
            }
        }
    });
    let b = bare(&prefix, "ping", "pong");
    std::thread::sleep(Duration::from_millis(200));
    let mut n = 0u64;
    let stop = StopOnDrop {
        stop,
        peer: Some(echo),
    };
    move |iters| {
        let _stop = &stop;
        let start = Instant::now();
        for _ in 0..iters {
            n += 1;
            b.publisher
                .loan_uninit()
                .unwrap()
                .write_payload(Payload64 { words: [n; 8] })
                .send()
                .unwrap();
            if wait == Wait::Event {
                b.notifier.notify().unwrap();
            }
            loop {
                if let Some(s) = b.subscriber.receive().unwrap()
                    && s.words[0] == n
                {
                    break;
                }
                if wait == Wait::Event {
                    b.listener
                        .timed_wait(|_| {}, Duration::from_millis(10))
                        .unwrap();
                } else {
                    std::hint::spin_loop();
                }
            }
            work();
        }
        start.elapsed()
    }
}
