//! The node's exit summary.

use super::*;

/// Counters the threads return at the end.
pub(super) struct ThreadCounters {
    pub(super) malformed: u64,
    pub(super) requests_refused: u64,
    pub(super) inputs_undelivered: u64,
    pub(super) feedback_failed: u64,
    pub(super) mode_events_failed: u64,
    pub(super) recognizer: Option<live_recognizer::RecognizerOutcome>,
    pub(super) predictor: Option<live_predictor::PredictorOutcome>,
}

/// This process's resident set size, KiB, from `/proc/self/status` (`None` where there is
/// no procfs).
pub(super) fn rss_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// `long_term` of the summary: the planner, the episodes, and the last episode's safe state
/// (each criterion, from the measured poses) and plan (MPs, model per MP, time to the safe
/// state).
pub(super) fn long_term_summary(opts: &NodeOptions, o: &LoopOutcome) -> Value {
    let last = o.tally.long_term_last.as_ref();
    json!({
        "kind": opts.config.long_term.kind.name,
        "episodes": o.tally.long_term_episodes,
        "safe_state_reached": last.map(|l| l["safe_state_reached"].clone()),
        "safe_state": last.map(|l| l["safe_state"].clone()),
        "time_to_safe_state_s": last.map(|l| l["time_to_safe_state_s"].clone()),
        "plan": last.map_or_else(|| json!(o.patient.controller().long_term_report()), |l| l["plan"].clone()),
    })
}

/// The exit summary (stdout and `--summary-out`).
pub(super) fn summary_json(
    opts: &NodeOptions,
    o: &LoopOutcome,
    tc: &ThreadCounters,
    sh: &Shared,
    recording: &Recording,
) -> Value {
    let controller = o.patient.controller();
    let time_in_mode = controller.time_in_mode_ns(o.end_ns);
    let visited: Vec<&str> = Mode::ALL
        .iter()
        .filter(|m| **m == Mode::Teleoperation || o.tally.transitions.visited[**m as usize])
        .map(|m| m.name())
        .collect();
    json!({
        "session_id": opts.session_id,
        "duration_s": (o.end_ns - o.start_ns) as f64 / 1e9,
        "timer": controller.timer_name(),
        "final_mode": controller.mode().name(),
        "modes_visited": visited,
        "time_in_mode_s": Mode::ALL.iter().map(|m| (m.name().to_string(), json!(time_in_mode[*m as usize] as f64 / 1e9))).collect::<serde_json::Map<_, _>>(),
        "mode_transitions_total": o.tally.transitions.total,
        "mode_transitions": o.tally.transitions.recent.iter().map(|(t, seq)| json!({
            "event_seq": seq,
            "time_s": (t.time_ns.saturating_sub(o.start_ns)) as f64 / 1e9,
            "from": t.from.name(), "to": t.to.name(), "reason": format!("{:?}", t.reason), "head_seq": t.head_seq,
        })).collect::<Vec<_>>(),
        "controller": controller.counters(),
        "malformed_packets": tc.malformed,
        "requests_refused": tc.requests_refused,
        "inputs_undelivered": tc.inputs_undelivered,
        "feedback_publish_failed": tc.feedback_failed,
        "mode_events_publish_failed": tc.mode_events_failed + o.tally.mode_events_undelivered,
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
