//! Which object the instruction shows in a multi-stage task (stacking: A, then B).
//!
//! In the paper the next object comes from outside the policy (a user, a detector, a planner):
//! the policy is told what to handle, it does not decide. [`StageSource::Rule`], the default,
//! stands for that source: once A lies released and at rest at its goal, the instruction shows
//! B. A learned stage head ([`StageSource::Head`]) is an option for policies that have one;
//! with the crop as instruction it can read the stage off its own input ("crop of A ⇒ stage
//! 0"), so it is compared against the rule, never assumed.

use serde::Serialize;

/// Where the evaluator takes the current stage from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum StageSource {
    /// The outside source's rule: A released and at rest at its goal ⇒ B, never back.
    #[default]
    Rule,
    /// The policy's stage head (VIRT with `stages > 0`), read after every policy call.
    Head,
}

impl StageSource {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            StageSource::Rule => "rule",
            StageSource::Head => "head",
        }
    }
}

/// The stage of one episode and how often it changed.
#[derive(Debug, Clone)]
pub(super) struct StageTracker {
    source: StageSource,
    stages: usize,
    stage: usize,
    switches: usize,
}

impl StageTracker {
    /// Stage 0 of a task with `stages` objects (1 unless stacking).
    pub fn new(source: StageSource, stages: usize) -> Self {
        Self { source, stages: stages.max(1), stage: 0, switches: 0 }
    }

    /// The object to show now (an index into the task's objects).
    pub fn stage(&self) -> usize {
        self.stage
    }

    /// Times the stage changed.
    pub fn switches(&self) -> usize {
        self.switches
    }

    /// Before a policy call: with the rule, A's being placed (`first_placed`) moves to B.
    pub fn before_call(&mut self, first_placed: bool) {
        if self.source == StageSource::Rule && self.stage == 0 && self.stages > 1 && first_placed {
            self.set(1);
        }
    }

    /// After a policy call: with the head, its prediction (clamped to the task's stages)
    /// becomes the stage.
    pub fn after_call(&mut self, predicted: Option<usize>) {
        if let (StageSource::Head, Some(s)) = (self.source, predicted) {
            self.set(s.min(self.stages - 1));
        }
    }

    fn set(&mut self, stage: usize) {
        if stage != self.stage {
            self.stage = stage;
            self.switches += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn with_the_rule_a_head_that_always_says_stage_0_still_gets_b_once_a_is_placed() {
        let mut t = StageTracker::new(StageSource::Rule, 2);
        for placed in [false, false, true, true, false] {
            t.before_call(placed);
            t.after_call(Some(0));
        }
        assert_eq!(
            (t.stage(), t.switches()),
            (1, 1),
            "B from the call after A was placed, for good"
        );
    }

    #[test]
    fn with_the_head_the_prediction_rules_and_is_clamped() {
        let mut t = StageTracker::new(StageSource::Head, 2);
        t.before_call(true);
        assert_eq!(t.stage(), 0, "the rule is not used");
        t.after_call(Some(2));
        assert_eq!(t.stage(), 1);
        t.after_call(Some(0));
        t.after_call(None);
        assert_eq!((t.stage(), t.switches()), (0, 2));
    }

    #[test]
    fn one_object_tasks_stay_at_stage_0() {
        for source in [StageSource::Rule, StageSource::Head] {
            let mut t = StageTracker::new(source, 1);
            t.before_call(true);
            t.after_call(Some(1));
            assert_eq!((t.stage(), t.switches()), (0, 0));
        }
    }
}
