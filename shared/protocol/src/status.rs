//! Live status for dashboards: JSON on `teleop/<session>/patient/status` and
//! `teleop/<session>/console/status` ([`crate::keys`]), a few times a second, best effort.
//! Nothing in the control path reads them; a lost one changes nothing but a display.

use serde::{Deserialize, Serialize};

/// The patient's status, [`PATIENT_STATUS_PERIOD_MS`] apart.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PatientStatus {
    /// The controller's mode name (`teleoperation`, ...).
    pub mode: String,
    /// `T_switch(k)` as the switching timer sees it now, ms; `None` before the network
    /// monitor has an inter-arrival sample.
    pub t_switch_ms: Option<f64>,
    /// Time since the newest surgeon command arrived, ms; `None` before the first one.
    pub since_last_packet_ms: Option<f64>,
    /// Per arm: the distance from the commanded tool tip (the patient's reference, what it
    /// tells the PD loop) to the measured one, mm.
    pub tracking_error_mm: Vec<f64>,
    /// Per arm: the commanded tool-tip position (the reference), in the arm's base frame, m
    /// (the live view's commanded path).
    #[serde(default)]
    pub reference_m: Vec<[f64; 3]>,
}

/// How often the patient publishes its [`PatientStatus`] (every fifth 100 Hz feedback).
pub const PATIENT_STATUS_PERIOD_MS: u64 = 50;

/// The console's status, [`CONSOLE_STATUS_PERIOD_MS`] apart.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ConsoleStatus {
    /// Commands sent so far.
    pub sent: u64,
    /// The newest round trip, ms: a command sent → the first feedback whose `head_seq`
    /// echoes it, both on the console's own clock (no clock offsets involved). It includes
    /// the relay's delay both ways and up to one feedback period (10 ms at 100 Hz). Only
    /// measured while the patient is in Teleoperation (in recovery, `head_seq` counts
    /// predicted commands).
    pub rtt_ms: Option<f64>,
    /// Median and 99th percentile of the round trips over the last
    /// [`CONSOLE_STATUS_PERIOD_MS`], ms.
    pub rtt_p50_ms: Option<f64>,
    pub rtt_p99_ms: Option<f64>,
    /// Round trips measured since the console started.
    pub rtt_samples: u64,
}

/// How often the console publishes its [`ConsoleStatus`].
pub const CONSOLE_STATUS_PERIOD_MS: u64 = 500;
