//! Property: for every registered short-term predictor under every registered switching
//! timer, whatever the arrival pattern (gaps, jumps back and forth in sequence numbers,
//! duplicates, long silences, resets at any time), the modes follow the paper's Fig. 3
//! graph, E-Stop is left only by a reset, and every output is finite and bounded.
//!
//! The kinds come from the registry, so a newly registered kind is covered without touching
//! this file.

use patient_core::controller::ReceivedCommand;
use patient_stack::config::PatientConfig;
use patient_stack::registry::{SHORT_TERM_KINDS, TIMER_KINDS};
use proptest::prelude::*;
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{Mode, TransitionReason};

const MS: u64 = 1_000_000;

fn pkt(seq: u64, recv_ns: u64, dx: f64) -> ReceivedCommand {
    let mut delta = BimanualDelta::zero();
    delta.arms[0].delta_position_m.x = dx;
    ReceivedCommand::engaged(1, seq, recv_ns, delta)
}

fn allowed(from: Mode, to: Mode, reason: TransitionReason) -> bool {
    use Mode::*;
    matches!(
        (from, to, reason),
        (Teleoperation, ShortTermRecovery, TransitionReason::SwitchTimerExpired)
            | (ShortTermRecovery, Teleoperation, TransitionReason::PacketsResumed)
            | (ShortTermRecovery, LongTermRecovery, TransitionReason::CommunicationLost)
            | (LongTermRecovery, EStop, TransitionReason::SafeStateReached)
            | (LongTermRecovery, EStop, TransitionReason::PredictorFault)
            | (ShortTermRecovery, EStop, TransitionReason::PredictorFault)
            | (EStop, Teleoperation, TransitionReason::SurgeonReset)
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]
    #[test]
    fn random_arrivals_respect_the_mode_graph(
        events in proptest::collection::vec((0u8..8, 0u64..6, -3i64..4, any::<bool>()), 1..400),
        predictor in 0..SHORT_TERM_KINDS.len(),
        timer in 0..TIMER_KINDS.len(),
    ) {
        let mut cfg = PatientConfig::default();
        cfg.predictor.short_term = SHORT_TERM_KINDS[predictor];
        cfg.predictor.long_term_stop_ms = 100.0;
        cfg.timer.kind = TIMER_KINDS[timer];
        let mut c = patient_stack::build_controller(&cfg, 1);
        c.start(0);
        let mut t = 0u64;
        let mut seq = 0i64;
        let mut mode = Mode::Teleoperation;
        for (kind, gap_ms, jump, reset) in events {
            t += gap_ms * MS + (kind as u64) * 400 * MS * (kind == 7) as u64;
            seq = (seq + jump).max(0);
            let mut pk = if kind < 6 { vec![pkt(seq as u64, t, 2e-5 * kind as f64)] } else { vec![] };
            if kind == 5 { pk.push(pkt(seq as u64, t, 1e-5)); } // duplicate
            if reset { c.request_reset(); }
            let out = c.step(t, &mut pk);
            for tr in &out.transitions {
                prop_assert!(allowed(tr.from, tr.to, tr.reason), "{:?}", tr);
                prop_assert_eq!(tr.from, mode);
                mode = tr.to;
            }
            prop_assert_eq!(out.mode, mode);
            prop_assert!(out.delta.is_finite());
            for a in &out.delta.arms {
                prop_assert!(a.delta_position_m.norm() < 0.2, "{:?}", a);
            }
        }
    }
}
