//! The control loop: the runtime's live adapter (`Live`, a `LoopIo`) driving
//! `PatientLoop::tick` at 1 kHz, what it records and what it counts.

use super::*;

/// Mode transitions the exit summary lists: the newest ones (the recording keeps every one,
/// on `/patient/mode_event`). A long session would otherwise grow the node's memory and its
/// summary without bound (27 789 transitions, 5.4 MB, in a 10-minute session).
pub(super) const SUMMARY_TRANSITIONS: usize = 1000;

/// The session's transitions: counts of all, the newest [`SUMMARY_TRANSITIONS`] in full.
#[derive(Default)]
pub(super) struct TransitionLog {
    pub(super) recent: std::collections::VecDeque<(ModeTransition, u32)>,
    pub(super) total: u32,
    pub(super) visited: [bool; 4],
}

impl TransitionLog {
    /// Records `t` and returns its event number.
    pub(super) fn push(&mut self, t: ModeTransition) -> u32 {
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

/// What the control loop counts while it runs, for the summary: [`Live`] fills it and
/// [`LoopOutcome`] hands it on.
pub(super) struct LoopTally {
    pub(super) transitions: TransitionLog,
    pub(super) mode_events_undelivered: u64,
    /// Long-Term Recovery episodes begun, and the last one's end record (plan, safe state).
    pub(super) long_term_episodes: u64,
    pub(super) long_term_last: Option<Value>,
    /// The control loop's schedule keeping.
    pub(super) timing: LoopTiming,
    /// The same in the first second of each Long-Term Recovery (the plan is being made).
    pub(super) long_term_first_s: FirstSecond,
}

impl LoopTally {
    fn new(period_ns: u64) -> Self {
        Self {
            transitions: TransitionLog::default(),
            mode_events_undelivered: 0,
            long_term_episodes: 0,
            long_term_last: None,
            timing: LoopTiming::new(period_ns),
            long_term_first_s: FirstSecond::new(period_ns),
        }
    }
}

/// What the control loop leaves for the summary.
pub(super) struct LoopOutcome {
    pub(super) patient: PatientLoop,
    pub(super) start_ns: u64,
    pub(super) end_ns: u64,
    /// Resident memory when the control loop started, KiB (Linux; `None` elsewhere).
    pub(super) rss_kb_start: Option<u64>,
    pub(super) tally: LoopTally,
    /// The planner thread's work, and the requests it could not take.
    pub(super) planner: PlanWorkerOutcome,
    pub(super) plans_undelivered: u64,
}

/// How the control loop kept its schedule in the first second of every Long-Term Recovery,
/// when the plan is made (off this thread): the same [`LoopTiming`] as the whole loop's, over
/// those iterations only, and the longest iteration (inputs, tick, outputs), microseconds.
pub(super) struct FirstSecond {
    pub(super) episodes: u64,
    pub(super) timing: LoopTiming,
    pub(super) max_tick_us: f64,
}

impl FirstSecond {
    pub(super) fn new(period_ns: u64) -> Self {
        Self { episodes: 0, timing: LoopTiming::new(period_ns), max_tick_us: 0.0 }
    }

    /// `{episodes, max_tick_us}` beside [`LoopTiming::summary`]'s keys.
    pub(super) fn summary(&self) -> Value {
        let mut v = self.timing.summary();
        v["episodes"] = json!(self.episodes);
        v["max_tick_us"] = json!(self.max_tick_us);
        v
    }
}

/// The window [`FirstSecond`] covers.
pub(super) const LONG_TERM_FIRST_NS: u64 = 1_000_000_000;

/// The control loop (this thread): the runtime ([`patient_stack::runtime`]) with the live
/// adapter, every control period until `stop` or the deadline.
pub(super) fn control_loop(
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
        start_ns,
        tally: LoopTally::new(period_ns),
        fault_log: RateLimiter::new(1_000_000_000),
        last_monitor_record_ns: 0,
        planner,
        tick_started_ns: start_ns,
        long_term_since_ns: None,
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
        rss_kb_start,
        tally: live.tally,
        planner,
        plans_undelivered,
    }
}

/// The live node as the runtime's adapter: the monotonic clock sleeping to each deadline
/// (no catching up after an overrun), the inputs the Zenoh callbacks and the model threads
/// left, the PD thread as the robot, and the tick's results published and recorded.
pub(super) struct Live<'a> {
    pub(super) session_id: u32,
    pub(super) inputs: &'a Inputs,
    pub(super) clock: MonotonicClock,
    pub(super) home: ArmPose,
    pub(super) sh: &'a Shared,
    pub(super) recording: &'a Recording,
    pub(super) mode_tx: &'a mpsc::Sender<ModeEvent>,
    pub(super) period_ns: u64,
    /// The next tick's deadline.
    pub(super) next_ns: u64,
    pub(super) first: bool,
    pub(super) deadline_ns: Option<u64>,
    pub(super) start_ns: u64,
    pub(super) tally: LoopTally,
    pub(super) fault_log: RateLimiter,
    pub(super) last_monitor_record_ns: u64,
    pub(super) planner: PlanWorker,
    /// When the current tick began (its `now`), for its duration.
    pub(super) tick_started_ns: u64,
    pub(super) long_term_since_ns: Option<u64>,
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
        self.tally.timing.woke(self.next_ns, now);
        if self.in_long_term_first_s(now) {
            self.tally.long_term_first_s.timing.woke(self.next_ns, now);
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
pub(super) fn log_requests(inputs: &TickInputs, tick: &TickOutput) {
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
pub(super) const MONITOR_RECORD_PERIOD_NS: u64 = 100_000_000;

impl Live<'_> {
    /// The first second of each Long-Term Recovery: this tick's duration, and its start.
    pub(super) fn time_long_term(&mut self, now: u64, tick: &TickOutput) {
        if tick.step.transitions.iter().any(|t| t.to == Mode::LongTermRecovery) {
            self.long_term_since_ns = Some(now);
            self.tally.long_term_first_s.episodes += 1;
        }
        if self.in_long_term_first_s(now) {
            let tick_us = self.clock.now_ns().saturating_sub(self.tick_started_ns) as f64 / 1e3;
            let w = &mut self.tally.long_term_first_s;
            w.max_tick_us = w.max_tick_us.max(tick_us);
        }
    }

    /// Whether `now` is in the first second of the latest Long-Term Recovery.
    pub(super) fn in_long_term_first_s(&self, now: u64) -> bool {
        self.long_term_since_ns.is_some_and(|t| now.saturating_sub(t) < LONG_TERM_FIRST_NS)
    }

    /// Hands a tick's results on: setpoints to the robot, status to feedback, anchors,
    /// long-term recovery's plan and verdict, and mode events to the recording and the
    /// mode-event publisher.
    pub(super) fn publish_tick(&mut self, tick: &TickOutput, now: u64, patient: &PatientLoop) {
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
    pub(super) fn publish_transitions(&mut self, tick: &TickOutput, now: u64) {
        for t in &tick.step.transitions {
            let event_seq = self.tally.transitions.push(*t);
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
                self.tally.mode_events_undelivered += 1;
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
    pub(super) fn record_long_term(&mut self, tick: &TickOutput, now: u64, patient: &PatientLoop) {
        let began = tick.step.transitions.iter().any(|t| t.to == Mode::LongTermRecovery);
        if !began && tick.safe_state.is_none() {
            return;
        }
        let plan = patient.controller().long_term_report();
        let steps = plan.as_ref().map_or(String::new(), |p| {
            p.steps.iter().map(|s| format!("{} (arm {}, {})", s.mp, s.arm, s.model)).collect::<Vec<_>>().join(" > ")
        });
        if began {
            self.tally.long_term_episodes += 1;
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
            self.tally.long_term_last = Some(end);
        }
    }
}

/// The network monitor's statistics, every [`MONITOR_RECORD_PERIOD_NS`].
pub(super) fn record_monitor(recording: &Recording, now: u64, c: &RecoveryController, mode: Mode) {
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
