//! Session metrics: how far the executed tool path was from the surgeon's intended one.
//!
//! The intended path is reconstructed from every command the console *sent* (lost ones
//! included): after an anchor `(base_seq, p0)` recorded by the patient, the intended position
//! at sequence number `s` is `p0 + Σ_{base_seq < i ≤ s} Δp_i`. Each patient state sample
//! (mode, `head_seq`, measured and reference positions) is compared with the intended
//! position at its `head_seq`. Only samples in Teleoperation and Short-Term Recovery count:
//! in Long-Term Recovery and E-Stop the arm is deliberately not following the surgeon.

use std::collections::BTreeMap;

use nalgebra::Vector3;
use serde::Serialize;
use teleop_protocol::wire::{Mode, ARM_COUNT};

/// Cumulative commanded displacement by sequence number.
#[derive(Clone, Debug, Default)]
pub struct IntendedPath {
    first_seq: u64,
    /// `cumulative[i]` = Σ Δp for seq in `first_seq ..= first_seq + i`.
    cumulative: Vec<[Vector3<f64>; ARM_COUNT]>,
}

impl IntendedPath {
    /// Builds the path from `(seq, per-arm Δp)` of every sent command (any order, gaps and
    /// duplicates tolerated: a missing seq contributes no motion, a duplicate counts once).
    pub fn from_commands(commands: impl IntoIterator<Item = (u64, [Vector3<f64>; ARM_COUNT])>) -> Self {
        let by_seq: BTreeMap<u64, [Vector3<f64>; ARM_COUNT]> = commands.into_iter().collect();
        let Some((&first, _)) = by_seq.iter().next() else { return Self::default() };
        let last = by_seq.keys().next_back().copied().unwrap_or(first);
        let mut cumulative = Vec::with_capacity((last - first + 1) as usize);
        let mut acc = [Vector3::zeros(); ARM_COUNT];
        for s in first..=last {
            if let Some(dp) = by_seq.get(&s) {
                for a in 0..ARM_COUNT {
                    acc[a] += dp[a];
                }
            }
            cumulative.push(acc);
        }
        Self { first_seq: first, cumulative }
    }

    fn cum(&self, seq: u64) -> Option<[Vector3<f64>; ARM_COUNT]> {
        if self.cumulative.is_empty() {
            return None;
        }
        if seq < self.first_seq {
            return Some([Vector3::zeros(); ARM_COUNT]);
        }
        let i = ((seq - self.first_seq) as usize).min(self.cumulative.len() - 1);
        Some(self.cumulative[i])
    }

    /// Σ Δp over `base_seq < s ≤ seq`.
    pub fn displacement(&self, base_seq: u64, seq: u64) -> Option<[Vector3<f64>; ARM_COUNT]> {
        let (a, b) = (self.cum(base_seq)?, self.cum(seq)?);
        Some(std::array::from_fn(|i| b[i] - a[i]))
    }

    pub fn len(&self) -> usize {
        self.cumulative.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cumulative.is_empty()
    }
}

/// Where the patient's reference stood relative to the intended path.
#[derive(Clone, Copy, Debug)]
pub struct Anchor {
    pub base_seq: u64,
    pub position_m: [Vector3<f64>; ARM_COUNT],
}

/// One patient state sample.
#[derive(Clone, Copy, Debug)]
pub struct StateSample {
    pub time_ns: u64,
    pub mode: Mode,
    pub head_seq: u64,
    pub measured_m: [Vector3<f64>; ARM_COUNT],
    pub reference_m: [Vector3<f64>; ARM_COUNT],
}

/// RMSE of the executed (measured) and reference paths against the intended path, mm.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PathErrorReport {
    /// Measured tool position vs intended, both arms, Teleoperation + Short-Term Recovery.
    pub position_rmse_mm: Option<f64>,
    /// The reference handed to the arm vs intended (excludes the arm's tracking lag).
    pub reference_rmse_mm: Option<f64>,
    pub max_error_mm: Option<f64>,
    /// Per mode (teleoperation, short_term_recovery), measured vs intended.
    pub position_rmse_mm_by_mode: BTreeMap<String, f64>,
    pub samples: usize,
}

/// Where the surgeon meant each tool to be at command `seq`: the latest anchor at or before
/// `seq` (`anchors` sorted by `base_seq`) plus the intended displacement since it, m.
pub fn intended_at(path: &IntendedPath, anchors: &[Anchor], seq: u64) -> Option<[Vector3<f64>; ARM_COUNT]> {
    let anchor = anchors.iter().rev().find(|a| a.base_seq <= seq)?;
    let disp = path.displacement(anchor.base_seq, seq)?;
    Some(std::array::from_fn(|a| anchor.position_m[a] + disp[a]))
}

/// Compares `samples` with the intended path under the most recent anchor of each sample.
pub fn path_error(path: &IntendedPath, anchors: &[Anchor], samples: &[StateSample]) -> PathErrorReport {
    let mut sq_meas = 0.0;
    let mut sq_ref = 0.0;
    let mut max_err: f64 = 0.0;
    let mut n = 0usize;
    let mut by_mode: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    let mut anchors: Vec<Anchor> = anchors.to_vec();
    anchors.sort_by_key(|a| a.base_seq);
    for s in samples {
        if !matches!(s.mode, Mode::Teleoperation | Mode::ShortTermRecovery) {
            continue;
        }
        let Some(intended) = intended_at(path, &anchors, s.head_seq) else { continue };
        for a in 0..ARM_COUNT {
            let intended = intended[a];
            let e = (s.measured_m[a] - intended).norm();
            let er = (s.reference_m[a] - intended).norm();
            sq_meas += e * e;
            sq_ref += er * er;
            max_err = max_err.max(e);
            n += 1;
            let m = by_mode.entry(s.mode.name().to_string()).or_default();
            m.0 += e * e;
            m.1 += 1;
        }
    }
    if n == 0 {
        return PathErrorReport::default();
    }
    PathErrorReport {
        position_rmse_mm: Some((sq_meas / n as f64).sqrt() * 1e3),
        reference_rmse_mm: Some((sq_ref / n as f64).sqrt() * 1e3),
        max_error_mm: Some(max_err * 1e3),
        position_rmse_mm_by_mode: by_mode.into_iter().map(|(k, (s, c))| (k, (s / c as f64).sqrt() * 1e3)).collect(),
        samples: n / ARM_COUNT,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dp(x: f64) -> [Vector3<f64>; ARM_COUNT] {
        [Vector3::new(x, 0.0, 0.0), Vector3::zeros()]
    }

    #[test]
    fn displacement_sums_only_after_the_base() {
        let p = IntendedPath::from_commands((10..20).map(|s| (s, dp(0.001))));
        let d = p.displacement(12, 15).unwrap();
        assert!((d[0].x - 0.003).abs() < 1e-12);
        assert!(p.displacement(9, 19).unwrap()[0].x - 0.010 < 1e-12);
    }

    #[test]
    fn perfect_tracking_is_zero_and_offsets_show() {
        let p = IntendedPath::from_commands((0..100).map(|s| (s, dp(0.001))));
        let anchors = [Anchor { base_seq: 0, position_m: [Vector3::zeros(); ARM_COUNT] }];
        let mk = |head: u64, off: f64, mode: Mode| StateSample {
            time_ns: 0,
            mode,
            head_seq: head,
            measured_m: [Vector3::new(head as f64 * 0.001 + off, 0.0, 0.0), Vector3::zeros()],
            reference_m: [Vector3::new(head as f64 * 0.001, 0.0, 0.0), Vector3::zeros()],
        };
        let perfect: Vec<StateSample> = (1..50).map(|h| mk(h, 0.0, Mode::Teleoperation)).collect();
        let r = path_error(&p, &anchors, &perfect);
        assert!(r.position_rmse_mm.unwrap() < 1e-9);
        // 2 mm off on arm 0, exact on arm 1: RMSE over both arms = 2/√2 mm.
        let off: Vec<StateSample> = (1..50).map(|h| mk(h, 0.002, Mode::ShortTermRecovery)).collect();
        let r = path_error(&p, &anchors, &off);
        assert!((r.position_rmse_mm.unwrap() - 2.0 / 2f64.sqrt()).abs() < 1e-9);
        assert!(r.reference_rmse_mm.unwrap() < 1e-9);
        // E-Stop samples do not count.
        let estop: Vec<StateSample> = (1..50).map(|h| mk(h, 0.5, Mode::EStop)).collect();
        assert!(path_error(&p, &anchors, &estop).position_rmse_mm.is_none());
    }
}
