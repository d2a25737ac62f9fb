//! The dashboard's terminal screen (`master-console top` without `--plain`): a ratatui view
//! of a [`Dashboard`]. Drawing only; the terminal, keys and subscriptions are the shell's
//! (`top_cmd`). Tested on ratatui's in-memory backend.
//!
//! ```text
//! ┌ session 1 · E_STOP for 3.2 s ───────────────────────── r reset · a abort · q quit ┐
//! │ time in mode: teleoperation 40.1 s · short-term 2.3 s · long-term 2.0 s · e-stop 3.2 s │
//! │ transitions: ...                                                                   │
//! ├ T_switch vs time since the last packet, ms (last 10 s) ─────────────────────────────┤
//! ├ relay burst lengths ─────────────────────┬ link and arms ─────────────────────────────┤
//! ```

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, BarChart, Block, Chart, Dataset, GraphType, Paragraph, Wrap};
use ratatui::Frame;
use teleop_protocol::wire::Mode;

use crate::dashboard::{Dashboard, TRACE_NS};

/// Longest burst length with a bar of its own; longer ones share the last bar.
const BURST_BARS: u64 = 12;

fn mode_color(mode: Option<Mode>) -> Color {
    match mode {
        Some(Mode::Teleoperation) => Color::Green,
        Some(Mode::ShortTermRecovery) => Color::Yellow,
        Some(Mode::LongTermRecovery) => Color::Magenta,
        Some(Mode::EStop) => Color::Red,
        None => Color::Gray,
    }
}

/// Draws the whole screen. `session` names it; `reset_keys` says whether r and a act.
pub fn draw(frame: &mut Frame, d: &Dashboard, now_ns: u64, session: u32, reset_keys: bool) {
    let [head, trace, bottom] =
        Layout::vertical([Constraint::Length(10), Constraint::Min(8), Constraint::Length(12)]).areas(frame.area());
    draw_modes(frame, head, d, now_ns, session, reset_keys);
    draw_timers(frame, trace, d, now_ns);
    let [bursts, link] = Layout::horizontal([Constraint::Percentage(50), Constraint::Percentage(50)]).areas(bottom);
    draw_bursts(frame, bursts, d);
    draw_link(frame, link, d, now_ns);
}

fn draw_modes(frame: &mut Frame, area: Rect, d: &Dashboard, now_ns: u64, session: u32, reset_keys: bool) {
    let mode = d.mode();
    let name = mode.map_or("UNKNOWN", |m| m.name()).to_uppercase();
    let style = Style::new().fg(mode_color(mode)).add_modifier(Modifier::BOLD);
    let keys = if reset_keys { " r reset · a abort · q quit " } else { " q quit (read-only: --allow-reset) " };
    let title = Line::from(vec![
        Span::raw(format!(" session {session} · ")),
        Span::styled(name, style),
        Span::raw(format!(" for {:.1} s ", d.in_mode_s(now_ns))),
    ]);
    let block = Block::bordered().title(title).title_top(Line::from(keys).right_aligned());
    let times: Vec<String> = d.time_in_modes_s(now_ns).iter().map(|(m, s)| format!("{} {s:.1} s", m.name())).collect();
    let mut lines = vec![Line::from(format!("time in mode: {}", times.join(" · ")))];
    if mode == Some(Mode::EStop) {
        let what = if reset_keys {
            "E-STOP: the arms hold still. Press r to reset once the site is safe."
        } else {
            "E-STOP: the arms hold still. The console must reset (this dashboard is read-only)."
        };
        lines.push(Line::styled(what, Style::new().fg(Color::White).bg(Color::Red).add_modifier(Modifier::BOLD)));
    }
    lines.push(Line::from(format!("short-term recoveries: {}; transitions (newest last):", d.short_term_recoveries())));
    for t in d.transitions() {
        let ago_s = now_ns.saturating_sub(t.at_ns) as f64 / 1e9;
        lines.push(Line::from(vec![
            Span::raw(format!("  {:>7.1} s ago  {} -> ", ago_s, t.from.name())),
            Span::styled(t.to.name(), Style::new().fg(mode_color(Some(t.to)))),
            Span::raw(format!("  ({})", t.reason)),
        ]));
    }
    frame.render_widget(Paragraph::new(lines).block(block).wrap(Wrap { trim: true }), area);
}

/// `T_switch` and the time since the last packet over the last [`TRACE_NS`]: where the
/// second crosses the first, the timer fired (Short-Term Recovery).
fn draw_timers(frame: &mut Frame, area: Rect, d: &Dashboard, now_ns: u64) {
    let at_s = |at_ns: u64| -((now_ns.saturating_sub(at_ns)) as f64) / 1e9;
    let t_switch: Vec<(f64, f64)> = d.timers().filter_map(|t| Some((at_s(t.at_ns), t.t_switch_ms?))).collect();
    let since: Vec<(f64, f64)> = d.timers().filter_map(|t| Some((at_s(t.at_ns), t.since_last_packet_ms?))).collect();
    // The scale: both traces, at most 4 × T_switch so that a 2 s outage does not flatten
    // the rest (the outage shows as a trace at the top).
    let top_switch = t_switch.iter().map(|p| p.1).fold(0.0, f64::max);
    let top_since = since.iter().map(|p| p.1).fold(0.0, f64::max);
    let y_max =
        if top_switch > 0.0 { top_since.min(4.0 * top_switch).max(top_switch) } else { top_since }.max(1.0) * 1.1;
    let clipped: Vec<(f64, f64)> = since.iter().map(|&(x, y)| (x, y.min(y_max))).collect();
    let now_label = match d.timers().last() {
        Some(t) => format!(
            " now: T_switch {} · last packet {} ago ",
            t.t_switch_ms.map_or("-".into(), |v| format!("{v:.1} ms")),
            t.since_last_packet_ms.map_or("-".into(), |v| format!("{v:.1} ms"))
        ),
        None => " no patient status yet ".into(),
    };
    let datasets = vec![
        Dataset::default()
            .name("T_switch")
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::new().fg(Color::Cyan))
            .data(&t_switch),
        Dataset::default()
            .name("since last packet")
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::new().fg(Color::Yellow))
            .data(&clipped),
    ];
    let span_s = TRACE_NS as f64 / 1e9;
    let chart = Chart::new(datasets)
        .block(
            Block::bordered().title(" T_switch vs time since the last packet, ms (last 10 s) ").title_bottom(now_label),
        )
        .x_axis(Axis::default().bounds([-span_s, 0.0]).labels([format!("-{span_s:.0} s"), "now".into()]))
        .y_axis(Axis::default().bounds([0.0, y_max]).labels(["0".to_string(), format!("{y_max:.0}")]));
    frame.render_widget(chart, area);
}

fn draw_bursts(frame: &mut Frame, area: Rect, d: &Dashboard) {
    let h = d.burst_histogram();
    let mut counts = vec![0u64; BURST_BARS as usize];
    for (&len, &n) in h {
        counts[(len.clamp(1, BURST_BARS) - 1) as usize] += n;
    }
    let labels: Vec<String> =
        (1..=BURST_BARS).map(|l| if l == BURST_BARS { format!("{l}+") } else { l.to_string() }).collect();
    let bars: Vec<(&str, u64)> = labels.iter().map(|l| l.as_str()).zip(counts).collect();
    let title = match d.relay_loss() {
        Some((loss, mean)) => {
            format!(" relay: loss {:.1} %, mean burst {mean:.1} packets (bursts by length) ", loss * 100.0)
        }
        None => " relay: no statistics yet ".into(),
    };
    let chart = BarChart::default()
        .block(Block::bordered().title(title))
        .data(&bars)
        .bar_width(3)
        .bar_gap(1)
        .bar_style(Style::new().fg(Color::Yellow));
    frame.render_widget(chart, area);
}

fn draw_link(frame: &mut Frame, area: Rect, d: &Dashboard, now_ns: u64) {
    let mut lines = Vec::new();
    let (rate, age) = d.feedback_rate(now_ns);
    lines.push(Line::from(match age {
        Some(age) => format!("feedback {rate} Hz, newest {age:.0} ms old"),
        None => "no feedback yet".into(),
    }));
    let ms = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
    lines.push(Line::from(match d.console() {
        Some(c) => format!(
            "round trip (console clock): newest {} ms, p50 {} ms, p99 {} ms ({} echoes)",
            ms(c.rtt_ms),
            ms(c.rtt_p50_ms),
            ms(c.rtt_p99_ms),
            c.rtt_samples
        ),
        None => "round trip: no console status yet".into(),
    }));
    lines.push(Line::from("  a command sent -> the feedback echoing it; one-way needs clock offsets"));
    let err: Vec<String> =
        d.tracking_error_mm().iter().enumerate().map(|(a, e)| format!("PSM{} {e:.2} mm", a + 1)).collect();
    lines.push(Line::from(format!(
        "executed vs commanded: {}",
        if err.is_empty() { "-".into() } else { err.join(", ") }
    )));
    let mp: Vec<String> = d
        .recognized()
        .iter()
        .enumerate()
        .map(|(a, m)| format!("PSM{} {}", a + 1, m.as_deref().unwrap_or("-")))
        .collect();
    lines.push(Line::from(format!("recognized MP: {}", mp.join(", "))));
    frame.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" link and arms ")).wrap(Wrap { trim: true }),
        area,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;
    use teleop_protocol::status::{ConsoleStatus, PatientStatus};
    use teleop_protocol::wire::{ModeEvent, TransitionReason};

    fn screen(d: &Dashboard, now_ns: u64, reset_keys: bool) -> String {
        let mut t = Terminal::new(TestBackend::new(120, 40)).unwrap();
        t.draw(|f| draw(f, d, now_ns, 3, reset_keys)).unwrap();
        let buf = t.backend().buffer();
        (0..buf.area.height)
            .map(|y| (0..buf.area.width).map(|x| buf[(x, y)].symbol()).collect::<String>() + "\n")
            .collect()
    }

    #[test]
    fn the_screen_shows_the_e_stop_its_key_the_trace_and_the_link() {
        let mut d = Dashboard::default();
        for i in 0..100u64 {
            let since = if i > 60 { (i - 60) as f64 * 50.0 } else { 2.0 };
            let s = PatientStatus {
                mode: "teleoperation".into(),
                t_switch_ms: Some(6.0),
                since_last_packet_ms: Some(since),
                tracking_error_mm: vec![0.5, 0.25],
                reference_m: vec![],
            };
            d.on_patient_status(i * 50_000_000, &s);
        }
        let e = ModeEvent {
            session_id: 3,
            event_seq: 1,
            time_ns: 0,
            from: Mode::LongTermRecovery,
            to: Mode::EStop,
            reason: TransitionReason::SafeStateReached,
            head_seq: 0,
        };
        d.on_mode_event(4_000_000_000, &e);
        d.on_console_status(&ConsoleStatus {
            rtt_ms: Some(3.0),
            rtt_p50_ms: Some(2.5),
            rtt_samples: 9,
            ..Default::default()
        });
        d.on_relay_stats(&serde_json::json!({"loss_rate": 0.07, "mean_burst_length": 3.0,
            "burst_length_histogram": {"1": 5, "2": 3, "40": 1}}));
        let s = screen(&d, 5_000_000_000, true);
        assert!(s.contains("E_STOP for 1.0 s") && s.contains("Press r to reset"), "{s}");
        assert!(s.contains("long_term_recovery -> e_stop  (SafeStateReached)"), "{s}");
        assert!(s.contains("T_switch 6.0 ms") && s.contains("last packet 1950.0 ms ago"), "{s}");
        assert!(s.contains("p50 2.5 ms") && s.contains("PSM1 0.50 mm, PSM2 0.25 mm"), "{s}");
        assert!(s.contains("loss 7.0 %") && s.contains("12+"), "{s}");
        assert!(s.chars().any(|c| ('\u{2801}'..='\u{28ff}').contains(&c)), "the trace is drawn (braille):\n{s}");
        let read_only = screen(&d, 5_000_000_000, false);
        assert!(read_only.contains("The console must reset") && !read_only.contains("Press r"), "{read_only}");
    }
}
