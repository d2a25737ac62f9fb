//! Tuning the short-term predictors' constants per fold, on its training trials only.
//!
//! Every predictor kind names the constants it has in the registry
//! ([`patient_stack::registry::ShortTermKind::tuning`]); each is searched on the same
//! objective with the same widening grid ([`crate::grid`]), as the switching timers are. The
//! fold hands in its [`TrainingTrials`]: a test trial cannot reach the search.
//!
//! **What is replayed.** Each training trial is streamed as the protocol says and sent through
//! every Fig. 7 loss profile with seeds that no test run uses. The predictor is then run open
//! loop on that stream, in sequence order ([`replay_errors`]): a delivered packet is observed
//! and executed, a lost one is predicted and the prediction executed, and in a gap longer than
//! `T_max` (long-term recovery would take over) nothing moves. The executed poses are the
//! integral of the executed commands, the intended ones the trial's. The error is Fig. 7's
//! quantity without the closed loop's robot and the DTW: per arm, the executed path against
//! the intended one, both relative to their pose where the MP began (every
//! [`crate::path::UNLABELLED_SEGMENT_S`] in an unlabelled trial), pooled over every packet.
//! The replay is cheap (one filter step a packet, over each trial's first [`MAX_REPLAY_S`]),
//! where the closed loop would cost a session per candidate, trial and profile.
//!
//! **The objective**, minimised: over the loss profiles, the mean of the candidate's error
//! relative to holding still on the same losses, position and orientation weighted alike
//! (`½ (RMSE_p / RMSE_p,hold + RMSE_q / RMSE_q,hold)`, a term whose hold error is zero left
//! out). Hold therefore scores 1, and a candidate below 1 beats it. Scores of one trial under
//! one candidate are kept in a [`ReplayMemo`] across folds (a trial trains several folds).

use std::collections::{BTreeMap, HashMap};
use std::sync::Mutex;

use serde::Serialize;
use teleop_data::dataset::{Dataset, TrainingTrials};
use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::experiments::{default_loss_profiles, parallel, NamedProfile};
use crate::grid::{search, Axis};
use crate::path::{orientation_error_rad, ErrorSums, UNLABELLED_SEGMENT_S};
use crate::protocol::StreamSpec;
use crate::stream::{Delivery, TrialStream};
use patient_core::predictor::KalmanConfig;
use patient_stack::config::{PatientConfig, PredictorConfig};
use patient_stack::registry::{self, ShortTermKind, Tunable};

/// The networks and streams the replays use.
#[derive(Clone, Debug)]
pub struct TuningSetup {
    pub stream: StreamSpec,
    /// Fig. 7's loss profiles, each with the seed of trial `i` given by `seed_of(i, profile)`.
    pub profiles: Vec<NamedProfile>,
    pub seed_of: fn(u64, usize, usize) -> u64,
    pub seed: u64,
    /// `[controller] t_max_ms`, as nanoseconds.
    pub t_max_ns: u64,
    /// Each training trial is replayed over its first this many seconds
    /// ([`MAX_REPLAY_S`]): the search's cost is bounded per trial, whatever the protocol's rate.
    pub max_replay_s: f64,
    pub threads: usize,
}

/// How much of each training trial a replay covers, seconds: about half a synthetic trial, a
/// fifth of a long JIGSAWS one. At 500 Hz the UKF's replays over 48 whole trials under four
/// profiles took over 15 minutes per grid; most of what they add is more of the same MPs.
pub const MAX_REPLAY_S: f64 = 60.0;

/// One tuned constant.
#[derive(Clone, Debug, Serialize)]
pub struct TunedConstant {
    pub name: &'static str,
    pub value: f64,
    /// The values searched (after widening).
    pub grid: Vec<f64>,
    /// Still on an edge of the widened grid.
    pub on_edge: bool,
}

/// What the search chose for one kind in one fold.
#[derive(Clone, Debug, Serialize)]
pub struct PredictorTuning {
    pub kind: &'static str,
    pub constants: Vec<TunedConstant>,
    /// The objective at the choice (hold = 1; module docs).
    pub objective: f64,
    pub candidates: usize,
    pub widenings: u32,
    /// The trials tuned on, by name.
    pub tuned_on: Vec<String>,
}

/// A replay: (trial index, profile index, kind, its constants' bits).
type ReplayKey = (usize, usize, &'static str, Vec<u64>);

/// Replay errors by [`ReplayKey`].
#[derive(Default)]
pub struct ReplayMemo(Mutex<HashMap<ReplayKey, ReplayErrors>>);

impl ReplayMemo {
    fn get(&self, k: &ReplayKey) -> Option<ReplayErrors> {
        self.0.lock().ok().and_then(|m| m.get(k).copied())
    }

    fn put(&self, k: ReplayKey, e: ReplayErrors) {
        if let Ok(mut m) = self.0.lock() {
            m.insert(k, e);
        }
    }
}

/// Every tunable constant's value in `cfg`, in the kind's order: the memo's key.
fn constants_key(kind: &ShortTermKind, cfg: &PredictorConfig) -> Vec<u64> {
    kind.tuning.iter().flat_map(|g| g.iter()).map(|t| (t.get)(cfg).to_bits()).collect()
}

/// What one replay scored: every packet, and those of the task's MPs (labelled, not Idle).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReplayErrors {
    pub all: ErrorSums,
    pub task: ErrorSums,
}

impl ReplayErrors {
    fn merge(&mut self, o: &ReplayErrors) {
        self.all.merge(&o.all);
        self.task.merge(&o.task);
    }

    /// What the objective scores: the task's MPs where the trials are labelled, else all.
    fn scored(&self) -> &ErrorSums {
        if self.task.pairs > 0 {
            &self.task
        } else {
            &self.all
        }
    }
}

/// The open-loop replay of `cfg`'s predictor on `stream` under `dropped` (module docs).
pub fn replay_errors(stream: &TrialStream, dropped: &[bool], cfg: &PredictorConfig, t_max_ns: u64) -> ReplayErrors {
    let mut sums = ReplayErrors::default();
    let Some(first) = stream.poses.first().copied() else { return sums };
    let window = ((UNLABELLED_SEGMENT_S * 1e9 / stream.period_ns.max(1) as f64) as usize).max(1);
    let mut predictor = (cfg.short_term.build)(cfg);
    let (mut exec, mut last_real_ns) = (first, 0u64);
    // Per arm: (executed, intended) pose where the segment began, its MP, its first packet.
    let mut seg: [(ArmPose, ArmPose, usize); ARM_COUNT] = [(first[0], first[0], 0), (first[1], first[1], 0)];
    for seq in stream.packets() {
        let real = stream.commands[seq];
        let command = if !dropped.get(seq).copied().unwrap_or(false) {
            predictor.observe(seq as u64, &real);
            last_real_ns = stream.send_ns(seq);
            real
        } else if stream.send_ns(seq).saturating_sub(last_real_ns) > t_max_ns {
            BimanualDelta::zero()
        } else {
            predictor.predict(seq as u64).ok().filter(BimanualDelta::is_finite).unwrap_or(BimanualDelta::zero())
        };
        for arm in 0..ARM_COUNT {
            let truth = stream.poses[seq][arm];
            let before = (exec[arm], stream.poses[seq - 1][arm]);
            exec[arm] = exec[arm].apply(&command.arms[arm]);
            let mp = |k: usize| stream.mp.get(k).and_then(|m| m[arm]);
            let labelled = mp(seq).is_some() || mp(seq - 1).is_some();
            let task = mp(seq).is_some_and(|m| m != MotionPrimitive::Idle);
            let cut = seq == 1 || (labelled && mp(seq) != mp(seq - 1)) || (!labelled && seq - seg[arm].2 >= window);
            if cut {
                seg[arm] = (before.0, before.1, seq);
            }
            let (e0, t0, _) = seg[arm];
            let e = (exec[arm].position_m - e0.position_m) - (truth.position_m - t0.position_m);
            let q_exec = exec[arm].orientation * e0.orientation.inverse();
            let q_true = truth.orientation * t0.orientation.inverse();
            let one = ErrorSums {
                sq_position_m2: e.norm_squared(),
                sq_orientation_rad2: orientation_error_rad(&q_exec, &q_true).powi(2),
                pairs: 1,
                segments: cut as u64,
            };
            sums.all.merge(&one);
            if task {
                sums.task.merge(&one);
            }
        }
    }
    sums
}

/// The replay errors of each configuration, pooled over `train`, per profile: `[config][profile]`.
fn pooled_errors(
    ds: &Dataset,
    train: &TrainingTrials,
    configs: &[PredictorConfig],
    setup: &TuningSetup,
    memo: &ReplayMemo,
) -> Vec<Vec<ReplayErrors>> {
    let per_trial: Vec<Vec<Vec<ReplayErrors>>> = parallel(train.len(), setup.threads, |j| {
        let i = train[j];
        let mut stream: Option<TrialStream> = None;
        let mut out = vec![vec![ReplayErrors::default(); setup.profiles.len()]; configs.len()];
        for (pi, np) in setup.profiles.iter().enumerate() {
            let mut delivery: Option<Delivery> = None;
            for (ci, cfg) in configs.iter().enumerate() {
                let key = (i, pi, cfg.short_term.name, constants_key(cfg.short_term, cfg));
                if let Some(e) = memo.get(&key) {
                    out[ci][pi] = e;
                    continue;
                }
                let s = stream.get_or_insert_with(|| {
                    let mut trial = ds.trials[i].clone();
                    trial.truncate_to_seconds(setup.max_replay_s);
                    TrialStream::from_trial(&trial, &setup.stream)
                });
                let d = delivery.get_or_insert_with(|| {
                    let mut p = np.profile.clone();
                    p.seed = (setup.seed_of)(setup.seed, i, pi);
                    Delivery::through(s, &p)
                });
                let e = replay_errors(s, &d.dropped, cfg, setup.t_max_ns);
                memo.put(key, e);
                out[ci][pi] = e;
            }
        }
        out
    });
    let mut pooled = vec![vec![ReplayErrors::default(); setup.profiles.len()]; configs.len()];
    for t in per_trial {
        for (ci, per_profile) in t.into_iter().enumerate() {
            for (pi, e) in per_profile.into_iter().enumerate() {
                pooled[ci][pi].merge(&e);
            }
        }
    }
    pooled
}

/// The objective of `errors` against hold's on the same losses (module docs).
fn relative_to_hold(errors: &[ReplayErrors], hold: &[ReplayErrors]) -> f64 {
    let mut terms = Vec::new();
    for (e, h) in errors.iter().zip(hold) {
        let (e, h) = (e.scored(), h.scored());
        let mut parts = Vec::new();
        for (x, y) in
            [(e.position_rmse_mm(), h.position_rmse_mm()), (e.orientation_rmse_rad(), h.orientation_rmse_rad())]
        {
            if y > 0.0 && y.is_finite() {
                parts.push(x / y);
            }
        }
        if !parts.is_empty() {
            terms.push(parts.iter().sum::<f64>() / parts.len() as f64);
        }
    }
    if terms.is_empty() {
        f64::NAN
    } else {
        terms.iter().sum::<f64>() / terms.len() as f64
    }
}

/// `base` with `group`'s constants set to `values`, in the group's order.
pub(crate) fn with_values(base: &PredictorConfig, group: &[Tunable], values: &[f64]) -> PredictorConfig {
    let mut c = base.clone();
    for (t, &v) in group.iter().zip(values) {
        (t.set)(&mut c, v);
    }
    c
}

/// `base` with `kind` and its constants tuned on `train` (module docs), group after group;
/// `None` when the kind has nothing to tune or `train` is empty.
///
/// The registry groups a kind's constants so that the groups act on parts of the prediction
/// whose terms in the objective add (`kalman.*` on position and gripper, `ukf.*` on
/// orientation): a group's best values then do not depend on the other groups', so each is
/// searched with the others as configured. A group whose every constant is in `known` (tuned
/// for another kind in this fold: the Kalman filter's, in `kalman` and `ukf`) takes those
/// values without a search. The objective reported is the choice's own.
pub fn tune_predictor(
    ds: &Dataset,
    train: &TrainingTrials,
    (kind, base): (&'static ShortTermKind, &PredictorConfig),
    known: &[TunedConstant],
    setup: &TuningSetup,
    memo: &ReplayMemo,
) -> Option<(PredictorConfig, PredictorTuning)> {
    if kind.tuning.is_empty() || train.is_empty() || setup.profiles.is_empty() {
        return None;
    }
    let mut cfg = PredictorConfig { short_term: kind, ..base.clone() };
    let hold =
        pooled_errors(ds, train, &[PredictorConfig { short_term: &registry::HOLD, ..base.clone() }], setup, memo)
            .pop()
            .unwrap_or_default();
    let mut tuning = PredictorTuning {
        kind: kind.name,
        constants: Vec::new(),
        objective: f64::NAN,
        candidates: 0,
        widenings: 0,
        tuned_on: train.iter().map(|&i| format!("{}_T{:02}", ds.trials[i].subject, ds.trials[i].trial)).collect(),
    };
    // Each group is searched with the other groups at `base`'s values (their effects add, see
    // above), so a fold's replays of one group are the other folds' too (the memo's key holds
    // every constant of the kind); the choices are then put together.
    let searched_from = cfg.clone();
    for group in kind.tuning {
        let shared: Vec<&TunedConstant> =
            group.iter().filter_map(|t| known.iter().find(|k| k.name == t.name)).collect();
        if shared.len() == group.len() {
            for (t, k) in group.iter().zip(shared) {
                (t.set)(&mut cfg, k.value);
                tuning.constants.push(k.clone());
            }
            continue;
        }
        let axes = group.iter().map(|t| Axis::new(t.name, t.grid, t.scale)).collect();
        let outcome = search(axes, |batch| {
            let configs: Vec<PredictorConfig> = batch.iter().map(|v| with_values(&searched_from, group, v)).collect();
            pooled_errors(ds, train, &configs, setup, memo).iter().map(|e| relative_to_hold(e, &hold)).collect()
        });
        cfg = with_values(&cfg, group, &outcome.best);
        for (k, t) in group.iter().enumerate() {
            tuning.constants.push(TunedConstant {
                name: t.name,
                value: (t.get)(&cfg),
                grid: outcome.grids.get(k).cloned().unwrap_or_default(),
                on_edge: outcome.edges.iter().any(|e| e.starts_with(&format!("{} =", t.name))),
            });
        }
        tuning.candidates += outcome.candidates;
        tuning.widenings += outcome.widenings;
    }
    let chosen = pooled_errors(ds, train, std::slice::from_ref(&cfg), setup, memo);
    tuning.objective = chosen.first().map_or(f64::NAN, |e| relative_to_hold(e, &hold));
    Some((cfg, tuning))
}

/// Each fold's Kalman constants (`[predictor.kalman]`), tuned on its training trials under
/// Fig. 7's shipped loss profiles, by held-out trial number: what the experiments that run the
/// filter inside a longer story (`eval interruptions`, Table IV) give it. A fold without
/// training trials keeps `base`'s.
pub fn fold_kalman(
    ds: &Dataset,
    base: &PatientConfig,
    stream: StreamSpec,
    seed: u64,
    threads: usize,
) -> BTreeMap<u32, KalmanConfig> {
    let setup = crate::experiments::tuning_setup(stream, default_loss_profiles(), base, seed, threads);
    let memo = ReplayMemo::default();
    let cfg = PredictorConfig { short_term: &registry::KALMAN, ..base.predictor.clone() };
    ds.loso_folds()
        .iter()
        .map(|f| {
            let tuned = tune_predictor(ds, &f.train, (&registry::KALMAN, &cfg), &[], &setup, &memo);
            let kalman = tuned.map_or_else(
                || cfg.kalman.clone(),
                |(c, t)| {
                    tracing::info!(
                        held_out = f.held_out_trial,
                        objective = t.objective,
                        "Kalman tuned on the training trials"
                    );
                    c.kalman
                },
            );
            (f.held_out_trial, kalman)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// Both arms moving 0.1 mm a packet along x, labelled Touch (synthetic).
    fn steady_stream(packets: usize) -> TrialStream {
        let pose = |k: usize| {
            let mut p = ArmPose::identity();
            p.position_m = Vector3::new(k as f64 * 1e-4, 0.0, 0.0);
            [p; ARM_COUNT]
        };
        let poses: Vec<_> = (0..packets).map(pose).collect();
        let commands = (0..packets)
            .map(|k| match k {
                0 => BimanualDelta::zero(),
                _ => BimanualDelta { arms: [poses[k - 1][0].delta_to(&poses[k][0]); ARM_COUNT] },
            })
            .collect();
        TrialStream {
            name: "steady".into(),
            period_ns: 33_333_333,
            send_times_ns: (0..packets as u64).map(|k| k * 33_333_333).collect(),
            mp: vec![[Some(MotionPrimitive::TouchGrasperPeg); ARM_COUNT]; packets],
            poses,
            commands,
        }
    }

    fn cfg(kind: &'static ShortTermKind) -> PredictorConfig {
        PredictorConfig { short_term: kind, ..PredictorConfig::default() }
    }

    #[test]
    fn the_replay_charges_hold_for_every_lost_packet_and_constant_velocity_for_none() {
        let s = steady_stream(200);
        // Every fourth packet from 20 on lost, and a run of 10.
        let mut dropped = vec![false; s.len()];
        for k in (20..200).step_by(4).chain(100..110) {
            dropped[k] = true;
        }
        let t_max_ns = 2_000_000_000;
        let hold = replay_errors(&s, &dropped, &cfg(&registry::HOLD), t_max_ns);
        let cv = replay_errors(&s, &dropped, &cfg(&registry::CONSTANT_VELOCITY), t_max_ns);
        assert_eq!((hold.all.pairs, hold.task.pairs), (2 * 199, 2 * 199));
        // Hold falls 0.1 mm behind per lost packet, for good (one segment): 55 lost by the end.
        assert!(hold.task.position_rmse_mm() > 1.0, "{}", hold.task.position_rmse_mm());
        assert!(cv.task.position_rmse_mm() < 1e-9, "{}", cv.task.position_rmse_mm());
        // Past T_max nothing moves, whatever the predictor.
        let short = replay_errors(&s, &dropped, &cfg(&registry::CONSTANT_VELOCITY), 100_000_000);
        assert!(short.task.position_rmse_mm() > 0.05, "{}", short.task.position_rmse_mm());
    }

    #[test]
    fn idle_frames_are_scored_apart_from_the_task() {
        let mut s = steady_stream(100);
        for m in &mut s.mp[50..] {
            *m = [Some(MotionPrimitive::Idle); ARM_COUNT];
        }
        let dropped: Vec<bool> = (0..s.len()).map(|k| k % 3 == 0 && k > 0).collect();
        let hold = replay_errors(&s, &dropped, &cfg(&registry::HOLD), u64::MAX);
        assert_eq!((hold.all.pairs, hold.task.pairs), (2 * 99, 2 * 49));
        assert_eq!(hold.all.segments, 4, "a segment begins at the start and where the MP changes, per arm");
        assert!(hold.all.sq_position_m2 > hold.task.sq_position_m2);
    }
}
