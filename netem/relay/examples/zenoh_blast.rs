//! Diagnostic: blast N messages sender → receiver over Zenoh on loopback (no relay) and count
//! what arrives, with and without `express`, to separate Zenoh's behaviour from the relay's.
//! `cargo run --release -p netem --example zenoh_blast -- 300000`

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use teleop_node::net::{open_session, ZenohOptions};
use zenoh::Wait;

fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(300_000);
    let ports: Vec<u16> = (0..2)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).unwrap_or(0))
        .collect();
    let ep = |p: u16| format!("tcp/127.0.0.1:{p}");
    let rx = open_session(&ZenohOptions { listen: vec![ep(ports[0])], ..Default::default() }).expect("rx");
    let tx =
        open_session(&ZenohOptions { listen: vec![ep(ports[1])], connect: vec![ep(ports[0])], ..Default::default() })
            .expect("tx");
    for express in [true, false] {
        let key = format!("blast/{express}");
        let got = Arc::new(AtomicU64::new(0));
        let g = got.clone();
        let _sub = rx
            .declare_subscriber(key.clone())
            .callback(move |_| {
                g.fetch_add(1, Ordering::Relaxed);
            })
            .wait()
            .expect("sub");
        let publ = tx
            .declare_publisher(key)
            .express(express)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .expect("pub");
        std::thread::sleep(Duration::from_millis(500));
        let msg = vec![0u8; 88];
        let t0 = Instant::now();
        let mut put_errors = 0u64;
        for _ in 0..n {
            put_errors += u64::from(publ.put(msg.clone()).wait().is_err());
        }
        if put_errors > 0 {
            eprintln!("{put_errors} puts failed");
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        while got.load(Ordering::Relaxed) < n && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "express={express}: {} of {n} delivered, {:.0} msg/s (send+drain {:.2} s)",
            got.load(Ordering::Relaxed),
            got.load(Ordering::Relaxed) as f64 / dt,
            dt
        );
    }
}
