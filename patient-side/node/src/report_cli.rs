//! `patient-side report DIR`: the session report (`patient_eval::session_report`) from a
//! session folder as `deploy/local-session.sh` writes it: `session.mcap` (required),
//! `console.mcap`, `relay.mcap`, `summary.json` and `console-stats.json` when present.
//!
//! Every time is the recordings' log time (Unix nanoseconds on one clock for the three nodes
//! of a one-machine session) relative to the patient's loop start.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use clap::Args;
use netem::profile::Profile;
use patient_eval::figures::Band;
use patient_eval::metrics::{intended_at, IntendedPath};
use patient_eval::session_report::{
    write_session_report, ArmPaths, SessionReport, E_STOP, LONG_TERM, LOSS, OUTAGE, SHORT_TERM,
};
use serde_json::Value;
use teleop_protocol::wire::ARM_COUNT;
use teleop_record::{read_recording_topics, records, RecordingContents};

use crate::{patient_samples, read_json, sent_motion};

#[derive(Args)]
pub struct ReportArgs {
    /// The session folder (session.mcap, and console.mcap, relay.mcap, summary.json,
    /// console-stats.json when present).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// Where report.html and its PNG figures go (default: DIR).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Packets of the profile's own run in virtual time, for the expected burst lengths.
    #[arg(long, default_value_t = 1_000_000)]
    expected_packets: u64,
}

pub fn run(a: ReportArgs) -> Result<()> {
    let dir = &a.dir;
    let session = dir.join("session.mcap");
    if !session.is_file() {
        return Err(anyhow!("{}: no session.mcap (give a session folder of deploy/local-session.sh)", dir.display()));
    }
    let mut r = SessionReport { title: format!("Teleoperation session {}", dir.display()), ..Default::default() };
    let patient = read_recording_topics(&session, |t| PATIENT_TOPICS.contains(&t))?;
    let t0_ns = patient
        .records(&records::LOOP_START)
        .next()
        .transpose()?
        .map(|(log_ns, _)| log_ns)
        .ok_or_else(|| anyhow!("{}: no /patient/loop_start record", session.display()))?;
    let t_s = |log_ns: u64| (log_ns as f64 - t0_ns as f64) / 1e9;
    let console = optional(dir, "console.mcap", &mut r.notes, |p| {
        read_recording_topics(p, |t| t == records::COMMAND_SENT.name).map_err(Into::into)
    })?;
    paths(&patient, console.as_ref(), &t_s, &mut r)?;
    r.bands.extend(mode_bands(&patient, &t_s));
    timing(&patient, &t_s, &mut r);
    let relay = optional(dir, "relay.mcap", &mut r.notes, |p| {
        read_recording_topics(p, |t| t == records::NETEM_VERDICT.name).map_err(Into::into)
    })?;
    if let Some(relay) = &relay {
        r.bands.extend(drop_bands(relay, &t_s));
    }
    let summary = optional(dir, "summary.json", &mut r.notes, read_json)?;
    if let Some(s) = &summary {
        r.summary_rows = summary_rows(s);
    }
    let relay_stats = optional(dir, "relay-stats.json", &mut r.notes, read_json)?;
    if let Some(h) = relay_stats.as_ref().and_then(|s| s.get("burst_length_histogram")) {
        r.bursts_observed = histogram(h);
    }
    r.bursts_expected = relay.as_ref().and_then(|rel| expected_bursts(rel, &r, a.expected_packets));
    let stats = optional(dir, "console-stats.json", &mut r.notes, read_json)?;
    let source = stats.as_ref().and_then(|s| s["source"].as_str()).unwrap_or("");
    if source.contains("synthetic") {
        r.synthetic_source = Some(source.to_string());
    }
    let out = a.out.unwrap_or_else(|| dir.clone());
    let page = write_session_report(&r, &out)?;
    println!("{}", page.display());
    Ok(())
}

/// The patient topics the report reads (the rest is only counted).
const PATIENT_TOPICS: [&str; 6] = [
    records::LOOP_START.name,
    records::PATIENT_STATE.name,
    records::ANCHOR.name,
    records::PATIENT_MODE_EVENT.name,
    records::COMMAND_RECEIVED.name,
    records::MONITOR.name,
];

/// Reads `dir/name` with `read` if it exists; otherwise notes that it is missing.
fn optional<T>(
    dir: &Path,
    name: &str,
    notes: &mut Vec<String>,
    read: impl FnOnce(&Path) -> Result<T>,
) -> Result<Option<T>> {
    let p = dir.join(name);
    if !p.is_file() {
        notes.push(format!("no {name} in the folder: what it gives is left out"));
        return Ok(None);
    }
    read(&p).with_context(|| format!("reading {}", p.display())).map(Some)
}

fn mm(v: &nalgebra::Vector3<f64>) -> [f64; 3] {
    [v.x * 1e3, v.y * 1e3, v.z * 1e3]
}

/// Executed (measured, 100 Hz) and intended (each sent command from its anchor) paths.
fn paths(
    patient: &RecordingContents,
    console: Option<&RecordingContents>,
    t_s: &dyn Fn(u64) -> f64,
    r: &mut SessionReport,
) -> Result<()> {
    let (mut anchors, samples, _) = patient_samples(patient);
    anchors.sort_by_key(|a| a.base_seq);
    r.arms = (0..ARM_COUNT).map(|a| ArmPaths { name: format!("PSM{}", a + 1), ..Default::default() }).collect();
    for s in &samples {
        for a in 0..ARM_COUNT {
            r.arms[a].executed.push((t_s(s.time_ns), mm(&s.measured_m[a])));
        }
    }
    let Some(console) = console else { return Ok(()) };
    let (sent, _) = sent_motion(console);
    let path = IntendedPath::from_commands(sent.iter().copied());
    for rec in console.records(&records::COMMAND_SENT) {
        let (log_ns, c) = rec?;
        if let Some(p) = intended_at(&path, &anchors, c.seq) {
            for a in 0..ARM_COUNT {
                r.arms[a].intended.push((t_s(log_ns), mm(&p[a])));
            }
        }
    }
    Ok(())
}

/// One band per stay in a recovery mode, from the mode events.
fn mode_bands(patient: &RecordingContents, t_s: &dyn Fn(u64) -> f64) -> Vec<Band> {
    let events: Vec<(f64, String)> =
        patient.records(&records::PATIENT_MODE_EVENT).filter_map(|x| x.ok()).map(|(t, e)| (t_s(t), e.to)).collect();
    let end = patient.messages.last().map_or(0.0, |m| t_s(m.log_time_ns));
    let mut bands = Vec::new();
    for (i, (t, to)) in events.iter().enumerate() {
        let until = events.get(i + 1).map_or(end, |e| e.0);
        let (color, name) = match to.as_str() {
            "short_term_recovery" => (SHORT_TERM, "short-term recovery"),
            "long_term_recovery" => (LONG_TERM, "long-term recovery"),
            "e_stop" => (E_STOP, "E-Stop"),
            _ => continue,
        };
        bands.push(Band { t0_s: *t, t1_s: until, color, name });
    }
    bands
}

/// Runs of consecutive dropped packets at the relay, one band per run and cause.
fn drop_bands(relay: &RecordingContents, t_s: &dyn Fn(u64) -> f64) -> Vec<Band> {
    let mut bands: Vec<Band> = Vec::new();
    let mut open: Option<(f64, f64, &str)> = None;
    let close = |run: Option<(f64, f64, &str)>, bands: &mut Vec<Band>| {
        if let Some((t0, t1, cause)) = run {
            let (color, name) = if cause == "outage" { (OUTAGE, "outage") } else { (LOSS, "loss burst") };
            bands.push(Band { t0_s: t0, t1_s: t1, color, name });
        }
    };
    let verdicts: Vec<(f64, String)> =
        relay.records(&records::NETEM_VERDICT).filter_map(|x| x.ok()).map(|(t, v)| (t_s(t), v.outcome)).collect();
    for (t, outcome) in &verdicts {
        let cause = match outcome.as_str() {
            "loss" => "loss",
            "outage" => "outage",
            _ => {
                close(open.take(), &mut bands);
                continue;
            }
        };
        open = match open {
            Some((t0, _, c)) if c == cause => Some((t0, *t, c)),
            other => {
                close(other, &mut bands);
                Some((*t, *t, cause))
            }
        };
    }
    close(open, &mut bands);
    bands
}

/// Inter-arrival times at the patient, and the monitor's T_switch.
fn timing(patient: &RecordingContents, t_s: &dyn Fn(u64) -> f64, r: &mut SessionReport) {
    let arrivals: Vec<u64> = patient.on_topic(records::COMMAND_RECEIVED.name).map(|m| m.log_time_ns).collect();
    r.inter_arrival_ms = arrivals.windows(2).map(|w| (t_s(w[1]), w[1].saturating_sub(w[0]) as f64 / 1e6)).collect();
    r.t_switch_ms = patient
        .records(&records::MONITOR)
        .filter_map(|x| x.ok())
        .filter(|(_, m)| m.t_switch_ms.is_finite())
        .map(|(t, m)| (t_s(t), m.t_switch_ms))
        .collect();
}

fn histogram(v: &Value) -> BTreeMap<u64, u64> {
    v.as_object()
        .map(|o| o.iter().filter_map(|(k, n)| Some((k.parse().ok()?, n.as_u64()?))).collect())
        .unwrap_or_default()
}

/// The relay's profile (its recording's metadata) run in virtual time at the session's send
/// period with another seed: the burst lengths the model itself gives.
fn expected_bursts(relay: &RecordingContents, r: &SessionReport, packets: u64) -> Option<BTreeMap<u64, u64>> {
    let text = relay.metadata.get("profile_toml")?;
    let mut profile = match Profile::parse(text) {
        Ok(p) => p,
        Err(e) => {
            tracing::warn!(error = %e, "the relay recording's profile does not parse: no expected bursts");
            return None;
        }
    };
    profile.seed = profile.seed.wrapping_add(1);
    let gaps: Vec<f64> = r.inter_arrival_ms.iter().map(|p| p.1).collect();
    let period_ms = teleop_stats::quantile::of(&gaps, 0.5).filter(|g| *g > 0.0).unwrap_or(2.0);
    let report = netem::pipeline::simulate(&profile, packets, (period_ms * 1e6) as u64);
    Some(report.burst_length_histogram)
}

/// The summary table: the figures people look for first, from `summary.json`.
fn summary_rows(s: &Value) -> Vec<(String, String)> {
    let mut rows = Vec::new();
    let mut row = |k: &str, v: &Value| {
        if !v.is_null() {
            let text = match v {
                Value::String(x) => x.clone(),
                Value::Number(n) => n.as_f64().map_or(n.to_string(), |f| {
                    if f.fract() == 0.0 {
                        format!("{f:.0}")
                    } else {
                        format!("{f:.3}")
                    }
                }),
                other => other.to_string(),
            };
            rows.push((k.to_string(), text));
        }
    };
    row("duration (s)", &s["duration_s"]);
    for k in [
        "sent",
        "dropped",
        "dropped_loss",
        "dropped_outage",
        "delivered",
        "patient_received",
        "relay_loss_rate",
        "relay_mean_burst_length",
    ] {
        row(&format!("packets: {k}"), &s["packets"][k]);
    }
    row("false triggers", &s["false_triggers"]);
    row("modes visited", &s["modes_visited"]);
    row("final mode", &s["final_mode"]);
    if let Some(t) = s["time_in_mode_s"].as_object() {
        for (m, v) in t {
            row(&format!("time in {m} (s)"), v);
        }
    }
    for t in s["mode_transitions"].as_array().into_iter().flatten() {
        let (from, to) = (t["from"].as_str().unwrap_or(""), t["to"].as_str().unwrap_or(""));
        let excursion =
            matches!((from, to), ("teleoperation", "short_term_recovery") | ("short_term_recovery", "teleoperation"));
        if !excursion {
            let when = t["time_s"].as_f64().unwrap_or(f64::NAN);
            row(
                &format!("transition at {when:.3} s"),
                &Value::String(format!("{from} → {to} ({})", t["reason"].as_str().unwrap_or(""))),
            );
        }
    }
    row("resets sent", &s["reset"]["resets_sent"]);
    row("E-Stop left only by a reset", &s["reset"]["estop_left_only_by_reset"]);
    row("position RMSE vs intended (mm)", &s["position_rmse_mm"]);
    row("long-term: safe state reached", &s["long_term"]["safe_state_reached"]);
    row("long-term: time to safe state (s)", &s["long_term"]["time_to_safe_state_s"]);
    if let Some(steps) = s["long_term"]["plan"]["steps"].as_array() {
        let plan: Vec<String> = steps
            .iter()
            .map(|x| format!("{} ({})", x["mp"].as_str().unwrap_or("?"), x["model"].as_str().unwrap_or("?")))
            .collect();
        row("long-term plan", &Value::String(plan.join(" > ")));
    }
    row("live MP recognition accuracy", &s["recognition"]["all"]["accuracy"]);
    rows
}
