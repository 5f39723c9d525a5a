//! The handling policy of DESIGN §2: intent × user word count × elapsed time → strategy, and
//! the "successful handling" table that `eval` scores strategies with.

use crate::classify::Intent;
use crate::detect::Detection;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// How the robot handles an interruption.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Strategy {
    /// Less than 2 s of planned speech left: keep talking to the end.
    FinishUp,
    /// Too early in the turn (or no words): keep talking.
    Ignore,
    /// Backchannel: go on from the last punctuation mark.
    Continue,
    /// Short verbal acknowledgement and a nod, then go on.
    AckAndContinue,
    /// Answer the question, then the rest of the plan.
    ClarifyAndContinue,
    /// Say it wants to finish its thought, summarise what is left, then yield.
    AckAndWrapUp,
    /// Stop at once and give the floor; a new response follows.
    YieldImmediately,
}

impl Strategy {
    pub const ALL: [Strategy; 7] = [
        Strategy::FinishUp,
        Strategy::Ignore,
        Strategy::Continue,
        Strategy::AckAndContinue,
        Strategy::ClarifyAndContinue,
        Strategy::AckAndWrapUp,
        Strategy::YieldImmediately,
    ];

    /// The name as written in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Strategy::FinishUp => "finish-up",
            Strategy::Ignore => "ignore",
            Strategy::Continue => "continue",
            Strategy::AckAndContinue => "ack-and-continue",
            Strategy::ClarifyAndContinue => "clarify-and-continue",
            Strategy::AckAndWrapUp => "ack-and-wrap-up",
            Strategy::YieldImmediately => "yield-immediately",
        }
    }

    /// True when the robot gives up the rest of its planned turn.
    pub fn ends_turn(self) -> bool {
        matches!(self, Strategy::AckAndWrapUp | Strategy::YieldImmediately)
    }
}

impl fmt::Display for Strategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Strategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Strategy::ALL.into_iter().find(|x| x.as_str() == s).ok_or_else(|| format!("unknown strategy {s:?}"))
    }
}

/// Thresholds of the policy table, with the paper's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Agreement of at most this many words (fillers not counted) is a backchannel.
    pub backchannel_max_words: usize,
    /// Disruptive interruptions earlier than this (seconds into the turn) are met with
    /// ack-and-wrap-up; later ones with yield-immediately.
    pub wrap_up_before_s: f64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig { backchannel_max_words: 2, wrap_up_before_s: 5.0 }
    }
}

/// The policy table.
#[derive(Debug, Clone, Default)]
pub struct Policy {
    pub config: PolicyConfig,
}

impl Policy {
    pub fn new(config: PolicyConfig) -> Policy {
        Policy { config }
    }

    /// The strategy for a classified interruption of `user_words` counted words that started
    /// `elapsed_s` seconds into the robot's turn.
    pub fn choose(&self, intent: Intent, user_words: usize, elapsed_s: f64) -> Strategy {
        match intent {
            Intent::Agreement if user_words <= self.config.backchannel_max_words => Strategy::Continue,
            Intent::Agreement | Intent::Assistance => Strategy::AckAndContinue,
            Intent::Clarification => Strategy::ClarifyAndContinue,
            Intent::Disruptive if elapsed_s < self.config.wrap_up_before_s => Strategy::AckAndWrapUp,
            Intent::Disruptive => Strategy::YieldImmediately,
        }
    }

    /// The strategy a detection rule fixes without the classifier, if any.
    pub fn for_detection(detection: &Detection) -> Option<Strategy> {
        match detection {
            Detection::Wakeword { .. } => Some(Strategy::YieldImmediately),
            Detection::FinishUp => Some(Strategy::FinishUp),
            Detection::TooEarly | Detection::NoWords => Some(Strategy::Ignore),
            Detection::Classify => None,
        }
    }
}

/// Whether `strategy` handles an interruption of true intent `intent` successfully (DESIGN §2,
/// after the paper's discussion section). `finish-up` is acceptable for every intent.
pub fn acceptable(intent: Intent, strategy: Strategy) -> bool {
    use Strategy::*;
    if strategy == FinishUp {
        return true;
    }
    match intent {
        Intent::Agreement | Intent::Assistance => {
            matches!(strategy, Continue | AckAndContinue | Ignore)
        }
        Intent::Clarification | Intent::Disruptive => {
            matches!(strategy, ClarifyAndContinue | YieldImmediately | AckAndWrapUp)
        }
    }
}

/// The paper's baselines: keep talking through every overlap, or yield to every overlap. Both
/// keep the finish-up rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    Ignore,
    AlwaysYield,
}

impl Baseline {
    pub fn strategy(self, in_finish_up: bool) -> Strategy {
        match (in_finish_up, self) {
            (true, _) => Strategy::FinishUp,
            (false, Baseline::Ignore) => Strategy::Ignore,
            (false, Baseline::AlwaysYield) => Strategy::YieldImmediately,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Intent::*;
    use Strategy::*;

    #[test]
    fn every_row_of_the_table() {
        let p = Policy::default();
        assert_eq!(p.choose(Agreement, 1, 3.0), Continue);
        assert_eq!(p.choose(Agreement, 2, 3.0), Continue);
        assert_eq!(p.choose(Agreement, 3, 3.0), AckAndContinue);
        assert_eq!(p.choose(Assistance, 1, 3.0), AckAndContinue);
        assert_eq!(p.choose(Assistance, 8, 9.0), AckAndContinue);
        assert_eq!(p.choose(Clarification, 1, 0.5), ClarifyAndContinue);
        assert_eq!(p.choose(Clarification, 9, 30.0), ClarifyAndContinue);
        assert_eq!(p.choose(Disruptive, 1, 4.99), AckAndWrapUp);
        assert_eq!(p.choose(Disruptive, 1, 5.0), YieldImmediately);
        assert_eq!(p.choose(Disruptive, 12, 0.0), AckAndWrapUp);
    }

    #[test]
    fn thresholds_configurable() {
        let p = Policy::new(PolicyConfig { backchannel_max_words: 3, wrap_up_before_s: 2.0 });
        assert_eq!(p.choose(Agreement, 3, 3.0), Continue);
        assert_eq!(p.choose(Disruptive, 3, 3.0), YieldImmediately);
    }

    #[test]
    fn detection_rules() {
        assert_eq!(Policy::for_detection(&Detection::Wakeword { word: "stop".into() }), Some(YieldImmediately));
        assert_eq!(Policy::for_detection(&Detection::FinishUp), Some(FinishUp));
        assert_eq!(Policy::for_detection(&Detection::TooEarly), Some(Ignore));
        assert_eq!(Policy::for_detection(&Detection::NoWords), Some(Ignore));
        assert_eq!(Policy::for_detection(&Detection::Classify), None);
    }

    #[test]
    fn successful_handling_table() {
        for s in Strategy::ALL {
            assert_eq!(acceptable(Agreement, s), matches!(s, Continue | AckAndContinue | Ignore | FinishUp));
            assert_eq!(acceptable(Assistance, s), matches!(s, Continue | AckAndContinue | Ignore | FinishUp));
            assert_eq!(
                acceptable(Clarification, s),
                matches!(s, ClarifyAndContinue | YieldImmediately | AckAndWrapUp | FinishUp)
            );
            assert_eq!(
                acceptable(Disruptive, s),
                matches!(s, ClarifyAndContinue | YieldImmediately | AckAndWrapUp | FinishUp)
            );
        }
        for s in Strategy::ALL {
            assert_eq!(s.as_str().parse::<Strategy>().unwrap(), s);
        }
    }
}
