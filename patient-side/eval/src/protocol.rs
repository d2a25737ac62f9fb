//! The two evaluation protocols, named in every table.
//!
//! - **Paper** (`--protocol paper`): the paper drops packets of the recorded kinematic stream
//!   itself (DESK: 30 Hz), one packet per recorded frame at the data set's frame rate. A burst
//!   of 8 packets is then 267 ms, as in the paper. This is the protocol under which our numbers
//!   sit beside the paper's.
//! - **Live** (`--protocol live`): what `master-console stream` sends, the trial sampled at the
//!   console rate (500 Hz) with the one interpolation of `teleop_data::interpolation` (cubic by
//!   default; linear only as an option, since its piecewise-constant velocity flatters
//!   constant-velocity and Kalman prediction). The same burst of 8 packets is 16 ms.
//!
//! A recorded console session (a trial with its own send times) is the console's stream
//! already: it streams at its own times under both protocols ([`ConsoleTiming::Recorded`],
//! `eval --timing recorded`, the default), or re-timed evenly over the same span
//! ([`ConsoleTiming::Even`], `--timing even`), which separates what the arrival pattern does
//! from what the motion does.

use serde::Serialize;
use teleop_data::interpolation::Interpolation;

/// Which stream the network impairs (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    Paper,
    Live,
}

impl Protocol {
    pub const ALL: [Protocol; 2] = [Protocol::Paper, Protocol::Live];

    /// The name in `--protocol`, CSV columns and reports.
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Paper => "paper",
            Protocol::Live => "live",
        }
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// When a recorded console session's packets are sent (module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ConsoleTiming {
    /// At the times the session recorded (its own cadence and bunching).
    #[default]
    Recorded,
    /// Evenly over the recorded span, at the session's mean rate.
    Even,
}

/// How trials become packet streams: the protocol and, for the live one, its rate and
/// interpolation; a console session's timing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StreamSpec {
    pub protocol: Protocol,
    /// The console rate of the live protocol, Hz (the paper protocol uses each trial's frame
    /// rate).
    pub command_rate_hz: f64,
    /// Between frames, under the live protocol.
    pub interpolation: Interpolation,
    /// When a recorded console session's packets are sent (either protocol).
    pub console_timing: ConsoleTiming,
}

impl StreamSpec {
    pub fn paper() -> Self {
        Self {
            protocol: Protocol::Paper,
            command_rate_hz: 0.0,
            interpolation: Interpolation::default(),
            console_timing: ConsoleTiming::default(),
        }
    }

    pub fn live(command_rate_hz: f64, interpolation: Interpolation) -> Self {
        Self { protocol: Protocol::Live, command_rate_hz, interpolation, console_timing: ConsoleTiming::default() }
    }

    /// The same spec with console sessions sent `timing`.
    pub fn with_console_timing(self, console_timing: ConsoleTiming) -> Self {
        Self { console_timing, ..self }
    }

    /// One line for reports, e.g. `live: 500 Hz, cubic interpolation`.
    pub fn describe(&self) -> String {
        let timing = match self.console_timing {
            ConsoleTiming::Recorded => "",
            ConsoleTiming::Even => "; console sessions re-timed evenly at their mean rate",
        };
        match self.protocol {
            Protocol::Paper => format!("paper: one packet per recorded frame, at the data set's frame rate{timing}"),
            Protocol::Live => {
                format!(
                    "live: {} Hz, {} interpolation between frames{timing}",
                    self.command_rate_hz, self.interpolation
                )
            }
        }
    }
}
