//! The one runtime of the patient loop: it drives [`PatientLoop::tick`] from a clock, an
//! input source and a robot, in one order, for every way the loop runs (in the spirit of
//! copper-rs's task graph, which is the same live and in resim):
//!
//! | adapter | clock | input source | robot |
//! |---|---|---|---|
//! | the live node (`patient-side`) | monotonic, sleeping to each deadline | Zenoh callbacks, the recognizer's and predictor's slots | the PD thread's setpoints and measured poses |
//! | `patient-side resim` | the recorded ticks' times | the recorded [`TickInputs`] | the recorded measured poses |
//! | the harness (`patient_eval::session`) | virtual, [`VirtualClock`] | the virtual network's deliveries, the harness's surgeon | simulated PSMs stepped in virtual time |
//! | `eval interruptions` (`patient_eval::interruptions`) | virtual, [`VirtualClock`] | a scripted outage | the setpoints (a perfect arm) |
//!
//! An adapter implements [`LoopIo`]; [`run`] is the loop. What decides what the robot does
//! (the order the inputs are applied in, a surgeon request acting once, the measured poses
//! read only when needed and kept for the record) is in the tick, so every adapter gets it.

use std::ops::ControlFlow;

use patient_core::tick_inputs::{PlanDelivery, PlanRequest, TickInputs};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

use crate::tick::{PatientLoop, TickOutput};

/// What an adapter gives the runtime: the clock, the inputs, the robot and the outputs.
pub trait LoopIo {
    /// The clock: the time of the next tick, nanoseconds on the loop's clock (a live clock
    /// waits for it first), or `None` to stop.
    fn next_tick(&mut self) -> Option<u64>;
    /// The input source: fills `inputs` (already cleared, at the tick's time) with what
    /// arrived since the last tick.
    fn gather(&mut self, inputs: &mut TickInputs);
    /// The robot: both arms' measured poses (base frames), read only when the tick needs them.
    fn measured(&mut self) -> [ArmPose; ARM_COUNT];
    /// The robot sink and the outputs: the setpoints to the arms, records, metrics. `inputs`
    /// is the tick's record (with the measured poses it read). `Break` stops the loop. The
    /// loop is lent for reading only: what the robot does comes from the inputs alone.
    fn emit(&mut self, inputs: &TickInputs, out: &TickOutput, patient: &PatientLoop) -> ControlFlow<()>;
    /// The planner's work, asked for at `T_max`, to be done off the control thread: the
    /// adapter makes it (a worker thread; in virtual time at once) and hands the plan back in
    /// the `plan` of a later tick's inputs ([`VirtualPlanner`] does this in virtual time).
    fn submit_plan(&mut self, request: PlanRequest);
}

/// Runs `patient` until the clock or the outputs stop it; returns the ticks run.
pub fn run(patient: &mut PatientLoop, io: &mut impl LoopIo) -> u64 {
    let mut inputs = TickInputs::default();
    let mut ticks = 0;
    while let Some(now_ns) = io.next_tick() {
        inputs.clear(now_ns);
        io.gather(&mut inputs);
        let out = patient.tick(&mut inputs, || io.measured());
        ticks += 1;
        if let Some(request) = patient.take_plan_job() {
            io.submit_plan(request);
        }
        if io.emit(&inputs, &out, patient).is_break() {
            break;
        }
    }
    ticks
}

/// Virtual time: ticks `0, period, 2·period, …` up to and including `last_ns`.
#[derive(Clone, Copy, Debug)]
pub struct VirtualClock {
    period_ns: u64,
    next_k: u64,
    iterations: u64,
}

impl VirtualClock {
    /// Ticks every `period_ns` from 0 to `last_ns` (both included when on the grid).
    pub fn until(period_ns: u64, last_ns: u64) -> Self {
        let period_ns = period_ns.max(1);
        Self { period_ns, next_k: 0, iterations: last_ns / period_ns + 1 }
    }

    /// The next tick's time, `None` past the end.
    pub fn next_tick(&mut self) -> Option<u64> {
        (self.next_k < self.iterations).then(|| {
            self.next_k += 1;
            (self.next_k - 1) * self.period_ns
        })
    }

    /// The index of the tick last returned (0 for the first).
    pub fn index(&self) -> u64 {
        self.next_k.saturating_sub(1)
    }

    /// The time between two ticks.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Ticks in all.
    pub fn iterations(&self) -> u64 {
        self.iterations
    }
}

/// Plans made off the control thread, in virtual time: each is made at once when asked for and
/// handed over `latency_ns` later (`[long_term.primitives] virtual_plan_latency_ms`), so the
/// harness's loop waits for its plan as the live one does, deterministically.
#[derive(Default)]
pub struct VirtualPlanner {
    latency_ns: u64,
    ready: Option<(u64, PlanDelivery)>,
}

impl VirtualPlanner {
    pub fn new(latency_ns: u64) -> Self {
        Self { latency_ns, ready: None }
    }

    /// Makes the plan now; it is ready `latency_ns` after the tick that asked.
    pub fn submit(&mut self, request: PlanRequest) {
        let due_ns = request.requested_ns.saturating_add(self.latency_ns);
        self.ready = Some((due_ns, request.make()));
    }

    /// The plan, once it is due at `now_ns`.
    pub fn take_ready(&mut self, now_ns: u64) -> Option<PlanDelivery> {
        match &self.ready {
            Some((due_ns, _)) if *due_ns <= now_ns => self.ready.take().map(|(_, d)| d),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PatientConfig;
    use patient_core::controller::ReceivedCommand;
    use patient_core::tick_inputs::{RequestKind, SurgeonRequest};
    use teleop_protocol::pose::BimanualDelta;
    use teleop_protocol::wire::Mode;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_virtual_clock_ticks_on_its_grid_to_the_end() {
        let mut c = VirtualClock::until(MS, 3 * MS);
        let ticks: Vec<u64> = std::iter::from_fn(|| c.next_tick()).collect();
        assert_eq!(ticks, vec![0, MS, 2 * MS, 3 * MS]);
        assert_eq!((c.index(), c.iterations()), (3, 4));
        let mut c = VirtualClock::until(MS, 2 * MS + 1);
        assert_eq!(std::iter::from_fn(|| c.next_tick()).count(), 3);
    }

    /// A scripted adapter: 500 Hz packets in the first second of every 15 s, silence between,
    /// the surgeon's reset (always the same id) one tick after each E-Stop; stops 200 ms after
    /// the second E-Stop.
    struct Scripted {
        clock: VirtualClock,
        home: [ArmPose; ARM_COUNT],
        seq: u64,
        reset_pending: bool,
        estops: u32,
        stop_at: Option<u64>,
        measured_reads: u32,
        modes: Vec<Mode>,
        planner: VirtualPlanner,
    }

    impl LoopIo for Scripted {
        fn next_tick(&mut self) -> Option<u64> {
            let t = self.clock.next_tick()?;
            (self.stop_at.is_none_or(|s| t < s)).then_some(t)
        }
        fn gather(&mut self, inputs: &mut TickInputs) {
            let t = inputs.now_ns;
            if t % (15_000 * MS) < 1000 * MS && t.is_multiple_of(2 * MS) {
                let mut delta = BimanualDelta::zero();
                delta.arms[0].delta_position_m.x = 1e-5;
                inputs.packets.push(ReceivedCommand::engaged(1, self.seq, t, delta));
                self.seq += 1;
            }
            if std::mem::take(&mut self.reset_pending) {
                inputs.requests.push(SurgeonRequest { request_id: 3, kind: RequestKind::Reset });
            }
            inputs.plan = self.planner.take_ready(t);
        }
        fn measured(&mut self) -> [ArmPose; ARM_COUNT] {
            self.measured_reads += 1;
            self.home
        }
        fn submit_plan(&mut self, request: PlanRequest) {
            self.planner.submit(request);
        }
        fn emit(&mut self, inputs: &TickInputs, out: &TickOutput, _: &PatientLoop) -> ControlFlow<()> {
            if out.step.transitions.iter().any(|t| t.to == Mode::EStop) {
                self.estops += 1;
                self.reset_pending = true;
                if self.estops == 2 {
                    self.stop_at = Some(inputs.now_ns + 200 * MS);
                }
            }
            self.modes.extend(out.step.transitions.iter().map(|t| t.to));
            ControlFlow::Continue(())
        }
    }

    #[test]
    fn the_runtime_drives_the_loop_through_its_modes_and_a_repeated_request_id_acts_once() {
        let cfg = PatientConfig::default();
        let home = [ArmPose::identity(); ARM_COUNT];
        let mut patient = PatientLoop::new(&cfg, 1, home);
        patient.start(0);
        let mut io = Scripted {
            clock: VirtualClock::until(MS, 40_000 * MS),
            home,
            seq: 0,
            reset_pending: false,
            estops: 0,
            stop_at: None,
            measured_reads: 0,
            modes: Vec::new(),
            planner: VirtualPlanner::new(30 * MS),
        };
        let ticks = run(&mut patient, &mut io);
        assert!(ticks < 40_001, "the outputs stopped the loop before the clock's end");
        assert_eq!(io.estops, 2);
        // The first reset (id 3) left E-Stop; its repeat after the second E-Stop did not.
        assert_eq!(patient.controller().mode(), Mode::EStop);
        assert_eq!(patient.request_counters().repeated, 1);
        assert!(io.modes.contains(&Mode::LongTermRecovery) && io.modes.contains(&Mode::Teleoperation));
        assert!(io.measured_reads >= 1, "the reset re-anchored at the measured poses");
        let c = patient.controller().counters();
        assert_eq!((c.plans_deferred, c.plans_adopted, c.plans_stale), (2, 2, 0), "each outage's plan came");
    }
}
