//! The threads beside the control loop: the robot's PD loop (both simulated PSMs), the
//! feedback at 100 Hz (published, recorded) and the mode-event publisher, and what they
//! share with the loop.

use super::*;

#[derive(Clone, Copy)]
pub(super) struct RobotState {
    pub(super) measured: [ArmPose; ARM_COUNT],
    pub(super) joints: [[f64; 7]; ARM_COUNT],
}

#[derive(Clone, Copy)]
pub(super) struct ControlStatus {
    pub(super) mode: Mode,
    pub(super) head_seq: u64,
    pub(super) reference: [ArmPose; ARM_COUNT],
    /// The network monitor's median inter-arrival time, if it has samples.
    pub(super) command_period_ns: Option<u64>,
    /// `T_switch(k)` now, once the monitor has samples (for the live status).
    pub(super) t_switch_ns: Option<f64>,
    /// When the newest surgeon command arrived (the loop's clock).
    pub(super) last_packet_ns: Option<u64>,
}

/// State shared between the control, robot and feedback threads.
#[derive(Clone)]
pub(super) struct Shared {
    pub(super) stop: Arc<AtomicBool>,
    pub(super) robot_state: Arc<Mutex<RobotState>>,
    pub(super) setpoints: Arc<Mutex<[ArmPose; ARM_COUNT]>>,
    pub(super) status: Arc<Mutex<ControlStatus>>,
    pub(super) max_ik_error_m: Arc<Mutex<f64>>,
    /// The recognizer's newest output, taken by the control loop (which never waits for it).
    pub(super) context_slot: Arc<Mutex<Option<MotionContext>>>,
    /// The MP per arm the feedback carries (the latest recognized; `None` until trusted).
    pub(super) recognized: Arc<Mutex<[Option<MotionPrimitive>; ARM_COUNT]>>,
    /// Resets the controller honoured so far: the learned models empty their windows on each.
    pub(super) resets_honoured: Arc<AtomicU64>,
    /// The predictor's newest horizon, taken by the control loop (which never waits for it).
    pub(super) horizon_slot: Arc<Mutex<Option<Horizon>>>,
}

impl Shared {
    /// Everything shared, with the arms at `arm`'s home pose and nothing recognized yet.
    pub(super) fn at_home(stop: &Arc<AtomicBool>, arm: &SimulatedArm) -> Self {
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
pub(super) fn spawn_robot(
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
pub(super) struct FeedbackOptions {
    pub(super) session_id: u32,
    pub(super) period_ns: u64,
    pub(super) time_offset_ns: u64,
    /// The live status for dashboards ([`teleop_protocol::status`]), published every
    /// `status_every` feedbacks.
    pub(super) status_pub: zenoh::pubsub::Publisher<'static>,
    pub(super) status_every: u64,
}

/// The feedback thread: robot feedback (with the latched mode, so a lost mode event heals
/// itself) at the feedback rate, and the recorded state, poses and transforms. Returns the
/// number of feedback messages that could not be published.
pub(super) fn spawn_feedback(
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
pub(super) fn live_status(now: u64, st: &RobotState, cs: &ControlStatus) -> String {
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
pub(super) fn record_state(recording: &Recording, now: u64, unix: u64, st: &RobotState, cs: &ControlStatus) {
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
pub(super) fn spawn_mode_publisher(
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
