//! The learned models online: sans-IO windows sampled at the model's frame rate. The
//! recognizer ([`OnlineRecognizer`]) reads the measured tool poses (task frame) and gives the
//! MP per arm of its last frame; the predictor ([`OnlinePredictor`]) reads the executed
//! reference with the MP labels and gives the next second of poses.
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
use std::sync::Arc;

use candle_core::{Device, Tensor};
use serde::Serialize;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

use crate::predictor::{Predictor, WindowInput};
use crate::recognizer::{Recognized, Recognizer};
use crate::windows::{window_features, FEATURES};
use crate::{LearnedError, Result};
use teleop_protocol::task::MotionPrimitive;

/// What a window counted of the frames pushed into it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct WindowCounters {
    /// Frames pushed.
    pub frames: u64,
    /// Frames refused because a pose was not finite (each empties the window).
    pub non_finite_frames: u64,
    /// Frames pushed while the window was filling (no output).
    pub warming_frames: u64,
}

/// The newest `len` frames of both arms' poses, each with a payload `T`; a pose that is not
/// finite empties it (a window with a hole is not the window a model was trained on).
#[derive(Clone)]
struct PoseWindow<T> {
    len: usize,
    frames: VecDeque<([ArmPose; ARM_COUNT], T)>,
    counters: WindowCounters,
}

impl<T: Copy> PoseWindow<T> {
    fn new(len: usize) -> Self {
        Self { len, frames: VecDeque::with_capacity(len + 1), counters: WindowCounters::default() }
    }

    /// Adds a frame; whether the window is now full.
    fn push(&mut self, poses: [ArmPose; ARM_COUNT], payload: T) -> bool {
        self.counters.frames += 1;
        if !poses.iter().all(ArmPose::is_finite) {
            self.counters.non_finite_frames += 1;
            self.frames.clear();
            return false;
        }
        self.frames.push_back((poses, payload));
        while self.frames.len() > self.len {
            self.frames.pop_front();
        }
        let full = self.frames.len() == self.len;
        if !full {
            self.counters.warming_frames += 1;
        }
        full
    }

    fn poses(&self) -> Vec<[ArmPose; ARM_COUNT]> {
        self.frames.iter().map(|(p, _)| *p).collect()
    }

    fn payloads(&self) -> Vec<T> {
        self.frames.iter().map(|(_, t)| *t).collect()
    }
}

/// What the online recognizer counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct OnlineCounters {
    #[serde(flatten)]
    pub window: WindowCounters,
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

/// The recognizer over a sliding window of measured poses. A clone shares the model and
/// copies the window and counters (the harness starts each session from a fresh one).
#[derive(Clone)]
pub struct OnlineRecognizer {
    model: Arc<Recognizer>,
    frame_rate_hz: f64,
    window: PoseWindow<()>,
    input: Vec<f32>,
    pub counters: OnlineCounters,
}

impl OnlineRecognizer {
    /// The online form of `model`; its header must say its frame rate.
    pub fn new(model: impl Into<Arc<Recognizer>>) -> Result<Self> {
        let model: Arc<Recognizer> = model.into();
        let frame_rate_hz = model
            .frame_rate_hz
            .filter(|r| r.is_finite() && *r > 0.0)
            .ok_or_else(|| LearnedError::Data("the recognizer's header has no valid frame_rate_hz".into()))?;
        let w = model.cfg.window;
        Ok(Self {
            frame_rate_hz,
            window: PoseWindow::new(w),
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
        self.window.frames.clear();
        self.counters.resets += 1;
    }

    /// Adds the frame at `time_ns` (both arms' tool poses in the task frame) and, once the
    /// window is full, recognizes it.
    pub fn push(&mut self, time_ns: u64, poses: [ArmPose; ARM_COUNT]) -> Result<Option<OnlineOutput>> {
        let full = self.window.push(poses, ());
        self.counters.window = self.window.counters;
        if !full {
            return Ok(None);
        }
        let w = self.model.cfg.window;
        self.fill_input();
        let x = Tensor::from_slice(&self.input, (1, w, FEATURES), &Device::Cpu)?;
        let recognized = self.model.recognize(&x)?;
        let arms = recognized.first().copied().ok_or_else(|| LearnedError::Data("empty recognition".into()))?;
        self.counters.recognitions += 1;
        Ok(Some(OnlineOutput { time_ns, arms }))
    }

    /// The window's standardised K11 features into `self.input`.
    fn fill_input(&mut self) {
        let frames = self.window.poses();
        let norm = &self.model.norm;
        for (k, frame) in window_features(&frames, self.frame_rate_hz, norm).iter().enumerate() {
            let out = &mut self.input[k * FEATURES..(k + 1) * FEATURES];
            self.counters.clamped_values += norm.apply(frame, out) as u64;
        }
    }
}

/// What the online predictor counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct OnlinePredictorCounters {
    #[serde(flatten)]
    pub window: WindowCounters,
    /// Horizons computed.
    pub horizons: u64,
    /// Resets (each empties the window).
    pub resets: u64,
}

/// The predictor over a sliding window of executed poses and their MP labels: what the live
/// node's predictor thread and the harness's horizon feed both run.
///
/// The caller pushes one frame per [`OnlinePredictor::frame_period_ns`]: both arms' poses in
/// the task frame, as executed (real and predicted commands alike, so that in a gap the
/// window fills with the predictor's own output and the forecast rolls out on it), and each
/// arm's MP. Once the window is full each push returns the model's `horizon` poses after the
/// newest frame. The labels reach the model only when it was trained with them.
pub struct OnlinePredictor {
    model: Arc<Predictor>,
    window: PoseWindow<[MotionPrimitive; ARM_COUNT]>,
    pub counters: OnlinePredictorCounters,
}

impl OnlinePredictor {
    pub fn new(model: Arc<Predictor>) -> Self {
        Self { window: PoseWindow::new(model.cfg.window), model, counters: Default::default() }
    }

    /// The period at which [`OnlinePredictor::push`] is to be called, nanoseconds.
    pub fn frame_period_ns(&self) -> u64 {
        (1e9 / self.model.frame_rate_hz).round() as u64
    }

    pub fn model(&self) -> &Predictor {
        &self.model
    }

    /// Empties the window: nothing is predicted until it is full again.
    pub fn reset(&mut self) {
        self.window.frames.clear();
        self.counters.resets += 1;
    }

    /// Adds a frame and, once the window is full, predicts the poses after it.
    pub fn push(
        &mut self,
        poses: [ArmPose; ARM_COUNT],
        mp: [MotionPrimitive; ARM_COUNT],
    ) -> Result<Option<Vec<[ArmPose; ARM_COUNT]>>> {
        let full = self.window.push(poses, mp);
        self.counters.window = self.window.counters;
        if !full {
            return Ok(None);
        }
        let (poses, labels) = (self.window.poses(), self.window.payloads());
        let input = WindowInput { poses: &poses, mp: self.model.cfg.use_mp.then_some(labels.as_slice()) };
        let future = self.model.predict(&input)?;
        self.counters.horizons += 1;
        Ok(Some(future))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predictor::PredictorConfig;
    use crate::windows::Normalizer;

    fn tiny_predictor(use_mp: bool) -> OnlinePredictor {
        let cfg =
            PredictorConfig { window: 4, horizon: 3, d_model: 8, heads: 2, layers: 1, ffn: 8, dropout: 0.0, use_mp };
        let norm = Normalizer { mean: [0.0; FEATURES], std: [1.0; FEATURES] };
        let target_std = vec![0.01; cfg.outputs()];
        OnlinePredictor::new(Arc::new(Predictor::new(cfg, norm, target_std, 30.0, 3).unwrap()))
    }

    fn pose(x_m: f64) -> [ArmPose; ARM_COUNT] {
        let mut p = ArmPose::identity();
        p.position_m.x = x_m;
        [p; ARM_COUNT]
    }

    #[test]
    fn a_horizon_comes_once_the_window_is_full_and_a_bad_pose_or_reset_empties_it() {
        let mut p = tiny_predictor(true);
        assert_eq!(p.frame_period_ns(), 33_333_333);
        let idle = [MotionPrimitive::Idle; ARM_COUNT];
        for k in 0..3 {
            assert!(p.push(pose(k as f64 * 1e-3), idle).unwrap().is_none(), "frame {k} warms the window");
        }
        let h = p.push(pose(3e-3), idle).unwrap().expect("the fourth frame fills the window");
        assert_eq!(h.len(), 3);
        assert!(h.iter().flatten().all(ArmPose::is_finite));

        let mut nan = pose(0.0);
        nan[1].position_m.y = f64::NAN;
        assert!(p.push(nan, idle).unwrap().is_none());
        assert_eq!(p.counters.window.non_finite_frames, 1);
        for k in 0..3 {
            assert!(p.push(pose(k as f64 * 1e-3), idle).unwrap().is_none(), "the window refills after a NaN");
        }
        assert!(p.push(pose(3e-3), idle).unwrap().is_some());
        p.reset();
        assert!(p.push(pose(4e-3), idle).unwrap().is_none(), "a reset empties the window");
        assert_eq!((p.counters.horizons, p.counters.resets), (2, 1));
    }

    #[test]
    fn the_mp_labels_reach_only_a_model_trained_with_them() {
        let run = |use_mp: bool, mp: MotionPrimitive| {
            let mut p = tiny_predictor(use_mp);
            (0..4).filter_map(|k| p.push(pose(k as f64 * 1e-3), [mp; ARM_COUNT]).unwrap()).last().unwrap()
        };
        let grasp = MotionPrimitive::from_label("Grasp(Grasper, Peg)").unwrap();
        assert_ne!(run(true, MotionPrimitive::Idle), run(true, grasp), "labels change the forecast");
        assert_eq!(run(false, MotionPrimitive::Idle), run(false, grasp), "an unlabelled model ignores them");
    }
}
