//! The live recognizer against the console's labels: `summarize`'s `recognition` section.
//!
//! The patient records each recognition on `/patient/recognized_mp`; the console records its
//! source's ground-truth MP on `/console/motion_primitive` whenever it changes. Both log times
//! are wall-clock (Unix) nanoseconds on one host, so each recognition is scored against the
//! label the console was sending at the same moment. The arm lags the console by the network
//! delay and the PD loop's tracking, and the window is centred about half a second back, so
//! transitions cost a few frames: the report gives accuracy over every recognition and over
//! those made in Teleoperation (an arm in recovery or E-Stop is not following the labels),
//! and before the first E-Stop (after a reset the arm no longer lies on the labels' path).

use serde::Serialize;
use teleop_protocol::wire::ARM_COUNT;
use teleop_record::records::{self, MotionPrimitiveRecord, RecognizedMpRecord};
use teleop_record::RecordingContents;

/// Accuracy of one set of recognitions.
#[derive(Debug, Default, Serialize)]
pub struct Scored {
    /// Arm-recognitions scored (2 per recognition).
    pub scored: u64,
    pub correct: u64,
    pub accuracy: Option<f64>,
    /// Per arm (PSM1, PSM2).
    pub accuracy_per_arm: [Option<f64>; ARM_COUNT],
}

/// The `recognition` section of the session summary.
#[derive(Debug, Serialize)]
pub struct LiveAccuracy {
    pub recognitions: u64,
    pub all: Scored,
    pub teleoperation: Scored,
    /// Before the first E-Stop: after a reset the arm is re-anchored where it stopped, so
    /// its pose in the task frame no longer lies on the path the console's labels describe
    /// (the surgeon's hand moved on during the outage).
    pub before_first_estop: Scored,
    /// Recognitions before the console's first label (not scored).
    pub before_first_label: u64,
    pub unreadable_records: u64,
}

#[derive(Default)]
struct Tally {
    correct: [u64; ARM_COUNT],
    scored: [u64; ARM_COUNT],
}

impl Tally {
    fn add(&mut self, a: usize, right: bool) {
        self.scored[a] += 1;
        self.correct[a] += u64::from(right);
    }

    fn scored(&self) -> Scored {
        let (c, s): (u64, u64) = (self.correct.iter().sum(), self.scored.iter().sum());
        let ratio = |c: u64, s: u64| (s > 0).then(|| c as f64 / s as f64);
        Scored {
            scored: s,
            correct: c,
            accuracy: ratio(c, s),
            accuracy_per_arm: std::array::from_fn(|a| ratio(self.correct[a], self.scored[a])),
        }
    }
}

/// Scores the patient's recognitions against the console's labels; `None` when the patient
/// recorded none (recognizer off, or a recording from before it).
pub fn live_accuracy(patient: &RecordingContents, console: &RecordingContents) -> Option<LiveAccuracy> {
    let mut unreadable = 0u64;
    let mut labels: Vec<(u64, MotionPrimitiveRecord)> =
        console.records(&records::MOTION_PRIMITIVE).filter_map(|r| r.map_err(|_| unreadable += 1).ok()).collect();
    labels.sort_by_key(|(t, _)| *t);
    let mut modes: Vec<(u64, String)> = patient
        .records(&records::PATIENT_MODE_EVENT)
        .filter_map(|r| r.map_err(|_| unreadable += 1).ok())
        .map(|(t, e)| (t, e.to))
        .collect();
    modes.sort_by_key(|(t, _)| *t);
    let recognized: Vec<(u64, RecognizedMpRecord)> =
        patient.records(&records::RECOGNIZED_MP).filter_map(|r| r.map_err(|_| unreadable += 1).ok()).collect();
    if recognized.is_empty() {
        return None;
    }
    let at = |t: u64| labels.partition_point(|(lt, _)| *lt <= t).checked_sub(1).map(|i| &labels[i].1);
    let teleoperating = |t: u64| {
        let i = modes.partition_point(|(mt, _)| *mt <= t);
        i == 0 || modes[i - 1].1 == teleop_protocol::wire::Mode::Teleoperation.name()
    };
    let first_estop = modes.iter().find(|(_, m)| m == teleop_protocol::wire::Mode::EStop.name()).map(|(t, _)| *t);
    let (mut all, mut teleop, mut clean, mut before) = (Tally::default(), Tally::default(), Tally::default(), 0u64);
    for (t, r) in &recognized {
        let Some(label) = at(*t) else {
            before += 1;
            continue;
        };
        for a in 0..ARM_COUNT {
            let (Some(got), Some(Some(want))) = (r.arms.get(a), label.arms.get(a)) else { continue };
            let right = &got.mp == want;
            all.add(a, right);
            if teleoperating(*t) {
                teleop.add(a, right);
            }
            if first_estop.is_none_or(|e| *t < e) {
                clean.add(a, right);
            }
        }
    }
    Some(LiveAccuracy {
        recognitions: recognized.len() as u64,
        all: all.scored(),
        teleoperation: teleop.scored(),
        before_first_estop: clean.scored(),
        before_first_label: before,
        unreadable_records: unreadable,
    })
}
