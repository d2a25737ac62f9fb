//! Figures 9 and 10 of the paper as PNG: tool paths over time, axis by axis.
//!
//! - Fig. 9 ([`fig9`]): one `Grasp(Grasper, Peg)` of a test trial generated whole by the
//!   CNMP, the Transformer and the Kalman filter, beside the demonstration (`table3`'s
//!   methods, the first fold's first test segment of the MP; the CNMP drawn over the
//!   demonstration's duration).
//! - Fig. 10 (`table4::fig10`): one end-to-end interruption, both arms, intended against
//!   executed, with the outage and the Long-Term Recovery start marked.
//!
//! Without a TrueType font nothing is drawn and a warning says so (as `report`).

use std::path::{Path, PathBuf};

use plotters::prelude::*;
use teleop_data::dataset::Dataset;
use teleop_protocol::task::MotionPrimitive;

use crate::report::{load_font, plot_err, ReportError, PALETTE};
use crate::table3::{kalman_path, transformer_path, Table3Plan};

/// One line of a figure: its name, colour, whether dashed, and `(t_s, [x, y, z] mm)`.
pub struct Series {
    pub name: String,
    pub color: RGBColor,
    pub dashed: bool,
    pub points: Vec<(f64, [f64; 3])>,
}

/// A shaded time interval behind a figure's lines: `[t0_s, t1_s]`, its colour and its name
/// (one legend entry per name).
#[derive(Clone, Debug)]
pub struct Band {
    pub t0_s: f64,
    pub t1_s: f64,
    pub color: RGBColor,
    pub name: &'static str,
}

/// A panel per axis (x, y, z in mm over time), one row per `rows` entry (its title and its
/// series), with vertical markers at `marks` (seconds, named).
pub fn plot_axes(
    path: &Path,
    title: &str,
    rows: &[(String, Vec<Series>)],
    marks: &[(f64, &str)],
) -> Result<bool, ReportError> {
    plot_axes_banded(path, title, rows, marks, &[])
}

/// [`plot_axes`] with `bands` shaded behind every panel.
pub fn plot_axes_banded(
    path: &Path,
    title: &str,
    rows: &[(String, Vec<Series>)],
    marks: &[(f64, &str)],
    bands: &[Band],
) -> Result<bool, ReportError> {
    let Some(font) = load_font() else {
        tracing::warn!("no TrueType font found: {} skipped; set TELEOP_PLOT_FONT", path.display());
        return Ok(false);
    };
    if plotters::style::register_font("sans-serif", FontStyle::Normal, font).is_err() {
        return Ok(false);
    }
    let root = BitMapBackend::new(path, (1500, 60 + 380 * rows.len().max(1) as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| plot_err(path, e))?;
    let panels = root.split_evenly((rows.len().max(1), 3));
    for (r, (row_title, series)) in rows.iter().enumerate() {
        for axis in 0..3 {
            draw_axis(path, &panels[r * 3 + axis], (row_title, axis), series, marks, bands)?;
        }
    }
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(true)
}

fn draw_axis(
    path: &Path,
    panel: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    (row_title, axis): (&str, usize),
    series: &[Series],
    marks: &[(f64, &str)],
    bands: &[Band],
) -> Result<(), ReportError> {
    let all = series.iter().flat_map(|s| s.points.iter());
    let (mut t0, mut t1, mut lo, mut hi) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (t, p) in all {
        (t0, t1, lo, hi) = (t0.min(*t), t1.max(*t), lo.min(p[axis]), hi.max(p[axis]));
    }
    if t0 >= t1 {
        (t0, t1) = (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.1).max(0.5);
    let name = ["x", "y", "z"][axis];
    let mut chart = ChartBuilder::on(panel)
        .caption(format!("{row_title}: {name}"), ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(t0..t1, (lo - pad)..(hi + pad))
        .map_err(|e| plot_err(path, e))?;
    chart.configure_mesh().x_desc("time (s)").y_desc(format!("{name} (mm)")).draw().map_err(|e| plot_err(path, e))?;
    draw_bands(path, &mut chart, bands, (lo - pad, hi + pad))?;
    for (t, label) in marks {
        let line = LineSeries::new([(*t, lo - pad), (*t, hi + pad)], BLACK.mix(0.4).stroke_width(1));
        chart
            .draw_series(line)
            .map_err(|e| plot_err(path, e))?
            .label(format!("{label} ({t:.1} s)"))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 14, y)], BLACK.mix(0.4).stroke_width(1)));
    }
    for s in series {
        let pts: Vec<(f64, f64)> = s.points.iter().map(|(t, p)| (*t, p[axis])).collect();
        let style = s.color.stroke_width(if s.dashed { 1 } else { 2 });
        let drawn = if s.dashed {
            chart.draw_series(DashedLineSeries::new(pts, 6, 4, style)).map_err(|e| plot_err(path, e))?
        } else {
            chart.draw_series(LineSeries::new(pts, style)).map_err(|e| plot_err(path, e))?
        };
        let c = s.color;
        drawn.label(s.name.as_str()).legend(move |(x, y)| PathElement::new([(x, y), (x + 14, y)], c.stroke_width(2)));
    }
    if axis == 0 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(|e| plot_err(path, e))?;
    }
    Ok(())
}

/// Shades `bands` over the chart's full height `y`, one legend entry per band name.
pub(crate) fn draw_bands<'a, DB: DrawingBackend + 'a>(
    path: &Path,
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    bands: &[Band],
    y: (f64, f64),
) -> Result<(), ReportError> {
    let mut named: Vec<&str> = Vec::new();
    for b in bands {
        let style = b.color.mix(0.18).filled();
        let drawn = chart
            .draw_series(std::iter::once(Rectangle::new([(b.t0_s, y.0), (b.t1_s.max(b.t0_s), y.1)], style)))
            .map_err(|e| plot_err(path, e))?;
        if !named.contains(&b.name) {
            named.push(b.name);
            let c = b.color;
            drawn
                .label(b.name)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.mix(0.4).filled()));
        }
    }
    Ok(())
}

/// Fig. 9 into `out/fig9.png` (module docs); the files written.
pub fn fig9(ds: &Dataset, plan: &Table3Plan, out: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let mp = MotionPrimitive::GraspGrasperPeg;
    let Some((fold, trial, s)) = ds.loso_folds().iter().find_map(|f| {
        f.test.iter().find_map(|&t| {
            let segs = crate::primitives::trial_segments(&ds.trials[t])?;
            segs.into_iter().find(|s| s.mp == mp && s.start > 40).map(|s| (f.held_out_trial, t, s))
        })
    }) else {
        return Ok(Vec::new());
    };
    let Some(lib) = plan.libraries.get(&fold) else { return Ok(Vec::new()) };
    let trial_ref = &ds.trials[trial];
    let dt = 1.0 / s.rate_hz;
    let mm = |poses: &[teleop_protocol::pose::ArmPose]| -> Vec<(f64, [f64; 3])> {
        poses.iter().enumerate().map(|(k, p)| (k as f64 * dt, (p.position_m * 1e3).into())).collect()
    };
    let mut series = vec![Series { name: "demonstration".into(), color: BLACK, dashed: false, points: mm(&s.poses) }];
    if let Some(model) = lib.model(mp, patient_primitives::shape::ModelKind::Cnmp) {
        // Over the demonstration's duration here (Table III scores it over its own, with DTW).
        let made = model.path(&s.poses[0], &s.poses[s.poses.len() - 1], s.poses.len());
        series.push(Series { name: "CNMP".into(), color: PALETTE[3], dashed: true, points: mm(&made) });
    }
    let recognizer = plan.recognizers.get(&fold);
    if let Some(path) = plan.predictors.get(&fold).and_then(|p| transformer_path(p, recognizer, trial_ref, &s)) {
        series.push(Series { name: "Transformer".into(), color: PALETTE[0], dashed: true, points: mm(&path) });
    }
    let kalman = kalman_path(trial_ref, &s, plan.kalman.get(&fold).unwrap_or(&plan.predictor));
    series.push(Series { name: "Kalman filter".into(), color: PALETTE[2], dashed: true, points: mm(&kalman) });
    let path = out.join("fig9.png");
    let title = format!(
        "Fig. 9: a whole {} of {} (arm {}, frame {}), generated from its start (SYNTHETIC data)",
        mp.label(),
        trial_ref.kinematics.name,
        s.arm,
        s.start
    );
    let title = if ds.manifest.synthetic { title } else { title.replace(" (SYNTHETIC data)", "") };
    Ok(if plot_axes(&path, &title, &[("tool position".into(), series)], &[])? { vec![path] } else { Vec::new() })
}
