//! One decision through the stages, offline: detect → classify → policy. `session` makes the
//! same decision in real time; `eval` and the CLI call this.

use crate::classify::{Answer, Classifier, ClassifyError, Input, Intent, Probs, Staged, Turn};
use crate::data::Case;
use crate::detect::{DetectConfig, Detection, Detector};
use crate::features::text::{counted_words, robot_words};
use crate::features::timing::{SpeechClock, DEFAULT_WORDS_PER_S};
use crate::llm::Pending;
use crate::policy::{Policy, PolicyConfig, Strategy};
use serde::Serialize;

/// One interruption to decide.
#[derive(Debug, Clone)]
pub struct Query {
    pub context: String,
    pub history: Vec<Turn>,
    pub robot_text: String,
    pub elapsed_s: f64,
    /// Words already spoken; estimated from the speaking rate when `None`.
    pub said_words: Option<usize>,
    /// Planned speech left; estimated when `None`.
    pub remaining_s: Option<f64>,
    pub user_text: String,
    /// The acoustic summary of the user's speech, when the host has audio.
    pub acoustic: Option<crate::features::summary::AcousticSummary>,
}

impl Query {
    pub fn new(robot_text: impl Into<String>, elapsed_s: f64, user_text: impl Into<String>) -> Query {
        Query {
            context: String::new(),
            history: Vec::new(),
            robot_text: robot_text.into(),
            elapsed_s,
            said_words: None,
            remaining_s: None,
            user_text: user_text.into(),
            acoustic: None,
        }
    }

    /// What a classifier sees of this query, with the robot's `words`, `said` of them spoken
    /// and `remaining_s` of planned speech left.
    pub fn input<'a>(&'a self, words: &'a [&'a str], said: usize, remaining_s: f64) -> Input<'a> {
        let said = said.min(words.len());
        Input {
            context: &self.context,
            history: &self.history,
            said: &words[..said],
            unsaid: &words[said..],
            user_text: &self.user_text,
            elapsed_s: self.elapsed_s,
            remaining_s,
            acoustic: self.acoustic.as_ref(),
        }
    }

    pub fn from_case(case: &Case) -> Query {
        Query {
            context: case.context.clone(),
            history: case.history.clone(),
            robot_text: case.robot_text.clone(),
            elapsed_s: case.elapsed_s,
            said_words: case.said_words,
            remaining_s: case.remaining_s,
            user_text: case.user_text.clone(),
            acoustic: None,
        }
    }
}

/// Who made a decision: a detection rule, or the named classifier.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(into = "String")]
pub enum DecidedBy {
    Rule,
    Classifier(String),
}

impl From<DecidedBy> for String {
    fn from(d: DecidedBy) -> String {
        match d {
            DecidedBy::Rule => "rule".into(),
            DecidedBy::Classifier(n) => n,
        }
    }
}

/// The outcome for one interruption.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub detection: Detection,
    /// The classifier's (or the wakeword rule's) intent; `None` when a timing rule decided
    /// without the classifier.
    pub probs: Option<Probs>,
    pub strategy: Strategy,
    pub decided_by: DecidedBy,
    /// Who gave `probs` (`rule`, `student`, `llm`, ...), also where a timing rule decided the
    /// strategy and the classifier ran only to report an intent.
    pub classified_by: Option<String>,
    pub said_words: usize,
    pub remaining_s: f64,
    /// Words of the user's speech that count for the backchannel rule.
    pub user_words: usize,
}

impl Decision {
    pub fn intent(&self) -> Option<Intent> {
        self.probs.map(|p| p.top().0)
    }

    /// The intent, or agreement when a timing rule decided without the classifier (the robot
    /// keeps talking, as after agreement): for display.
    pub fn intent_or_default(&self) -> Intent {
        self.intent().unwrap_or(Intent::Agreement)
    }
}

/// Makes decisions: detector, classifier and policy with their configuration.
pub struct Decider {
    pub detector: Detector,
    pub policy: Policy,
    pub classifier: Box<dyn Classifier>,
    /// Speaking rate used when a query has no `said_words` / `remaining_s`.
    pub words_per_s: f64,
}

impl Decider {
    pub fn new(classifier: Box<dyn Classifier>) -> Decider {
        Decider::with_config(classifier, DetectConfig::default(), PolicyConfig::default())
    }

    pub fn with_config(classifier: Box<dyn Classifier>, detect: DetectConfig, policy: PolicyConfig) -> Decider {
        Decider {
            detector: Detector::new(detect),
            policy: Policy::new(policy),
            classifier,
            words_per_s: DEFAULT_WORDS_PER_S,
        }
    }

    /// The decision for `q`. Timing rules skip the classifier; see [`Decider::classify`] to get
    /// an intent regardless. A cascade's LLM fallback is waited for (at most its deadline).
    pub fn decide(&self, q: &Query) -> Result<Decision, ClassifyError> {
        Ok(self.decide_inner(q, false)?.wait(self))
    }

    /// Like [`Decider::decide`], but runs the classifier also where a timing rule decided, so
    /// that every decision carries an intent (for `classify --json` and `eval`).
    pub fn decide_with_intent(&self, q: &Query) -> Result<Decision, ClassifyError> {
        Ok(self.decide_inner(q, true)?.wait(self))
    }

    /// The decision now, or the student's decision with the LLM's answer on its way (a cascade
    /// unsure of itself); never blocks. Finish a deferred one with [`Decider::complete`].
    pub fn decide_staged(&self, q: &Query) -> Result<StagedDecision, ClassifyError> {
        self.decide_inner(q, false)
    }

    /// The decision `partial` remade with a (late) classifier answer.
    pub fn complete(&self, partial: &Decision, answer: Answer, elapsed_s: f64) -> Decision {
        let strategy = self.policy.choose(answer.probs.top().0, partial.user_words, elapsed_s);
        Decision {
            probs: Some(answer.probs),
            strategy,
            classified_by: Some(answer.by.clone()),
            decided_by: DecidedBy::Classifier(answer.by),
            ..partial.clone()
        }
    }

    fn decide_inner(&self, q: &Query, always_classify: bool) -> Result<StagedDecision, ClassifyError> {
        let words = robot_words(&q.robot_text);
        let clock = SpeechClock::Rate(self.words_per_s);
        let said = q.said_words.unwrap_or_else(|| clock.said_words(q.elapsed_s, words.len())).min(words.len());
        let remaining = q.remaining_s.unwrap_or_else(|| clock.remaining_s(q.elapsed_s, said, words.len()));
        let user_words = counted_words(&q.user_text);
        let detection = self.detector.detect(&q.user_text, q.elapsed_s, remaining);
        let classify = || self.classifier.classify_staged(&q.input(&words, said, remaining));
        let decision = |probs: Option<Probs>, by: Option<String>, strategy, decided_by| Decision {
            detection: detection.clone(),
            probs,
            strategy,
            decided_by,
            classified_by: by,
            said_words: said,
            remaining_s: remaining,
            user_words,
        };
        Ok(match Policy::for_detection(&detection) {
            Some(strategy) => {
                let (probs, by) = match detection {
                    Detection::Wakeword { .. } => (Some(Probs::certain(Intent::Disruptive)), Some("rule".to_string())),
                    _ if always_classify => {
                        let a = classify()?.wait();
                        (Some(a.probs), Some(a.by))
                    }
                    _ => (None, None),
                };
                StagedDecision::Ready(decision(probs, by, strategy, DecidedBy::Rule))
            }
            None => match classify()? {
                Staged::Ready(a) => {
                    let strategy = self.policy.choose(a.probs.top().0, user_words, q.elapsed_s);
                    StagedDecision::Ready(decision(
                        Some(a.probs),
                        Some(a.by.clone()),
                        strategy,
                        DecidedBy::Classifier(a.by),
                    ))
                }
                Staged::Deferred(pending) => {
                    let a = pending.fallback().clone();
                    let strategy = self.policy.choose(a.probs.top().0, user_words, q.elapsed_s);
                    let partial = decision(Some(a.probs), Some(a.by.clone()), strategy, DecidedBy::Classifier(a.by));
                    StagedDecision::Deferred { partial, pending, elapsed_s: q.elapsed_s }
                }
            },
        })
    }
}

/// A decision now, or the fallback decision with a better answer on its way.
#[derive(Debug)]
pub enum StagedDecision {
    Ready(Decision),
    Deferred {
        /// The decision that stands if the answer does not come in time.
        partial: Decision,
        pending: Pending<Answer>,
        elapsed_s: f64,
    },
}

impl StagedDecision {
    /// The decision, waiting at most for the deadline of a deferred answer.
    pub fn wait(self, decider: &Decider) -> Decision {
        match self {
            StagedDecision::Ready(d) => d,
            StagedDecision::Deferred { partial, pending, elapsed_s } => {
                let (answer, _) = pending.wait();
                decider.complete(&partial, answer, elapsed_s)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::RulesClassifier;

    #[test]
    fn rules_then_policy() {
        let d = Decider::new(Box::new(RulesClassifier));
        let text =
            "Next, I suggest the parachute. It can serve as a shelter and a signal, and it is light to carry around.";
        let dec =
            d.decide(&Query { said_words: Some(5), remaining_s: Some(5.0), ..Query::new(text, 1.7, "yeah") }).unwrap();
        assert_eq!(dec.strategy, Strategy::Continue);
        assert_eq!(dec.decided_by, DecidedBy::Classifier("rules".into()));
        let dec = d.decide(&Query::new(text, 1.7, "Luna stop")).unwrap();
        assert_eq!(dec.strategy, Strategy::YieldImmediately);
        assert_eq!(dec.decided_by, DecidedBy::Rule);
        assert_eq!(dec.intent(), Some(Intent::Disruptive));
        let dec = d.decide(&Query::new(text, 6.5, "no")).unwrap();
        assert_eq!(dec.strategy, Strategy::FinishUp, "21 words at 3/s: 0.5 s left");
        assert_eq!(dec.intent(), None);
        assert!(d.decide_with_intent(&Query::new(text, 6.5, "no")).unwrap().intent().is_some());
    }
}

/// The acoustic input of one interruption, from the microphone audio around it.
#[derive(Debug, Clone, PartialEq)]
pub struct AudioInput {
    /// Onset and end of the user's speech found by the VAD (seconds into the clip).
    pub onset_s: f64,
    pub end_s: f64,
    pub summary: crate::features::summary::AcousticSummary,
}

/// Runs detect (VAD) and features (frames, summary) on 16 kHz audio: the first stretch of
/// speech the VAD finds, from its onset to its end (or the end of the clip), summarised.
/// `None` when the VAD finds no speech.
pub fn audio_input(
    samples_16k: &[f32],
    vad: &crate::detect::vad::VadConfig,
    robot_level_db: Option<f32>,
) -> Option<AudioInput> {
    use crate::detect::vad::{Vad, VadEvent};
    use crate::features::acoustic::{frame_start_s, FrameExtractor};
    let mut fx = FrameExtractor::new();
    let mut frames = Vec::with_capacity(samples_16k.len() / crate::features::acoustic::HOP + 1);
    fx.push(samples_16k, &mut frames);
    let mut v = Vad::new(vad.clone());
    let (mut start, mut end) = (None, None);
    for f in &frames {
        match v.push(f).1 {
            Some(VadEvent::SpeechStart { frame, .. }) if start.is_none() => start = Some(frame),
            Some(VadEvent::SpeechEnd { frame, .. }) if start.is_some() && end.is_none() => end = Some(frame),
            _ => {}
        }
    }
    let start = start?;
    let end = end.unwrap_or(frames.len()).max(start + 1).min(frames.len());
    let summary = crate::features::summary::summarize(&frames[start..end], robot_level_db)?;
    Some(AudioInput { onset_s: v.onset_time(start), end_s: frame_start_s(end), summary })
}
