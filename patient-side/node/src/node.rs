//! The live patient node: the thin shell around the sans-IO core.
//!
//! Threads:
//! - Zenoh callbacks decode packets and hand them, time-stamped, to the control thread;
//! - **control** (1 kHz): recovery controller → Cartesian reference and envelope → setpoint;
//! - **robot** (1 kHz): IK + joint PD + joint dynamics of both simulated PSMs;
//! - **feedback** (100 Hz): publishes robot feedback (with the latched mode), records poses
//!   and state;
//! - **mode-events**: publishes every mode transition reliably (congestion control Block
//!   here, never in the control loop); a failed put is counted;
//! - **recognizer** and **predictor** (30 Hz, `SCHED_IDLE`): the learned models, off the
//!   control thread (`live_recognizer`, `live_predictor`); their outputs reach the loop
//!   through slots it takes without waiting, and it records what it took, for resim;
//! - **recorder**: the only thread that touches the MCAP file (no disk I/O in the loops).
//!
//! [`run`] is these phases in order: recording, Zenoh inputs, the robot, feedback and mode
//! threads, the control loop, then the join and the summary.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use patient_core::context::MotionContext;
use patient_core::controller::{CommandOrigin, ModeTransition, ReceivedCommand, RecoveryController};
use patient_core::horizon::Horizon;
use patient_core::tick_inputs::{
    PlanRequest, RequestKind, SurgeonRequest, TickInputs, PATIENT_TICK, TICK_FORMAT_KEY, TICK_FORMAT_VERSION,
};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::frames::{mode_event_record, world_from_base, ARM_FRAMES, TOOL_FRAMES};
use patient_stack::runtime::{self, LoopIo};
use patient_stack::tick::{PatientLoop, TickOutput};

use crate::loop_timing::LoopTiming;
use crate::plan_worker::{PlanWorker, PlanWorkerOutcome};
use crate::{live_predictor, live_recognizer};
use serde_json::{json, Value};
use teleop_node::clock::{sleep_until, unix_time_ns, Clock, MonotonicClock};
use teleop_node::ingress::{Ingress, Refused};
use teleop_node::net::{open_session, ZenohOptions};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{Message, Mode, ModeEvent, RobotFeedback, ARM_COUNT};
use teleop_protocol::RateLimiter;
use teleop_record::records::{
    self, AnchorArm, AnchorRecord, ArmStateRecord, CommandRecord, ExecutedRecord, LoopStartRecord, MalformedRecord,
    MonitorRecord, PatientStateRecord, ResetRecord,
};
use teleop_record::{frame_transform, pose_in_frame, RecordSender, Recorder, RecorderThread};
use zenoh::Wait;

/// What the node needs to run.
pub struct NodeOptions {
    pub session_id: u32,
    pub config: PatientConfig,
    /// The configuration as text, embedded in the recording.
    pub config_text: String,
    pub zenoh: ZenohOptions,
    /// Subscribe to the console's key instead of the relay's.
    pub direct: bool,
    pub record: Option<PathBuf>,
    pub duration_s: Option<f64>,
}

enum Input {
    Command(ReceivedCommand),
    Request(SurgeonRequest),
}

#[derive(Clone, Copy)]
struct RobotState {
    measured: [ArmPose; ARM_COUNT],
    joints: [[f64; 7]; ARM_COUNT],
}

#[derive(Clone, Copy)]
struct ControlStatus {
    mode: Mode,
    head_seq: u64,
    reference: [ArmPose; ARM_COUNT],
    /// The network monitor's median inter-arrival time, if it has samples.
    command_period_ns: Option<u64>,
    /// `T_switch(k)` now, once the monitor has samples (for the live status).
    t_switch_ns: Option<f64>,
    /// When the newest surgeon command arrived (the loop's clock).
    last_packet_ns: Option<u64>,
}

/// The patient's recording: typed records (`teleop_record::records`), turned into JSON in
/// the recorder thread.
type Recording = RecordSender;

/// Starts the recorder thread when `--record` was given.
fn start_recording(opts: &NodeOptions, time_offset_ns: u64) -> Result<(Recording, Option<RecorderThread>)> {
    let Some(path) = &opts.record else { return Ok((Recording::disabled(), None)) };
    let mut meta = BTreeMap::new();
    meta.insert("node".into(), "patient-side".into());
    meta.insert("session_id".into(), opts.session_id.to_string());
    meta.insert("config_toml".into(), opts.config_text.clone());
    // Every key with the value it ran with (resim reads this; a file may leave keys out).
    meta.insert("config_effective_toml".into(), toml::to_string(&opts.config).unwrap_or_default());
    meta.insert("timer".into(), format!("{:?}", opts.config.timer.kind));
    meta.insert(TICK_FORMAT_KEY.into(), TICK_FORMAT_VERSION.to_string());
    let mut rec = Recorder::create(path, time_offset_ns, meta)?;
    rec.add_topics(&[
        records::COMMAND_RECEIVED.channel(),
        records::COMMAND_EXECUTED.channel(),
        records::PATIENT_MODE_EVENT.channel(),
        PATIENT_TICK.channel(),
        records::LOOP_START.channel(),
        records::PATIENT_RESET.channel(),
        records::PATIENT_STATE.channel(),
        records::ANCHOR.channel(),
        records::MONITOR.channel(),
        records::MALFORMED.channel(),
        records::RECOGNIZED_MP.channel(),
        records::LONG_TERM.channel(),
        records::TOOL_POSE[0].channel(),
        records::TOOL_POSE[1].channel(),
        records::TF.channel(),
    ])?;
    let (sender, thread) = RecorderThread::spawn(rec)?;
    Ok((sender, Some(thread)))
}

/// The Zenoh subscriptions feeding the control thread (kept alive while they are held).
struct Inputs {
    rx: Receiver<Input>,
    malformed: Arc<AtomicU64>,
    /// Resets and aborts refused: malformed, of another kind, or of another session.
    requests_refused: Arc<AtomicU64>,
    /// Inputs the control thread had already stopped taking (only at shutdown).
    undelivered: Arc<AtomicU64>,
    _cmd_sub: zenoh::pubsub::Subscriber<()>,
    _reset_sub: zenoh::pubsub::Subscriber<()>,
    _abort_sub: zenoh::pubsub::Subscriber<()>,
}

/// Subscribes to the surgeon's commands and resets: through the ingress guard, stamp
/// `recv_ns`, record, hand on.
fn subscribe_inputs(
    session: &zenoh::Session,
    keys: [&str; 3],
    session_id: u32,
    clock: MonotonicClock,
    recording: &Recording,
) -> Result<Inputs> {
    let [cmd_key, reset_key, abort_key] = keys;
    let (tx, rx) = mpsc::channel::<Input>();
    let (malformed, requests_refused) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let undelivered = Arc::new(AtomicU64::new(0));
    let (cmd_tx, cmd_undelivered, cmd_rec) = (tx.clone(), undelivered.clone(), recording.clone());
    let ingress = Ingress::counting_into(cmd_key, malformed.clone());
    let cmd_sub = session
        .declare_subscriber(cmd_key.to_string())
        .callback(move |sample| {
            let now = clock.now_ns();
            match ingress.admit(sample.payload(), now, |m| match m {
                Message::SurgeonCommand(command) => Ok(command),
                other => Err(format!("unexpected {:?} on the command key", other.kind())),
            }) {
                Ok((_, command)) => {
                    cmd_rec.send(&records::COMMAND_RECEIVED, now, CommandRecord::new(&command, Some(now)));
                    if cmd_tx.send(Input::Command(ReceivedCommand { recv_ns: now, command })).is_err() {
                        cmd_undelivered.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(Refused { len, error }) => cmd_rec.send(&records::MALFORMED, now, MalformedRecord { len, error }),
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {cmd_key}: {e}"))?;
    let requests =
        RequestInputs { session_id, clock, recording, tx: &tx, undelivered: &undelivered, refused: &requests_refused };
    let reset_sub = requests.subscribe(session, reset_key)?;
    let abort_sub = requests.subscribe(session, abort_key)?;
    Ok(Inputs {
        rx,
        malformed,
        requests_refused,
        undelivered,
        _cmd_sub: cmd_sub,
        _reset_sub: reset_sub,
        _abort_sub: abort_sub,
    })
}

/// What the reset and abort subscribers share.
struct RequestInputs<'a> {
    session_id: u32,
    clock: MonotonicClock,
    recording: &'a Recording,
    tx: &'a mpsc::Sender<Input>,
    undelivered: &'a Arc<AtomicU64>,
    /// Requests refused: malformed, of another kind, or of another session.
    refused: &'a Arc<AtomicU64>,
}

impl RequestInputs<'_> {
    /// Subscribes to the surgeon's resets or aborts on `key` (this session's only): record
    /// each (`/patient/reset`, with its kind) and hand it to the control thread.
    fn subscribe(&self, session: &zenoh::Session, key: &str) -> Result<zenoh::pubsub::Subscriber<()>> {
        let (rec, undelivered, tx) = (self.recording.clone(), self.undelivered.clone(), self.tx.clone());
        let (clock, session_id) = (self.clock, self.session_id);
        let ingress = Ingress::counting_into(key, self.refused.clone());
        session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let now = clock.now_ns();
                let Ok((_, (kind, request_id, time_ns))) = ingress.admit(sample.payload(), now, |m| match m {
                    Message::ResetRequest(r) if r.session_id == session_id => {
                        Ok((RequestKind::Reset, r.request_id, r.time_ns))
                    }
                    Message::AbortRequest(r) if r.session_id == session_id => {
                        Ok((RequestKind::Abort, r.request_id, r.time_ns))
                    }
                    Message::ResetRequest(_) | Message::AbortRequest(_) => Err("a request of another session".into()),
                    other => Err(format!("unexpected {:?} on a request key", other.kind())),
                }) else {
                    return;
                };
                let abort = kind == RequestKind::Abort;
                let record = ResetRecord { request_id: request_id.into(), time_ns, abort };
                rec.send(&records::PATIENT_RESET, now, record);
                if tx.send(Input::Request(SurgeonRequest { request_id, kind })).is_err() {
                    undelivered.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscriber {key}: {e}"))
    }
}

/// State shared between the control, robot and feedback threads.
#[derive(Clone)]
struct Shared {
    stop: Arc<AtomicBool>,
    robot_state: Arc<Mutex<RobotState>>,
    setpoints: Arc<Mutex<[ArmPose; ARM_COUNT]>>,
    status: Arc<Mutex<ControlStatus>>,
    max_ik_error_m: Arc<Mutex<f64>>,
    /// The recognizer's newest output, taken by the control loop (which never waits for it).
    context_slot: Arc<Mutex<Option<MotionContext>>>,
    /// The MP per arm the feedback carries (the latest recognized; `None` until trusted).
    recognized: Arc<Mutex<[Option<MotionPrimitive>; ARM_COUNT]>>,
    /// Resets the controller honoured so far: the learned models empty their windows on each.
    resets_honoured: Arc<AtomicU64>,
    /// The predictor's newest horizon, taken by the control loop (which never waits for it).
    horizon_slot: Arc<Mutex<Option<Horizon>>>,
}

impl Shared {
    /// Everything shared, with the arms at `arm`'s home pose and nothing recognized yet.
    fn at_home(stop: &Arc<AtomicBool>, arm: &SimulatedArm) -> Self {
        let home = arm.measured();
        Self {
            stop: stop.clone(),
            robot_state: Arc::new(Mutex::new(RobotState {
                measured: [home; ARM_COUNT],
                joints: [*arm.joints(); ARM_COUNT],
            })),
            setpoints: Arc::new(Mutex::new([home; ARM_COUNT])),
            status: Arc::new(Mutex::new(ControlStatus {
                mode: Mode::Teleoperation,
                head_seq: 0,
                reference: [home; ARM_COUNT],
                command_period_ns: None,
                t_switch_ns: None,
                last_packet_ns: None,
            })),
            max_ik_error_m: Arc::new(Mutex::new(0.0f64)),
            context_slot: Arc::new(Mutex::new(None)),
            recognized: Arc::new(Mutex::new([None; ARM_COUNT])),
            resets_honoured: Arc::new(AtomicU64::new(0)),
            horizon_slot: Arc::new(Mutex::new(None)),
        }
    }
}

/// The robot thread: both simulated PSMs' IK, joint PD and dynamics at the PD rate, tracking
/// the latest setpoints.
fn spawn_robot(
    cfg: &PatientConfig,
    home: ArmPose,
    clock: MonotonicClock,
    sh: Shared,
) -> Result<std::thread::JoinHandle<LoopTiming>> {
    let rcfg = cfg.robot.clone();
    Ok(std::thread::Builder::new().name("robot-pd".into()).spawn(move || {
        let mut arms = [SimulatedArm::new(rcfg.clone()), SimulatedArm::new(rcfg.clone())];
        let period_ns = rcfg.pd_period_us * 1000;
        let dt_s = period_ns as f64 / 1e9;
        let mut timing = LoopTiming::new(period_ns);
        let mut next = clock.now_ns();
        while !sh.stop.load(Ordering::Relaxed) {
            timing.woke(next, clock.now_ns());
            next += period_ns;
            let sp = sh.setpoints.lock().map(|s| *s).unwrap_or([home; ARM_COUNT]);
            for (a, arm) in arms.iter_mut().enumerate() {
                arm.step(&sp[a], dt_s);
            }
            if let Ok(mut st) = sh.robot_state.lock() {
                for a in 0..ARM_COUNT {
                    st.measured[a] = arms[a].measured();
                    st.joints[a] = *arms[a].joints();
                }
            }
            if let Ok(mut m) = sh.max_ik_error_m.lock() {
                *m = arms.iter().map(|a| a.max_ik_error_m).fold(*m, f64::max);
            }
            let now = clock.now_ns();
            if next < now {
                next = now; // overrun: do not try to catch up in a burst
            }
            sleep_until(clock.instant_at(next), 0);
        }
        timing
    })?)
}

/// What the feedback thread publishes and records.
struct FeedbackOptions {
    session_id: u32,
    period_ns: u64,
    time_offset_ns: u64,
    /// The live status for dashboards ([`teleop_protocol::status`]), published every
    /// `status_every` feedbacks.
    status_pub: zenoh::pubsub::Publisher<'static>,
    status_every: u64,
}

/// The feedback thread: robot feedback (with the latched mode, so a lost mode event heals
/// itself) at the feedback rate, and the recorded state, poses and transforms. Returns the
/// number of feedback messages that could not be published.
fn spawn_feedback(
    publisher: zenoh::pubsub::Publisher<'static>,
    o: FeedbackOptions,
    clock: MonotonicClock,
    sh: Shared,
    recording: Recording,
) -> Result<std::thread::JoinHandle<u64>> {
    Ok(std::thread::Builder::new().name("feedback".into()).spawn(move || {
        let (mut seq, mut failed) = (0u64, 0u64);
        let mut next = clock.now_ns();
        for a in 0..ARM_COUNT {
            let world_from_base = frame_transform(o.time_offset_ns, "world", ARM_FRAMES[a], &world_from_base(a));
            recording.send(&records::TF, 0, world_from_base);
        }
        while !sh.stop.load(Ordering::Relaxed) {
            next += o.period_ns;
            let now = clock.now_ns();
            let st = sh.robot_state.lock().map(|s| *s).ok();
            let cs = sh.status.lock().map(|s| *s).ok();
            let motion_primitive = sh.recognized.lock().map(|r| *r).unwrap_or([None; ARM_COUNT]);
            if let (Some(st), Some(cs)) = (st, cs) {
                let fb = Message::RobotFeedback(RobotFeedback {
                    session_id: o.session_id,
                    feedback_seq: seq,
                    robot_time_ns: now,
                    mode: cs.mode,
                    motion_primitive,
                    head_seq: cs.head_seq,
                    measured: st.measured,
                });
                seq += 1;
                if publisher.put(fb.encode()).wait().is_err() {
                    failed += 1;
                }
                if seq % o.status_every == 0 && o.status_pub.put(live_status(now, &st, &cs)).wait().is_err() {
                    failed += 1;
                }
                record_state(&recording, now, o.time_offset_ns + now, &st, &cs);
            }
            if next < clock.now_ns() {
                next = clock.now_ns();
            }
            sleep_until(clock.instant_at(next), 0);
        }
        failed
    })?)
}

/// The dashboards' status (JSON) from the newest robot state and control status.
fn live_status(now: u64, st: &RobotState, cs: &ControlStatus) -> String {
    let status = teleop_protocol::status::PatientStatus {
        mode: cs.mode.name().into(),
        t_switch_ms: cs.t_switch_ns.map(|t| t / 1e6),
        since_last_packet_ms: cs.last_packet_ns.map(|t| now.saturating_sub(t) as f64 / 1e6),
        tracking_error_mm: (0..ARM_COUNT)
            .map(|a| (cs.reference[a].position_m - st.measured[a].position_m).norm() * 1e3)
            .collect(),
        reference_m: cs.reference.iter().map(|r| r.position_m.into()).collect(),
    };
    // A struct of numbers and a string: serialising it cannot fail.
    serde_json::to_string(&status).unwrap_or_default()
}

/// The 100 Hz state, tool poses and transforms.
fn record_state(recording: &Recording, now: u64, unix: u64, st: &RobotState, cs: &ControlStatus) {
    let arms = (0..ARM_COUNT)
        .map(|a| ArmStateRecord {
            reference_m: cs.reference[a].position_m.into(),
            measured_m: st.measured[a].position_m.into(),
            gripper_rad: st.measured[a].gripper_rad,
            joints: st.joints[a].to_vec(),
        })
        .collect();
    let state = PatientStateRecord { mode: cs.mode.name().into(), head_seq: cs.head_seq, arms };
    recording.send(&records::PATIENT_STATE, now, state);
    for a in 0..ARM_COUNT {
        recording.send(&records::TOOL_POSE[a], now, pose_in_frame(unix, ARM_FRAMES[a], &st.measured[a]));
        recording.send(&records::TF, now, frame_transform(unix, ARM_FRAMES[a], TOOL_FRAMES[a], &st.measured[a]));
    }
}

/// The mode-event publisher thread: the control loop hands it each event over a channel and
/// never waits on the network; the put blocks under congestion here instead of dropping.
/// Returns the number of events that could not be published.
fn spawn_mode_publisher(
    publisher: zenoh::pubsub::Publisher<'static>,
) -> Result<(mpsc::Sender<ModeEvent>, std::thread::JoinHandle<u64>)> {
    let (tx, rx) = mpsc::channel::<ModeEvent>();
    let h = std::thread::Builder::new().name("mode-events".into()).spawn(move || {
        let mut failed = 0u64;
        for ev in rx {
            let event_seq = ev.event_seq;
            if let Err(e) = publisher.put(Message::ModeEvent(ev).encode()).wait() {
                failed += 1;
                tracing::warn!(error = %e, event_seq, "could not publish a mode event");
            }
        }
        failed
    })?;
    Ok((tx, h))
}

/// Mode transitions the exit summary lists: the newest ones (the recording keeps every one,
/// on `/patient/mode_event`). A long session would otherwise grow the node's memory and its
/// summary without bound (27 789 transitions, 5.4 MB, in a 10-minute session).
const SUMMARY_TRANSITIONS: usize = 1000;

/// The session's transitions: counts of all, the newest [`SUMMARY_TRANSITIONS`] in full.
#[derive(Default)]
struct TransitionLog {
    recent: std::collections::VecDeque<(ModeTransition, u32)>,
    total: u32,
    visited: [bool; 4],
}

impl TransitionLog {
    /// Records `t` and returns its event number.
    fn push(&mut self, t: ModeTransition) -> u32 {
        let event_seq = self.total;
        self.total += 1;
        self.visited[t.to as usize] = true;
        if self.recent.len() == SUMMARY_TRANSITIONS {
            self.recent.pop_front();
        }
        self.recent.push_back((t, event_seq));
        event_seq
    }
}

/// What the control loop leaves for the summary.
struct LoopOutcome {
    patient: PatientLoop,
    start_ns: u64,
    end_ns: u64,
    transitions: TransitionLog,
    /// Resident memory when the control loop started, KiB (Linux; `None` elsewhere).
    rss_kb_start: Option<u64>,
    mode_events_undelivered: u64,
    /// Long-Term Recovery episodes begun, and the last one's end record (plan, safe state).
    long_term_episodes: u64,
    long_term_last: Option<Value>,
    /// The control loop's schedule keeping.
    timing: LoopTiming,
    /// The same in the first second of each Long-Term Recovery (the plan is being made).
    long_term_first_s: FirstSecond,
    /// The planner thread's work, and the requests it could not take.
    planner: PlanWorkerOutcome,
    plans_undelivered: u64,
}

/// How the control loop kept its schedule in the first second of every Long-Term Recovery,
/// when the plan is made (off this thread): the same [`LoopTiming`] as the whole loop's, over
/// those iterations only, and the longest iteration (inputs, tick, outputs), microseconds.
struct FirstSecond {
    episodes: u64,
    timing: LoopTiming,
    max_tick_us: f64,
}

impl FirstSecond {
    fn new(period_ns: u64) -> Self {
        Self { episodes: 0, timing: LoopTiming::new(period_ns), max_tick_us: 0.0 }
    }

    /// `{episodes, max_tick_us}` beside [`LoopTiming::summary`]'s keys.
    fn summary(&self) -> Value {
        let mut v = self.timing.summary();
        v["episodes"] = json!(self.episodes);
        v["max_tick_us"] = json!(self.max_tick_us);
        v
    }
}

/// The window [`FirstSecond`] covers.
const LONG_TERM_FIRST_NS: u64 = 1_000_000_000;

/// The control loop (this thread): the runtime ([`patient_stack::runtime`]) with the live
/// adapter, every control period until `stop` or the deadline.
fn control_loop(
    opts: &NodeOptions,
    inputs: &Inputs,
    clock: MonotonicClock,
    home: ArmPose,
    sh: &Shared,
    recording: &Recording,
    mode_tx: &mpsc::Sender<ModeEvent>,
) -> LoopOutcome {
    let cfg = &opts.config;
    let mut patient = PatientLoop::new(cfg, opts.session_id, [home; ARM_COUNT]);
    let start_ns = clock.now_ns();
    patient.start(start_ns);
    recording.send(&records::LOOP_START, start_ns, LoopStartRecord { start_ns });
    let period_ns = cfg.control_period_us * 1000;
    let planner = match PlanWorker::spawn() {
        Ok(w) => w,
        Err(e) => {
            // Without it every plan is given up after plan_timeout_ms and the arms stop: safe,
            // and said at once.
            tracing::error!(error = %e, "could not start the planner thread");
            PlanWorker::unstarted()
        }
    };
    let mut live = Live {
        session_id: opts.session_id,
        inputs,
        clock,
        home,
        sh,
        recording,
        mode_tx,
        period_ns,
        next_ns: start_ns,
        first: true,
        deadline_ns: opts.duration_s.map(|d| start_ns + (d * 1e9) as u64),
        timing: LoopTiming::new(period_ns),
        start_ns,
        transitions: TransitionLog::default(),
        mode_events_undelivered: 0,
        long_term_episodes: 0,
        long_term_last: None,
        fault_log: RateLimiter::new(1_000_000_000),
        last_monitor_record_ns: 0,
        planner,
        tick_started_ns: start_ns,
        long_term_since_ns: None,
        long_term_first_s: FirstSecond::new(period_ns),
    };
    let rss_kb_start = rss_kb();
    runtime::run(&mut patient, &mut live);
    let plans_undelivered = live.planner.undelivered;
    let planner = live.planner.finish().unwrap_or_else(|e| {
        tracing::error!(error = %e, "the planner thread");
        PlanWorkerOutcome::default()
    });
    LoopOutcome {
        patient,
        start_ns,
        end_ns: clock.now_ns(),
        transitions: live.transitions,
        rss_kb_start,
        mode_events_undelivered: live.mode_events_undelivered,
        long_term_episodes: live.long_term_episodes,
        long_term_last: live.long_term_last,
        timing: live.timing,
        long_term_first_s: live.long_term_first_s,
        planner,
        plans_undelivered,
    }
}

/// The live node as the runtime's adapter: the monotonic clock sleeping to each deadline
/// (no catching up after an overrun), the inputs the Zenoh callbacks and the model threads
/// left, the PD thread as the robot, and the tick's results published and recorded.
struct Live<'a> {
    session_id: u32,
    inputs: &'a Inputs,
    clock: MonotonicClock,
    home: ArmPose,
    sh: &'a Shared,
    recording: &'a Recording,
    mode_tx: &'a mpsc::Sender<ModeEvent>,
    period_ns: u64,
    /// The next tick's deadline.
    next_ns: u64,
    first: bool,
    deadline_ns: Option<u64>,
    timing: LoopTiming,
    start_ns: u64,
    transitions: TransitionLog,
    mode_events_undelivered: u64,
    long_term_episodes: u64,
    long_term_last: Option<Value>,
    fault_log: RateLimiter,
    last_monitor_record_ns: u64,
    planner: PlanWorker,
    /// When the current tick began (its `now`), for its duration.
    tick_started_ns: u64,
    long_term_since_ns: Option<u64>,
    long_term_first_s: FirstSecond,
}

impl LoopIo for Live<'_> {
    fn next_tick(&mut self) -> Option<u64> {
        if !std::mem::take(&mut self.first) {
            self.next_ns = self.next_ns.max(self.clock.now_ns());
            sleep_until(self.clock.instant_at(self.next_ns), 0);
        }
        if self.sh.stop.load(Ordering::Relaxed) {
            return None;
        }
        let now = self.clock.now_ns();
        self.timing.woke(self.next_ns, now);
        if self.in_long_term_first_s(now) {
            self.long_term_first_s.timing.woke(self.next_ns, now);
        }
        self.tick_started_ns = now;
        self.next_ns += self.period_ns;
        self.deadline_ns.is_none_or(|d| now < d).then_some(now)
    }

    /// Everything that arrived since the last tick: packets and requests from the Zenoh
    /// callbacks, the recognizer's and the predictor's newest outputs from their slots (taken
    /// without waiting).
    fn gather(&mut self, inputs: &mut TickInputs) {
        while let Ok(input) = self.inputs.rx.try_recv() {
            match input {
                Input::Command(c) => inputs.packets.push(c),
                Input::Request(r) => inputs.requests.push(r),
            }
        }
        inputs.motion_context = self.sh.context_slot.try_lock().ok().and_then(|mut slot| slot.take());
        let horizon = self.sh.horizon_slot.try_lock().ok().and_then(|mut slot| slot.take());
        inputs.horizons.extend(horizon);
        inputs.plan = self.planner.take_ready();
    }

    fn submit_plan(&mut self, request: PlanRequest) {
        self.planner.submit(request);
    }

    fn measured(&mut self) -> [ArmPose; ARM_COUNT] {
        self.sh.robot_state.lock().map(|s| s.measured).unwrap_or([self.home; ARM_COUNT])
    }

    fn emit(&mut self, inputs: &TickInputs, tick: &TickOutput, patient: &PatientLoop) -> ControlFlow<()> {
        let now = inputs.now_ns;
        self.time_long_term(now, tick);
        log_requests(inputs, tick);
        self.publish_tick(tick, now, patient);
        self.sh.resets_honoured.store(patient.controller().counters().resets_honoured, Ordering::Relaxed);
        if let Some(f) = &tick.step.fault {
            if let Some(suppressed) = self.fault_log.allow(now) {
                tracing::warn!(fault = %f, suppressed, "predictor fault: fell back to a safer behaviour");
            }
        }
        let s = &tick.step;
        if s.origin != CommandOrigin::Hold {
            let executed = ExecutedRecord::new(s.mode.name(), s.origin.name(), s.head_seq, &s.delta);
            self.recording.send(&records::COMMAND_EXECUTED, now, executed);
        }
        if self.recording.on() {
            self.recording.send(&PATIENT_TICK, now, inputs.clone());
        }
        if now.saturating_sub(self.last_monitor_record_ns) >= MONITOR_RECORD_PERIOD_NS {
            self.last_monitor_record_ns = now;
            record_monitor(self.recording, now, patient.controller(), s.mode);
        }
        ControlFlow::Continue(())
    }
}

/// The surgeon's requests of a tick: those that acted, and the repeats (a console's retries).
fn log_requests(inputs: &TickInputs, tick: &TickOutput) {
    for r in &tick.requests_taken {
        match r.kind {
            RequestKind::Reset => tracing::info!(request_id = r.request_id, "surgeon reset request"),
            RequestKind::Abort => tracing::warn!(request_id = r.request_id, "surgeon abort of the autonomy"),
        }
    }
    let repeated = inputs.requests.len() - tick.requests_taken.len();
    if repeated > 0 {
        tracing::debug!(repeated, "repeated surgeon requests (retries), ignored");
    }
}

/// How often the network monitor's statistics are recorded.
const MONITOR_RECORD_PERIOD_NS: u64 = 100_000_000;

impl Live<'_> {
    /// The first second of each Long-Term Recovery: this tick's duration, and its start.
    fn time_long_term(&mut self, now: u64, tick: &TickOutput) {
        if tick.step.transitions.iter().any(|t| t.to == Mode::LongTermRecovery) {
            self.long_term_since_ns = Some(now);
            self.long_term_first_s.episodes += 1;
        }
        if self.in_long_term_first_s(now) {
            let tick_us = self.clock.now_ns().saturating_sub(self.tick_started_ns) as f64 / 1e3;
            let w = &mut self.long_term_first_s;
            w.max_tick_us = w.max_tick_us.max(tick_us);
        }
    }

    /// Whether `now` is in the first second of the latest Long-Term Recovery.
    fn in_long_term_first_s(&self, now: u64) -> bool {
        self.long_term_since_ns.is_some_and(|t| now.saturating_sub(t) < LONG_TERM_FIRST_NS)
    }

    /// Hands a tick's results on: setpoints to the robot, status to feedback, anchors,
    /// long-term recovery's plan and verdict, and mode events to the recording and the
    /// mode-event publisher.
    fn publish_tick(&mut self, tick: &TickOutput, now: u64, patient: &PatientLoop) {
        let s = &tick.step;
        if let Some(stream_id) = s.new_stream {
            tracing::warn!(
                stream_id = format!("{stream_id:016x}"),
                "a new console stream (the console restarted): following it, re-synchronised"
            );
        }
        let targets: [ArmPose; ARM_COUNT] = std::array::from_fn(|a| *patient.references()[a].target());
        if let Some(base_seq) = s.anchor_base_seq {
            let arms = targets.iter().map(|p| AnchorArm { position_m: p.position_m.into() }).collect();
            self.recording.send(&records::ANCHOR, now, AnchorRecord { base_seq, arms });
        }
        if let Ok(mut sp) = self.sh.setpoints.lock() {
            *sp = tick.setpoints;
        }
        if let Ok(mut st) = self.sh.status.lock() {
            st.mode = s.mode;
            st.head_seq = s.head_seq.unwrap_or(0);
            st.reference = targets;
            let stats = patient.controller().monitor_stats();
            st.command_period_ns = (stats.samples > 0 && stats.median_ns > 0.0).then(|| stats.median_ns.round() as u64);
            st.t_switch_ns = (stats.samples > 0).then(|| patient.controller().t_switch_ns());
            st.last_packet_ns = stats.t_last_ns;
        }
        self.record_long_term(tick, now, patient);
        self.publish_transitions(tick, now);
    }

    /// Every mode transition of the tick: numbered, handed to the mode-event publisher,
    /// recorded and logged (short-term excursions at debug level).
    fn publish_transitions(&mut self, tick: &TickOutput, now: u64) {
        for t in &tick.step.transitions {
            let event_seq = self.transitions.push(*t);
            let ev = ModeEvent {
                session_id: self.session_id,
                event_seq,
                time_ns: t.time_ns,
                from: t.from,
                to: t.to,
                reason: t.reason,
                head_seq: t.head_seq.unwrap_or(0),
            };
            if self.mode_tx.send(ev).is_err() {
                self.mode_events_undelivered += 1;
            }
            self.recording.send(&records::PATIENT_MODE_EVENT, now, mode_event_record(t, event_seq));
            let t_s = (t.time_ns - self.start_ns) as f64 / 1e9;
            if Mode::is_short_term_excursion(t.from, t.to) {
                tracing::debug!(from = t.from.name(), to = t.to.name(), reason = ?t.reason, t_s, "mode change");
            } else {
                tracing::info!(from = t.from.name(), to = t.to.name(), reason = ?t.reason, t_s, "mode change");
            }
        }
    }

    /// Long-term recovery's plan when it starts and its safe state when it ends: recorded on
    /// `/patient/long_term`, logged, and kept for the summary.
    fn record_long_term(&mut self, tick: &TickOutput, now: u64, patient: &PatientLoop) {
        let began = tick.step.transitions.iter().any(|t| t.to == Mode::LongTermRecovery);
        if !began && tick.safe_state.is_none() {
            return;
        }
        let plan = patient.controller().long_term_report();
        let steps = plan.as_ref().map_or(String::new(), |p| {
            p.steps.iter().map(|s| format!("{} (arm {}, {})", s.mp, s.arm, s.model)).collect::<Vec<_>>().join(" > ")
        });
        if began {
            self.long_term_episodes += 1;
            let fallback = plan.as_ref().and_then(|p| p.fallback_reason.clone());
            tracing::info!(plan = %steps, fallback = ?fallback, "long-term recovery: plan");
            self.recording.send(&records::LONG_TERM, now, json!({"event": "plan", "plan": plan}));
        }
        if let Some(safe) = tick.safe_state {
            let time_to_safe_state_s =
                plan.as_ref().and_then(|p| p.ended_ns.map(|e| e.saturating_sub(p.started_ns) as f64 / 1e9));
            tracing::info!(reached = safe.reached(), failed = ?safe.failures(), time_to_safe_state_s, "long-term recovery: safe state checked");
            let end = json!({
                "event": "end",
                "safe_state_reached": safe.reached(),
                "safe_state": safe,
                "failed": safe.failures(),
                "time_to_safe_state_s": time_to_safe_state_s,
                "plan": plan,
            });
            self.recording.send(&records::LONG_TERM, now, end.clone());
            self.long_term_last = Some(end);
        }
    }
}

/// The network monitor's statistics, every [`MONITOR_RECORD_PERIOD_NS`].
fn record_monitor(recording: &Recording, now: u64, c: &RecoveryController, mode: Mode) {
    let m = c.monitor_stats();
    let record = MonitorRecord {
        median_ms: m.median_ns / 1e6,
        mean_ms: m.mean_ns / 1e6,
        std_ms: m.std_ns / 1e6,
        t_switch_ms: c.t_switch_ns() / 1e6,
        samples: m.samples,
        mode: mode.name().into(),
    };
    recording.send(&records::MONITOR, now, record);
}

/// Runs the node until `stop` is set (or `duration_s` passes); returns the exit summary.
pub fn run(opts: NodeOptions, stop: Arc<AtomicBool>) -> Result<Value> {
    let keys = SessionKeys::new(opts.session_id);
    let clock = MonotonicClock::new();
    let time_offset_ns = unix_time_ns();
    let (recording, recorder) = start_recording(&opts, time_offset_ns)?;

    let recognizer = live_recognizer::load(&opts.config.recognizer, opts.config.task_frame.task_frame())?;
    let predictor = live_predictor::load(&opts.config)?;
    let session = open_session(&opts.zenoh)?;
    let cmd_key = if opts.direct { keys.console_cmd.clone() } else { keys.patient_cmd.clone() };
    // Feedback is periodic and superseded by the next one: Zenoh's default (drop under
    // congestion, counted). Mode events must arrive: they block, in their own thread.
    let feedback_pub = session
        .declare_publisher(keys.feedback.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.feedback))?;
    let mode_pub = session
        .declare_publisher(keys.mode.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.mode))?;
    let (mode_tx, mode_thread) = spawn_mode_publisher(mode_pub)?;
    let inputs = subscribe_inputs(&session, [&cmd_key, &keys.reset, &keys.abort], opts.session_id, clock, &recording)?;

    let arm0 = SimulatedArm::new(opts.config.robot.clone());
    let home = arm0.measured();
    let sh = Shared::at_home(&stop, &arm0);
    let robot = spawn_robot(&opts.config, home, clock, sh.clone())?;
    let status_pub = session
        .declare_publisher(keys.patient_status.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.patient_status))?;
    let fo = FeedbackOptions {
        session_id: opts.session_id,
        period_ns: (1e9 / opts.config.feedback_rate_hz) as u64,
        time_offset_ns,
        status_pub,
        status_every: ((teleop_protocol::status::PATIENT_STATUS_PERIOD_MS as f64 * 1e-3 * opts.config.feedback_rate_hz)
            .round() as u64)
            .max(1),
    };
    let feedback = spawn_feedback(feedback_pub, fo, clock, sh.clone(), recording.clone())?;
    let recognizer_thread = match recognizer {
        Some(r) => Some(start_recognizer(r, &session, &keys, clock, &sh, &recording)?),
        None => None,
    };
    let predictor_thread = predictor.map(|p| start_predictor(p, clock, &sh)).transpose()?;
    tracing::info!(session = opts.session_id, command_key = %cmd_key, timer = ?opts.config.timer.kind, "patient side running");
    let outcome = control_loop(&opts, &inputs, clock, home, &sh, &recording, &mode_tx);
    stop.store(true, Ordering::SeqCst);
    drop(mode_tx);
    let threads =
        Threads { robot, feedback, recognizer: recognizer_thread, predictor: predictor_thread, mode: mode_thread };
    let (counters, robot_timing) = join_threads(threads, inputs, session)?;
    let mut summary = summary_json(&opts, &outcome, &counters, &sh, &recording);
    summary["loop_timing"] = json!({
        "control": outcome.timing.summary(),
        "control_long_term_first_s": outcome.long_term_first_s.summary(),
        "robot_pd": robot_timing.summary(),
    });
    summary["planner_thread"] = json!({"outcome": outcome.planner, "requests_undelivered": outcome.plans_undelivered});
    finish_recording(recording, recorder)?;
    Ok(summary)
}

/// The node's threads besides the control loop, to join at the end.
struct Threads {
    robot: std::thread::JoinHandle<LoopTiming>,
    feedback: std::thread::JoinHandle<u64>,
    recognizer: Option<std::thread::JoinHandle<live_recognizer::RecognizerOutcome>>,
    predictor: Option<std::thread::JoinHandle<live_predictor::PredictorOutcome>>,
    mode: std::thread::JoinHandle<u64>,
}

/// Joins the threads once `stop` is set, closes the inputs and the Zenoh session; the
/// threads' counters and the robot loop's timing.
fn join_threads(t: Threads, inputs: Inputs, session: zenoh::Session) -> Result<(ThreadCounters, LoopTiming)> {
    let robot_result = t.robot.join();
    let feedback = t.feedback;
    let recognizer_thread = t.recognizer;
    let predictor_thread = t.predictor;
    let mode_thread = t.mode;
    let feedback_failed = feedback.join().map_err(|_| anyhow!("the feedback thread panicked"));
    let recognizer_outcome =
        recognizer_thread.map(|h| h.join().map_err(|_| anyhow!("the recognizer thread panicked"))).transpose()?;
    let predictor_outcome =
        predictor_thread.map(|h| h.join().map_err(|_| anyhow!("the predictor thread panicked"))).transpose()?;
    let mode_failed = mode_thread.join().map_err(|_| anyhow!("the mode-event thread panicked"));
    let counters = ThreadCounters {
        malformed: inputs.malformed.load(Ordering::Relaxed),
        requests_refused: inputs.requests_refused.load(Ordering::Relaxed),
        inputs_undelivered: inputs.undelivered.load(Ordering::Relaxed),
        feedback_failed: feedback_failed?,
        mode_events_failed: mode_failed?,
        recognizer: recognizer_outcome,
        predictor: predictor_outcome,
    };
    drop(inputs);
    if let Err(e) = session.close().wait() {
        tracing::warn!(error = %e, "closing the zenoh session");
    }
    let robot_timing =
        robot_result.map_err(|_| anyhow!("the robot PD thread panicked: the arms were not driven to the end"))?;
    Ok((counters, robot_timing))
}

/// Starts the recognizer thread on the measured poses, publishing on the session's MP key.
fn start_recognizer(
    r: live_recognizer::LiveRecognizer,
    session: &zenoh::Session,
    keys: &SessionKeys,
    clock: MonotonicClock,
    sh: &Shared,
    recording: &Recording,
) -> Result<std::thread::JoinHandle<live_recognizer::RecognizerOutcome>> {
    tracing::info!(model = %r.name, "MP recognizer running on the measured poses");
    let publisher = session
        .declare_publisher(keys.recognized_mp.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.recognized_mp))?;
    let state = sh.robot_state.clone();
    let links = live_recognizer::Links {
        stop: sh.stop.clone(),
        measured: Box::new(move || state.lock().map(|s| s.measured).ok()),
        context_slot: sh.context_slot.clone(),
        recognized: sh.recognized.clone(),
        resets_honoured: sh.resets_honoured.clone(),
    };
    live_recognizer::spawn(r, publisher, clock, links, recording.clone())
}

/// Starts the predictor thread on the loop's executed reference.
fn start_predictor(
    p: live_predictor::LivePredictor,
    clock: MonotonicClock,
    sh: &Shared,
) -> Result<std::thread::JoinHandle<live_predictor::PredictorOutcome>> {
    tracing::info!(model = %p.name, "learned short-term predictor running on the executed reference");
    let status = sh.status.clone();
    let links = live_predictor::Links {
        stop: sh.stop.clone(),
        view: Box::new(move || {
            let st = status.lock().ok()?;
            Some(live_predictor::LoopView {
                head_seq: st.head_seq,
                reference: st.reference,
                command_period_ns: st.command_period_ns,
            })
        }),
        recognized: sh.recognized.clone(),
        horizon_slot: sh.horizon_slot.clone(),
        resets_honoured: sh.resets_honoured.clone(),
    };
    live_predictor::spawn(p, clock, links)
}

/// Counters the threads return at the end.
struct ThreadCounters {
    malformed: u64,
    requests_refused: u64,
    inputs_undelivered: u64,
    feedback_failed: u64,
    mode_events_failed: u64,
    recognizer: Option<live_recognizer::RecognizerOutcome>,
    predictor: Option<live_predictor::PredictorOutcome>,
}

/// Closes the recording: the recorder thread drains its channel, finishes the file.
fn finish_recording(recording: Recording, recorder: Option<RecorderThread>) -> Result<()> {
    let dropped = recording.dropped();
    drop(recording);
    if let Some(h) = recorder {
        let written = h.finish().context("recording")?;
        tracing::info!(messages = written, dropped, "recording closed");
    }
    Ok(())
}

/// This process's resident set size, KiB, from `/proc/self/status` (`None` where there is
/// no procfs).
fn rss_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// `long_term` of the summary: the planner, the episodes, and the last episode's safe state
/// (each criterion, from the measured poses) and plan (MPs, model per MP, time to the safe
/// state).
fn long_term_summary(opts: &NodeOptions, o: &LoopOutcome) -> Value {
    let last = o.long_term_last.as_ref();
    json!({
        "kind": opts.config.long_term.kind.name,
        "episodes": o.long_term_episodes,
        "safe_state_reached": last.map(|l| l["safe_state_reached"].clone()),
        "safe_state": last.map(|l| l["safe_state"].clone()),
        "time_to_safe_state_s": last.map(|l| l["time_to_safe_state_s"].clone()),
        "plan": last.map_or_else(|| json!(o.patient.controller().long_term_report()), |l| l["plan"].clone()),
    })
}

/// The exit summary (stdout and `--summary-out`).
fn summary_json(opts: &NodeOptions, o: &LoopOutcome, tc: &ThreadCounters, sh: &Shared, recording: &Recording) -> Value {
    let controller = o.patient.controller();
    let time_in_mode = controller.time_in_mode_ns(o.end_ns);
    let visited: Vec<&str> = Mode::ALL
        .iter()
        .filter(|m| **m == Mode::Teleoperation || o.transitions.visited[**m as usize])
        .map(|m| m.name())
        .collect();
    json!({
        "session_id": opts.session_id,
        "duration_s": (o.end_ns - o.start_ns) as f64 / 1e9,
        "timer": controller.timer_name(),
        "final_mode": controller.mode().name(),
        "modes_visited": visited,
        "time_in_mode_s": Mode::ALL.iter().map(|m| (m.name().to_string(), json!(time_in_mode[*m as usize] as f64 / 1e9))).collect::<serde_json::Map<_, _>>(),
        "mode_transitions_total": o.transitions.total,
        "mode_transitions": o.transitions.recent.iter().map(|(t, seq)| json!({
            "event_seq": seq,
            "time_s": (t.time_ns.saturating_sub(o.start_ns)) as f64 / 1e9,
            "from": t.from.name(), "to": t.to.name(), "reason": format!("{:?}", t.reason), "head_seq": t.head_seq,
        })).collect::<Vec<_>>(),
        "controller": controller.counters(),
        "malformed_packets": tc.malformed,
        "requests_refused": tc.requests_refused,
        "inputs_undelivered": tc.inputs_undelivered,
        "feedback_publish_failed": tc.feedback_failed,
        "mode_events_publish_failed": tc.mode_events_failed + o.mode_events_undelivered,
        "records_dropped": recording.dropped(),
        "resets_received": o.patient.request_counters().resets_received,
        "requests_repeated": o.patient.request_counters().repeated,
        "recognizer": tc.recognizer,
        "motion_context_refused": controller.motion_context().refused,
        "horizon_predictor": tc.predictor,
        "horizons": controller.horizon_counters(),
        "long_term": long_term_summary(opts, o),
        "max_ik_error_mm": sh.max_ik_error_m.lock().map(|m| *m * 1e3).unwrap_or(f64::NAN),
        "rss_kb_start": o.rss_kb_start,
        "rss_kb_end": rss_kb(),
        "recording": opts.record.as_ref().map(|p| p.display().to_string()),
    })
}
