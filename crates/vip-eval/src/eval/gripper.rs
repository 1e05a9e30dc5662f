//! From a predicted end-effector action to one the robot can execute: how the gripper
//! opening becomes a command ([`GripperMode`], [`GripperLatch`]) and the workspace limits
//! ([`safe_end_effector`]).

use vip_sim::scene::TABLE_TOP_Z;

/// How predicted gripper openings become commands (end-effector policies).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum GripperMode {
    /// [`GripperLatch`]: close when the prediction falls clearly below the fingers' measured
    /// opening, open when it rises clearly above; closed is a firm 0, open follows the
    /// prediction.
    #[default]
    Latch,
    /// Open fully above [`GRIPPER_THRESHOLD`], close below it.
    Binary,
    /// The predicted opening as is.
    Continuous,
}

impl GripperMode {
    /// The opening to command for a `predicted` one, the fingers being `measured` apart (m);
    /// `latch` is the episode's [`GripperLatch`].
    pub fn command(self, latch: &mut GripperLatch, predicted: f64, measured: f64) -> f64 {
        match self {
            GripperMode::Latch => latch.command(predicted, measured),
            GripperMode::Binary => {
                if predicted > GRIPPER_THRESHOLD {
                    0.08
                } else {
                    0.0
                }
            }
            GripperMode::Continuous => predicted,
        }
    }
}

/// A prediction this far (m) below / above the measured finger opening is an intent to close /
/// open. Larger than the policies' gripper error on held-out demonstrations (about 4 mm),
/// smaller than the first steps of the expert's closing and opening ramps.
pub const GRIPPER_INTENT_MARGIN: f64 = 0.008;

/// [`GripperMode::Binary`]: predicted gripper openings above this (m) open the gripper fully,
/// below it close it.
pub const GRIPPER_THRESHOLD: f64 = 0.025;

/// Open/closed state of [`GripperMode::Latch`].
///
/// A demonstration closes the gripper with a ramp, so its first commanded steps are only a
/// little below the current opening. A fixed threshold (binary mode) turns those steps back
/// into "open", the fingers do not move, the policy sees the same state and predicts the
/// same start of the ramp: it waits at the cube forever. Comparing the prediction with the
/// measured opening reads the ramp's direction instead, and latching keeps the grasp firm.
#[derive(Debug, Clone, Copy, Default)]
pub struct GripperLatch {
    closed: bool,
}

impl GripperLatch {
    /// The command for a predicted opening given the measured one (both m).
    pub fn command(&mut self, predicted: f64, measured: f64) -> f64 {
        if predicted < measured - GRIPPER_INTENT_MARGIN {
            self.closed = true;
        } else if predicted > measured + GRIPPER_INTENT_MARGIN {
            self.closed = false;
        }
        if self.closed {
            0.0
        } else {
            predicted.max(measured)
        }
    }
}

/// Lowest tool-centre-point height a policy may command: the fingertips reach the table
/// top slightly below it (a workspace limit real deployments have too).
pub const MIN_TCP_Z: f64 = TABLE_TOP_Z + 0.012;

/// Makes a predicted end-effector action executable: unit quaternion, TCP above
/// [`MIN_TCP_Z`], gripper opening within [0, 0.08] m.
pub fn safe_end_effector(values: &mut [f64]) {
    values[2] = values[2].max(MIN_TCP_Z);
    let n = values[3..7].iter().map(|v| v * v).sum::<f64>().sqrt();
    if n > 1e-6 {
        for v in &mut values[3..7] {
            *v /= n;
        }
    }
    values[7] = values[7].clamp(0.0, 0.08);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_latch_follows_the_ramps_and_ignores_small_errors() {
        let mut g = GripperLatch::default();
        // Approach: predictions a few mm around the measured opening keep it open and follow.
        for (pred, meas) in [(0.066, 0.068), (0.072, 0.068), (0.063, 0.068)] {
            assert_eq!(g.command(pred, meas), pred.max(meas));
        }
        // The expert's closing ramp starts ~6 mm/step down from 7 cm: the ensemble's average of
        // it is well below the opening, where the binary threshold would still say "open".
        let first = 0.055;
        assert!(first > GRIPPER_THRESHOLD);
        assert_eq!(g.command(first, 0.07), 0.0);
        // Closed on the cube (4.5 cm) with predictions near 0, or even near the cube: stays shut.
        assert_eq!(g.command(0.002, 0.045), 0.0);
        assert_eq!(g.command(0.05, 0.045), 0.0);
        // The release ramp rises above the fingers: open, following the prediction.
        assert_eq!(g.command(0.058, 0.045), 0.058);
        assert_eq!(g.command(0.07, 0.05), 0.07);
    }

    #[test]
    fn the_modes_are_named_as_on_the_command_line() {
        use clap::ValueEnum;
        let names: Vec<String> = GripperMode::value_variants()
            .iter()
            .map(|m| m.to_possible_value().unwrap().get_name().to_string())
            .collect();
        assert_eq!(names, ["latch", "binary", "continuous"]);
        let mut latch = GripperLatch::default();
        assert_eq!(GripperMode::Binary.command(&mut latch, 0.03, 0.0), 0.08);
        assert_eq!(GripperMode::Binary.command(&mut latch, 0.02, 0.0), 0.0);
        assert_eq!(GripperMode::Continuous.command(&mut latch, 0.031, 0.0), 0.031);
    }
}
