//! Intent classification: what the interrupter meant. A [`Classifier`] maps one interruption
//! ([`Input`]) to the four probabilities ([`Probs`]).

mod cascade;
mod rules;
pub mod student;

pub use cascade::{Cascade, CascadeStats, DEFAULT_DEADLINE as CASCADE_DEADLINE};
pub use rules::RulesClassifier;
pub use student::StudentClassifier;

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The paper's four interruption intents.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Intent {
    #[serde(rename = "cooperative-agreement")]
    Agreement,
    #[serde(rename = "cooperative-assistance")]
    Assistance,
    #[serde(rename = "cooperative-clarification")]
    Clarification,
    #[serde(rename = "disruptive")]
    Disruptive,
}

impl Intent {
    /// All intents, in the fixed order of probability vectors and confusion matrices.
    pub const ALL: [Intent; 4] = [Intent::Agreement, Intent::Assistance, Intent::Clarification, Intent::Disruptive];

    /// The label as written in case files and JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Intent::Agreement => "cooperative-agreement",
            Intent::Assistance => "cooperative-assistance",
            Intent::Clarification => "cooperative-clarification",
            Intent::Disruptive => "disruptive",
        }
    }

    /// Position in [`Intent::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// True for the intents after which the robot should stop its planned speech
    /// (clarification or disruptive): the positive class of stop detection.
    pub fn stops_plan(self) -> bool {
        matches!(self, Intent::Clarification | Intent::Disruptive)
    }
}

impl fmt::Display for Intent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A label that is not one of the four intents.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown intent label {0:?} (expected cooperative-agreement, cooperative-assistance, cooperative-clarification or disruptive)")]
pub struct UnknownIntent(pub String);

impl FromStr for Intent {
    type Err = UnknownIntent;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Intent::ALL.into_iter().find(|i| i.as_str() == s.trim()).ok_or_else(|| UnknownIntent(s.to_string()))
    }
}

/// Probabilities of the four intents, in [`Intent::ALL`] order; they sum to 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Probs(pub [f32; 4]);

impl Probs {
    /// Softmax of unnormalised scores.
    pub fn from_logits(logits: [f32; 4]) -> Probs {
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let exps = logits.map(|l| (l - max).exp());
        let sum: f32 = exps.iter().sum();
        Probs(exps.map(|e| e / sum))
    }

    /// All mass on one intent.
    pub fn certain(intent: Intent) -> Probs {
        let mut p = [0.0; 4];
        p[intent.index()] = 1.0;
        Probs(p)
    }

    /// Probability of one intent.
    pub fn get(&self, intent: Intent) -> f32 {
        self.0[intent.index()]
    }

    /// The most probable intent (the first on ties) and its probability.
    pub fn top(&self) -> (Intent, f32) {
        let mut best = 0;
        for i in 1..4 {
            if self.0[i] > self.0[best] {
                best = i;
            }
        }
        (Intent::ALL[best], self.0[best])
    }

    /// Label -> probability, for JSON output.
    pub fn to_map(&self) -> serde_json::Map<String, serde_json::Value> {
        Intent::ALL.iter().map(|i| (i.as_str().to_string(), serde_json::json!(round6(self.get(*i) as f64)))).collect()
    }
}

fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

/// A turn of the earlier conversation.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Turn {
    pub role: Role,
    pub text: String,
}

/// Who spoke a turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Robot,
    User,
}

/// What a classifier sees of one interruption.
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    /// Short description of the task or setting ("" when unknown).
    pub context: &'a str,
    /// Earlier turns, oldest first.
    pub history: &'a [Turn],
    /// Words of the robot's utterance already spoken.
    pub said: &'a [&'a str],
    /// Words it had yet to say.
    pub unsaid: &'a [&'a str],
    /// What the user said (ASR transcript).
    pub user_text: &'a str,
    /// Seconds into the robot's turn when the user started speaking.
    pub elapsed_s: f64,
    /// Planned robot speech left, seconds.
    pub remaining_s: f64,
    /// The acoustic summary of the user's overlapping speech, when there is audio.
    pub acoustic: Option<&'a crate::features::summary::AcousticSummary>,
}

/// Why a classifier could not answer.
#[derive(Debug, thiserror::Error)]
pub enum ClassifyError {
    #[error("classifier {name} failed: {reason}")]
    Failed { name: String, reason: String },
}

/// Maps one interruption to intent probabilities.
pub trait Classifier: Send + Sync {
    /// Short name, as in `decided_by` (`rules`, `student`, `llm`, ...).
    fn name(&self) -> &str;
    /// The four probabilities for this interruption.
    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError>;

    /// The answer now, or (for a cascade unsure of itself) an answer on its way with a
    /// deadline and the answer that stands if it does not come. Callers that must not block
    /// (the real-time session) use this; the default answers at once.
    fn classify_staged(&self, input: &Input<'_>) -> Result<Staged, ClassifyError> {
        Ok(Staged::Ready(Answer { probs: self.classify(input)?, by: self.name().to_string() }))
    }
}

/// Probabilities and who gave them (`decided_by`).
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub probs: Probs,
    pub by: String,
}

/// An answer now, or one on its way.
#[derive(Debug)]
pub enum Staged {
    Ready(Answer),
    /// The fallback inside is the answer if the slow path misses its deadline or fails.
    Deferred(crate::llm::Pending<Answer>),
}

impl Staged {
    /// The answer, waiting (at most until the deadline) if it is on its way.
    pub fn wait(self) -> Answer {
        match self {
            Staged::Ready(a) => a,
            Staged::Deferred(p) => p.wait().0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_round_trip() {
        for i in Intent::ALL {
            assert_eq!(i.as_str().parse::<Intent>().unwrap(), i);
            assert_eq!(serde_json::to_string(&i).unwrap(), format!("\"{}\"", i.as_str()));
        }
        assert!("agreement".parse::<Intent>().is_err());
    }

    #[test]
    fn softmax_sums_to_one_and_orders() {
        let p = Probs::from_logits([1.0, 0.0, 3.0, -2.0]);
        assert!((p.0.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(p.top().0, Intent::Clarification);
        assert!(p.get(Intent::Clarification) > 0.8);
    }
}
