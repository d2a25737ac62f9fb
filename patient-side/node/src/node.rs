//! The live patient node: the thin shell around the sans-IO core.
//!
//! Threads:
//! - Zenoh callbacks decode packets and hand them, time-stamped, to the control thread;
//! - **control** (1 kHz): recovery controller → Cartesian reference and envelope → setpoint;
//! - **robot** (1 kHz): IK + joint PD + joint dynamics of both simulated PSMs;
//! - **feedback** (100 Hz): publishes robot feedback, records poses and state;
//! - **recorder**: the only thread that touches the MCAP file (no disk I/O in the loops).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use patient_core::controller::{CommandOrigin, ModeTransition, ReceivedCommand};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::frames::{mode_event_json, world_from_base, ARM_FRAMES, TOOL_FRAMES};
use patient_stack::tick::PatientLoop;

use crate::resim;
use serde_json::{json, Value};
use teleop_node::clock::{sleep_until, unix_time_ns, Clock, MonotonicClock};
use teleop_node::net::{open_session, ZenohOptions};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::wire::{Message, Mode, ModeEvent, RobotFeedback, ARM_COUNT};
use teleop_protocol::RateLimiter;
use teleop_record::{command_json, frame_transform, pose_in_frame, schemas, vec3_json, Recorder};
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
    Reset { request_id: u32, recv_ns: u64 },
}

struct RecordItem {
    topic: &'static str,
    time_ns: u64,
    payload: Payload,
}

/// What a loop hands the recorder. The 1 kHz control loop sends the typed `Executed`; only
/// the recorder thread turns it into JSON, so the loop neither formats nor builds JSON.
enum Payload {
    Json(Value),
    Executed {
        mode: Mode,
        origin: CommandOrigin,
        head_seq: Option<u64>,
        delta: BimanualDelta,
    },
    /// One control iteration's inputs, for `resim`.
    Tick {
        now_ns: u64,
        packets: Vec<ReceivedCommand>,
        resets: u32,
        reanchored_at: Option<[ArmPose; ARM_COUNT]>,
    },
}

impl Payload {
    fn into_json(self) -> Value {
        match self {
            Payload::Json(v) => v,
            Payload::Executed { mode, origin, head_seq, delta } => resim::executed_json(mode, origin, head_seq, &delta),
            Payload::Tick { now_ns, packets, resets, reanchored_at } => {
                resim::tick_json(now_ns, &packets, resets, reanchored_at.as_ref())
            }
        }
    }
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
}

fn recorder_thread(mut rec: Recorder, rx: Receiver<RecordItem>) -> Result<u64> {
    let mut written = 0u64;
    let mut first_error: Option<anyhow::Error> = None;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(item) => {
                if let Err(e) = rec.write(item.topic, item.time_ns, &item.payload.into_json()) {
                    first_error.get_or_insert_with(|| anyhow!(e));
                } else {
                    written += 1;
                }
            }
            Err(RecvTimeoutError::Timeout) => {
                if let Err(e) = rec.maybe_flush() {
                    first_error.get_or_insert_with(|| anyhow!(e));
                }
            }
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    rec.finish()?;
    match first_error {
        Some(e) => Err(e.context("while recording")),
        None => Ok(written),
    }
}

/// Runs the node until `stop` is set or the duration passes; returns its summary.
pub fn run(opts: NodeOptions, stop: Arc<AtomicBool>) -> Result<Value> {
    let cfg = opts.config.clone();
    let keys = SessionKeys::new(opts.session_id);
    let clock = MonotonicClock::new();
    let time_offset_ns = unix_time_ns();

    // Recording.
    let (rec_tx, rec_rx) = mpsc::channel::<RecordItem>();
    let recorder = match &opts.record {
        Some(path) => {
            let mut meta = BTreeMap::new();
            meta.insert("node".into(), "patient-side".into());
            meta.insert("session_id".into(), opts.session_id.to_string());
            meta.insert("config_toml".into(), opts.config_text.clone());
            meta.insert("timer".into(), format!("{:?}", cfg.timer.kind));
            let mut rec = Recorder::create(path, time_offset_ns, meta)?;
            for (topic, schema) in [
                ("/patient/command_received", schemas::SURGEON_COMMAND),
                (resim::EXECUTED_TOPIC, schemas::EXECUTED_COMMAND),
                (resim::MODE_EVENT_TOPIC, schemas::MODE_EVENT),
                (resim::TICK_TOPIC, schemas::PATIENT_TICK),
                (resim::LOOP_START_TOPIC, schemas::STATS),
                ("/patient/reset", schemas::RESET_REQUEST),
                ("/patient/state", schemas::PATIENT_STATE),
                ("/patient/anchor", schemas::ANCHOR),
                ("/patient/monitor", schemas::STATS),
                ("/patient/malformed", schemas::STATS),
                ("/psm1/tool_pose", schemas::POSE_IN_FRAME),
                ("/psm2/tool_pose", schemas::POSE_IN_FRAME),
                ("/tf", schemas::FRAME_TRANSFORM),
            ] {
                rec.add_channel(topic, schema)?;
            }
            let h = std::thread::Builder::new().name("recorder".into()).spawn(move || recorder_thread(rec, rec_rx))?;
            Some(h)
        }
        None => {
            drop(rec_rx);
            None
        }
    };
    let recording = recorder.is_some();
    let record = {
        let tx = rec_tx.clone();
        let on = recording;
        move |topic: &'static str, time_ns: u64, value: Value| {
            if on {
                let _ = tx.send(RecordItem { topic, time_ns, payload: Payload::Json(value) });
            }
        }
    };

    // Zenoh.
    let session = open_session(&opts.zenoh)?;
    let cmd_key = if opts.direct { keys.console_cmd.clone() } else { keys.patient_cmd.clone() };
    let feedback_pub = session
        .declare_publisher(keys.feedback.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.feedback))?;
    let mode_pub =
        session.declare_publisher(keys.mode.clone()).wait().map_err(|e| anyhow!("publisher {}: {e}", keys.mode))?;
    let (in_tx, in_rx) = mpsc::channel::<Input>();
    let malformed = Arc::new(AtomicU64::new(0));
    let sub_tx = in_tx.clone();
    let sub_malformed = malformed.clone();
    let sub_record = record.clone();
    let warn = Mutex::new(RateLimiter::new(1_000_000_000));
    let _cmd_sub = session
        .declare_subscriber(cmd_key.clone())
        .callback(move |sample| {
            let now = clock.now_ns();
            let bytes = sample.payload().to_bytes();
            match Message::decode(&bytes) {
                Ok(Message::SurgeonCommand(command)) => {
                    sub_record("/patient/command_received", now, command_json(&command, Some(now)));
                    let _ = sub_tx.send(Input::Command(ReceivedCommand { recv_ns: now, command }));
                }
                other => {
                    let err = match other {
                        Err(e) => e.to_string(),
                        Ok(m) => format!("unexpected {:?} on the command key", m.kind()),
                    };
                    sub_malformed.fetch_add(1, Ordering::Relaxed);
                    sub_record("/patient/malformed", now, json!({"len": bytes.len(), "error": err}));
                    if let Some(suppressed) = warn.lock().ok().and_then(|mut w| w.allow(now)) {
                        tracing::warn!(error = %err, suppressed, "dropping malformed packet on the command key");
                    }
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {cmd_key}: {e}"))?;
    let reset_tx = in_tx.clone();
    let reset_record = record.clone();
    let session_id = opts.session_id;
    let _reset_sub = session
        .declare_subscriber(keys.reset.clone())
        .callback(move |sample| {
            let now = clock.now_ns();
            match Message::decode(&sample.payload().to_bytes()) {
                Ok(Message::ResetRequest(r)) if r.session_id == session_id => {
                    reset_record("/patient/reset", now, json!({"request_id": r.request_id, "time_ns": r.time_ns}));
                    let _ = reset_tx.send(Input::Reset { request_id: r.request_id, recv_ns: now });
                }
                Ok(_) | Err(_) => tracing::warn!("ignoring a malformed or foreign reset request"),
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.reset))?;
    drop(in_tx);

    // Shared state.
    let arm0 = SimulatedArm::new(cfg.robot.clone());
    let home = arm0.measured();
    let robot_state =
        Arc::new(Mutex::new(RobotState { measured: [home; ARM_COUNT], joints: [*arm0.joints(); ARM_COUNT] }));
    let setpoints = Arc::new(Mutex::new([home; ARM_COUNT]));
    let status =
        Arc::new(Mutex::new(ControlStatus { mode: Mode::Teleoperation, head_seq: 0, reference: [home; ARM_COUNT] }));
    let max_ik_error_m = Arc::new(Mutex::new(0.0f64));

    // Robot thread.
    let robot = {
        let stop = stop.clone();
        let setpoints = setpoints.clone();
        let robot_state = robot_state.clone();
        let max_ik = max_ik_error_m.clone();
        let rcfg = cfg.robot.clone();
        std::thread::Builder::new().name("robot-pd".into()).spawn(move || {
            let mut arms = [SimulatedArm::new(rcfg.clone()), SimulatedArm::new(rcfg.clone())];
            let period_ns = rcfg.pd_period_us * 1000;
            let dt_s = period_ns as f64 / 1e9;
            let mut next = clock.now_ns();
            while !stop.load(Ordering::Relaxed) {
                next += period_ns;
                let sp = setpoints.lock().map(|s| *s).unwrap_or([home; ARM_COUNT]);
                for (a, arm) in arms.iter_mut().enumerate() {
                    arm.step(&sp[a], dt_s);
                }
                if let Ok(mut st) = robot_state.lock() {
                    for a in 0..ARM_COUNT {
                        st.measured[a] = arms[a].measured();
                        st.joints[a] = *arms[a].joints();
                    }
                }
                if let Ok(mut m) = max_ik.lock() {
                    *m = arms.iter().map(|a| a.max_ik_error_m).fold(*m, f64::max);
                }
                let now = clock.now_ns();
                if next < now {
                    next = now; // overrun: do not try to catch up in a burst
                }
                sleep_until(clock.instant_at(next), 0);
            }
        })?
    };

    // Feedback thread.
    let feedback = {
        let stop = stop.clone();
        let robot_state = robot_state.clone();
        let status = status.clone();
        let record = record.clone();
        let period_ns = (1e9 / cfg.feedback_rate_hz) as u64;
        std::thread::Builder::new().name("feedback".into()).spawn(move || {
            let mut seq = 0u64;
            let mut next = clock.now_ns();
            // Static transforms: world → arm bases.
            for a in 0..ARM_COUNT {
                let base = world_from_base(a);
                record("/tf", 0, frame_transform(time_offset_ns, "world", ARM_FRAMES[a], &base));
            }
            while !stop.load(Ordering::Relaxed) {
                next += period_ns;
                let now = clock.now_ns();
                let st = robot_state.lock().map(|s| *s).ok();
                let cs = status.lock().map(|s| *s).ok();
                if let (Some(st), Some(cs)) = (st, cs) {
                    let fb = Message::RobotFeedback(RobotFeedback {
                        session_id,
                        feedback_seq: seq,
                        robot_time_ns: now,
                        mode: cs.mode,
                        motion_primitive: [None; ARM_COUNT],
                        head_seq: cs.head_seq,
                        measured: st.measured,
                    });
                    seq += 1;
                    let _ = feedback_pub.put(fb.encode()).wait();
                    let unix = time_offset_ns + now;
                    let arms: Vec<Value> = (0..ARM_COUNT)
                        .map(|a| {
                            json!({
                                "reference_m": vec3_json(&cs.reference[a].position_m),
                                "measured_m": vec3_json(&st.measured[a].position_m),
                                "gripper_rad": st.measured[a].gripper_rad,
                                "joints": st.joints[a].to_vec(),
                            })
                        })
                        .collect();
                    record(
                        "/patient/state",
                        now,
                        json!({"mode": cs.mode.name(), "head_seq": cs.head_seq, "arms": arms}),
                    );
                    record("/psm1/tool_pose", now, pose_in_frame(unix, ARM_FRAMES[0], &st.measured[0]));
                    record("/psm2/tool_pose", now, pose_in_frame(unix, ARM_FRAMES[1], &st.measured[1]));
                    for a in 0..ARM_COUNT {
                        record("/tf", now, frame_transform(unix, ARM_FRAMES[a], TOOL_FRAMES[a], &st.measured[a]));
                    }
                }
                if next < clock.now_ns() {
                    next = clock.now_ns();
                }
                sleep_until(clock.instant_at(next), 0);
            }
        })?
    };

    // Control loop (this thread).
    let mut patient = PatientLoop::new(&cfg, opts.session_id, [home; ARM_COUNT]);
    let start_ns = clock.now_ns();
    patient.start(start_ns);
    record(resim::LOOP_START_TOPIC, start_ns, json!({"start_ns": start_ns}));
    let period_ns = cfg.control_period_us * 1000;
    let mut next = start_ns;
    let mut packets: Vec<ReceivedCommand> = Vec::with_capacity(64);
    let mut transitions: Vec<(ModeTransition, u32)> = Vec::new();
    let mut event_seq = 0u32;
    let mut resets_received = 0u64;
    let mut fault_log = RateLimiter::new(1_000_000_000);
    let mut last_monitor_record = 0u64;
    let deadline_ns = opts.duration_s.map(|d| start_ns + (d * 1e9) as u64);
    tracing::info!(session = opts.session_id, command_key = %cmd_key, timer = patient.controller().timer_name(), "patient side running");
    while !stop.load(Ordering::Relaxed) {
        next += period_ns;
        let now = clock.now_ns();
        if deadline_ns.is_some_and(|d| now >= d) {
            break;
        }
        packets.clear();
        let mut resets_now = 0u32;
        while let Ok(input) = in_rx.try_recv() {
            match input {
                Input::Command(c) => packets.push(c),
                Input::Reset { request_id, recv_ns } => {
                    resets_received += 1;
                    resets_now += 1;
                    tracing::info!(request_id, recv_ms = recv_ns / 1_000_000, "surgeon reset request");
                    patient.request_reset();
                }
            }
        }
        let consumed = if recording { packets.clone() } else { Vec::new() };
        let tick =
            patient.tick(now, &mut packets, || robot_state.lock().map(|s| s.measured).unwrap_or([home; ARM_COUNT]));
        let out = &tick.step;
        let targets: [ArmPose; ARM_COUNT] = std::array::from_fn(|a| *patient.references()[a].target());
        if let Some(base_seq) = out.anchor_base_seq {
            let arms: Vec<Value> = targets.iter().map(|p| json!({"position_m": vec3_json(&p.position_m)})).collect();
            record("/patient/anchor", now, json!({"base_seq": base_seq, "arms": arms}));
        }
        if let Ok(mut s) = setpoints.lock() {
            *s = tick.setpoints;
        }
        if let Ok(mut s) = status.lock() {
            s.mode = out.mode;
            s.head_seq = out.head_seq.unwrap_or(0);
            s.reference = targets;
        }
        for t in &out.transitions {
            let ev = Message::ModeEvent(ModeEvent {
                session_id: opts.session_id,
                event_seq,
                time_ns: t.time_ns,
                from: t.from,
                to: t.to,
                reason: t.reason,
                head_seq: t.head_seq.unwrap_or(0),
            });
            let _ = mode_pub.put(ev.encode()).wait();
            record(resim::MODE_EVENT_TOPIC, now, mode_event_json(t, event_seq));
            let t_s = (t.time_ns - start_ns) as f64 / 1e9;
            if Mode::is_short_term_excursion(t.from, t.to) {
                tracing::debug!(from = t.from.name(), to = t.to.name(), reason = ?t.reason, t_s, "mode change");
            } else {
                tracing::info!(from = t.from.name(), to = t.to.name(), reason = ?t.reason, t_s, "mode change");
            }
            transitions.push((*t, event_seq));
            event_seq += 1;
        }
        if let Some(f) = &out.fault {
            if let Some(suppressed) = fault_log.allow(now) {
                tracing::warn!(fault = %f, suppressed, "predictor fault: fell back to a safer behaviour");
            }
        }
        if out.origin != CommandOrigin::Hold && recording {
            let payload =
                Payload::Executed { mode: out.mode, origin: out.origin, head_seq: out.head_seq, delta: out.delta };
            let _ = rec_tx.send(RecordItem { topic: resim::EXECUTED_TOPIC, time_ns: now, payload });
        }
        if recording {
            let payload =
                Payload::Tick { now_ns: now, packets: consumed, resets: resets_now, reanchored_at: tick.reanchored_at };
            let _ = rec_tx.send(RecordItem { topic: resim::TICK_TOPIC, time_ns: now, payload });
        }
        if now.saturating_sub(last_monitor_record) >= 100_000_000 {
            last_monitor_record = now;
            let m = patient.controller().monitor_stats();
            record(
                "/patient/monitor",
                now,
                json!({"median_ms": m.median_ns / 1e6, "mean_ms": m.mean_ns / 1e6, "std_ms": m.std_ns / 1e6,
                       "t_switch_ms": patient.controller().t_switch_ns() / 1e6, "samples": m.samples, "mode": out.mode.name()}),
            );
        }
        let now2 = clock.now_ns();
        if next < now2 {
            next = now2;
        }
        sleep_until(clock.instant_at(next), 0);
    }
    let end_ns = clock.now_ns();
    stop.store(true, Ordering::SeqCst);
    let _ = robot.join();
    let _ = feedback.join();
    drop(_cmd_sub);
    drop(_reset_sub);
    let _ = session.close().wait();

    let controller = patient.controller();
    let time_in_mode = controller.time_in_mode_ns(end_ns);
    let mut visited: Vec<&str> = vec![Mode::Teleoperation.name()];
    for (t, _) in &transitions {
        if !visited.contains(&t.to.name()) {
            visited.push(t.to.name());
        }
    }
    let summary = json!({
        "session_id": opts.session_id,
        "duration_s": (end_ns - start_ns) as f64 / 1e9,
        "timer": controller.timer_name(),
        "final_mode": controller.mode().name(),
        "modes_visited": visited,
        "time_in_mode_s": Mode::ALL.iter().map(|m| (m.name().to_string(), json!(time_in_mode[*m as usize] as f64 / 1e9))).collect::<serde_json::Map<_, _>>(),
        "mode_transitions": transitions.iter().map(|(t, seq)| json!({
            "event_seq": seq,
            "time_s": (t.time_ns.saturating_sub(start_ns)) as f64 / 1e9,
            "from": t.from.name(), "to": t.to.name(), "reason": format!("{:?}", t.reason), "head_seq": t.head_seq,
        })).collect::<Vec<_>>(),
        "controller": controller.counters(),
        "malformed_packets": malformed.load(Ordering::Relaxed),
        "resets_received": resets_received,
        "max_ik_error_mm": max_ik_error_m.lock().map(|m| *m * 1e3).unwrap_or(f64::NAN),
        "recording": opts.record.as_ref().map(|p| p.display().to_string()),
    });
    drop(record);
    drop(rec_tx);
    if let Some(h) = recorder {
        let written = h.join().map_err(|_| anyhow!("the recorder thread panicked"))?.context("recording")?;
        tracing::info!(messages = written, "recording closed");
    }
    Ok(summary)
}
