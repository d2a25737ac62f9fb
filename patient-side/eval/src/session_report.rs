//! The session report (`patient-side report DIR`): a self-contained `report.html` with its
//! PNG figures beside it, for the people who ran a session.
//!
//! - `paths.png`: the intended (the console's commands from each anchor) and the executed
//!   (measured) tool positions per arm and axis over time, with the relay's loss and outage
//!   and the patient's recovery modes shaded;
//! - `projections.png`: the same paths seen from above (x–y) and from the side (x–z);
//! - `timers.png`: the switching timer `T_switch` against the inter-arrival times the patient
//!   saw, with the same bands;
//! - `bursts.png`: the relay's loss-burst lengths against the profile's own expectation (the
//!   same model run in virtual time);
//! - the summary table.
//!
//! This module draws and writes; it reads no file (the node's `report` command gathers a
//! [`SessionReport`] from the MCAP files and `summary.json`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::figures::{draw_bands, plot_axes_banded, Band, Series};
use crate::report::{load_font, plot_err, ReportError, PALETTE};

/// A point of a tool path: seconds since the patient's loop started, and x, y, z in mm.
pub type PathPoint = (f64, [f64; 3]);

/// One arm's paths.
#[derive(Clone, Debug, Default)]
pub struct ArmPaths {
    pub name: String,
    pub intended: Vec<PathPoint>,
    pub executed: Vec<PathPoint>,
}

/// What the report shows, gathered from a session folder.
#[derive(Clone, Debug, Default)]
pub struct SessionReport {
    pub title: String,
    /// The console's source is synthetic (scripted or generated): said on the page.
    pub synthetic_source: Option<String>,
    pub arms: Vec<ArmPaths>,
    /// Loss, outage and recovery-mode intervals (seconds since the loop started).
    pub bands: Vec<Band>,
    /// `(t_s, ms)`: the time since the previous command, at each command's arrival.
    pub inter_arrival_ms: Vec<(f64, f64)>,
    /// `(t_s, ms)`: the monitor's `T_switch`.
    pub t_switch_ms: Vec<(f64, f64)>,
    /// Burst length (packets) → bursts, as the relay counted them.
    pub bursts_observed: BTreeMap<u64, u64>,
    /// The same from the relay's profile in virtual time, if the recording named its profile.
    pub bursts_expected: Option<BTreeMap<u64, u64>>,
    /// The summary table's rows.
    pub summary_rows: Vec<(String, String)>,
    /// Things the reader should know (missing inputs, what a figure leaves out).
    pub notes: Vec<String>,
}

/// Band colours, shared by every figure.
pub const SHORT_TERM: RGBColor = RGBColor(255, 190, 0);
pub const LONG_TERM: RGBColor = RGBColor(0, 140, 255);
pub const E_STOP: RGBColor = RGBColor(220, 0, 0);
pub const LOSS: RGBColor = RGBColor(120, 0, 160);
pub const OUTAGE: RGBColor = RGBColor(90, 90, 90);

/// A TrueType font is registered for the figures' text (without one nothing is drawn).
fn font_ready() -> bool {
    load_font().is_some_and(|f| plotters::style::register_font("sans-serif", FontStyle::Normal, f).is_ok())
}

/// Most points drawn per line (longer series are thinned evenly).
const MAX_POINTS: usize = 4000;

fn thin<T: Copy>(v: &[T]) -> Vec<T> {
    let step = v.len().div_ceil(MAX_POINTS).max(1);
    v.iter().step_by(step).copied().collect()
}

/// Writes the figures and `report.html` into `dir`; returns the page's path. Without a
/// TrueType font the page is written with a note instead of the figures.
pub fn write_session_report(r: &SessionReport, dir: &Path) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(dir).map_err(|e| ReportError::Io { path: dir.into(), source: e })?;
    let mut figures: Vec<(&str, &str)> = Vec::new();
    let mut notes = r.notes.clone();
    let drawn = [
        ("paths.png", "Intended and executed tool paths, per axis", paths(r, &dir.join("paths.png"))?),
        (
            "projections.png",
            "The paths from above (x–y) and from the side (x–z)",
            projections(r, &dir.join("projections.png"))?,
        ),
        ("timers.png", "T_switch against the inter-arrival times", timers(r, &dir.join("timers.png"))?),
        ("bursts.png", "Loss-burst lengths: the relay against its profile", bursts(r, &dir.join("bursts.png"))?),
    ];
    for (file, caption, ok) in drawn {
        if ok {
            figures.push((file, caption));
        } else {
            notes.push(format!("{file} not drawn (no data, or no TrueType font: set TELEOP_PLOT_FONT)"));
        }
    }
    let page = dir.join("report.html");
    let html = html(r, &figures, &notes);
    std::fs::write(&page, html).map_err(|e| ReportError::Io { path: page.clone(), source: e })?;
    Ok(page)
}

fn paths(r: &SessionReport, path: &Path) -> Result<bool, ReportError> {
    if r.arms.iter().all(|a| a.executed.is_empty()) {
        return Ok(false);
    }
    let rows: Vec<(String, Vec<Series>)> = r
        .arms
        .iter()
        .map(|a| {
            // Solid lines, the intended drawn over the executed: where they coincide (most of
            // Teleoperation) a dashed intended under the executed could not be seen at all.
            let executed =
                Series { name: "executed".into(), color: PALETTE[1], dashed: false, points: thin(&a.executed) };
            let intended =
                Series { name: "intended".into(), color: PALETTE[0], dashed: false, points: thin(&a.intended) };
            (a.name.clone(), vec![executed, intended])
        })
        .collect();
    plot_axes_banded(path, &r.title, &rows, &[], &r.bands)
}

/// A line's name, colour and points.
type NamedLine = (&'static str, RGBColor, Vec<(f64, f64)>);

fn projections(r: &SessionReport, path: &Path) -> Result<bool, ReportError> {
    if r.arms.iter().all(|a| a.executed.is_empty()) {
        return Ok(false);
    }
    if !font_ready() {
        return Ok(false);
    }
    let root = BitMapBackend::new(path, (1200, 60 + 520 * r.arms.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let root =
        root.titled("Tool paths: above (x–y) and side (x–z), mm", ("sans-serif", 22)).map_err(|e| plot_err(path, e))?;
    let panels = root.split_evenly((r.arms.len(), 2));
    for (i, arm) in r.arms.iter().enumerate() {
        for (j, (v, label)) in [(1usize, "y"), (2, "z")].into_iter().enumerate() {
            let lines: [NamedLine; 2] = [
                ("executed", PALETTE[1], thin(&arm.executed).iter().map(|(_, p)| (p[0], p[v])).collect()),
                ("intended", PALETTE[0], thin(&arm.intended).iter().map(|(_, p)| (p[0], p[v])).collect()),
            ];
            let all = || lines.iter().flat_map(|l| l.2.iter());
            let (x0, x1) = bounds(all().map(|p| p.0));
            let (y0, y1) = bounds(all().map(|p| p.1));
            let mut chart = ChartBuilder::on(&panels[i * 2 + j])
                .caption(format!("{}: x–{label}", arm.name), ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(55)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| plot_err(path, e))?;
            chart
                .configure_mesh()
                .x_desc("x (mm)")
                .y_desc(format!("{label} (mm)"))
                .draw()
                .map_err(|e| plot_err(path, e))?;
            for (name, color, pts) in lines {
                chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(|e| plot_err(path, e))?
                    .label(name)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 14, y)], color.stroke_width(2)));
            }
            legend(path, &mut chart)?;
        }
    }
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(true)
}

fn timers(r: &SessionReport, path: &Path) -> Result<bool, ReportError> {
    if r.inter_arrival_ms.is_empty() {
        return Ok(false);
    }
    if !font_ready() {
        return Ok(false);
    }
    let root = BitMapBackend::new(path, (1500, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let (t0, t1) = bounds(r.inter_arrival_ms.iter().chain(&r.t_switch_ms).map(|p| p.0));
    // The y range shows T_switch and the bulk of the gaps; an outage's gap is clipped (its
    // length is in the summary).
    let mut gaps: Vec<f64> = r.inter_arrival_ms.iter().map(|p| p.1).collect();
    teleop_stats::quantile::sort(&mut gaps);
    let p999 = teleop_stats::quantile::of_sorted(&gaps, 0.999).unwrap_or(0.0);
    let top = r.t_switch_ms.iter().map(|p| p.1).fold(p999, f64::max) * 1.2;
    let mut chart = ChartBuilder::on(&root)
        .caption("T_switch against the time between commands (patient receive times)", ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(t0..t1, 0.0..top.max(1.0))
        .map_err(|e| plot_err(path, e))?;
    chart.configure_mesh().x_desc("time (s)").y_desc("ms").draw().map_err(|e| plot_err(path, e))?;
    draw_bands(path, &mut chart, &r.bands, (0.0, top.max(1.0)))?;
    let c = PALETTE[0];
    let pts = thin(&r.inter_arrival_ms).into_iter().map(|(t, ms)| Circle::new((t, ms.min(top)), 1, c.filled()));
    chart
        .draw_series(pts)
        .map_err(|e| plot_err(path, e))?
        .label("inter-arrival")
        .legend(move |(x, y)| Circle::new((x + 7, y), 3, c.filled()));
    let c = PALETTE[3];
    chart
        .draw_series(LineSeries::new(r.t_switch_ms.iter().copied(), c.stroke_width(2)))
        .map_err(|e| plot_err(path, e))?
        .label("T_switch")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 14, y)], c.stroke_width(2)));
    legend(path, &mut chart)?;
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(true)
}

/// The longest burst length with a bar of its own; longer ones share the last bar.
const BURST_BARS: u64 = 30;

/// Fractions of bursts per length `1..=BURST_BARS` (the last bar holds the longer ones).
pub fn burst_fractions(h: &BTreeMap<u64, u64>) -> Vec<f64> {
    let total: u64 = h.values().sum();
    let mut out = vec![0.0; BURST_BARS as usize];
    for (len, n) in h {
        let bar = (*len).clamp(1, BURST_BARS) as usize - 1;
        out[bar] += *n as f64 / total.max(1) as f64;
    }
    out
}

fn bursts(r: &SessionReport, path: &Path) -> Result<bool, ReportError> {
    if r.bursts_observed.is_empty() {
        return Ok(false);
    }
    if !font_ready() {
        return Ok(false);
    }
    let observed = burst_fractions(&r.bursts_observed);
    let expected = r.bursts_expected.as_ref().map(burst_fractions);
    let top = observed.iter().chain(expected.iter().flatten()).fold(0.0f64, |a, b| a.max(*b)) * 1.15;
    let root = BitMapBackend::new(path, (1200, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let n_obs: u64 = r.bursts_observed.values().sum();
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("Loss-burst lengths ({n_obs} bursts; the last bar: {BURST_BARS} or longer)"),
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.5..(BURST_BARS as f64 + 0.5), 0.0..top.max(0.01))
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("burst length (packets)")
        .y_desc("fraction of bursts")
        .draw()
        .map_err(|e| plot_err(path, e))?;
    let c = PALETTE[0];
    let bars = observed.iter().enumerate().map(|(i, f)| {
        let x = i as f64 + 1.0;
        Rectangle::new([(x - 0.4, 0.0), (x + 0.4, *f)], c.mix(0.7).filled())
    });
    chart
        .draw_series(bars)
        .map_err(|e| plot_err(path, e))?
        .label("relay (this session)")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.mix(0.7).filled()));
    if let Some(expected) = expected {
        let c = PALETTE[3];
        let pts: Vec<(f64, f64)> = expected.iter().enumerate().map(|(i, f)| (i as f64 + 1.0, *f)).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
            .map_err(|e| plot_err(path, e))?
            .label("the profile's expectation (virtual time)")
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 14, y)], c.stroke_width(2)));
        chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, c.filled()))).map_err(|e| plot_err(path, e))?;
    }
    legend(path, &mut chart)?;
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(true)
}

fn legend<'a, DB: DrawingBackend + 'a>(
    path: &Path,
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
) -> Result<(), ReportError> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(|e| plot_err(path, e))
}

/// `(lo, hi)` of `values` with a margin; `(0, 1)` when there are none.
fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(0.5);
    (lo - pad, hi + pad)
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn html(r: &SessionReport, figures: &[(&str, &str)], notes: &[String]) -> String {
    let mut h = String::new();
    let title = escape(&r.title);
    h.push_str(&format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{title}</title>\n<style>\
         body{{font-family:sans-serif;margin:2em;max-width:1550px}} table{{border-collapse:collapse}} \
         td,th{{border:1px solid #bbb;padding:3px 8px;text-align:left}} img{{max-width:100%;border:1px solid #ddd}} \
         .synthetic{{background:#fff3cd;padding:.5em;border:1px solid #e0c060}}</style></head><body>\n<h1>{title}</h1>\n"
    ));
    if let Some(src) = &r.synthetic_source {
        h.push_str(&format!(
            "<p class=\"synthetic\">SYNTHETIC: the console's source was {} (not a recorded surgeon).</p>\n",
            escape(src)
        ));
    }
    h.push_str("<h2>Summary</h2>\n<table id=\"summary\">\n");
    for (k, v) in &r.summary_rows {
        h.push_str(&format!("<tr><th>{}</th><td>{}</td></tr>\n", escape(k), escape(v)));
    }
    h.push_str("</table>\n");
    for (file, caption) in figures {
        h.push_str(&format!("<h2>{}</h2>\n<img src=\"{file}\" alt=\"{}\">\n", escape(caption), escape(caption)));
    }
    if !notes.is_empty() {
        h.push_str("<h2>Notes</h2>\n<ul>\n");
        for n in notes {
            h.push_str(&format!("<li>{}</li>\n", escape(n)));
        }
        h.push_str("</ul>\n");
    }
    h.push_str("</body></html>\n");
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn burst_fractions_sum_to_one_and_pool_the_tail() {
        let h: BTreeMap<u64, u64> = [(1, 6), (2, 2), (500, 2)].into_iter().collect();
        let f = burst_fractions(&h);
        assert!((f.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((f[0] - 0.6).abs() < 1e-12 && (f[1] - 0.2).abs() < 1e-12);
        assert!((f[BURST_BARS as usize - 1] - 0.2).abs() < 1e-12, "the 500-packet outage is in the last bar");
    }

    #[test]
    fn the_page_escapes_and_lists_what_it_has() {
        let r = SessionReport {
            title: "a <b> session".into(),
            synthetic_source: Some("scripted".into()),
            summary_rows: vec![("loss".into(), "5 % & more".into())],
            ..Default::default()
        };
        let page = html(&r, &[("paths.png", "Paths")], &["no relay recording".into()]);
        assert!(page.contains("a &lt;b&gt; session") && page.contains("5 % &amp; more"));
        assert!(page.contains("<img src=\"paths.png\"") && page.contains("SYNTHETIC"));
        assert!(page.contains("no relay recording"));
    }
}
