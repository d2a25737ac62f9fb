//! Quantiles of a sample held in memory, one definition for the whole workspace: the value
//! at index `round((n − 1)·q)` of the sorted sample (the nearest index of the linear
//! interpolation; q = 0.5 of an even sample is its upper median, q = 1 the maximum). NaN sorts
//! last (`f64::total_cmp`).

use serde::Serialize;

/// The value at quantile `q` (clamped to [0, 1]) of `sorted` (ascending), or None for none.
pub fn of_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    let q = if q.is_nan() { 1.0 } else { q.clamp(0.0, 1.0) };
    sorted.get(((last as f64 * q).round() as usize).min(last)).copied()
}

/// `values` sorted ascending (`f64::total_cmp`), in place.
pub fn sort(values: &mut [f64]) {
    values.sort_by(f64::total_cmp);
}

/// The value at quantile `q` of `values` (a sorted copy), or None for none.
pub fn of(values: &[f64], q: f64) -> Option<f64> {
    let mut v = values.to_vec();
    sort(&mut v);
    of_sorted(&v, q)
}

/// The percentiles a benchmark prints: `{"p50", "p90", "p99", "max", "n"}` (null when empty).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    pub p50: Option<f64>,
    pub p90: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
    pub n: usize,
}

impl Summary {
    /// The summary of `values` (sorted here).
    pub fn of(mut values: Vec<f64>) -> Self {
        sort(&mut values);
        let at = |q| of_sorted(&values, q);
        Self { p50: at(0.5), p90: at(0.9), p99: at(0.99), max: at(1.0), n: values.len() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_index_is_the_rounded_position_in_the_sorted_sample() {
        let v: Vec<f64> = (1..=101).rev().map(f64::from).collect();
        assert_eq!(of(&v, 0.5), Some(51.0));
        assert_eq!(of(&v, 0.99), Some(100.0));
        assert_eq!(of(&v, 0.0), Some(1.0));
        assert_eq!(of(&v, 1.0), Some(101.0));
        assert_eq!(of(&[3.0, 1.0], 0.5), Some(3.0), "the upper median of an even sample");
        assert_eq!(of(&[], 0.5), None);
    }

    #[test]
    fn a_q_outside_the_unit_interval_is_clamped_and_nan_sorts_last() {
        let v = [2.0, f64::NAN, 1.0];
        assert_eq!(of(&v, -1.0), Some(1.0));
        assert_eq!(of(&v, 0.5), Some(2.0));
        assert!(of(&v, 7.0).is_some_and(f64::is_nan));
    }

    #[test]
    fn the_summary_prints_as_the_benchmarks_json() {
        let s = Summary::of((0..1000).map(f64::from).collect());
        assert_eq!((s.p50, s.p90, s.p99, s.max, s.n), (Some(500.0), Some(899.0), Some(989.0), Some(999.0), 1000));
        let json = serde_json::to_value(Summary::of(vec![4.0])).unwrap();
        assert_eq!(json, serde_json::json!({"p50": 4.0, "p90": 4.0, "p99": 4.0, "max": 4.0, "n": 1}));
        assert_eq!(serde_json::to_value(Summary::of(vec![])).unwrap()["p50"], serde_json::Value::Null);
    }
}
