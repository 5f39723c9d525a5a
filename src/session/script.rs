//! Scripted conversations and their replay: a simulated host (a voice that plays the robot's
//! words at the speaking rate, an ASR that sends partials and a final transcript) drives a
//! [`Session`] through robot turns and user speech given with times, and records the timeline.

use super::{Action, Event, Session, SessionConfig, SessionError, Step};
use crate::classify::Classifier;
use crate::features::text::robot_words;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A scripted conversation (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Script {
    #[serde(default)]
    pub title: String,
    /// Session settings (robot name, thresholds, speaking rate, seed, context).
    #[serde(default)]
    pub config: SessionConfig,
    /// Seconds between the user's last word (or the robot's) and the next robot turn.
    #[serde(default = "default_gap")]
    pub gap_s: f64,
    /// Delay of the final transcript after the user stops speaking.
    #[serde(default = "default_asr_latency")]
    pub asr_latency_s: f64,
    /// Interval of ASR partial transcripts while the user speaks.
    #[serde(default = "default_partial_every")]
    pub partial_every_s: f64,
    pub turns: Vec<ScriptTurn>,
}

fn default_gap() -> f64 {
    1.0
}
fn default_asr_latency() -> f64 {
    0.3
}
fn default_partial_every() -> f64 {
    0.25
}

/// One robot turn and what the user says during or after it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScriptTurn {
    pub robot: String,
    #[serde(default)]
    pub user: Vec<ScriptUser>,
}

/// User speech: starts `at` seconds after the robot's turn started, lasts `duration_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScriptUser {
    pub at: f64,
    pub duration_s: f64,
    pub text: String,
}

/// A script that cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not a valid script: {reason}")]
    Invalid { path: String, reason: String },
    #[error("{path}: turn {turn}: {source}")]
    Session { path: String, turn: usize, source: SessionError },
}

impl Script {
    /// Reads and checks a script file.
    pub fn load(path: impl AsRef<Path>) -> Result<Script, ScriptError> {
        let p = path.as_ref();
        let name = p.display().to_string();
        let bytes = std::fs::read(p).map_err(|source| ScriptError::Io { path: name.clone(), source })?;
        let script: Script = serde_json::from_slice(&bytes)
            .map_err(|e| ScriptError::Invalid { path: name.clone(), reason: e.to_string() })?;
        script.check().map_err(|reason| ScriptError::Invalid { path: name, reason })?;
        Ok(script)
    }

    /// Checks times and texts.
    pub fn check(&self) -> Result<(), String> {
        let pos = |x: f64| x.is_finite() && x >= 0.0;
        if !(self.config.words_per_s.is_finite() && self.config.words_per_s > 0.0) {
            return Err("config.words_per_s must be a positive number".into());
        }
        if !(pos(self.gap_s)
            && pos(self.asr_latency_s)
            && self.partial_every_s.is_finite()
            && self.partial_every_s > 0.0)
        {
            return Err("gap_s, asr_latency_s must be >= 0 and partial_every_s > 0".into());
        }
        if self.turns.is_empty() {
            return Err("no turns".into());
        }
        for (i, turn) in self.turns.iter().enumerate() {
            if robot_words(&turn.robot).is_empty() {
                return Err(format!("turn {}: robot text is empty", i + 1));
            }
            let mut last_end = f64::NEG_INFINITY;
            for u in &turn.user {
                if !(pos(u.at) && u.duration_s.is_finite() && u.duration_s > 0.0) {
                    return Err(format!("turn {}: user speech needs at >= 0 and duration_s > 0", i + 1));
                }
                if u.at < last_end {
                    return Err(format!("turn {}: user speech at {} overlaps the previous one", i + 1, u.at));
                }
                last_end = u.at + u.duration_s;
            }
        }
        Ok(())
    }
}

/// One line of a replayed timeline: an event fed to the session, or a step it returned.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum TimelineEntry {
    Event {
        #[serde(rename = "type")]
        kind: &'static str,
        #[serde(flatten)]
        event: Event,
    },
    Step(Step),
}

/// Playback state of the simulated voice within one turn.
#[derive(Debug, Clone, Copy)]
enum Voice {
    /// Playing planned word `from` since time `since` (after any speech said first).
    Playing {
        from: usize,
        since: f64,
    },
    Paused,
    Done,
}

/// Replays `script` with `classifier`; returns the whole timeline.
pub fn simulate(script: &Script, classifier: Box<dyn Classifier>) -> Result<Vec<TimelineEntry>, ScriptError> {
    simulate_with_llm(script, classifier, None)
}

/// Like [`simulate`], with an LLM writing the clarification, wrap-up and new-response texts.
pub fn simulate_with_llm(
    script: &Script,
    classifier: Box<dyn Classifier>,
    llm: Option<std::sync::Arc<crate::llm::LlmClient>>,
) -> Result<Vec<TimelineEntry>, ScriptError> {
    script.check().map_err(|reason| ScriptError::Invalid { path: "script".into(), reason })?;
    let rate = script.config.words_per_s;
    let mut session = Session::new(script.config.clone(), classifier);
    session.set_llm(llm);
    let mut timeline = Vec::new();
    let mut now = 0.0f64;
    for (ti, turn) in script.turns.iter().enumerate() {
        let words = robot_words(&turn.robot).len();
        let start = now;
        // scripted user events of this turn, in time order
        let mut user_events: Vec<Event> = Vec::new();
        for u in &turn.user {
            let t0 = start + u.at;
            let t1 = t0 + u.duration_s;
            let uw: Vec<&str> = u.text.split_whitespace().collect();
            user_events.push(Event::UserSpeechStarted { t: t0 });
            let mut k = 1;
            loop {
                let tp = t0 + k as f64 * script.partial_every_s;
                if tp >= t1 {
                    break;
                }
                let shown = ((uw.len() as f64) * (tp - t0) / u.duration_s).ceil() as usize;
                if shown > 0 {
                    user_events.push(Event::AsrPartial { t: tp, text: uw[..shown.min(uw.len())].join(" ") });
                }
                k += 1;
            }
            user_events.push(Event::UserSpeechEnded { t: t1 });
            user_events.push(Event::AsrFinal { t: t1 + script.asr_latency_s, text: u.text.clone() });
        }
        user_events.sort_by(|a, b| a.t().total_cmp(&b.t()));
        let mut pending = user_events.into_iter().peekable();
        let mut voice = Voice::Playing { from: 0, since: start };
        let mut busy_until = start; // the robot is saying something (ack, answer, new response)
        let mut feed = |ev: Event, timeline: &mut Vec<TimelineEntry>| -> Result<Vec<Step>, ScriptError> {
            timeline.push(TimelineEntry::Event { kind: "event", event: ev.clone() });
            let t = ev.t();
            let mut steps = session.handle(ev).map_err(|source| ScriptError::Session {
                path: "script".into(),
                turn: ti + 1,
                source,
            })?;
            if session.waiting() {
                // replay does not model the LLM's latency: its answer (or the fallback at the
                // deadline) takes effect at the time of the event that asked for it
                let more = session.settle(t).map_err(|source| ScriptError::Session {
                    path: "script".into(),
                    turn: ti + 1,
                    source,
                })?;
                steps.extend(more);
            }
            timeline.extend(steps.iter().cloned().map(TimelineEntry::Step));
            Ok(steps)
        };
        feed(
            Event::RobotTurnStarted { t: start, text: turn.robot.clone(), word_times: None, end_s: None },
            &mut timeline,
        )?;
        let mut last_t = start;
        loop {
            let finish_t = match voice {
                Voice::Playing { from, since } => Some(since + (words - from.min(words)) as f64 / rate),
                _ => None,
            };
            let next_user_t = pending.peek().map(Event::t);
            let ev = match (finish_t, next_user_t) {
                (Some(f), Some(u)) if f <= u => {
                    voice = Voice::Done;
                    Event::RobotTurnFinished { t: f }
                }
                (_, Some(_)) => pending.next().expect("peeked"),
                (Some(f), None) => {
                    voice = Voice::Done;
                    Event::RobotTurnFinished { t: f }
                }
                (None, None) => break,
            };
            let t = ev.t();
            last_t = last_t.max(t);
            let steps = feed(ev, &mut timeline)?;
            for step in steps {
                if let Step::Action { action, .. } = step {
                    match action {
                        Action::PauseSpeech => {
                            if matches!(voice, Voice::Playing { .. }) {
                                voice = Voice::Paused;
                            }
                        }
                        Action::Speak { est_s, .. } => {
                            busy_until = busy_until.max(t) + est_s;
                            last_t = last_t.max(busy_until);
                        }
                        Action::ResumeFrom { word, .. } => {
                            voice = Voice::Playing { from: word, since: busy_until.max(t) };
                        }
                        Action::Yield => voice = Voice::Done,
                        Action::Nod => {}
                    }
                }
            }
        }
        now = last_t.max(busy_until) + script.gap_s;
    }
    Ok(timeline)
}

impl std::fmt::Display for TimelineEntry {
    /// One readable timeline line: time, what, details.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TimelineEntry::Event { event, .. } => {
                let t = event.t();
                match event {
                    Event::RobotTurnStarted { text, .. } => {
                        write!(f, "{t:7.2}  robot     starts: {text:?}")
                    }
                    Event::TtsProgress { word, .. } => {
                        write!(f, "{t:7.2}  tts       at word {word}")
                    }
                    Event::UserSpeechStarted { .. } => {
                        write!(f, "{t:7.2}  user      starts speaking")
                    }
                    Event::UserSpeechEnded { .. } => write!(f, "{t:7.2}  user      stops speaking"),
                    Event::AsrPartial { text, .. } => {
                        write!(f, "{t:7.2}  asr       partial {text:?}")
                    }
                    Event::AsrFinal { text, .. } => write!(f, "{t:7.2}  asr       final {text:?}"),
                    Event::RobotTurnFinished { .. } => {
                        write!(f, "{t:7.2}  robot     turn finished")
                    }
                    Event::Tick { .. } => write!(f, "{t:7.2}  tick"),
                    Event::Audio { rate, samples, .. } => {
                        write!(f, "{t:7.2}  mic       {} samples at {rate} Hz", samples.len())
                    }
                }
            }
            TimelineEntry::Step(Step::Detected { t, what }) => {
                use super::Detected::*;
                match what {
                    Overlap { elapsed_s, said_words, remaining_s } => write!(
                        f,
                        "{t:7.2}  DETECT    overlap {elapsed_s:.2} s into the turn, {said_words} words said, {remaining_s:.2} s left"
                    ),
                    UserTurn => write!(f, "{t:7.2}  DETECT    user turn (robot silent)"),
                    Wakeword { word } => write!(f, "{t:7.2}  DETECT    wakeword {word:?}"),
                    Hold => write!(f, "{t:7.2}  DETECT    user holds the floor: pause to listen"),
                    AsrTimeout => write!(f, "{t:7.2}  DETECT    no final transcript: overlap without words"),
                    AskedLlm { deadline_ms } => {
                        write!(f, "{t:7.2}  DETECT    classifier unsure: asked the LLM (deadline {deadline_ms} ms)")
                    }
                }
            }
            TimelineEntry::Step(Step::Decided { t, decision }) => {
                let intent = decision.intent.map_or("-".to_string(), |i| i.to_string());
                let conf = decision.confidence.map_or(String::new(), |c| format!(" ({c:.2})"));
                write!(
                    f,
                    "{t:7.2}  DECIDE    {:?}: {intent}{conf} by {} -> {}",
                    decision.user_text,
                    String::from(decision.decided_by.clone()),
                    decision.strategy
                )
            }
            TimelineEntry::Step(Step::Action { t, action }) => match action {
                Action::PauseSpeech => write!(f, "{t:7.2}  ACTION    pause speech"),
                Action::Nod => write!(f, "{t:7.2}  ACTION    nod"),
                Action::Speak { text, purpose, .. } => {
                    write!(f, "{t:7.2}  ACTION    speak ({purpose:?}): {text:?}")
                }
                Action::ResumeFrom { word, text } => {
                    write!(f, "{t:7.2}  ACTION    resume from word {word}: {text:?}")
                }
                Action::Yield => write!(f, "{t:7.2}  ACTION    yield the floor"),
            },
        }
    }
}
