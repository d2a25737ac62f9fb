//! The relay notices a patient that is gone: packets it publishes while nobody subscribes to
//! the output key are counted, not silently lost. Real Zenoh peers on loopback.

use std::time::{Duration, Instant};

use netem::{Pipeline, Profile};
use netem_relay::relay::{Relay, RelayConfig};
use teleop_node::clock::MonotonicClock;
use teleop_node::net::{open_session, ZenohOptions};
use zenoh::Wait;

/// A valid surgeon command (the relay drops what does not decode).
fn command(seq: u64) -> Vec<u8> {
    use teleop_protocol::pose::BimanualDelta;
    use teleop_protocol::wire::{Message, SurgeonCommand};
    Message::SurgeonCommand(SurgeonCommand {
        session_id: 1,
        stream_id: 1,
        seq,
        sent_ns: 0,
        flags: 1,
        delta: BimanualDelta::zero(),
    })
    .encode()
}

fn wait_until(mut f: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while !f() && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(10));
    }
    f()
}

#[test]
fn packets_published_with_nobody_subscribed_are_counted() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let relay_session =
        open_session(&ZenohOptions { listen: vec![format!("tcp/127.0.0.1:{port}")], ..Default::default() }).unwrap();
    let peer =
        open_session(&ZenohOptions { connect: vec![format!("tcp/127.0.0.1:{port}")], ..Default::default() }).unwrap();
    let cfg = RelayConfig {
        input_key: "teleop/test/in".into(),
        output_key: "teleop/test/out".into(),
        stats_key: None,
        queue_capacity: 1024,
        trace_out: None,
        express: true,
        realtime_priority: None,
        release_cpu: None,
        record_mcap: None,
    };
    let relay = Relay::start(&relay_session, cfg, Pipeline::new(&Profile::default()), MonotonicClock::new()).unwrap();
    let sender = peer.declare_publisher("teleop/test/in").wait().unwrap();
    // Nobody listens on the output: the relay publishes into the void, and counts it.
    assert!(wait_until(|| sender.matching_status().wait().is_ok_and(|m| m.matching())));
    for i in 0..50 {
        sender.put(command(i)).wait().unwrap();
    }
    assert!(wait_until(|| relay.report().published == 50), "{:?}", relay.report());
    assert_eq!(relay.report().published_without_subscriber, 50);
    // A subscriber comes: what follows is delivered and no longer counted as lost.
    let got = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let g = got.clone();
    let _sub = peer
        .declare_subscriber("teleop/test/out")
        .callback(move |_| {
            g.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    for i in 50..100 {
        sender.put(command(i)).wait().unwrap();
    }
    assert!(wait_until(|| got.load(std::sync::atomic::Ordering::Relaxed) == 50));
    let r = relay.stop().unwrap();
    assert_eq!(r.published, 100);
    assert_eq!(r.published_without_subscriber, 50, "{r:?}");
}
