//! The cascade: the student answers; when its calibrated confidence is below a threshold the
//! LLM is asked within a deadline, and past the deadline, or on any failure, the student's
//! answer stands.

use super::{Answer, Classifier, ClassifyError, Input, Probs, Staged};
use crate::llm::{ask_label, classify_request, LlmClient, Pending};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How often the cascade asked the LLM and how often the answer came in time.
#[derive(Debug, Default)]
pub struct CascadeStats {
    pub decisions: AtomicUsize,
    /// Sent to the LLM (whether or not its answer came in time: decisions whose
    /// `classified_by` is `llm` are the ones it did).
    pub asked: AtomicUsize,
}

impl CascadeStats {
    /// (decisions, asked).
    pub fn get(&self) -> (usize, usize) {
        (self.decisions.load(Ordering::Relaxed), self.asked.load(Ordering::Relaxed))
    }
}

/// Default deadline of the LLM fallback.
pub const DEFAULT_DEADLINE: Duration = Duration::from_millis(800);

/// Student first, LLM when the student is unsure.
pub struct Cascade {
    pub student: Box<dyn Classifier>,
    /// `None`: no LLM configured, the student always answers.
    pub llm: Option<Arc<LlmClient>>,
    /// Ask the LLM when the student's top probability is below this (1.0 = always).
    pub threshold: f32,
    pub deadline: Duration,
    /// Counts, shared with whoever wants to report them.
    pub stats: Arc<CascadeStats>,
}

impl Cascade {
    pub fn new(student: Box<dyn Classifier>, llm: Option<Arc<LlmClient>>, threshold: f32) -> Cascade {
        Cascade { student, llm, threshold, deadline: DEFAULT_DEADLINE, stats: Arc::default() }
    }

    /// True when the student's answer `p` would go to the LLM.
    pub fn wants_llm(&self, p: &Probs) -> bool {
        self.llm.is_some() && (self.threshold >= 1.0 || p.top().1 < self.threshold)
    }
}

impl Classifier for Cascade {
    fn name(&self) -> &str {
        "cascade"
    }

    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        Ok(self.classify_staged(input)?.wait().probs)
    }

    fn classify_staged(&self, input: &Input<'_>) -> Result<Staged, ClassifyError> {
        let probs = self.student.classify(input)?;
        let student = Answer { probs, by: self.student.name().to_string() };
        self.stats.decisions.fetch_add(1, Ordering::Relaxed);
        let Some(client) = self.llm.clone().filter(|_| self.wants_llm(&probs)) else {
            return Ok(Staged::Ready(student));
        };
        self.stats.asked.fetch_add(1, Ordering::Relaxed);
        let request = classify_request(input);
        let deadline = self.deadline;
        Ok(Staged::Deferred(Pending::spawn(deadline, student, move || {
            let label = ask_label(&client, &request, deadline).ok()?;
            Some(Answer { probs: label.probs, by: "llm".into() })
        })))
    }
}
