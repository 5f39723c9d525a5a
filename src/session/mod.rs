//! The real-time session: an event-driven state machine for one robot turn after another.
//!
//! Events come in ([`Event`]: robot turn started, TTS progress, user speech started/ended, ASR
//! partial and final transcripts, robot turn finished, clock ticks); steps come out ([`Step`]:
//! detections, decisions, and [`Action`]s for the host — pause speech, speak text, resume from
//! word N, yield, nod). Time comes only from the events, never from the wall clock, so every run
//! is replayable.
//!
//! How decisions are timed:
//! - A wakeword in an ASR partial pauses speech and yields at once; the final transcript then
//!   only produces the new response.
//! - When the user keeps talking over the robot for `hold_s` (default 0.6 s, longer than a
//!   backchannel) outside the finish-up window and after `min_elapsed_s`, the robot pauses to
//!   listen, as people do; the decision still waits for the final transcript.
//! - The policy decides on the final transcript. If no final comes within `asr_timeout_s` of the
//!   end of the user's speech, the overlap is treated as one without words.

mod audio;
mod script;

pub use audio::{AudioFront, SpeechChange};
pub use script::{simulate, simulate_with_llm, Script, ScriptError, ScriptTurn, ScriptUser, TimelineEntry};

use crate::classify::Answer;
use crate::classify::{Classifier, Intent, Turn};
use crate::detect::{DetectConfig, Detection};
use crate::features::text::robot_words;
use crate::features::timing::{SpeechClock, DEFAULT_WORDS_PER_S};
use crate::llm::{LlmClient, Pending};
use crate::pipeline::StagedDecision;
use crate::pipeline::{DecidedBy, Decider, Query};
use crate::policy::{PolicyConfig, Strategy};
use crate::respond::{Interrupted, LlmRequest, Responder, Utterance};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Settings of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SessionConfig {
    pub detect: DetectConfig,
    pub policy: PolicyConfig,
    /// Speaking rate of the robot's voice, words per second, when no word timings are given.
    pub words_per_s: f64,
    /// User speech over the robot for this long makes the robot pause and listen (seconds).
    pub hold_s: f64,
    /// No final transcript this long after the user stopped: treat as an overlap without words.
    pub asr_timeout_s: f64,
    /// Seed of the acknowledgement choices.
    pub seed: u64,
    /// Context line passed to LLM requests.
    pub context: String,
    /// With an LLM ([`Session::set_llm`]): how long to wait for its clarification, wrap-up or
    /// new-response text before saying the template instead (milliseconds).
    pub reply_deadline_ms: u64,
    /// The VAD of the microphone path (`audio` events).
    pub vad: crate::detect::vad::VadConfig,
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            detect: DetectConfig::default(),
            policy: PolicyConfig::default(),
            words_per_s: DEFAULT_WORDS_PER_S,
            hold_s: 0.6,
            asr_timeout_s: 2.0,
            seed: 0,
            context: String::new(),
            reply_deadline_ms: 1500,
            vad: crate::detect::vad::VadConfig::default(),
        }
    }
}

/// What the host tells the session. `t` is the host's clock in seconds; it must not go back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case", deny_unknown_fields)]
pub enum Event {
    /// The robot starts speaking `text`; `word_times` are the start times of its words in
    /// seconds from now (optional), `end_s` the end of the last word.
    RobotTurnStarted {
        t: f64,
        text: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        word_times: Option<Vec<f64>>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        end_s: Option<f64>,
    },
    /// The robot's voice is now at word `word` (0-based) of the current turn.
    TtsProgress {
        t: f64,
        word: usize,
    },
    UserSpeechStarted {
        t: f64,
    },
    UserSpeechEnded {
        t: f64,
    },
    AsrPartial {
        t: f64,
        text: String,
    },
    AsrFinal {
        t: f64,
        text: String,
    },
    /// The robot's voice played the end of the turn.
    RobotTurnFinished {
        t: f64,
    },
    /// Time passes; lets the session act on timeouts between other events.
    Tick {
        t: f64,
    },
    /// Microphone audio starting at `t`: mono samples in [-1, 1] at `rate` Hz, at most 10 s a
    /// chunk, chunks contiguous. The session's VAD then finds the user's speech (no need for
    /// `user_speech_started` / `_ended`) and the classifier gets its acoustic summary.
    Audio {
        t: f64,
        rate: u32,
        samples: Vec<f32>,
    },
}

impl Event {
    pub fn t(&self) -> f64 {
        match self {
            Event::RobotTurnStarted { t, .. }
            | Event::TtsProgress { t, .. }
            | Event::UserSpeechStarted { t }
            | Event::UserSpeechEnded { t }
            | Event::AsrPartial { t, .. }
            | Event::AsrFinal { t, .. }
            | Event::RobotTurnFinished { t }
            | Event::Tick { t }
            | Event::Audio { t, .. } => *t,
        }
    }
}

/// Why speech is said.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Purpose {
    Acknowledgement,
    Clarification,
    WrapUp,
    NewResponse,
}

/// What the host must do.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum Action {
    /// Stop the voice now (the turn may go on later).
    PauseSpeech,
    /// Nod (non-verbal acknowledgement).
    Nod,
    /// Say this text now.
    Speak {
        text: String,
        purpose: Purpose,
        words: usize,
        est_s: f64,
        /// True when an LLM wrote `text`; false for the template.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        from_llm: bool,
        /// For a template text: the request an LLM would get for a better one, where one helps.
        #[serde(skip_serializing_if = "Option::is_none")]
        llm_request: Option<LlmRequest>,
    },
    /// Go on with the planned utterance from word `word` (0-based) once anything said has
    /// ended; `text` is what follows from there.
    ResumeFrom { word: usize, text: String },
    /// Give up the rest of the planned turn; the floor is the user's.
    Yield,
}

impl Action {
    /// Short name, as in the JSON tag.
    pub fn name(&self) -> &'static str {
        match self {
            Action::PauseSpeech => "pause_speech",
            Action::Nod => "nod",
            Action::Speak { .. } => "speak",
            Action::ResumeFrom { .. } => "resume_from",
            Action::Yield => "yield",
        }
    }
}

/// A decision the session made.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DecisionRecord {
    pub intent: Option<Intent>,
    pub confidence: Option<f32>,
    pub strategy: Strategy,
    pub decided_by: DecidedBy,
    pub user_text: String,
    pub elapsed_s: f64,
    pub said_words: usize,
    pub remaining_s: f64,
    /// True when the decision came from an ASR partial (wakeword).
    pub on_partial: bool,
}

/// What the session noticed.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "detected", rename_all = "kebab-case")]
pub enum Detected {
    /// User speech started while the robot was speaking.
    Overlap { elapsed_s: f64, said_words: usize, remaining_s: f64 },
    /// User speech started while the robot was silent: an ordinary user turn.
    UserTurn,
    /// A wakeword in a partial transcript.
    Wakeword { word: String },
    /// The user kept talking over the robot for `hold_s`: pause and listen.
    Hold,
    /// No final transcript arrived in time.
    AsrTimeout,
    /// The classifier is unsure and asked the LLM; speech is paused until the answer (or the
    /// deadline, after which the classifier's own answer stands).
    AskedLlm { deadline_ms: u64 },
}

/// One entry of the session's output.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Step {
    Detected {
        t: f64,
        #[serde(flatten)]
        what: Detected,
    },
    Decided {
        t: f64,
        #[serde(flatten)]
        decision: DecisionRecord,
    },
    Action {
        t: f64,
        #[serde(flatten)]
        action: Action,
    },
}

/// Events the session refuses; the state is left as it was.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("event time {t} is not a finite number")]
    BadTime { t: f64 },
    #[error("event time {t} is before the previous event's time {last}")]
    TimeWentBack { t: f64, last: f64 },
    #[error("robot_turn_started: {0}")]
    BadTurn(String),
    #[error("tts_progress: word {word} is past the end of the turn ({words} words)")]
    BadProgress { word: usize, words: usize },
    #[error("audio: {0}")]
    BadAudio(String),
}

#[derive(Debug, Clone)]
struct RobotTurn {
    text: String,
    words: usize,
    clock: SpeechClock,
    start_t: f64,
    /// Where the voice is anchored: word `anchor_word` started at `anchor_t`.
    anchor_word: usize,
    anchor_t: f64,
    /// Word at which the voice was paused; `None` while speaking.
    paused_at: Option<usize>,
    /// The turn has ended (finished or yielded).
    over: bool,
}

impl RobotTurn {
    /// Words spoken at time `t`.
    fn said_at(&self, t: f64) -> usize {
        if let Some(w) = self.paused_at {
            return w;
        }
        let offset = self.clock.word_start(self.anchor_word);
        let local = offset + (t - self.anchor_t).max(0.0);
        self.clock.said_words(local, self.words).max(self.anchor_word.min(self.words))
    }

    fn remaining_at(&self, t: f64, said: usize) -> f64 {
        match &self.clock {
            SpeechClock::Rate(_) => self.clock.remaining_s(0.0, said, self.words),
            SpeechClock::WordTimes { .. } => {
                let offset = self.clock.word_start(self.anchor_word);
                let local = if self.paused_at.is_some() {
                    self.clock.word_start(said)
                } else {
                    offset + (t - self.anchor_t).max(0.0)
                };
                self.clock.remaining_s(local, said, self.words)
            }
        }
    }
}

#[derive(Debug, Clone)]
struct Overlap {
    onset_t: f64,
    elapsed_s: f64,
    said_words: usize,
    remaining_s: f64,
    speech_ended_t: Option<f64>,
    decided: bool,
    /// A rule (finish-up, too early) means the robot keeps talking through this overlap.
    keep_talking: bool,
}

/// The session for one robot-user conversation.
pub struct Session {
    config: SessionConfig,
    decider: Decider,
    responder: Responder,
    last_t: f64,
    turn: Option<RobotTurn>,
    overlap: Option<Overlap>,
    history: Vec<Turn>,
    llm: Option<Arc<LlmClient>>,
    waiting: Option<Waiting>,
    audio: Option<AudioFront>,
}

/// Work the session waits for without blocking: the cascade's LLM answer, or an LLM reply.
enum Waiting {
    Decision {
        overlap: Overlap,
        turn: Box<RobotTurn>,
        text: String,
        history_before: Vec<Turn>,
        partial: crate::pipeline::Decision,
        pending: Pending<Answer>,
    },
    Reply {
        purpose: Purpose,
        template: Utterance,
        request: LlmRequest,
        pending: Pending<Option<String>>,
        then: Then,
    },
}

/// What follows a reply.
#[derive(Debug, Clone, Copy)]
enum Then {
    Nothing,
    Resume(usize),
    Yield,
}

impl Session {
    pub fn new(config: SessionConfig, classifier: Box<dyn Classifier>) -> Session {
        let mut decider = Decider::with_config(classifier, config.detect.clone(), config.policy.clone());
        decider.words_per_s = config.words_per_s;
        let mut responder = Responder::new(config.seed);
        responder.words_per_s = config.words_per_s;
        if let Some(name) = config.detect.robot_names.first() {
            responder.robot_name = name.clone();
        }
        Session {
            config,
            decider,
            responder,
            last_t: f64::NEG_INFINITY,
            turn: None,
            overlap: None,
            history: Vec::new(),
            llm: None,
            waiting: None,
            audio: None,
        }
    }

    /// Lets an LLM write the clarification, wrap-up and new-response texts (within
    /// `reply_deadline_ms`, else the template is said). A cascade classifier brings its own
    /// client for the intent.
    pub fn set_llm(&mut self, client: Option<Arc<LlmClient>>) {
        self.llm = client;
    }

    /// True while the session waits for an LLM; call [`Session::poll`] (or send any event,
    /// such as a tick) to act once the answer is there.
    pub fn waiting(&self) -> bool {
        self.waiting.is_some()
    }

    /// Wall-clock time until the LLM's deadline, while waiting.
    pub fn wait_left(&self) -> Option<std::time::Duration> {
        self.waiting.as_ref().map(|w| match w {
            Waiting::Decision { pending, .. } => pending.time_left(),
            Waiting::Reply { pending, .. } => pending.time_left(),
        })
    }

    /// Acts on an LLM answer that has arrived (or whose deadline passed) at host time `t`;
    /// returns nothing while still waiting. Never blocks.
    pub fn poll(&mut self, t: f64) -> Result<Vec<Step>, SessionError> {
        self.check_time(t)?;
        let mut out = Vec::new();
        self.poll_into(t, false, &mut out);
        self.finish(t, out)
    }

    /// Like [`Session::poll`], but blocks until the answer or its deadline (for offline replay).
    pub fn settle(&mut self, t: f64) -> Result<Vec<Step>, SessionError> {
        self.check_time(t)?;
        let mut out = Vec::new();
        self.poll_into(t, true, &mut out);
        self.finish(t, out)
    }

    fn check_time(&self, t: f64) -> Result<(), SessionError> {
        if !t.is_finite() {
            return Err(SessionError::BadTime { t });
        }
        if t < self.last_t {
            return Err(SessionError::TimeWentBack { t, last: self.last_t });
        }
        Ok(())
    }

    fn poll_into(&mut self, t: f64, block: bool, out: &mut Vec<Step>) {
        // a resolved answer can start another wait (a decision, then its reply)
        while let Some(w) = self.waiting.take() {
            match w {
                Waiting::Decision { overlap, turn, text, history_before, partial, pending } => {
                    let answer = if block { Ok(pending.wait()) } else { pending.poll() };
                    match answer {
                        Ok((answer, _)) => {
                            let decision = self.decider.complete(&partial, answer, overlap.elapsed_s);
                            self.act(t, &overlap, &turn, decision, &text, &history_before, out);
                        }
                        Err(pending) => {
                            self.waiting =
                                Some(Waiting::Decision { overlap, turn, text, history_before, partial, pending });
                            return;
                        }
                    }
                }
                Waiting::Reply { purpose, template, request, pending, then } => {
                    let answer = if block { Ok(pending.wait()) } else { pending.poll() };
                    match answer {
                        Ok((Some(reply), _)) => {
                            let say = Utterance::new(reply, self.config.words_per_s);
                            self.speak_then(t, purpose, say, true, None, then, out);
                        }
                        Ok((None, _)) => self.speak_then(t, purpose, template, false, Some(request), then, out),
                        Err(pending) => {
                            self.waiting = Some(Waiting::Reply { purpose, template, request, pending, then });
                            return;
                        }
                    }
                }
            }
        }
    }

    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    /// The conversation so far as it was really spoken.
    pub fn history(&self) -> &[Turn] {
        &self.history
    }

    /// True while the robot's voice is playing its planned turn.
    pub fn robot_speaking(&self) -> bool {
        self.turn.as_ref().is_some_and(|t| !t.over && t.paused_at.is_none())
    }

    /// Feeds one event; returns what the session noticed, decided and wants done.
    pub fn handle(&mut self, event: Event) -> Result<Vec<Step>, SessionError> {
        let t = event.t();
        self.check_time(t)?;
        let mut out = Vec::new();
        // every check before anything changes, so a refused event leaves the state as it was
        let mut clock = match &event {
            Event::RobotTurnStarted { text, word_times, end_s, .. } => {
                Some(self.turn_clock(text, word_times.as_deref(), *end_s)?)
            }
            Event::TtsProgress { word, .. } => {
                if let Some(turn) = self.turn.as_ref().filter(|tr| !tr.over) {
                    if *word > turn.words {
                        return Err(SessionError::BadProgress { word: *word, words: turn.words });
                    }
                }
                None
            }
            Event::Audio { samples, rate, .. } => {
                AudioFront::check(samples, *rate).map_err(SessionError::BadAudio)?;
                if let Some(front) = &self.audio {
                    if front.rate() != *rate {
                        return Err(SessionError::BadAudio(format!(
                            "rate {rate} Hz after chunks at {} Hz: one rate per session",
                            front.rate()
                        )));
                    }
                }
                None
            }
            _ => None,
        };
        self.poll_into(t, false, &mut out);
        if matches!(event, Event::RobotTurnStarted { .. }) && self.waiting.is_some() {
            // the host moved on to a new turn: whatever was awaited no longer applies
            self.waiting = None;
        }
        match event {
            Event::RobotTurnStarted { text, .. } => {
                let words = robot_words(&text).len();
                let clock = clock.take().expect("checked above");
                self.close_turn();
                self.turn = Some(RobotTurn {
                    text,
                    words,
                    clock,
                    start_t: t,
                    anchor_word: 0,
                    anchor_t: t,
                    paused_at: None,
                    over: false,
                });
                self.overlap = None;
            }
            Event::TtsProgress { word, .. } => {
                if let Some(turn) = self.turn.as_mut().filter(|tr| !tr.over) {
                    turn.anchor_word = word;
                    turn.anchor_t = t;
                }
            }
            Event::UserSpeechStarted { .. } => self.speech_started(t, t, &mut out),
            Event::UserSpeechEnded { .. } => self.speech_ended(t, &mut out),
            Event::Audio { rate, samples, .. } => {
                let vad = self.config.vad.clone();
                let front = match self.audio.as_mut() {
                    Some(f) => f,
                    None => self.audio.insert(AudioFront::new(t, rate, vad).map_err(SessionError::BadAudio)?),
                };
                let changes = front.push(&samples);
                let mut now = t;
                for change in changes {
                    match change {
                        SpeechChange::Started { t: at } => {
                            // the VAD confirms an onset a little after it: the overlap dates
                            // from the onset (not before the turn began), the step from now
                            let onset = self.turn.as_ref().map_or(at, |tr| at.max(tr.start_t));
                            now = now.max(at);
                            self.speech_started(onset, now, &mut out);
                        }
                        SpeechChange::Ended { t: at } => {
                            now = now.max(at);
                            self.speech_ended(now, &mut out);
                        }
                    }
                }
                let end = self.audio.as_ref().map_or(now, |f| f.now()).max(now);
                self.check_hold(end, &mut out);
                return self.finish(end.max(t), out);
            }
            Event::AsrPartial { text, .. } => {
                if let Some(o) = self.overlap.as_ref().filter(|o| !o.decided) {
                    if let Some(word) = self.decider.detector.wakeword(&text) {
                        let o = o.clone();
                        out.push(Step::Detected { t, what: Detected::Wakeword { word: word.clone() } });
                        self.decide_wakeword(t, &o, &text, &mut out);
                        return self.finish(t, out);
                    }
                }
                self.check_hold(t, &mut out);
            }
            Event::AsrFinal { text, .. } => self.on_final(t, &text, &mut out),
            Event::RobotTurnFinished { .. } => {
                if let Some(turn) = self.turn.as_mut().filter(|tr| !tr.over) {
                    turn.over = true;
                    let text = turn.text.clone();
                    if self.overlap.is_none() {
                        self.history.push(Turn { role: crate::classify::Role::Robot, text });
                    }
                }
            }
            Event::Tick { .. } => {
                self.check_hold(t, &mut out);
                let timed_out = self.overlap.as_ref().is_some_and(|o| {
                    !o.decided && o.speech_ended_t.is_some_and(|e| t - e >= self.config.asr_timeout_s)
                });
                if timed_out {
                    out.push(Step::Detected { t, what: Detected::AsrTimeout });
                    self.on_final(t, "", &mut out);
                }
            }
        }
        self.finish(t, out)
    }

    fn turn_clock(
        &self,
        text: &str,
        word_times: Option<&[f64]>,
        end_s: Option<f64>,
    ) -> Result<SpeechClock, SessionError> {
        let words = robot_words(text).len();
        Ok(match word_times {
            None => SpeechClock::Rate(self.config.words_per_s),
            Some(starts) => {
                if starts.len() != words {
                    return Err(SessionError::BadTurn(format!("{} word_times for {words} words", starts.len())));
                }
                if starts.iter().any(|s| !s.is_finite() || *s < 0.0) || starts.windows(2).any(|p| p[1] < p[0]) {
                    return Err(SessionError::BadTurn("word_times must be finite, >= 0 and non-decreasing".into()));
                }
                let last = starts.last().copied().unwrap_or(0.0);
                let end = end_s.unwrap_or(last + 1.0 / self.config.words_per_s);
                if !end.is_finite() || end < last {
                    return Err(SessionError::BadTurn("end_s must be finite and after the last word".into()));
                }
                SpeechClock::WordTimes { starts: starts.to_vec(), end }
            }
        })
    }

    /// User speech that began at `at` (host time), noticed at `t`.
    fn speech_started(&mut self, at: f64, t: f64, out: &mut Vec<Step>) {
        match (&self.overlap, self.robot_speaking()) {
            (Some(o), _) if !o.decided => {} // the same overlap goes on (the user paused briefly)
            (_, true) => {
                let turn = self.turn.as_ref().expect("speaking implies a turn");
                let said = turn.said_at(at);
                let remaining = turn.remaining_at(at, said);
                let elapsed = at - turn.start_t;
                let detector = &self.decider.detector;
                let keep_talking = detector.in_finish_up(remaining) || detector.too_early(elapsed);
                self.overlap = Some(Overlap {
                    onset_t: at,
                    elapsed_s: elapsed,
                    said_words: said,
                    remaining_s: remaining,
                    speech_ended_t: None,
                    decided: false,
                    keep_talking,
                });
                out.push(Step::Detected {
                    t,
                    what: Detected::Overlap { elapsed_s: elapsed, said_words: said, remaining_s: remaining },
                });
            }
            _ => out.push(Step::Detected { t, what: Detected::UserTurn }),
        }
    }

    fn speech_ended(&mut self, t: f64, out: &mut Vec<Step>) {
        self.check_hold(t, out);
        if let Some(o) = self.overlap.as_mut() {
            o.speech_ended_t = Some(t);
        }
    }

    fn finish(&mut self, t: f64, out: Vec<Step>) -> Result<Vec<Step>, SessionError> {
        self.last_t = t;
        Ok(out)
    }

    fn close_turn(&mut self) {
        if let Some(turn) = self.turn.take() {
            if !turn.over && self.overlap.is_none() {
                self.history.push(Turn { role: crate::classify::Role::Robot, text: turn.text });
            }
        }
    }

    /// Pause to listen when the user has talked over the robot for `hold_s`.
    fn check_hold(&mut self, t: f64, out: &mut Vec<Step>) {
        let Some(o) = self.overlap.as_ref() else {
            return;
        };
        if o.decided || o.keep_talking || t - o.onset_t < self.config.hold_s || !self.robot_speaking() {
            return;
        }
        out.push(Step::Detected { t, what: Detected::Hold });
        self.pause(t, out);
    }

    fn pause(&mut self, t: f64, out: &mut Vec<Step>) {
        if let Some(turn) = self.turn.as_mut().filter(|tr| !tr.over && tr.paused_at.is_none()) {
            turn.paused_at = Some(turn.said_at(t));
            out.push(Step::Action { t, action: Action::PauseSpeech });
        }
    }

    fn decide_wakeword(&mut self, t: f64, o: &Overlap, text: &str, out: &mut Vec<Step>) {
        self.pause(t, out);
        out.push(Step::Decided {
            t,
            decision: DecisionRecord {
                intent: Some(Intent::Disruptive),
                confidence: Some(1.0),
                strategy: Strategy::YieldImmediately,
                decided_by: DecidedBy::Rule,
                user_text: text.to_string(),
                elapsed_s: o.elapsed_s,
                said_words: o.said_words,
                remaining_s: o.remaining_s,
                on_partial: true,
            },
        });
        self.end_turn_spoken(o.said_words);
        out.push(Step::Action { t, action: Action::Yield });
        if let Some(ov) = self.overlap.as_mut() {
            ov.decided = true;
        }
    }

    /// Puts the spoken part of the current turn into the history and ends the turn.
    fn end_turn_spoken(&mut self, said: usize) {
        if let Some(turn) = self.turn.as_mut() {
            let words = robot_words(&turn.text);
            let spoken = words[..said.min(words.len())].join(" ");
            let text = if said < words.len() {
                format!("{spoken} {}", crate::respond::INTERRUPTED).trim().to_string()
            } else {
                spoken
            };
            self.history.push(Turn { role: crate::classify::Role::Robot, text });
            turn.over = true;
        }
    }

    fn on_final(&mut self, t: f64, text: &str, out: &mut Vec<Step>) {
        let Some(o) = self.overlap.clone() else {
            // the user spoke while the robot was silent: an ordinary turn for the host
            if !text.trim().is_empty() {
                self.history.push(Turn { role: crate::classify::Role::User, text: text.to_string() });
            }
            return;
        };
        self.overlap = None;
        let Some(turn) = self.turn.clone() else {
            return;
        };
        let history_before: Vec<Turn> = self.history.clone();
        if o.decided {
            // a wakeword already made the robot yield: now answer what was said
            let interrupted = Interrupted {
                context: &self.config.context,
                history: &history_before,
                robot_text: &turn.text,
                said_words: o.said_words,
                user_text: text,
            };
            let plan = self.responder.plan(Strategy::YieldImmediately, Some(Intent::Disruptive), &interrupted);
            self.say_then(t, Purpose::NewResponse, plan, Then::Nothing, out);
            self.history.push(Turn { role: crate::classify::Role::User, text: text.to_string() });
            return;
        }
        let q = Query {
            context: self.config.context.clone(),
            history: history_before.clone(),
            robot_text: turn.text.clone(),
            elapsed_s: o.elapsed_s,
            said_words: Some(o.said_words),
            remaining_s: Some(o.remaining_s),
            user_text: text.to_string(),
            acoustic: self.audio.as_ref().and_then(AudioFront::summary),
        };
        let no_intent = || crate::pipeline::Decision {
            // no intent: treat as a backchannel-free overlap, the robot goes on
            detection: Detection::NoWords,
            probs: None,
            strategy: Strategy::Ignore,
            decided_by: DecidedBy::Rule,
            classified_by: None,
            said_words: o.said_words,
            remaining_s: o.remaining_s,
            user_words: 0,
        };
        let decision = match self.decider.decide_staged(&q) {
            Ok(StagedDecision::Ready(d)) => d,
            Ok(StagedDecision::Deferred { partial, pending, .. }) => {
                // the classifier is unsure and asked the LLM: stop talking and listen until it answers
                let deadline_ms = pending.time_left().as_millis() as u64;
                out.push(Step::Detected { t, what: Detected::AskedLlm { deadline_ms } });
                self.pause(t, out);
                let turn = Box::new(self.turn.clone().unwrap_or(turn));
                self.waiting = Some(Waiting::Decision {
                    overlap: o,
                    turn,
                    text: text.to_string(),
                    history_before,
                    partial,
                    pending,
                });
                return;
            }
            Err(_) => no_intent(),
        };
        self.act(t, &o, &turn, decision, text, &history_before, out);
    }

    /// Carries out a decision on the overlap `o` of `turn`.
    #[allow(clippy::too_many_arguments)]
    fn act(
        &mut self,
        t: f64,
        o: &Overlap,
        turn: &RobotTurn,
        decision: crate::pipeline::Decision,
        text: &str,
        history_before: &[Turn],
        out: &mut Vec<Step>,
    ) {
        let interrupted = Interrupted {
            context: &self.config.context,
            history: history_before,
            robot_text: &turn.text,
            said_words: o.said_words,
            user_text: text,
        };
        let intent = decision.intent();
        out.push(Step::Decided {
            t,
            decision: DecisionRecord {
                intent,
                confidence: decision.probs.map(|p| p.top().1),
                strategy: decision.strategy,
                decided_by: decision.decided_by.clone(),
                user_text: text.to_string(),
                elapsed_s: o.elapsed_s,
                said_words: o.said_words,
                remaining_s: o.remaining_s,
                on_partial: false,
            },
        });
        let plan = self.responder.plan(decision.strategy, intent, &interrupted);
        // paused by a hold or while the LLM was asked
        let paused = self.turn.as_ref().is_some_and(|tr| tr.paused_at.is_some() && !tr.over);
        match decision.strategy {
            Strategy::FinishUp | Strategy::Ignore | Strategy::Continue => {
                if paused {
                    let word = if decision.strategy == Strategy::Continue {
                        plan.resume_from.unwrap_or(o.said_words)
                    } else {
                        crate::respond::resume_point(&robot_words(&turn.text), o.said_words)
                    };
                    self.resume(t, word, 0.0, out);
                }
            }
            Strategy::AckAndContinue => {
                self.pause(t, out);
                out.push(Step::Action { t, action: Action::Nod });
                let word = plan.resume_from.unwrap_or(o.said_words);
                self.say_then(t, Purpose::Acknowledgement, plan, Then::Resume(word), out);
            }
            Strategy::ClarifyAndContinue => {
                self.pause(t, out);
                let word = plan.resume_from.unwrap_or(o.said_words);
                self.say_then(t, Purpose::Clarification, plan, Then::Resume(word), out);
            }
            Strategy::AckAndWrapUp => {
                self.pause(t, out);
                self.end_turn_spoken(o.said_words);
                self.say_then(t, Purpose::WrapUp, plan, Then::Yield, out);
            }
            Strategy::YieldImmediately => {
                self.pause(t, out);
                self.end_turn_spoken(o.said_words);
                out.push(Step::Action { t, action: Action::Yield });
                self.say_then(t, Purpose::NewResponse, plan, Then::Nothing, out);
            }
        }
        if !text.trim().is_empty() && decision.strategy.ends_turn() {
            self.history.push(Turn { role: crate::classify::Role::User, text: text.to_string() });
        }
    }

    /// Says the plan's text, then resumes or yields. With an LLM and a request for a better
    /// text, asks it first (the robot stays paused) and falls back to the template past
    /// `reply_deadline_ms` or on a refused reply.
    fn say_then(&mut self, t: f64, purpose: Purpose, plan: crate::respond::Plan, then: Then, out: &mut Vec<Step>) {
        let Some(template) = plan.say else {
            return self.then(t, 0.0, then, out);
        };
        match (self.llm.clone(), plan.llm_request) {
            (Some(client), Some(request)) => {
                let deadline = std::time::Duration::from_millis(self.config.reply_deadline_ms);
                let asked = request.clone();
                let pending = Pending::spawn(deadline, None, move || {
                    crate::llm::ask_reply(&client, &asked, deadline).ok().map(Some)
                });
                self.waiting = Some(Waiting::Reply { purpose, template, request, pending, then });
            }
            (_, request) => self.speak_then(t, purpose, template, false, request, then, out),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn speak_then(
        &mut self,
        t: f64,
        purpose: Purpose,
        say: Utterance,
        from_llm: bool,
        llm_request: Option<LlmRequest>,
        then: Then,
        out: &mut Vec<Step>,
    ) {
        let est_s = say.est_s;
        out.push(Step::Action {
            t,
            action: Action::Speak { text: say.text, purpose, words: say.words, est_s, from_llm, llm_request },
        });
        self.then(t, est_s, then, out);
    }

    fn then(&mut self, t: f64, after_s: f64, then: Then, out: &mut Vec<Step>) {
        match then {
            Then::Nothing => {}
            Then::Resume(word) => self.resume(t, word, after_s, out),
            Then::Yield => out.push(Step::Action { t, action: Action::Yield }),
        }
    }

    fn resume(&mut self, t: f64, word: usize, after_s: f64, out: &mut Vec<Step>) {
        if let Some(turn) = self.turn.as_mut() {
            if turn.over {
                return;
            }
            if word >= turn.words {
                // nothing of the plan is left to say: the turn ends with what was just said
                let text = turn.text.clone();
                turn.over = true;
                self.history.push(Turn { role: crate::classify::Role::Robot, text });
                return;
            }
            let text = robot_words(&turn.text)[word..].join(" ");
            turn.paused_at = None;
            turn.anchor_word = word;
            turn.anchor_t = t + after_s;
            out.push(Step::Action { t, action: Action::ResumeFrom { word, text } });
        }
    }
}
