//! How well a recognizer labels frames: frame accuracy, macro-F1 over the classes that occur,
//! and the segmental edit score (MTRSAP's and the action-segmentation literature's: 100 × (1 −
//! the Levenshtein distance between the two label sequences with repeats collapsed, over the
//! longer one's length)).

use serde::Serialize;

use crate::windows::CLASSES;

/// A confusion matrix, truth by prediction.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Confusion {
    pub counts: Vec<Vec<u64>>,
}

impl Confusion {
    pub fn new() -> Self {
        Self { counts: vec![vec![0; CLASSES]; CLASSES] }
    }

    pub fn add(&mut self, truth: u32, predicted: u32) {
        if let Some(row) = self.counts.get_mut(truth as usize) {
            if let Some(c) = row.get_mut(predicted as usize) {
                *c += 1;
            }
        }
    }

    pub fn merge(&mut self, o: &Confusion) {
        for (r, or) in self.counts.iter_mut().zip(&o.counts) {
            for (c, oc) in r.iter_mut().zip(or) {
                *c += oc;
            }
        }
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().flatten().sum()
    }

    /// Fraction of frames labelled right; NaN for none.
    pub fn accuracy(&self) -> f64 {
        let right: u64 = (0..self.counts.len()).map(|i| self.counts[i][i]).sum();
        right as f64 / self.total() as f64
    }

    /// Mean F1 over the classes that occur in the truth or the predictions.
    pub fn macro_f1(&self) -> f64 {
        let n = self.counts.len();
        let mut f1s = Vec::new();
        for c in 0..n {
            let tp = self.counts[c][c] as f64;
            let truth: f64 = self.counts[c].iter().sum::<u64>() as f64;
            let predicted: f64 = (0..n).map(|r| self.counts[r][c]).sum::<u64>() as f64;
            if truth + predicted > 0.0 {
                f1s.push(2.0 * tp / (truth + predicted));
            }
        }
        if f1s.is_empty() {
            f64::NAN
        } else {
            f1s.iter().sum::<f64>() / f1s.len() as f64
        }
    }
}

/// `labels` with consecutive repeats collapsed.
fn segments(labels: &[u32]) -> Vec<u32> {
    let mut out: Vec<u32> = Vec::new();
    for &l in labels {
        if out.last() != Some(&l) {
            out.push(l);
        }
    }
    out
}

/// The segmental edit score of `predicted` against `truth`, 0–100 (100: the same segment order).
pub fn edit_score(truth: &[u32], predicted: &[u32]) -> f64 {
    let (a, b) = (segments(truth), segments(predicted));
    let longest = a.len().max(b.len());
    if longest == 0 {
        return 100.0;
    }
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for i in 1..=a.len() {
        let mut row = vec![i; b.len() + 1];
        for j in 1..=b.len() {
            let sub = prev[j - 1] + usize::from(a[i - 1] != b[j - 1]);
            row[j] = sub.min(prev[j] + 1).min(row[j - 1] + 1);
        }
        prev = row;
    }
    100.0 * (1.0 - prev[b.len()] as f64 / longest as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accuracy_and_macro_f1_follow_their_definitions() {
        let mut c = Confusion::new();
        for _ in 0..8 {
            c.add(1, 1);
        }
        c.add(1, 2);
        c.add(2, 2);
        assert!((c.accuracy() - 0.9).abs() < 1e-12);
        // Class 1: F1 = 16/17; class 2: 2/3.
        assert!((c.macro_f1() - (16.0 / 17.0 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
    }

    #[test]
    fn edit_score_counts_segments_not_frames() {
        assert_eq!(edit_score(&[1, 1, 1, 2, 2, 3], &[1, 2, 2, 2, 3, 3]), 100.0);
        // Two spurious segments (4, then 1 again) against five: 1 − 2/5.
        assert!((edit_score(&[1, 1, 2, 2, 3], &[1, 4, 1, 2, 3]) - 100.0 * (1.0 - 2.0 / 5.0)).abs() < 1e-9);
        assert_eq!(edit_score(&[], &[]), 100.0);
        assert_eq!(edit_score(&[1], &[2]), 0.0);
    }
}
