//! Scoring a classifier on labelled cases: accuracy, macro-F1, per-class scores, confusion,
//! successful handling of the chosen strategies against the paper's baselines, stop detection,
//! and per-case latency (DESIGN §4).

pub mod bench;
pub mod vad;

use crate::classify::{ClassifyError, Intent};
use crate::data::Case;
use crate::pipeline::{Decider, Decision, Query};
use crate::policy::{acceptable, Baseline};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

/// Why a case set cannot be scored.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("case {id:?} has no label; eval needs labelled cases")]
    Unlabelled { id: String },
    #[error("no cases to score")]
    Empty,
    #[error("case {id:?}: {source}")]
    Classify { id: String, source: ClassifyError },
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ClassScores {
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub support: usize,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Confusion {
    pub labels: Vec<&'static str>,
    /// Rows are true labels, columns predictions, in `labels` order.
    pub matrix: Vec<Vec<usize>>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PrecisionRecall {
    pub precision: f64,
    pub recall: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SettingScores {
    pub n: usize,
    pub accuracy: f64,
    pub macro_f1: f64,
}

/// The `eval --json` report.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    pub classifier: String,
    pub n: usize,
    pub accuracy: f64,
    pub macro_f1: f64,
    pub per_class: BTreeMap<&'static str, ClassScores>,
    pub confusion: Confusion,
    /// System -> fraction of cases handled successfully (`model`, `ignore`, `always_yield`).
    pub policy_success: BTreeMap<&'static str, f64>,
    pub stop_detection: PrecisionRecall,
    pub latency_ms: Percentiles,
    /// Scores per `setting` field of the cases (absent when no case has one).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub per_setting: BTreeMap<String, SettingScores>,
    /// Who gave the intent of each case (`rule`, `student`, `llm`, ...) -> number of cases; for
    /// a cascade, `llm` / `n` is the fallback rate.
    pub classified_by: BTreeMap<String, usize>,
    /// One row per case, in input order (not in the JSON report; `eval --predictions` writes
    /// them as JSON Lines).
    #[serde(skip)]
    pub predictions: Vec<CasePrediction>,
}

/// What the classifier made of one case: for error analysis.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CasePrediction {
    pub id: String,
    pub label: &'static str,
    pub predicted: &'static str,
    /// The classifier's probabilities in `Intent::ALL` order.
    pub probs: [f32; 4],
    pub strategy: &'static str,
    /// Who gave the intent (`rule`, `student`, `llm`, ...).
    pub classified_by: String,
}

/// Scores of predicted against true intents.
#[derive(Debug, Clone, Default)]
pub struct Tally {
    pub confusion: [[usize; 4]; 4],
}

impl Tally {
    pub fn add(&mut self, truth: Intent, predicted: Intent) {
        self.confusion[truth.index()][predicted.index()] += 1;
    }

    pub fn n(&self) -> usize {
        self.confusion.iter().flatten().sum()
    }

    pub fn accuracy(&self) -> f64 {
        let right: usize = (0..4).map(|i| self.confusion[i][i]).sum();
        ratio(right, self.n())
    }

    pub fn class(&self, i: usize) -> ClassScores {
        let tp = self.confusion[i][i];
        let support: usize = self.confusion[i].iter().sum();
        let predicted: usize = (0..4).map(|r| self.confusion[r][i]).sum();
        let precision = ratio(tp, predicted);
        let recall = ratio(tp, support);
        let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
        ClassScores { precision, recall, f1, support }
    }

    /// Mean F1 over the classes that occur (as truth or prediction).
    pub fn macro_f1(&self) -> f64 {
        let present: Vec<ClassScores> = (0..4)
            .map(|i| (i, self.class(i)))
            .filter(|(i, c)| c.support > 0 || (0..4).any(|r| self.confusion[r][*i] > 0))
            .map(|(_, c)| c)
            .collect();
        if present.is_empty() {
            return 0.0;
        }
        present.iter().map(|c| c.f1).sum::<f64>() / present.len() as f64
    }

    /// Stop detection: positive = clarification or disruptive.
    pub fn stop_detection(&self) -> PrecisionRecall {
        let (mut tp, mut fp, mut fne) = (0, 0, 0);
        for t in Intent::ALL {
            for p in Intent::ALL {
                let n = self.confusion[t.index()][p.index()];
                match (t.stops_plan(), p.stops_plan()) {
                    (true, true) => tp += n,
                    (false, true) => fp += n,
                    (true, false) => fne += n,
                    _ => {}
                }
            }
        }
        PrecisionRecall { precision: ratio(tp, tp + fp), recall: ratio(tp, tp + fne) }
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// Percentile by nearest rank of an unsorted sample.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

/// Successful handling counts of one case set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Handling {
    pub n: usize,
    pub model: usize,
    pub ignore: usize,
    pub always_yield: usize,
}

impl Handling {
    /// Adds one case: its true intent and the model's decision.
    pub fn add(&mut self, truth: Intent, decision: &Decision, finish_up_s: f64) {
        let in_finish_up = decision.remaining_s < finish_up_s;
        self.n += 1;
        self.model += acceptable(truth, decision.strategy) as usize;
        self.ignore += acceptable(truth, Baseline::Ignore.strategy(in_finish_up)) as usize;
        self.always_yield += acceptable(truth, Baseline::AlwaysYield.strategy(in_finish_up)) as usize;
    }

    pub fn fractions(&self) -> BTreeMap<&'static str, f64> {
        BTreeMap::from([
            ("model", ratio(self.model, self.n)),
            ("ignore", ratio(self.ignore, self.n)),
            ("always_yield", ratio(self.always_yield, self.n)),
        ])
    }
}

/// Runs `decider` on every case and scores it.
pub fn evaluate(decider: &Decider, cases: &[Case]) -> Result<Report, EvalError> {
    evaluate_with_audio(decider, cases, None)
}

/// Like [`evaluate`], giving the classifier the acoustic summary of each case found in `audio`
/// (by case id).
pub fn evaluate_with_audio(
    decider: &Decider,
    cases: &[Case],
    audio: Option<&std::collections::HashMap<String, crate::features::summary::AcousticSummary>>,
) -> Result<Report, EvalError> {
    if cases.is_empty() {
        return Err(EvalError::Empty);
    }
    let mut tally = Tally::default();
    let mut handling = Handling::default();
    let mut latencies = Vec::with_capacity(cases.len());
    let mut settings: BTreeMap<String, Tally> = BTreeMap::new();
    let finish_up_s = decider.detector.config().finish_up_s;
    let mut classified_by: BTreeMap<String, usize> = BTreeMap::new();
    let mut predictions = Vec::with_capacity(cases.len());
    for case in cases {
        let truth = case.label.ok_or_else(|| EvalError::Unlabelled { id: case.id.clone() })?;
        let mut q = Query::from_case(case);
        q.acoustic = audio.and_then(|m| m.get(&case.id)).cloned();
        let started = Instant::now();
        let decision =
            decider.decide_with_intent(&q).map_err(|source| EvalError::Classify { id: case.id.clone(), source })?;
        latencies.push(started.elapsed().as_secs_f64() * 1e3);
        let predicted = decision.intent().expect("decide_with_intent always gives an intent");
        let by = decision.classified_by.clone().unwrap_or_else(|| "rule".into());
        predictions.push(CasePrediction {
            id: case.id.clone(),
            label: truth.as_str(),
            predicted: predicted.as_str(),
            probs: decision.probs.map(|p| p.0).unwrap_or_default(),
            strategy: decision.strategy.as_str(),
            classified_by: by.clone(),
        });
        *classified_by.entry(by).or_default() += 1;
        tally.add(truth, predicted);
        handling.add(truth, &decision, finish_up_s);
        if let Some(setting) = case.extra.get("setting").and_then(|v| v.as_str()) {
            settings.entry(setting.to_string()).or_default().add(truth, predicted);
        }
    }
    Ok(Report {
        classifier: decider.classifier.name().to_string(),
        n: tally.n(),
        accuracy: tally.accuracy(),
        macro_f1: tally.macro_f1(),
        per_class: Intent::ALL.iter().map(|i| (i.as_str(), tally.class(i.index()))).collect(),
        confusion: Confusion {
            labels: Intent::ALL.iter().map(|i| i.as_str()).collect(),
            matrix: tally.confusion.iter().map(|r| r.to_vec()).collect(),
        },
        policy_success: handling.fractions(),
        stop_detection: tally.stop_detection(),
        latency_ms: Percentiles { p50: percentile(&latencies, 50.0), p99: percentile(&latencies, 99.0) },
        per_setting: settings
            .into_iter()
            .map(|(k, t)| (k, SettingScores { n: t.n(), accuracy: t.accuracy(), macro_f1: t.macro_f1() }))
            .collect(),
        classified_by,
        predictions,
    })
}

/// Replaces each case's `user_text` by a seeded noisy transcript at word error rate `wer` (see
/// [`crate::features::text::asr_noise`]); the noise of a case depends only on the seed and its id.
pub fn add_asr_noise(cases: &mut [Case], wer: f64, seed: u64) {
    use rand::SeedableRng;
    for c in cases {
        let mut h: u64 = 0xcbf29ce484222325 ^ seed;
        for b in c.id.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(h);
        c.user_text = crate::features::text::asr_noise(&c.user_text, wer, &mut rng);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tally_scores() {
        let mut t = Tally::default();
        for _ in 0..3 {
            t.add(Intent::Agreement, Intent::Agreement);
        }
        t.add(Intent::Agreement, Intent::Disruptive);
        t.add(Intent::Disruptive, Intent::Disruptive);
        assert_eq!(t.n(), 5);
        assert!((t.accuracy() - 0.8).abs() < 1e-12);
        let a = t.class(0);
        assert_eq!((a.precision, a.recall, a.support), (1.0, 0.75, 4));
        let d = t.class(3);
        assert_eq!((d.precision, d.recall), (0.5, 1.0));
        let f1a = 2.0 * 0.75 / 1.75;
        let f1d = 2.0 * 0.5 / 1.5;
        assert!((t.macro_f1() - (f1a + f1d) / 2.0).abs() < 1e-12);
        let s = t.stop_detection();
        assert_eq!((s.precision, s.recall), (0.5, 1.0));
    }

    #[test]
    fn percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&[3.0], 99.0), 3.0);
        assert_eq!(percentile(&[], 50.0), 0.0);
    }
}
