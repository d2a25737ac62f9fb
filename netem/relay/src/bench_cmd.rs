//! `netem-relay bench`: three peers on loopback (sender, relay, receiver). The sender
//! publishes each packet twice, on a direct key and through the relay, so both paths are
//! measured in the same run; then the release timing under a constant delay, then the
//! throughput with the relay express and batched.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use netem::{Pipeline, Profile};
use netem_relay::relay::{Relay, RelayConfig};
use teleop_node::clock::{sleep_until, Clock, MonotonicClock};
use teleop_node::net::{open_session, ZenohOptions};
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{Message, SurgeonCommand};
use teleop_stats::histogram::{LatencyHistogram, Percentiles};
use zenoh::Wait;

use crate::{positive, reserve_release_cpu, BenchArgs};

const KEY_IN: &str = "bench/relay/in";
const KEY_OUT: &str = "bench/relay/out";
const KEY_DIRECT: &str = "bench/direct";

/// The three sessions, what the receiver measured, and the sender's publishers.
struct Rig {
    sessions: [zenoh::Session; 3],
    clock: MonotonicClock,
    direct: Arc<Mutex<LatencyHistogram>>,
    via_relay: Arc<Mutex<LatencyHistogram>>,
    received: Arc<AtomicU64>,
    last_rx_ns: Arc<AtomicU64>,
    _subscribers: [zenoh::pubsub::Subscriber<()>; 2],
    to_relay: zenoh::pubsub::Publisher<'static>,
    direct_pub: zenoh::pubsub::Publisher<'static>,
    /// Puts the bench's sender could not make; reported beside the figures.
    sender_put_errors: AtomicU64,
}

pub(crate) fn bench(a: BenchArgs) -> Result<()> {
    positive("--rate", a.rate)?;
    positive("--seconds", a.seconds)?;
    if !(a.delay_ms >= 0.0 && a.delay_ms.is_finite()) {
        return Err(anyhow!("--delay-ms must be ≥ 0, got {}", a.delay_ms));
    }
    if let Some(cpu) = a.release_cpu {
        reserve_release_cpu(cpu)?;
    }
    let rig = Rig::open()?;
    let n = (a.seconds * a.rate) as u64;
    let (direct, via_relay) = rig.passthrough(&a, n)?;
    let timing = rig.release_timing(&a, n)?;
    let throughput = rig.throughput(&a)?;
    let diff = |r: f64, d: f64| r - d;
    let out = serde_json::json!({
        "sender_put_errors": rig.sender_put_errors.load(Ordering::Relaxed),
        "rate_hz": a.rate,
        "delay_ms": a.delay_ms,
        "profile": a.profile.as_ref().map(|p| p.display().to_string()),
        "realtime_priority": a.realtime,
        "release_cpu": a.release_cpu,
        "seconds": a.seconds,
        "release_error_us": timing.release_error_us,
        "passthrough_added_latency_us": {
            "p50": diff(via_relay.p50, direct.p50), "p90": diff(via_relay.p90, direct.p90),
            "p99": diff(via_relay.p99, direct.p99), "max": diff(via_relay.max, direct.max),
        },
        "direct_latency_us": direct,
        "relay_latency_us": via_relay,
        "throughput_msgs_per_s": throughput.get("relay_batched").and_then(|v| v["msgs_per_s"].as_f64()),
        "throughput": throughput,
    });
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    for s in rig.sessions {
        if let Err(e) = s.close().wait() {
            tracing::warn!(error = %e, "closing a bench session");
        }
    }
    Ok(())
}

/// A relay between the rig's keys with `queue_capacity`, express or batched.
fn relay_config(a: &BenchArgs, queue_capacity: usize, express: bool) -> RelayConfig {
    RelayConfig {
        input_key: KEY_IN.into(),
        output_key: KEY_OUT.into(),
        stats_key: None,
        queue_capacity,
        trace_out: None,
        express,
        realtime_priority: a.realtime,
        release_cpu: a.release_cpu,
        record_mcap: None,
    }
}

fn encode(seq: u64, sent_ns: u64) -> Vec<u8> {
    Message::SurgeonCommand(SurgeonCommand {
        session_id: 0,
        stream_id: 1,
        seq,
        sent_ns,
        flags: 1,
        delta: BimanualDelta::zero(),
    })
    .encode()
}

impl Rig {
    /// Three peers on free loopback ports, the receiver's subscribers, the sender's publishers.
    fn open() -> Result<Self> {
        let ports: Vec<u16> = (0..3)
            .map(|_| std::net::TcpListener::bind("127.0.0.1:0").map(|l| l.local_addr().map(|a| a.port())))
            .collect::<std::io::Result<std::io::Result<Vec<u16>>>>()??;
        let ep = |p: u16| format!("tcp/127.0.0.1:{p}");
        let receiver = open_session(&ZenohOptions { listen: vec![ep(ports[0])], ..Default::default() })?;
        let relay = open_session(&ZenohOptions {
            listen: vec![ep(ports[1])],
            connect: vec![ep(ports[0])],
            ..Default::default()
        })?;
        let sender = open_session(&ZenohOptions {
            listen: vec![ep(ports[2])],
            connect: vec![ep(ports[0]), ep(ports[1])],
            ..Default::default()
        })?;
        let clock = MonotonicClock::new();
        let (direct, via_relay) = (Arc::default(), Arc::default());
        let (received, last_rx_ns) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        let sub = |key: &str, h: &Arc<Mutex<LatencyHistogram>>| {
            let (h, rc, last) = (h.clone(), received.clone(), last_rx_ns.clone());
            receiver
                .declare_subscriber(key.to_string())
                .callback(move |s| {
                    let now = clock.now_ns();
                    rc.fetch_add(1, Ordering::Relaxed);
                    last.store(now, Ordering::Relaxed);
                    if let Ok(Message::SurgeonCommand(c)) = Message::decode(&s.payload().to_bytes()) {
                        if let (true, Ok(mut h)) = (c.sent_ns > 0, h.lock()) {
                            h.record_ns(now.saturating_sub(c.sent_ns));
                        }
                    }
                })
                .wait()
                .map_err(|e| anyhow!("bench subscriber {key}: {e}"))
        };
        let subscribers = [sub(KEY_DIRECT, &direct)?, sub(KEY_OUT, &via_relay)?];
        let to_relay = sender
            .declare_publisher(KEY_IN)
            .express(true)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        let direct_pub = sender.declare_publisher(KEY_DIRECT).express(true).wait().map_err(|e| anyhow!("{e}"))?;
        std::thread::sleep(Duration::from_millis(500)); // let the three peers connect
        Ok(Self {
            sessions: [sender, relay, receiver],
            clock,
            direct,
            via_relay,
            received,
            last_rx_ns,
            _subscribers: subscribers,
            to_relay,
            direct_pub,
            sender_put_errors: AtomicU64::new(0),
        })
    }

    fn relay_session(&self) -> &zenoh::Session {
        &self.sessions[1]
    }

    fn count(&self, r: zenoh::Result<()>) {
        if r.is_err() {
            self.sender_put_errors.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A fresh relay's subscriber takes a moment to reach the sender; until then its packets
    /// have no route. Waits for the route before each phase.
    fn wait_route(p: &zenoh::pubsub::Publisher<'_>) {
        let until = Instant::now() + Duration::from_secs(5);
        while !p.matching_status().wait().map(|m| m.matching()).unwrap_or(false) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(100)); // and the relay's own output route
    }

    /// `n` packets at `--rate` through the relay (and on the direct key too if `both`).
    fn paced(&self, a: &BenchArgs, n: u64, both: bool) {
        let period_ns = (1e9 / a.rate) as u64;
        let t0 = self.clock.now_ns();
        for i in 0..n {
            // No spin: the sender must not take a core from the relay it measures. Its own
            // pacing jitter does not enter the release error (measured per packet).
            sleep_until(self.clock.instant_at(t0 + i * period_ns), 0);
            if both {
                self.count(self.direct_pub.put(encode(i, self.clock.now_ns())).wait());
            }
            self.count(self.to_relay.put(encode(i, self.clock.now_ns())).wait());
        }
        std::thread::sleep(Duration::from_millis(200) + Duration::from_secs_f64(a.delay_ms / 1e3));
    }

    /// 1. Pass-through: both paths, same packets, same run.
    fn passthrough(&self, a: &BenchArgs, n: u64) -> Result<(Percentiles, Percentiles)> {
        eprintln!("bench: pass-through latency, {n} packets at {} Hz…", a.rate);
        let config = relay_config(a, 65_536, true);
        let relay = Relay::start(self.relay_session(), config, Pipeline::new(&Profile::default()), self.clock)?;
        Self::wait_route(&self.to_relay);
        self.paced(a, n, true);
        relay.stop()?;
        let direct = self.direct.lock().map(|h| h.percentiles_us()).unwrap_or_default();
        Ok((direct, self.via_relay.lock().map(|h| h.percentiles_us()).unwrap_or_default()))
    }

    /// 2. Release timing with a constant delay.
    fn release_timing(&self, a: &BenchArgs, n: u64) -> Result<netem_relay::relay::RelayReport> {
        let delayed = match &a.profile {
            Some(path) => {
                eprintln!("bench: release timing, profile {}…", path.display());
                Profile::load(path)?
            }
            None => {
                eprintln!("bench: release timing, delay {} ms…", a.delay_ms);
                Profile::parse(&format!("[delay]\nmodel = \"constant\"\nbase_ms = {}\n", a.delay_ms))?
            }
        };
        let relay =
            Relay::start(self.relay_session(), relay_config(a, 65_536, true), Pipeline::new(&delayed), self.clock)?;
        Self::wait_route(&self.to_relay);
        self.paced(a, n, false);
        Ok(relay.stop()?)
    }

    /// 3. Throughput: pass-through, the sender batching, the relay express and batched.
    fn throughput(&self, a: &BenchArgs) -> Result<serde_json::Map<String, serde_json::Value>> {
        let blast = self.sessions[0]
            .declare_publisher(KEY_IN)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        let mut throughput = serde_json::Map::new();
        for express in [true, false] {
            eprintln!("bench: throughput, {} messages, relay express={express}…", a.throughput_messages);
            let config = relay_config(a, 1 << 20, express);
            let relay = Relay::start(self.relay_session(), config, Pipeline::new(&Profile::default()), self.clock)?;
            Self::wait_route(&blast);
            let before = self.received.load(Ordering::Relaxed);
            let msg = encode(0, 0);
            let t0_ns = self.clock.now_ns();
            for _ in 0..a.throughput_messages {
                self.count(blast.put(msg.clone()).wait());
            }
            let deadline = Instant::now() + Duration::from_secs(10);
            while self.received.load(Ordering::Relaxed) - before < a.throughput_messages && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(1));
            }
            // First send to last delivery.
            let elapsed = self.last_rx_ns.load(Ordering::Relaxed).saturating_sub(t0_ns) as f64 / 1e9;
            let got = self.received.load(Ordering::Relaxed) - before;
            let report = relay.stop()?;
            throughput.insert(
                if express { "relay_express".into() } else { "relay_batched".into() },
                serde_json::json!({"msgs_per_s": got as f64 / elapsed, "delivered": got, "sent": a.throughput_messages,
                    "relay_received": report.stats.received}),
            );
        }
        Ok(throughput)
    }
}
