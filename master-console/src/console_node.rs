//! The live console node (`stream` and `replay`): the shell around the sans-IO
//! [`ConsoleSender`]. It opens the Zenoh session and the recording, follows the patient's
//! feedback and mode events (callbacks into [`Observed`]), sleeps until each planned packet's
//! time, puts what the sender returns (the command, the surgeon's requests), publishes the
//! round-trip status and prints the exit statistics.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use master_console::patient_mode::{Observation, PatientModeTracker};
use master_console::requests::Acks;
use master_console::round_trip::RoundTrips;
use master_console::sender::{Clocks, ConsoleSender, Planned, RequestSchedule, Seen, Step};
use serde_json::json;
use teleop_node::cli::ZenohArgs;
use teleop_node::clock::{sleep_until, unix_time_ns, Clock, MonotonicClock};
use teleop_node::net::{open_session, SubscriberPresence};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::status::CONSOLE_STATUS_PERIOD_MS;
use teleop_protocol::wire::{Message, Mode, TransitionReason};
use teleop_record::records::{self, CommandRecord, FeedbackRecord, ModeEventRecord, MotionPrimitiveRecord};
use teleop_record::{RecordSender, Recorder, RecorderThread};
use zenoh::Wait;

use crate::live_cmd::KeyRequests;
use crate::surgeon_requests::RequestPublishers;

/// Options of a live console node (stream and replay).
#[derive(clap::Args)]
pub(crate) struct NodeArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    pub session: u32,
    /// Send a reset this many seconds after seeing the patient enter E-Stop.
    #[arg(long, value_name = "SECONDS")]
    pub reset_after_estop_s: Option<f64>,
    /// Send a reset at this time (seconds since streaming started; repeatable).
    #[arg(long, value_name = "SECONDS")]
    pub reset_at_s: Vec<f64>,
    /// Abort the autonomy this many seconds after seeing the patient enter Long-Term Recovery:
    /// the plan stops and E-Stop latches at once. Re-sent every 200 ms until the patient
    /// acknowledges it (its mode event long_term_recovery → e_stop, SurgeonAbort).
    #[arg(long, value_name = "SECONDS")]
    pub abort_after_long_term_s: Option<f64>,
    /// Read the keyboard: `r` + Enter sends a reset (`--source keyboard` has its own keys).
    #[arg(long)]
    pub interactive: bool,
    /// Wait up to this long for a subscriber (relay or patient) before streaming.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub wait_for_subscriber_s: f64,
    /// Record what is sent and received to this MCAP file.
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Write the exit statistics (JSON) to this file as well as stdout.
    #[arg(long, value_name = "FILE")]
    pub stats_out: Option<PathBuf>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// The stream being sent: the planned packets, said as, at rate.
pub(crate) struct Plan {
    pub packets: Box<dyn Iterator<Item = Planned>>,
    pub describe: String,
    pub rate_hz: f64,
}

/// A random, non-zero id for this run (the standard library's per-process random hash keys,
/// mixed with the time and the process id): stream ids and request-id bases.
pub(crate) fn new_stream_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
    h.write_u32(std::process::id());
    h.finish().max(1)
}

/// Streams `plan` until it ends or SIGINT/SIGTERM, then prints (and writes) the statistics.
pub(crate) fn run_node(a: NodeArgs, plan: Plan, keys_asked: KeyRequests) -> Result<()> {
    let schedule = RequestSchedule {
        reset_at_s: a.reset_at_s.clone(),
        reset_after_estop_s: a.reset_after_estop_s,
        abort_after_long_term_s: a.abort_after_long_term_s,
    };
    // This run's stream: a restarted console is a new stream to the patient, not a replay of
    // sequence numbers it has already seen.
    let mut sender = ConsoleSender::new(a.session, new_stream_id(), new_stream_id(), schedule)?;
    tracing::info!(source = %plan.describe, "console starting");
    let keys = SessionKeys::new(a.session);
    let session = open_session(&a.zenoh.options())?;
    let clock = MonotonicClock::new();
    // The recorder thread writes the file; the send loop and the callbacks only hand it
    // records (no disk I/O or lock in the send loop).
    let (record_tx, recorder) = open_recording(&a, &plan, clock)?;
    let shared = Shared { clock, observed: Arc::default(), round_trips: Arc::default(), record_tx };
    let subscribers = shared.subscribe(&session, &keys)?;
    let mut outputs = Outputs::declare(&session, &keys, a.session)?;
    let stop = stop_on_signal_or_key(a.interactive, &keys_asked)?;
    outputs.wait_for_subscriber(a.wait_for_subscriber_s, &stop, &keys.console_cmd);
    let started_ns = clock.now_ns();
    let Plan { packets, describe, rate_hz } = plan;
    let silences = send_loop(packets, &mut sender, &mut outputs, &shared, (&keys_asked, &stop));
    let elapsed_s = (clock.now_ns() - started_ns) as f64 / 1e9;
    // Let the last feedback and mode events arrive before closing.
    std::thread::sleep(Duration::from_millis(200));
    drop(subscribers);
    let mut stats = exit_stats(&a, (&describe, rate_hz), &sender, &outputs, &shared, &keys_asked);
    stats["patient_silences"] = json!(silences);
    stats["duration_s"] = json!(elapsed_s);
    // Close the session first: its callbacks hold recording senders, and the recorder
    // finishes once every sender is gone.
    if let Err(e) = session.close().wait() {
        tracing::warn!(error = %e, "closing the zenoh session");
    }
    stats["records_dropped"] = json!(shared.record_tx.dropped());
    drop(shared);
    if let Some(thread) = recorder {
        let written = thread.finish().context("recording")?;
        tracing::info!(messages = written, "recording closed");
    }
    let text = serde_json::to_string_pretty(&stats)?;
    println!("{text}");
    if let Some(p) = &a.stats_out {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Sleeps until each packet's time and sends what the sender says; returns the patient's
/// silences seen.
fn send_loop(
    packets: Box<dyn Iterator<Item = Planned>>,
    sender: &mut ConsoleSender,
    outputs: &mut Outputs,
    shared: &Shared,
    (keys_asked, stop): (&KeyRequests, &AtomicBool),
) -> u64 {
    let clock = shared.clock;
    let started_ns = clock.now_ns();
    let mut patient_watch = PatientWatch::new();
    for packet in packets {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        sleep_until(clock.instant_at(started_ns + (packet.t_s * 1e9) as u64), 100_000);
        patient_watch.check(&shared.observed, clock.now_ns());
        let seen = shared.observed.seen(keys_asked);
        let step = sender.step(&packet, Clocks { now_ns: clock.now_ns(), wall_ns: unix_time_ns() }, &seen);
        outputs.send(&step, shared);
    }
    patient_watch.silences
}

/// The console's publishers and what their puts counted.
struct Outputs {
    cmd: zenoh::pubsub::Publisher<'static>,
    /// The dashboards' status: the round trips (teleop_protocol::status::ConsoleStatus).
    status: zenoh::pubsub::Publisher<'static>,
    requests: RequestPublishers,
    cmd_presence: SubscriberPresence,
    buf: Vec<u8>,
    next_status_ns: u64,
    sent_without_subscriber: u64,
    send_errors: u64,
    status_publish_errors: u64,
}

impl Outputs {
    fn declare(session: &zenoh::Session, keys: &SessionKeys, session_id: u32) -> Result<Self> {
        // Block, not Zenoh's default drop: the only losses in an experiment are the modelled ones.
        let cmd = session
            .declare_publisher(keys.console_cmd.clone())
            .express(true)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("publisher {}: {e}", keys.console_cmd))?;
        let status = session
            .declare_publisher(keys.console_status.clone())
            .wait()
            .map_err(|e| anyhow!("publisher {}: {e}", keys.console_status))?;
        // A put with no subscriber succeeds and the command is gone: watch for the relay (or a
        // direct patient), say when it goes and comes back, and count what nobody took.
        let cmd_key = keys.console_cmd.clone();
        let cmd_presence = SubscriberPresence::watch(&cmd, move |present| {
            if present {
                tracing::info!(key = %cmd_key, "a subscriber takes the commands again");
            } else {
                tracing::warn!(key = %cmd_key, "nobody subscribes to the commands (relay or patient gone): they are lost and counted");
            }
        })?;
        Ok(Self {
            cmd,
            status,
            requests: RequestPublishers::declare(session, session_id)?,
            cmd_presence,
            buf: Vec::with_capacity(128),
            next_status_ns: 0,
            sent_without_subscriber: 0,
            send_errors: 0,
            status_publish_errors: 0,
        })
    }

    /// Waits for the relay (or a direct patient) to subscribe, so the session starts complete.
    fn wait_for_subscriber(&self, wait_s: f64, stop: &AtomicBool, key: &str) {
        let wait_until = Instant::now() + Duration::from_secs_f64(wait_s.max(0.0));
        loop {
            let matching = self.cmd.matching_status().wait().map(|m| m.matching()).unwrap_or(false);
            if matching || Instant::now() >= wait_until || stop.load(Ordering::SeqCst) {
                if !matching {
                    tracing::warn!(key, "no subscriber yet; streaming anyway");
                }
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Puts the step's command, the status when due and the requests; records them.
    fn send(&mut self, step: &Step, shared: &Shared) {
        let clock = shared.clock;
        self.buf.clear();
        let msg = Message::SurgeonCommand(step.command.clone());
        msg.encode_into(&mut self.buf);
        if !self.cmd_presence.present() {
            self.sent_without_subscriber += 1;
        }
        let sent_at_ns = clock.now_ns();
        if self.cmd.put(self.buf.clone()).wait().is_err() {
            self.send_errors += 1;
        }
        if let Ok(mut rt) = shared.round_trips.lock() {
            rt.on_sent(step.command.seq, sent_at_ns);
            if sent_at_ns >= self.next_status_ns {
                self.next_status_ns = sent_at_ns + CONSOLE_STATUS_PERIOD_MS * 1_000_000;
                let status = serde_json::to_string(&rt.status(step.command.seq)).unwrap_or_default();
                if self.status.put(status).wait().is_err() {
                    self.status_publish_errors += 1;
                }
            }
        }
        let rec = &shared.record_tx;
        rec.send(&records::COMMAND_SENT, clock.now_ns(), CommandRecord::new(&step.command, None));
        // The source's ground-truth motion primitives, when they change.
        if let Some(mp) = step.motion_primitive_changed {
            let arms = mp.iter().map(|m| m.map(|m| m.label().to_string())).collect();
            rec.send(&records::MOTION_PRIMITIVE, clock.now_ns(), MotionPrimitiveRecord { seq: step.command.seq, arms });
        }
        self.requests.put(&step.requests, clock.now_ns(), Some(rec));
    }
}

/// What the callbacks and the send loop share.
struct Shared {
    clock: MonotonicClock,
    observed: Arc<Observed>,
    round_trips: Arc<Mutex<RoundTrips>>,
    record_tx: RecordSender,
}

impl Shared {
    /// The patient's mode events and feedback into [`Observed`], the round trips and the
    /// recording.
    fn subscribe(&self, session: &zenoh::Session, keys: &SessionKeys) -> Result<[zenoh::pubsub::Subscriber<()>; 2]> {
        let (obs, rec, clock) = (self.observed.clone(), self.record_tx.clone(), self.clock);
        let mode = session
            .declare_subscriber(keys.mode.clone())
            .callback(move |s| {
                if let Ok(Message::ModeEvent(e)) = Message::decode(&s.payload().to_bytes()) {
                    obs.on_mode_event(&e, clock.now_ns());
                    rec.send(&records::CONSOLE_MODE_EVENT, clock.now_ns(), ModeEventRecord::from(&e));
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscriber {}: {e}", keys.mode))?;
        let (obs, rec, rt) = (self.observed.clone(), self.record_tx.clone(), self.round_trips.clone());
        let feedback = session
            .declare_subscriber(keys.feedback.clone())
            .callback(move |s| {
                if let Ok(Message::RobotFeedback(f)) = Message::decode(&s.payload().to_bytes()) {
                    if let Ok(mut rt) = rt.lock() {
                        rt.on_feedback(clock.now_ns(), f.mode, f.head_seq);
                    }
                    obs.observe_mode(clock.now_ns(), |m| m.on_feedback(f.robot_time_ns, f.mode));
                    let n = obs.feedback.fetch_add(1, Ordering::Relaxed);
                    if n % 10 == 0 {
                        let record = FeedbackRecord {
                            feedback_seq: f.feedback_seq,
                            mode: f.mode.name().into(),
                            head_seq: f.head_seq,
                            measured_m: f.measured.iter().map(|m| m.position_m.into()).collect(),
                        };
                        rec.send(&records::CONSOLE_FEEDBACK, clock.now_ns(), record);
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscriber {}: {e}", keys.feedback))?;
        Ok([mode, feedback])
    }
}

/// The console's recording (`--record`), its metadata and channels.
fn open_recording(a: &NodeArgs, plan: &Plan, clock: MonotonicClock) -> Result<(RecordSender, Option<RecorderThread>)> {
    let Some(path) = &a.record else { return Ok((RecordSender::disabled(), None)) };
    let mut meta = BTreeMap::new();
    meta.insert("node".into(), "master-console".into());
    meta.insert("session_id".into(), a.session.to_string());
    meta.insert("source".into(), plan.describe.clone());
    meta.insert("software_version".into(), env!("CARGO_PKG_VERSION").into());
    meta.insert("rate_hz".into(), plan.rate_hz.to_string());
    // The recording's log times are the clock's, from Unix time at its epoch.
    let time_offset_ns = unix_time_ns().saturating_sub(clock.now_ns());
    let mut r = Recorder::create(path, time_offset_ns, meta)?;
    r.add_topics(&[
        records::COMMAND_SENT.channel(),
        records::RESET_SENT.channel(),
        records::CONSOLE_MODE_EVENT.channel(),
        records::CONSOLE_FEEDBACK.channel(),
        records::MOTION_PRIMITIVE.channel(),
    ])?;
    let (tx, thread) = RecorderThread::spawn(r)?;
    Ok((tx, Some(thread)))
}

/// A stop flag set by SIGINT/SIGTERM; with `interactive`, a thread reads `r` + Enter from the
/// terminal as a reset.
fn stop_on_signal_or_key(interactive: bool, keys_asked: &KeyRequests) -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst)).context("installing the signal handler")?;
    if interactive {
        let key_reset = keys_asked.reset.clone();
        std::thread::Builder::new().name("keyboard".into()).spawn(move || {
            eprintln!("console: type `r` + Enter to send a reset");
            for line in std::io::stdin().lock().lines().map_while(Result::ok) {
                if line.trim().eq_ignore_ascii_case("r") {
                    key_reset.store(true, Ordering::SeqCst);
                }
            }
        })?;
    }
    Ok(stop)
}

/// The exit statistics (`--stats-out`).
fn exit_stats(
    a: &NodeArgs,
    (describe, rate_hz): (&str, f64),
    sender: &ConsoleSender,
    outputs: &Outputs,
    shared: &Shared,
    keys_asked: &KeyRequests,
) -> serde_json::Value {
    let (observed, requests) = (&shared.observed, &sender.requests);
    json!({
        "session_id": a.session,
        "source": describe,
        "rate_hz": rate_hz,
        "sent": sender.sent(),
        "send_errors": outputs.send_errors,
        "status_publish_errors": outputs.status_publish_errors,
        // Command sent -> the first feedback echoing it, on this console's clock (round_trip).
        "round_trip_ms": shared.round_trips.lock().ok().map(|r| r.summary()),
        "sent_without_subscriber": outputs.sent_without_subscriber,
        "request_send_errors": outputs.requests.send_errors,
        // Requests made, sends (first attempts and retries), acknowledged, dropped as moot.
        "resets_sent": requests.reset.requested,
        "reset_attempts": requests.reset.attempts,
        "resets_acknowledged": requests.reset.acknowledged,
        "resets_moot": requests.reset.moot,
        "resets_pending_at_exit": requests.reset.is_pending(),
        "aborts_sent": requests.abort.requested,
        "abort_attempts": requests.abort.attempts,
        "aborts_acknowledged": requests.abort.acknowledged,
        "feedback_received": observed.feedback.load(Ordering::Relaxed),
        "mode_events_received": observed.mode_events.load(Ordering::Relaxed),
        "estop_entries_seen": observed.estop_entries.load(Ordering::Relaxed),
        "live_keys_ignored_while_released": keys_asked.ignored_while_released.load(Ordering::Relaxed),
        "last_mode": observed.last_mode().map(|m| m.name()),
        "mode_learned_from_feedback": observed.mode.lock().map(|m| m.feedback_overrides()).unwrap_or(0),
    })
}

/// The patient's 100 Hz feedback silent this long means it may be gone.
const PATIENT_SILENCE_NS: u64 = 1_000_000_000;

/// Watches the patient's feedback: says when it falls silent and when it is back, forgets
/// the last mode while silent (it is not known any more), and counts the silences.
struct PatientWatch {
    last_count: u64,
    last_change_ns: Option<u64>,
    silent: bool,
    silences: u64,
}

impl PatientWatch {
    fn new() -> Self {
        Self { last_count: 0, last_change_ns: None, silent: false, silences: 0 }
    }

    fn check(&mut self, observed: &Observed, now_ns: u64) {
        let count = observed.feedback.load(Ordering::Relaxed);
        let since = *self.last_change_ns.get_or_insert(now_ns);
        if count != self.last_count {
            if self.silent {
                tracing::info!("the patient's feedback is back");
            }
            (self.last_count, self.last_change_ns, self.silent) = (count, Some(now_ns), false);
        } else if !self.silent && count > 0 && now_ns.saturating_sub(since) >= PATIENT_SILENCE_NS {
            self.silent = true;
            self.silences += 1;
            if let Ok(mut m) = observed.mode.lock() {
                m.forget();
            }
            tracing::warn!(
                silent_s = PATIENT_SILENCE_NS as f64 / 1e9,
                "no feedback from the patient: it may be gone; its mode is unknown"
            );
        }
    }
}

/// What the callbacks saw of the patient. Times are on the console's clock, ns.
#[derive(Default)]
struct Observed {
    feedback: AtomicU64,
    mode_events: AtomicU64,
    estop_entries: AtomicU64,
    /// The patient's mode from its mode events and its feedback (`patient_mode`).
    mode: Mutex<PatientModeTracker>,
    estop_entered_ns: Mutex<Option<u64>>,
    /// When the patient last entered Long-Term Recovery.
    long_term_entered_ns: Mutex<Option<u64>>,
    /// Mode events that acknowledge a reset (reason SurgeonReset) or an abort.
    resets_acknowledged: AtomicU64,
    aborts_acknowledged: AtomicU64,
}

impl Observed {
    /// The patient's mode as last known.
    fn last_mode(&self) -> Option<Mode> {
        self.mode.lock().ok().and_then(|m| m.mode())
    }

    /// What the sender needs now; takes the keys' requests.
    fn seen(&self, keys_asked: &KeyRequests) -> Seen {
        Seen {
            mode: self.last_mode(),
            estop_entered_ns: self.estop_entered_ns.lock().ok().and_then(|t| *t),
            long_term_entered_ns: self.long_term_entered_ns.lock().ok().and_then(|t| *t),
            acks: Acks {
                resets: self.resets_acknowledged.load(Ordering::SeqCst),
                aborts: self.aborts_acknowledged.load(Ordering::SeqCst),
            },
            key_reset: keys_asked.reset.swap(false, Ordering::SeqCst),
            key_abort: keys_asked.abort.swap(false, Ordering::SeqCst),
        }
    }

    fn on_mode_event(&self, e: &teleop_protocol::wire::ModeEvent, now_ns: u64) {
        self.mode_events.fetch_add(1, Ordering::Relaxed);
        if Mode::is_short_term_excursion(e.from, e.to) {
            tracing::debug!(from = e.from.name(), to = e.to.name(), reason = ?e.reason, "patient mode change");
        } else {
            tracing::info!(from = e.from.name(), to = e.to.name(), reason = ?e.reason, "patient mode change");
        }
        self.observe_mode(now_ns, |m| m.on_event(e.time_ns, e.to));
        if e.to == Mode::LongTermRecovery {
            if let Ok(mut t) = self.long_term_entered_ns.lock() {
                *t = Some(now_ns);
            }
        }
        if e.reason == TransitionReason::SurgeonAbort {
            self.aborts_acknowledged.fetch_add(1, Ordering::SeqCst);
            tracing::warn!("the patient acknowledged the abort: the autonomy stopped");
        }
        if e.reason == TransitionReason::SurgeonReset {
            self.resets_acknowledged.fetch_add(1, Ordering::SeqCst);
        }
    }

    /// Feeds one observation of the patient's mode to the tracker; an entry into E-Stop
    /// (said by an event or, when its event was lost, by the feedback) starts the reset clock.
    fn observe_mode(&self, now_ns: u64, observe: impl FnOnce(&mut PatientModeTracker) -> Observation) {
        let Ok(mut tracker) = self.mode.lock() else { return };
        if observe(&mut tracker) == Observation::EnteredEStop {
            self.estop_entries.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut t) = self.estop_entered_ns.lock() {
                *t = Some(now_ns);
            }
            tracing::warn!("patient is in E-STOP: a surgeon reset is needed to resume");
        }
    }
}
