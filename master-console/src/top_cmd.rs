//! `master-console top`: the dashboard process (`master_console::dashboard`). It subscribes
//! to the session's mode events, feedback and relay statistics and prints a line a second
//! (`--plain`; a terminal UI is not built yet). With `--allow-reset`, `r` + Enter sends the
//! surgeon's reset and `a` + Enter the abort, through the console's own
//! [`Requests`](crate::surgeon_requests::Requests).

use std::io::BufRead;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Result};
use clap::Args;
use master_console::dashboard::Dashboard;
use teleop_node::cli::ZenohArgs;
use teleop_node::clock::{Clock, MonotonicClock};
use teleop_node::net::open_session;
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::wire::{Message, TransitionReason};
use zenoh::Wait;

use crate::surgeon_requests::{Acks, Requests};

#[derive(Args)]
pub struct TopArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    session: u32,
    /// Print one line a second, starting with the patient's mode (the only view so far).
    #[arg(long)]
    plain: bool,
    /// Let `r` + Enter send the surgeon's reset and `a` + Enter the abort of the autonomy.
    #[arg(long)]
    allow_reset: bool,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

pub fn run(a: TopArgs) -> Result<()> {
    if !a.plain {
        return Err(anyhow!("only the plain view exists so far: run `master-console top --plain`"));
    }
    let keys = SessionKeys::new(a.session);
    let session = open_session(&a.zenoh.options())?;
    let clock = MonotonicClock::new();
    let dash = Arc::new(Mutex::new(Dashboard::default()));
    let acks: Arc<Mutex<Acks>> = Arc::default();
    let subs = subscribe(&session, &keys, a.session, &dash, &acks, clock)?;
    let reset_pub =
        session.declare_publisher(keys.reset.clone()).wait().map_err(|e| anyhow!("publisher {}: {e}", keys.reset))?;
    let abort_pub =
        session.declare_publisher(keys.abort.clone()).wait().map_err(|e| anyhow!("publisher {}: {e}", keys.abort))?;
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst))?;
    let typed: Arc<Mutex<Vec<char>>> = Arc::default();
    if a.allow_reset {
        let typed = typed.clone();
        std::thread::Builder::new().name("keys".into()).spawn(move || {
            for line in std::io::stdin().lock().lines().map_while(Result::ok) {
                if let (Some(c), Ok(mut t)) = (line.trim().chars().next(), typed.lock()) {
                    t.push(c.to_ascii_lowercase());
                }
            }
        })?;
    }
    let mut requests = Requests::new(crate::new_stream_id());
    let end_ns = a.duration_s.map(|d| (d.max(0.0) * 1e9) as u64);
    let mut next_line_ns = 0u64;
    while !stop.load(Ordering::SeqCst) && end_ns.is_none_or(|e| clock.now_ns() < e) {
        let now = clock.now_ns();
        let mode = dash.lock().ok().and_then(|d| d.mode());
        for c in typed.lock().map(|mut t| std::mem::take(&mut *t)).unwrap_or_default() {
            match c {
                'r' => requests.reset.request(),
                'a' => requests.abort.request(),
                _ => {}
            }
        }
        let seen = acks.lock().map(|k| *k).unwrap_or_default();
        requests.poll(a.session, now, (mode, seen), [&reset_pub, &abort_pub], None);
        if now >= next_line_ns {
            next_line_ns = now + 1_000_000_000;
            if let Ok(d) = dash.lock() {
                println!("{}", d.plain_line(now, a.allow_reset));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(subs);
    let (mode_events, feedback) = dash.lock().map(|d| (d.mode_events, d.feedback)).unwrap_or_default();
    tracing::info!(
        mode_events,
        feedback,
        resets = requests.reset.requested,
        resets_acknowledged = requests.reset.acknowledged,
        "top done"
    );
    Ok(())
}

type Subscribers = Vec<zenoh::pubsub::Subscriber<()>>;

/// Mode events, feedback and relay statistics into the dashboard; acknowledgements counted
/// (resets, aborts) for the retried requests.
fn subscribe(
    session: &zenoh::Session,
    keys: &SessionKeys,
    session_id: u32,
    dash: &Arc<Mutex<Dashboard>>,
    acks: &Arc<Mutex<Acks>>,
    clock: MonotonicClock,
) -> Result<Subscribers> {
    let (d, k) = (dash.clone(), acks.clone());
    let mode = session
        .declare_subscriber(keys.mode.clone())
        .callback(move |s| {
            if let Ok(Message::ModeEvent(e)) = Message::decode(&s.payload().to_bytes()) {
                if e.session_id != session_id {
                    return;
                }
                if let Ok(mut k) = k.lock() {
                    match e.reason {
                        TransitionReason::SurgeonReset => k.resets += 1,
                        TransitionReason::SurgeonAbort => k.aborts += 1,
                        _ => {}
                    }
                }
                if let Ok(mut d) = d.lock() {
                    d.on_mode_event(clock.now_ns(), &e);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.mode))?;
    let d = dash.clone();
    let feedback = session
        .declare_subscriber(keys.feedback.clone())
        .callback(move |s| {
            if let Ok(Message::RobotFeedback(f)) = Message::decode(&s.payload().to_bytes()) {
                if let (true, Ok(mut d)) = (f.session_id == session_id, d.lock()) {
                    d.on_feedback(clock.now_ns(), &f);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.feedback))?;
    let d = dash.clone();
    let stats = session
        .declare_subscriber(keys.netem_stats.clone())
        .callback(move |s| {
            let v: Option<serde_json::Value> = serde_json::from_slice(&s.payload().to_bytes()).ok();
            if let (Some(v), Ok(mut d)) = (v, d.lock()) {
                d.on_relay_stats(&v);
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.netem_stats))?;
    Ok(vec![mode, feedback, stats])
}
