//! # patient-robot
//!
//! The simulated patient-side robot, sans-IO (every function takes `now` or a step):
//!
//! - [`psm`]: dVRK PSM kinematics (modified DH, geometric Jacobian IK, joint limits);
//! - [`arm`]: the simulated arm (1 kHz joint PD and joint dynamics) and the Cartesian
//!   safety envelope that clamps every reference before it reaches the arm.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod arm;
pub mod psm;
