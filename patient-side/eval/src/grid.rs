//! Grid search that widens past an edge: the rule every tuned constant of the evaluation
//! follows (the switching timers in [`crate::tuning`], the short-term predictors in
//! [`crate::predictor_tuning`]).
//!
//! The candidates are the product of the axes' values. When the best lies on an axis's
//! lowest or highest value and that value is not a bound of the constant's range
//! ([`TunableScale`]), the axis is widened on that side and the search runs again (only the new
//! candidates are scored), up to [`crate::tuning::MAX_WIDENINGS`] times. An axis still on an
//! edge afterwards is named in [`GridOutcome::edges`]. Ties go to the candidate first in
//! product order (axes' values ascending), so the search is deterministic.

use std::collections::BTreeMap;

use patient_stack::registry::TunableScale;
use serde::Serialize;

use crate::tuning::MAX_WIDENINGS;

/// One constant's values.
#[derive(Clone, Debug)]
pub struct Axis {
    pub name: &'static str,
    /// Ascending.
    pub values: Vec<f64>,
    pub scale: TunableScale,
}

impl Axis {
    pub fn new(name: &'static str, values: &[f64], scale: TunableScale) -> Self {
        let mut values = values.to_vec();
        values.sort_by(f64::total_cmp);
        values.dedup();
        Self { name, values, scale }
    }

    /// The value past the lowest (`low`) or highest one, if that one is no bound.
    fn beyond(&self, low: bool) -> Option<f64> {
        let (first, last) = (*self.values.first()?, *self.values.last()?);
        let step = |a: f64, b: f64| if a > 0.0 && b > a { b / a } else { 10.0 };
        match (self.scale, low) {
            (TunableScale::Log, true) => Some(first / step(first, self.values.get(1).copied().unwrap_or(first * 10.0))),
            (TunableScale::Log, false) => {
                let before = self.values.len().checked_sub(2).map_or(last / 10.0, |i| self.values[i]);
                Some(last * step(before, last))
            }
            (TunableScale::Fraction, true) => (first > 0.0).then_some(first / 2.0),
            (TunableScale::Fraction, false) => (last < 1.0).then_some((last + 1.0) / 2.0),
            (TunableScale::Count, true) => (first > 1.0).then_some((first / 2.0).floor().max(1.0)),
            (TunableScale::Count, false) => Some(last * 2.0),
        }
    }
}

/// Where a search ended.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct GridOutcome {
    /// The best value per axis, in axis order.
    pub best: Vec<f64>,
    pub objective: f64,
    /// Each axis's values at the end (after widening).
    pub grids: Vec<Vec<f64>>,
    /// The axes whose best value is still on an edge that is no bound: `name = value (grid min|max)`.
    pub edges: Vec<String>,
    pub widenings: u32,
    /// Candidates scored.
    pub candidates: usize,
}

/// Every candidate of the axes' product, in product order (the last axis fastest).
fn product(axes: &[Axis]) -> Vec<Vec<f64>> {
    let mut out: Vec<Vec<f64>> = vec![Vec::new()];
    for a in axes {
        out = out.iter().flat_map(|head| a.values.iter().map(move |v| [head.as_slice(), &[*v]].concat())).collect();
    }
    out
}

fn key(c: &[f64]) -> Vec<u64> {
    c.iter().map(|v| v.to_bits()).collect()
}

/// Minimises `score` over the axes' product, widening at the edges (module docs). `score`
/// takes a batch of candidates (values in axis order) and returns one objective each, so
/// that it can score them in parallel; a NaN objective never wins.
pub fn search(mut axes: Vec<Axis>, mut score: impl FnMut(&[Vec<f64>]) -> Vec<f64>) -> GridOutcome {
    let mut scored: BTreeMap<Vec<u64>, f64> = BTreeMap::new();
    let mut widenings = 0;
    loop {
        let all = product(&axes);
        let new: Vec<Vec<f64>> = all.iter().filter(|c| !scored.contains_key(&key(c))).cloned().collect();
        for (c, s) in new.iter().zip(score(&new)) {
            scored.insert(key(c), if s.is_nan() { f64::INFINITY } else { s });
        }
        let Some((best, objective)) = all
            .iter()
            .map(|c| (c, scored.get(&key(c)).copied().unwrap_or(f64::INFINITY)))
            .reduce(|a, b| if b.1 < a.1 { b } else { a })
        else {
            return GridOutcome { candidates: scored.len(), ..GridOutcome::default() };
        };
        let best = best.clone();
        let mut edges = Vec::new();
        let mut widened = false;
        for (a, &v) in axes.iter_mut().zip(&best) {
            for low in [true, false] {
                let at_edge = if low { a.values.first() } else { a.values.last() } == Some(&v);
                let Some(next) = a.beyond(low).filter(|_| at_edge && a.values.len() > 1) else { continue };
                if widenings < MAX_WIDENINGS {
                    a.values.push(next);
                    a.values.sort_by(f64::total_cmp);
                    widened = true;
                } else {
                    edges.push(format!("{} = {v} (grid {})", a.name, if low { "min" } else { "max" }));
                }
            }
        }
        if !widened {
            return GridOutcome {
                best,
                objective,
                grids: axes.iter().map(|a| a.values.clone()).collect(),
                edges,
                widenings,
                candidates: scored.len(),
            };
        }
        widenings += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bowl(centre: [f64; 2]) -> impl FnMut(&[Vec<f64>]) -> Vec<f64> {
        move |cs| cs.iter().map(|c| (c[0].log10() - centre[0]).powi(2) + (c[1] - centre[1]).powi(2)).collect()
    }

    #[test]
    fn an_optimum_inside_the_grid_is_found_without_widening() {
        let axes = vec![
            Axis::new("q", &[1e-4, 1e-3, 1e-2], TunableScale::Log),
            Axis::new("d", &[0.0, 0.5, 0.9], TunableScale::Fraction),
        ];
        let o = search(axes, bowl([-3.0, 0.4]));
        assert_eq!(o.best, vec![1e-3, 0.5]);
        assert_eq!((o.widenings, o.candidates), (0, 9));
        assert!(o.edges.is_empty());
    }

    #[test]
    fn an_optimum_past_an_edge_widens_the_grid_toward_it() {
        let axes = vec![
            Axis::new("q", &[1e-4, 1e-3, 1e-2], TunableScale::Log),
            Axis::new("d", &[0.0, 0.5], TunableScale::Fraction),
        ];
        let o = search(axes, bowl([-7.0, 0.0]));
        assert!((o.best[0].log10() + 7.0).abs() < 1e-9, "{:?}", o.best);
        assert_eq!(o.best[1], 0.0, "0 is the decay's bound, not an edge");
        assert_eq!(o.widenings, 4);
        assert!(o.edges.is_empty());
    }

    #[test]
    fn an_optimum_beyond_every_widening_is_named_as_an_edge() {
        let axes =
            vec![Axis::new("n", &[1.0, 2.0, 3.0], TunableScale::Count), Axis::new("d", &[0.5], TunableScale::Fraction)];
        let o = search(axes, |cs| cs.iter().map(|c| -c[0]).collect());
        assert_eq!(o.widenings, MAX_WIDENINGS);
        assert_eq!(o.best[0], 3.0 * 2f64.powi(MAX_WIDENINGS as i32));
        assert_eq!(o.edges, vec![format!("n = {} (grid max)", o.best[0])]);
    }

    #[test]
    fn a_nan_objective_never_wins() {
        let axes = vec![Axis::new("d", &[0.0, 0.5, 1.0], TunableScale::Fraction)];
        let o = search(axes, |cs| cs.iter().map(|c| if c[0] == 0.5 { f64::NAN } else { c[0] }).collect());
        assert_eq!(o.best, vec![0.0]);
    }
}
