//! The recognizer online: a sans-IO window over the measured tool poses (task frame), sampled
//! at the model's frame rate, and the MP per arm of its last frame.
//!
//! The caller (the live node's recognizer thread, or the harness) owns time: it calls
//! [`OnlineRecognizer::push`] with `now` and both arms' poses once per frame period. The
//! window is the model's training input exactly: K11 features of consecutive frames
//! (`teleop_data::dataset::k11_features`; central differences inside the window, a backward
//! one at its newest frame, as at a trial's last frame), standardised by the model's own
//! normaliser, each quaternion on the training data's side (`q` and `−q`).
//!
//! **Trust.** Nothing is recognized until the window is full: after the start, after
//! [`OnlineRecognizer::reset`] (the surgeon's reset), and after a pose that is not finite,
//! which empties it (a window with a hole is not the window the model was trained on). A
//! feature that lies more than `Normalizer::CLAMP` deviations out is clamped and counted, so
//! neither NaN nor an out-of-range value reaches the model.

use std::collections::VecDeque;

use candle_core::{Device, Tensor};
use serde::Serialize;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

use crate::recognizer::{Recognized, Recognizer};
use crate::windows::{window_features, FEATURES};
use crate::{LearnedError, Result};

/// What the online recognizer counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct OnlineCounters {
    /// Frames pushed.
    pub frames: u64,
    /// Frames refused because a pose was not finite (each empties the window).
    pub non_finite_frames: u64,
    /// Frames pushed while the window was filling (no output).
    pub warming_frames: u64,
    /// Feature values clamped to the normaliser's range.
    pub clamped_values: u64,
    /// Windows recognized.
    pub recognitions: u64,
    /// Resets (each empties the window).
    pub resets: u64,
}

/// One recognition: the MP per arm of the window ending at `time_ns`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OnlineOutput {
    pub time_ns: u64,
    pub arms: [Recognized; ARM_COUNT],
}

/// The recognizer over a sliding window of measured poses.
pub struct OnlineRecognizer {
    model: Recognizer,
    frame_rate_hz: f64,
    window: VecDeque<[ArmPose; ARM_COUNT]>,
    input: Vec<f32>,
    pub counters: OnlineCounters,
}

impl OnlineRecognizer {
    /// The online form of `model`; its header must say its frame rate.
    pub fn new(model: Recognizer) -> Result<Self> {
        let frame_rate_hz = model
            .frame_rate_hz
            .filter(|r| r.is_finite() && *r > 0.0)
            .ok_or_else(|| LearnedError::Data("the recognizer's header has no valid frame_rate_hz".into()))?;
        let w = model.cfg.window;
        Ok(Self {
            frame_rate_hz,
            window: VecDeque::with_capacity(w + 1),
            input: vec![0.0; w * FEATURES],
            model,
            counters: OnlineCounters::default(),
        })
    }

    /// The period at which [`OnlineRecognizer::push`] is to be called, nanoseconds.
    pub fn frame_period_ns(&self) -> u64 {
        (1e9 / self.frame_rate_hz).round() as u64
    }

    /// Frames in a full window.
    pub fn window_frames(&self) -> usize {
        self.model.cfg.window
    }

    /// Empties the window: nothing is recognized until it is full again.
    pub fn reset(&mut self) {
        self.window.clear();
        self.counters.resets += 1;
    }

    /// Adds the frame at `time_ns` (both arms' tool poses in the task frame) and, once the
    /// window is full, recognizes it.
    pub fn push(&mut self, time_ns: u64, poses: [ArmPose; ARM_COUNT]) -> Result<Option<OnlineOutput>> {
        self.counters.frames += 1;
        if !poses.iter().all(ArmPose::is_finite) {
            self.counters.non_finite_frames += 1;
            self.window.clear();
            return Ok(None);
        }
        let w = self.model.cfg.window;
        self.window.push_back(poses);
        while self.window.len() > w {
            self.window.pop_front();
        }
        if self.window.len() < w {
            self.counters.warming_frames += 1;
            return Ok(None);
        }
        self.fill_input();
        let x = Tensor::from_slice(&self.input, (1, w, FEATURES), &Device::Cpu)?;
        let recognized = self.model.recognize(&x)?;
        let arms = recognized.first().copied().ok_or_else(|| LearnedError::Data("empty recognition".into()))?;
        self.counters.recognitions += 1;
        Ok(Some(OnlineOutput { time_ns, arms }))
    }

    /// The window's standardised K11 features into `self.input`.
    fn fill_input(&mut self) {
        let frames: Vec<[ArmPose; ARM_COUNT]> = self.window.iter().copied().collect();
        let norm = &self.model.norm;
        for (k, frame) in window_features(&frames, self.frame_rate_hz, norm).iter().enumerate() {
            let out = &mut self.input[k * FEATURES..(k + 1) * FEATURES];
            self.counters.clamped_values += norm.apply(frame, out) as u64;
        }
    }
}
