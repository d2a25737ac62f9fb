//! Long-term recovery on interruptions (issue 15's experiment, in virtual time, LOSO): a
//! complete outage starts at a random point of a labelled MP in a test trial, and each method
//! runs from there until it stops.
//!
//! **Where.** Per MP, [`InterruptionPlan::per_mp`] points drawn with a seeded generator over
//! every LOSO fold's test trials: a segment of that MP (both arms' segments), then a point
//! uniformly in its middle 90 %. The transfer the point belongs to ends with the right
//! grasper's next `Release(Grasper, Peg)`; points in a transfer that does not finish in the
//! trial are not drawn.
//!
//! **How.** The whole trial up to the point is teleoperated through the real
//! [`PatientLoop`] without loss at the live protocol's command rate (so the task trackers have
//! seen every earlier transfer); then no packet arrives again. Short-term recovery is the
//! Kalman filter for every method; after `T_max` the methods differ:
//! - `dmp`: Long-Term Recovery with the primitives planner and the fold's DMP library
//!   (learned from its training trials);
//! - `decelerate_to_stop`: the stop in place;
//! - `kalman_only`: no Long-Term Recovery: the Kalman filter predicts until the
//!   demonstration's transfer ends.
//!
//! The recognizer is stood in for by the ground-truth labels: until the outage the label of
//! the frame, after it the label at the outage, offered at 30 Hz with the current time (the
//! live recognizer keeps recognizing the robot's own motion). The arms are kinematic: the
//! executed pose is the envelope's setpoint (the PD arm tracks it at 20 Hz bandwidth; the
//! closed-loop harness of Fig. 7 simulates it).
//!
//! **Scored** at the end (E-Stop entered, or the demonstration's transfer end for
//! `kalman_only`, at most [`InterruptionPlan::max_run_s`] after the outage):
//! - the safe state, checked by [`PatientLoop`]'s judge from the executed poses
//!   (`patient_primitives::safe_state`), every criterion;
//! - the position and orientation RMSE of the executed path from the outage to the end
//!   against the demonstrated rest of the transfer, both arms, both resampled to
//!   [`PATH_SAMPLES`] poses by normalised time (as `eval primitives` compares paths: the
//!   course, not the timing);
//! - envelope clamps from the plan's start (Long-Term Recovery entered; for `kalman_only`,
//!   `T_max` after the outage) to the end: the envelope had to change a command (a setpoint
//!   outside it cannot happen). What the short-term phase before it does is the same Kalman
//!   filter for every method.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::sync::Arc;

use patient_core::context::{ArmActivity, MotionContext};
use patient_core::controller::ReceivedCommand;
use patient_core::predictor::{KalmanConfig, PlanReport};
use patient_core::tick_inputs::{PlanRequest, TickInputs};
use patient_primitives::dmp::{resample, DmpConfig};
use patient_primitives::library::DmpLibrary;
use patient_primitives::PrimitiveError;
use patient_stack::config::PatientConfig;
use patient_stack::long_term::{planner_with_library, Site};
use patient_stack::registry;
use patient_stack::runtime::{self, LoopIo, VirtualClock};
use patient_stack::tick::{PatientLoop, TickOutput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use teleop_data::dataset::{Dataset, Trial};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::{Grasper, GrasperArms, MotionPrimitive};
use teleop_protocol::wire::{flags, Mode, SurgeonCommand, ARM_COUNT};

use crate::horizon_feed::{AfterTick, HorizonSource, VirtualWorkers};
use crate::path::ErrorSums;
use crate::protocol::StreamSpec;
use crate::stream::TrialStream;

/// The methods, in report order.
pub const METHODS: [&str; 3] = ["dmp", "decelerate_to_stop", "kalman_only"];

/// What follows Short-Term Recovery in a method.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LongTerm {
    /// The primitives planner with the fold's library.
    Primitives,
    /// Decelerate to a stop.
    Stop,
    /// Nothing: Short-Term Recovery predicts until the demonstration's transfer ends.
    Never,
}

/// How a method recovers from an outage.
#[derive(Clone, Copy, Debug)]
pub struct Method {
    pub name: &'static str,
    pub short_term: &'static registry::ShortTermKind,
    /// How long Short-Term Recovery lasts, ms (`None`: the configuration's `T_max`).
    pub t_max_ms: Option<f64>,
    pub long_term: LongTerm,
}

impl Method {
    /// The configuration of the method: `base` with its predictor, `T_max` and planner.
    fn config(&self, base: &PatientConfig) -> PatientConfig {
        let mut cfg = base.clone();
        cfg.predictor.short_term = self.short_term;
        cfg.long_term.kind =
            if self.long_term == LongTerm::Primitives { &registry::PRIMITIVES } else { &registry::DECELERATE_TO_STOP };
        if self.long_term == LongTerm::Never {
            cfg.controller.t_max_ms = 1e12;
        } else if let Some(t) = self.t_max_ms {
            cfg.controller.t_max_ms = t;
        }
        cfg
    }
}

/// The methods of this experiment (module docs), in [`METHODS`] order.
pub const INTERRUPTION_METHODS: [Method; 3] = [
    Method { name: "dmp", short_term: &registry::KALMAN, t_max_ms: None, long_term: LongTerm::Primitives },
    Method { name: "decelerate_to_stop", short_term: &registry::KALMAN, t_max_ms: None, long_term: LongTerm::Stop },
    Method { name: "kalman_only", short_term: &registry::KALMAN, t_max_ms: None, long_term: LongTerm::Never },
];

/// Poses each path is resampled to before the errors.
pub const PATH_SAMPLES: usize = 200;

/// The recognizer's stand-in rate (the live recognizer runs at the model's 30 Hz).
const CONTEXT_PERIOD_NS: u64 = 33_333_333;

/// What to run.
#[derive(Clone, Debug)]
pub struct InterruptionPlan {
    /// Interruptions per MP, over all folds' test trials.
    pub per_mp: usize,
    pub seed: u64,
    /// How the console streams the trials before the outage.
    pub stream: StreamSpec,
    /// The longest run after the outage, seconds.
    pub max_run_s: f64,
    pub threads: usize,
}

/// One interruption.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interruption {
    pub trial: usize,
    pub mp: MotionPrimitive,
    pub arm: usize,
    /// The outage starts at this frame of the trial.
    pub frame: usize,
    /// The frame after the transfer's last `Release(Grasper, Peg)`.
    pub transfer_end_frame: usize,
}

/// One method on one interruption.
#[derive(Clone, Debug)]
pub struct RunResult {
    pub method: &'static str,
    pub interruption: Interruption,
    pub safe: bool,
    pub failures: Vec<&'static str>,
    pub errors: ErrorSums,
    /// The same paths' errors after DTW (the paper's metric; the executed path taken at the
    /// demonstration's frame rate first).
    pub errors_dtw: ErrorSums,
    pub envelope_clamps: u64,
    /// From the outage to the end, seconds.
    pub run_s: f64,
    pub plan: Option<PlanReport>,
    /// The executed poses from the outage to the end, both arms, task frame, one per control
    /// period (for figures; [`evaluate_methods`] keeps them only when asked).
    pub executed: Vec<[ArmPose; ARM_COUNT]>,
}

/// Every run, in (interruption, method) order.
#[derive(Clone, Debug, Default)]
pub struct InterruptionResults {
    pub runs: Vec<RunResult>,
    pub interruptions: usize,
    pub wall_s: f64,
}

/// The frame after the right grasper's first `Release(Grasper, Peg)` at or after `from`.
fn transfer_end(trial: &Trial, from: usize) -> Option<usize> {
    let labels = trial.labels.as_ref()?;
    let right = GrasperArms::default().arm(Grasper::Right);
    let is_release = |k: usize| labels.get(k).is_some_and(|l| l.arm[right] == MotionPrimitive::ReleaseGrasperPeg);
    let start = (from..labels.len()).find(|&k| is_release(k))?;
    Some((start..labels.len()).find(|&k| !is_release(k)).unwrap_or(labels.len()))
}

/// Draws the interruptions (module docs).
pub fn choose(ds: &Dataset, per_mp: usize, seed: u64) -> Vec<Interruption> {
    let mut by_mp: BTreeMap<MotionPrimitive, Vec<(usize, usize, usize, usize)>> = BTreeMap::new();
    for fold in ds.loso_folds() {
        for &t in &fold.test {
            for s in crate::primitives::trial_segments(&ds.trials[t]).unwrap_or_default() {
                by_mp.entry(s.mp).or_default().push((t, s.arm, s.start, s.poses.len()));
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for (mp, segments) in by_mp {
        let mut drawn = 0;
        let mut tries = 0;
        while drawn < per_mp && tries < 20 * per_mp && !segments.is_empty() {
            tries += 1;
            let (t, arm, start, len) = segments[rng.random_range(0..segments.len())];
            let frame = start + (len as f64 * rng.random_range(0.05..0.95)) as usize;
            if let Some(end) = transfer_end(&ds.trials[t], frame) {
                out.push(Interruption { trial: t, mp, arm, frame, transfer_end_frame: end });
                drawn += 1;
            }
        }
    }
    out
}

/// The ground-truth stand-in for the recognizer at `frame`.
fn context_at(trial: &Trial, frame: usize, now_ns: u64) -> Option<MotionContext> {
    let l = trial.labels.as_ref()?.get(frame)?;
    Some(MotionContext { time_ns: now_ns, arms: l.arm.map(|mp| ArmActivity { mp, confidence: 1.0 }) })
}

/// What one run needs besides its interruption: the fold's library and, for a
/// horizon-driven short-term predictor, the fold's learned model.
#[derive(Clone, Copy)]
pub struct RunInputs<'a> {
    pub library: &'a Arc<DmpLibrary>,
    pub horizon: Option<&'a HorizonSource>,
    /// The fold's Kalman constants ([`FoldInputs::kalman`]); `None`: the configuration's.
    pub kalman: Option<&'a KalmanConfig>,
}

/// The packets the console sent by `now_ns` and before the outage, from `next_seq` on.
fn packets_until(
    stream: &TrialStream,
    now_ns: u64,
    outage_ns: u64,
    next_seq: &mut usize,
    out: &mut Vec<ReceivedCommand>,
) {
    while *next_seq < stream.len() && stream.send_ns(*next_seq) <= now_ns && stream.send_ns(*next_seq) < outage_ns {
        let seq = *next_seq;
        let command = SurgeonCommand {
            session_id: 1,
            stream_id: 0,
            seq: seq as u64,
            sent_ns: stream.send_ns(seq),
            flags: flags::PEDAL_ENGAGED,
            delta: stream.commands[seq],
        };
        out.push(ReceivedCommand { recv_ns: stream.send_ns(seq), command });
        *next_seq += 1;
    }
}

/// What a run recorded after the outage.
#[derive(Default)]
struct Trace {
    executed: Vec<[ArmPose; ARM_COUNT]>,
    safe_state: Option<patient_primitives::safe_state::SafeStateReport>,
    clamps_at_plan: Option<u64>,
    stopped_ns: Option<u64>,
}

/// One interruption as the runtime's adapter: virtual time, the trial's packets until the
/// outage and none after, the labels standing in for the recognizer, a kinematic arm (the
/// measured pose is the last setpoint), and the trace after the outage.
struct Interrupted<'a> {
    clock: VirtualClock,
    trial: &'a Trial,
    stream: &'a TrialStream,
    /// The outage's frame, and its time.
    frame: usize,
    outage_ns: u64,
    next_seq: usize,
    last_setpoints: [ArmPose; ARM_COUNT],
    trace: Trace,
    workers: VirtualWorkers,
}

impl LoopIo for Interrupted<'_> {
    fn next_tick(&mut self) -> Option<u64> {
        self.clock.next_tick()
    }

    fn gather(&mut self, inputs: &mut TickInputs) {
        let now_ns = inputs.now_ns;
        packets_until(self.stream, now_ns, self.outage_ns, &mut self.next_seq, &mut inputs.packets);
        if now_ns % CONTEXT_PERIOD_NS < self.clock.period_ns() {
            let rate = self.trial.kinematics.rate_hz;
            let frame = ((now_ns.min(self.outage_ns) as f64 / 1e9) * rate) as usize;
            inputs.motion_context = context_at(self.trial, frame.min(self.frame), now_ns);
        }
        self.workers.gather(inputs);
    }

    fn submit_plan(&mut self, request: PlanRequest) {
        self.workers.submit_plan(request);
    }

    fn measured(&mut self) -> [ArmPose; ARM_COUNT] {
        self.last_setpoints
    }

    fn emit(&mut self, inputs: &TickInputs, tick: &TickOutput, patient: &PatientLoop) -> ControlFlow<()> {
        let now_ns = inputs.now_ns;
        self.last_setpoints = tick.setpoints;
        let executed = || patient.task_frame().to_task(&tick.setpoints);
        let controller = patient.controller();
        let at = AfterTick {
            now_ns,
            head_seq: tick.step.head_seq.unwrap_or(0),
            s_last: controller.monitor_stats().s_last,
            mode: tick.step.mode,
            resets_honoured: controller.counters().resets_honoured,
            stream: self.stream,
        };
        // The measured poses are the setpoints here (`measured`), the executed reference too.
        self.workers.after_tick(&at, executed, executed);
        if now_ns < self.outage_ns {
            return ControlFlow::Continue(());
        }
        // Clamps count from the judged episode's start: entering Long-Term Recovery, or T_max
        // for a method that never enters it (the loop begins it there: run_one).
        if patient.safe_state_episode_open() && self.trace.clamps_at_plan.is_none() {
            self.trace.clamps_at_plan = Some(patient.clamps());
        }
        self.trace.executed.push(patient.task_frame().to_task(&tick.setpoints));
        if tick.safe_state.is_some() {
            self.trace.safe_state = tick.safe_state;
        }
        if tick.step.mode == Mode::EStop {
            self.trace.stopped_ns = Some(now_ns);
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    }
}

/// Runs one method on one interruption (module docs).
pub fn run_one(
    ds: &Dataset,
    base: &PatientConfig,
    inputs: RunInputs,
    plan: &InterruptionPlan,
    it: &Interruption,
    method: &Method,
) -> RunResult {
    let trial = &ds.trials[it.trial];
    let mut cfg = method.config(base);
    if let Some(k) = inputs.kalman {
        cfg.predictor.kalman = k.clone();
    }
    let stream = TrialStream::from_trial(trial, &plan.stream);
    let rate = trial.kinematics.rate_hz;
    let frame_ns = |k: usize| (k as f64 / rate * 1e9) as u64;
    let outage_ns = frame_ns(it.frame);
    let to_transfer_end = method.long_term == LongTerm::Never;
    let end_ns =
        if to_transfer_end { frame_ns(it.transfer_end_frame) } else { outage_ns + (plan.max_run_s * 1e9) as u64 };
    let task_frame = cfg.task_frame.task_frame();
    let home = task_frame.to_base(&stream.poses[0]);
    let mut patient = if method.long_term == LongTerm::Primitives {
        let planner = planner_with_library(&cfg, &Site::new(&cfg, home), Arc::clone(inputs.library));
        PatientLoop::with_planner(&cfg, 1, home, Box::new(planner))
    } else {
        PatientLoop::new(&cfg, 1, home)
    };
    let period_ns = cfg.control_period_us * 1000;
    let mut io = Interrupted {
        clock: VirtualClock::until(period_ns, end_ns),
        trial,
        stream: &stream,
        frame: it.frame,
        outage_ns,
        next_seq: 1,
        last_setpoints: home,
        trace: Trace::default(),
        workers: VirtualWorkers::new(inputs.horizon, stream.period_ns, crate::session::virtual_plan_latency_ns(&cfg)),
    };
    patient.start(0);
    if to_transfer_end {
        patient.begin_safe_state_episode_at(outage_ns + (base.controller.t_max_ms * 1e6) as u64);
    }
    runtime::run(&mut patient, &mut io);
    let (trace, last_setpoints) = (io.trace, io.last_setpoints);
    let safe_state = trace.safe_state.unwrap_or_else(|| patient.check_safe_state(&last_setpoints));
    let demo: Vec<[ArmPose; ARM_COUNT]> =
        trial.kinematics.frames[it.frame..it.transfer_end_frame.min(trial.kinematics.frames.len())].to_vec();
    RunResult {
        method: method.name,
        interruption: *it,
        safe: safe_state.reached(),
        failures: safe_state.failures(),
        errors: path_errors(&trace.executed, &demo),
        errors_dtw: path_errors_dtw(&trace.executed, &demo, period_ns, rate),
        envelope_clamps: patient.clamps().saturating_sub(trace.clamps_at_plan.unwrap_or(patient.clamps())),
        run_s: trace.stopped_ns.unwrap_or(end_ns).saturating_sub(outage_ns) as f64 / 1e9,
        plan: patient.controller().long_term_report(),
        executed: trace.executed,
    }
}

/// Both arms' errors of `executed` against `demo`, each resampled to [`PATH_SAMPLES`] (one
/// segment).
fn path_errors(executed: &[[ArmPose; ARM_COUNT]], demo: &[[ArmPose; ARM_COUNT]]) -> ErrorSums {
    let mut e = ErrorSums { segments: 1, ..Default::default() };
    if executed.len() < 2 || demo.len() < 2 {
        return e;
    }
    for arm in 0..ARM_COUNT {
        let a = resample(&executed.iter().map(|p| p[arm]).collect::<Vec<_>>(), PATH_SAMPLES);
        let b = resample(&demo.iter().map(|p| p[arm]).collect::<Vec<_>>(), PATH_SAMPLES);
        let arm_errors = crate::primitives::errors(&b, &a);
        e.sq_position_m2 += arm_errors.sq_position_m2;
        e.sq_orientation_rad2 += arm_errors.sq_orientation_rad2;
        e.pairs += arm_errors.pairs;
    }
    e
}

/// Both arms' errors of `executed` (one per `period_ns`) against `demo` (at `rate_hz`)
/// after DTW, the executed path taken at the demonstration's rate first.
fn path_errors_dtw(
    executed: &[[ArmPose; ARM_COUNT]],
    demo: &[[ArmPose; ARM_COUNT]],
    period_ns: u64,
    rate_hz: f64,
) -> ErrorSums {
    let mut e = ErrorSums { segments: 1, ..Default::default() };
    let every = ((1e9 / rate_hz) / period_ns.max(1) as f64).round().max(1.0) as usize;
    if executed.len() < 2 || demo.len() < 2 {
        return e;
    }
    for arm in 0..ARM_COUNT {
        let made: Vec<ArmPose> = executed.iter().step_by(every).map(|p| p[arm]).collect();
        let shown: Vec<ArmPose> = demo.iter().map(|p| p[arm]).collect();
        let (dtw, _) = crate::library_fit::score(&shown, &made, rate_hz);
        e.sq_position_m2 += dtw.sq_position_m2;
        e.sq_orientation_rad2 += dtw.sq_orientation_rad2;
        e.pairs += dtw.pairs;
    }
    e
}

/// Every interruption with every method, each fold's library learned from its training
/// trials.
pub fn evaluate(
    ds: &Dataset,
    base: &PatientConfig,
    plan: &InterruptionPlan,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<InterruptionResults, PrimitiveError> {
    let mut libraries: BTreeMap<u32, Arc<DmpLibrary>> = BTreeMap::new();
    for fold in ds.loso_folds() {
        libraries.insert(
            fold.held_out_trial,
            Arc::new(crate::primitives::library_for(ds, &fold.train, &DmpConfig::default())?),
        );
    }
    let kalman = crate::predictor_tuning::fold_kalman(ds, base, plan.stream, plan.seed, plan.threads);
    let folds = FoldInputs { libraries, horizons: BTreeMap::new(), kalman };
    Ok(evaluate_methods(ds, base, plan, &INTERRUPTION_METHODS, &folds, false, progress))
}

/// Each fold's library and learned short-term model, by held-out trial number.
#[derive(Clone, Default)]
pub struct FoldInputs {
    pub libraries: BTreeMap<u32, Arc<DmpLibrary>>,
    pub horizons: BTreeMap<u32, HorizonSource>,
    /// The Kalman constants each fold tuned on its training trials
    /// ([`crate::predictor_tuning::fold_kalman`]), for the short-term phase and the learned
    /// predictor's fallback; a fold without runs the configuration's.
    pub kalman: BTreeMap<u32, KalmanConfig>,
}

/// Every interruption with every one of `methods`, each trial run with its fold's inputs;
/// the executed poses are kept when `keep_paths` (for figures), else dropped.
pub fn evaluate_methods(
    ds: &Dataset,
    base: &PatientConfig,
    plan: &InterruptionPlan,
    methods: &[Method],
    folds: &FoldInputs,
    keep_paths: bool,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> InterruptionResults {
    let wall = std::time::Instant::now();
    let interruptions = choose(ds, plan.per_mp, plan.seed);
    let jobs: Vec<(usize, usize)> =
        (0..interruptions.len()).flat_map(|i| (0..methods.len()).map(move |m| (i, m))).collect();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let empty = Arc::new(DmpLibrary::default());
    let runs = crate::experiments::parallel(jobs.len(), plan.threads, |j| {
        let (i, m) = jobs[j];
        let it = &interruptions[i];
        let fold = ds.trials[it.trial].trial;
        let method = &methods[m];
        let horizon = method.short_term.horizon.and_then(|_| folds.horizons.get(&fold));
        let inputs = RunInputs {
            library: folds.libraries.get(&fold).unwrap_or(&empty),
            horizon,
            kalman: folds.kalman.get(&fold),
        };
        let mut r = run_one(ds, base, inputs, plan, it, method);
        if !keep_paths {
            r.executed = Vec::new();
        }
        progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1, jobs.len());
        r
    });
    InterruptionResults { runs, interruptions: interruptions.len(), wall_s: wall.elapsed().as_secs_f64() }
}

/// Per (method, MP), and pooled: what the CSV and the table show.
#[derive(Clone, Debug, Default)]
pub struct Cell {
    pub runs: usize,
    pub safe: usize,
    pub errors: ErrorSums,
    pub errors_dtw: ErrorSums,
    pub envelope_clamps: u64,
    /// Runs whose plan fell back to the stop.
    pub fallbacks: usize,
    pub run_s: f64,
}

impl Cell {
    fn add(&mut self, r: &RunResult) {
        self.runs += 1;
        self.safe += usize::from(r.safe);
        self.errors.merge(&r.errors);
        self.errors_dtw.merge(&r.errors_dtw);
        self.envelope_clamps += r.envelope_clamps;
        self.fallbacks += usize::from(r.plan.as_ref().is_some_and(|p| p.fallback_reason.is_some()));
        self.run_s += r.run_s;
    }

    pub fn safe_state_rate(&self) -> f64 {
        if self.runs == 0 {
            0.0
        } else {
            self.safe as f64 / self.runs as f64
        }
    }
}

impl InterruptionResults {
    /// The cell of `method` and `mp` (`None`: every MP pooled).
    pub fn cell(&self, method: &str, mp: Option<MotionPrimitive>) -> Cell {
        let mut c = Cell::default();
        for r in self.runs.iter().filter(|r| r.method == method && mp.is_none_or(|m| r.interruption.mp == m)) {
            c.add(r);
        }
        c
    }

    pub fn mps(&self) -> Vec<MotionPrimitive> {
        let set: std::collections::BTreeSet<MotionPrimitive> = self.runs.iter().map(|r| r.interruption.mp).collect();
        set.into_iter().collect()
    }

    /// How often each safe-state criterion failed, per method.
    pub fn failures(&self, method: &str) -> BTreeMap<&'static str, usize> {
        let mut out = BTreeMap::new();
        for r in self.runs.iter().filter(|r| r.method == method) {
            for f in &r.failures {
                *out.entry(*f).or_default() += 1;
            }
        }
        out
    }
}

/// `interruptions.csv`: `method,mp,safe_state_rate,position_rmse_mm,orientation_rmse_rad,
/// envelope_violations,runs` (pooled row `all MPs`; `envelope_violations` counts the
/// envelope's clamps from the plan's start).
pub fn csv(res: &InterruptionResults) -> String {
    let mut s =
        String::from("method,mp,safe_state_rate,position_rmse_mm,orientation_rmse_rad,envelope_violations,runs\n");
    for method in METHODS {
        let rows = res.mps().into_iter().map(|mp| (mp.label(), res.cell(method, Some(mp))));
        for (label, c) in rows.chain([("all MPs", res.cell(method, None))]) {
            s.push_str(&format!(
                "{method},\"{label}\",{:.4},{:.4},{:.5},{},{}\n",
                c.safe_state_rate(),
                c.errors.position_rmse_mm(),
                c.errors.orientation_rmse_rad(),
                c.envelope_clamps,
                c.runs
            ));
        }
    }
    s
}

/// `interruptions.md`: the table, the failed criteria, the fallbacks' reasons.
pub fn markdown(res: &InterruptionResults, synthetic: bool, t_max_ms: f64) -> String {
    let data = if synthetic { "SYNTHETIC data" } else { "real data" };
    let mut md = format!(
        "# Long-term recovery on interruptions ({data})\n\n{} complete outages at random points of the labelled MPs \
         of every LOSO fold's test trials; Kalman short-term recovery for {t_max_ms:.0} ms (T_max), then each method \
         (module docs of `patient_eval::interruptions`). Safe-state rate / position RMSE mm / orientation RMSE rad of \
         the executed against the demonstrated rest of the transfer / envelope clamps from the plan's start.\n\n| MP | runs |",
        res.interruptions
    );
    for m in METHODS {
        md.push_str(&format!(" {m} |"));
    }
    md.push_str(&format!("\n|---|---|{}\n", "---|".repeat(METHODS.len())));
    for mp in res.mps().into_iter().map(Some).chain([None]) {
        let runs = res.cell(METHODS[0], mp).runs;
        md.push_str(&format!("| {} | {runs} |", mp.map_or("all MPs", |m| m.label())));
        for m in METHODS {
            let c = res.cell(m, mp);
            md.push_str(&format!(
                " {:.0} % / {:.2} / {:.3} / {} |",
                100.0 * c.safe_state_rate(),
                c.errors.position_rmse_mm(),
                c.errors.orientation_rmse_rad(),
                c.envelope_clamps
            ));
        }
        md.push('\n');
    }
    md.push_str("\nFailed safe-state criteria (runs):\n\n");
    for m in METHODS {
        let f: Vec<String> = res.failures(m).iter().map(|(k, n)| format!("{k} {n}")).collect();
        let c = res.cell(m, None);
        let listed = if f.is_empty() { "none".to_string() } else { f.join(", ") };
        md.push_str(&format!("- {m}: {listed} (mean run {:.1} s)\n", c.run_s / c.runs.max(1) as f64));
    }
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    for r in &res.runs {
        if let Some(why) = r.plan.as_ref().and_then(|p| p.fallback_reason.clone()) {
            *reasons.entry(why).or_default() += 1;
        }
    }
    if !reasons.is_empty() {
        md.push_str("\nPlans that fell back to the stop:\n\n");
        for (why, n) in reasons {
            md.push_str(&format!("- {n} × {why}\n"));
        }
    }
    md
}

/// `interruptions_runs.csv`: one row per run (trial, MP, arm, frame, method, safe, failed
/// criteria, errors, clamps, run time, the plan's MPs and fallback).
pub fn runs_csv(ds: &Dataset, res: &InterruptionResults) -> String {
    let mut s = String::from(
        "trial,mp,arm,frame,method,safe,failures,position_rmse_mm,orientation_rmse_rad,envelope_clamps,run_s,plan,fallback\n",
    );
    for r in &res.runs {
        let it = &r.interruption;
        let t = &ds.trials[it.trial];
        let plan = r.plan.as_ref().map_or(String::new(), |p| {
            p.steps
                .iter()
                .map(|s| format!("{}@{}{}", s.mp, s.arm, if s.settled == Some(false) { "!" } else { "" }))
                .collect::<Vec<_>>()
                .join(" > ")
        });
        let fallback = r.plan.as_ref().and_then(|p| p.fallback_reason.clone().or(p.from.clone())).unwrap_or_default();
        s.push_str(&format!(
            "{}_T{:02},\"{}\",{},{},{},{},\"{}\",{:.3},{:.4},{},{:.2},\"{}\",\"{}\"\n",
            t.subject,
            t.trial,
            it.mp.label(),
            it.arm,
            it.frame,
            r.method,
            r.safe,
            r.failures.join(" "),
            r.errors.position_rmse_mm(),
            r.errors.orientation_rmse_rad(),
            r.envelope_clamps,
            r.run_s,
            plan,
            fallback.replace('"', "'")
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_data::interpolation::Interpolation;

    /// On a small SYNTHETIC set the DMP planner reaches the checked safe state where stopping
    /// and extrapolating do not, and stays closer to the demonstrated rest of the transfer.
    #[test]
    fn the_planner_completes_interrupted_transfers_that_the_baselines_leave_unsafe() {
        let dir = tempfile::tempdir().unwrap();
        teleop_data::synthetic::generate_dataset(dir.path(), 4, 3, 5).unwrap();
        let ds = Dataset::load(dir.path()).unwrap();
        let plan = InterruptionPlan {
            per_mp: 2,
            seed: 3,
            stream: StreamSpec::live(500.0, Interpolation::Cubic),
            max_run_s: 60.0,
            threads: 2,
        };
        let res = evaluate(&ds, &PatientConfig::default(), &plan, &|_, _| {}).unwrap();
        assert_eq!(res.interruptions, 12, "two per MP, six MPs");
        assert_eq!(res.runs.len(), 36);
        let (dmp, stop, kalman) =
            (res.cell("dmp", None), res.cell("decelerate_to_stop", None), res.cell("kalman_only", None));
        assert!(dmp.safe_state_rate() >= 0.9, "dmp safe in {} of {}: {:?}", dmp.safe, dmp.runs, res.failures("dmp"));
        assert!(
            dmp.safe_state_rate() > stop.safe_state_rate() + 0.5
                && dmp.safe_state_rate() > kalman.safe_state_rate() + 0.5
        );
        assert!(dmp.errors.position_rmse_mm() < stop.errors.position_rmse_mm());
        assert!(res.runs.iter().all(|r| r.errors.position_rmse_mm().is_finite()));
        let csv = csv(&res);
        assert!(csv.starts_with("method,mp,safe_state_rate,position_rmse_mm,orientation_rmse_rad,envelope_violations"));
        assert!(csv.contains("dmp,\"all MPs\""));
    }
}
