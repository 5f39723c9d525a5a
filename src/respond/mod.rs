//! Responding: where to resume, what to say, and the requests an LLM would get.
//!
//! - [`resume_point`]: the word to speak again from — the word after the last punctuation mark
//!   (`.,!?;:`) before the interruption, as in the paper, so no context is lost.
//! - [`Responder`]: varied acknowledgements (deterministic under a seed) and, for each strategy,
//!   a usable utterance from templates when no LLM is configured.
//! - [`LlmRequest`]: the chat messages for clarify-and-continue, ack-and-wrap-up and the new
//!   response after yielding, from the prompts in `prompts/`, with a history that holds only the
//!   words actually spoken, marked as interrupted.

pub mod prompts;

pub use prompts::{fill, LlmRequest, Message, PromptKind, PromptTemplate};

use crate::classify::{Intent, Role, Turn};
use crate::features::text::{ends_with_resume_punctuation, robot_words};
use crate::features::timing::{speaking_time, DEFAULT_WORDS_PER_S};
use crate::policy::Strategy;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Marker appended to a robot turn that was cut off.
pub const INTERRUPTED: &str = "[interrupted]";

/// The index of the first word to speak again after an interruption that came when `said`
/// words of `words` had been spoken: the word after the last one (among the spoken) that ends
/// with a punctuation mark, or 0 when none does.
pub fn resume_point(words: &[&str], said: usize) -> usize {
    let said = said.min(words.len());
    words[..said].iter().rposition(|w| ends_with_resume_punctuation(w)).map_or(0, |i| i + 1)
}

/// Index one past the end of the sentence that starts at `from` (a word ending in `.`, `!` or
/// `?`), or the end of the utterance.
pub fn sentence_end(words: &[&str], from: usize) -> usize {
    let trimmed = |w: &str| w.trim_end_matches(['"', '\'', ')', ']', '\u{201d}', '\u{2019}']).to_string();
    (from..words.len()).find(|&i| trimmed(words[i]).ends_with(['.', '!', '?'])).map_or(words.len(), |i| i + 1)
}

/// The sentence a clarification most likely asks about, as a word range, when `said` words
/// were spoken: the sentence in progress, or the one just finished when fewer than three words
/// of the next had been said.
pub fn asked_sentence(words: &[&str], said: usize) -> (usize, usize) {
    let said = said.min(words.len());
    let is_end = |w: &str| w.trim_end_matches(['"', '\'', ')', ']', '\u{201d}', '\u{2019}']).ends_with(['.', '!', '?']);
    let start_of = |i: usize| words[..i].iter().rposition(|w| is_end(w)).map_or(0, |j| j + 1);
    let current = start_of(said);
    if said - current < 3 && current > 0 {
        (start_of(current - 1), current)
    } else {
        (current, sentence_end(words, current))
    }
}

/// True when a transcript reads as a question (a question mark, or a question word first).
pub fn is_question(text: &str) -> bool {
    let first = crate::features::text::normalize_words(text)
        .into_iter()
        .find(|w| !crate::features::text::FILLERS.contains(&w.as_str()));
    text.contains('?')
        || first.is_some_and(|w| {
            matches!(
                w.as_str(),
                "what"
                    | "which"
                    | "who"
                    | "where"
                    | "when"
                    | "why"
                    | "how"
                    | "is"
                    | "are"
                    | "do"
                    | "does"
                    | "did"
                    | "can"
                    | "could"
                    | "would"
                    | "should"
                    | "will"
            )
        })
}

/// Text the robot says, with its length for the next turn's timing.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Utterance {
    pub text: String,
    pub words: usize,
    /// Estimated speaking time at the responder's rate.
    pub est_s: f64,
}

impl Utterance {
    pub fn new(text: impl Into<String>, words_per_s: f64) -> Utterance {
        let text = text.into();
        let words = robot_words(&text).len();
        Utterance { text, words, est_s: speaking_time(words, words_per_s) }
    }
}

/// What the robot does for one decided interruption, before any LLM.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    pub strategy: Strategy,
    /// Nod as a non-verbal acknowledgement.
    pub nod: bool,
    /// What to say now (acknowledgement, template answer, wrap-up or new response).
    pub say: Option<Utterance>,
    /// Word of the planned utterance to go on from afterwards; `None` when the turn ends.
    pub resume_from: Option<usize>,
    /// True when the robot gives up the rest of its turn.
    pub yields: bool,
    /// The request an LLM would get for a better `say` (clarify, wrap-up, new response).
    pub llm_request: Option<LlmRequest>,
}

/// Everything a response needs to know about the interrupted turn.
#[derive(Debug, Clone)]
pub struct Interrupted<'a> {
    pub context: &'a str,
    pub history: &'a [Turn],
    pub robot_text: &'a str,
    /// Words spoken when the user started.
    pub said_words: usize,
    pub user_text: &'a str,
}

/// Chooses acknowledgements and template utterances; deterministic for a given seed.
#[derive(Debug, Clone)]
pub struct Responder {
    rng: ChaCha8Rng,
    last: Option<&'static str>,
    pub robot_name: String,
    pub words_per_s: f64,
}

const AGREEMENT_ACKS: &[&str] = &["Yes.", "Sure.", "Uh-huh.", "Ya.", "Mm-hm.", "Right."];
const ASSISTANCE_ACKS: &[&str] = &["Yeah.", "Yes.", "Thanks.", "Thank you.", "Right, thanks."];
const CLARIFY_LEADS: &[&str] = &["Let me say that again:", "To be clear:", "What I said was:", "Sorry, I meant:"];
const WRAP_UP_LEADS: &[&str] =
    &["Let me finish my thought.", "Let me just finish this thought.", "One second, let me finish."];
const HAND_OVER: &[&str] = &["Go ahead.", "Over to you.", "Now, go ahead."];
const NEW_RESPONSES: &[&str] =
    &["Okay, understood.", "Alright, let's go with that.", "Sure, I hear you.", "Okay, noted."];
const NEW_RESPONSES_TO_QUESTION: &[&str] =
    &["Good question, let me think about that.", "Let me think about that for a second.", "Good question."];

impl Responder {
    pub fn new(seed: u64) -> Responder {
        Responder {
            rng: ChaCha8Rng::seed_from_u64(seed),
            last: None,
            robot_name: "Luna".into(),
            words_per_s: DEFAULT_WORDS_PER_S,
        }
    }

    fn pick(&mut self, options: &'static [&'static str]) -> &'static str {
        // never the same phrase twice in a row
        loop {
            let p = options[self.rng.random_range(0..options.len())];
            if options.len() == 1 || Some(p) != self.last {
                self.last = Some(p);
                return p;
            }
        }
    }

    /// A short verbal acknowledgement for an intent ("Sure.", "Thanks.").
    pub fn acknowledgement(&mut self, intent: Intent) -> &'static str {
        match intent {
            Intent::Assistance => self.pick(ASSISTANCE_ACKS),
            _ => self.pick(AGREEMENT_ACKS),
        }
    }

    /// The plan for `strategy`, with template utterances and the LLM request where one helps.
    pub fn plan(&mut self, strategy: Strategy, intent: Option<Intent>, turn: &Interrupted<'_>) -> Plan {
        let words = robot_words(turn.robot_text);
        let said = turn.said_words.min(words.len());
        let resume = resume_point(&words, said);
        let rate = self.words_per_s;
        let mut plan = Plan { strategy, nod: false, say: None, resume_from: None, yields: false, llm_request: None };
        match strategy {
            Strategy::FinishUp | Strategy::Ignore => {}
            Strategy::Continue => plan.resume_from = Some(resume),
            Strategy::AckAndContinue => {
                let ack = self.acknowledgement(intent.unwrap_or(Intent::Agreement));
                plan.nod = true;
                plan.say = Some(Utterance::new(ack, rate));
                plan.resume_from = Some(resume);
            }
            Strategy::ClarifyAndContinue => {
                // template: repeat the sentence asked about, then go on after it
                let (from, to) = asked_sentence(&words, said);
                let sentence = words[from..to].join(" ");
                let lead = self.pick(CLARIFY_LEADS);
                let text = if sentence.is_empty() {
                    lead.trim_end_matches(':').to_string() + "."
                } else {
                    format!("{lead} {sentence}")
                };
                plan.say = Some(Utterance::new(text, rate));
                plan.resume_from = Some(to);
                plan.llm_request = Some(self.request(PromptKind::Clarify, turn, &words, said));
            }
            Strategy::AckAndWrapUp => {
                let end = sentence_end(&words, resume);
                let rest = words[resume..end].join(" ");
                let lead = self.pick(WRAP_UP_LEADS);
                let hand = self.pick(HAND_OVER);
                let text = if rest.is_empty() { format!("{lead} {hand}") } else { format!("{lead} {rest} {hand}") };
                plan.say = Some(Utterance::new(text, rate));
                plan.yields = true;
                plan.llm_request = Some(self.request(PromptKind::WrapUp, turn, &words, said));
            }
            Strategy::YieldImmediately => {
                let options = if is_question(turn.user_text) { NEW_RESPONSES_TO_QUESTION } else { NEW_RESPONSES };
                plan.say = Some(Utterance::new(self.pick(options), rate));
                plan.yields = true;
                plan.llm_request = Some(self.request(PromptKind::NewResponse, turn, &words, said));
            }
        }
        plan
    }

    fn request(&self, kind: PromptKind, turn: &Interrupted<'_>, words: &[&str], said: usize) -> LlmRequest {
        let history = spoken_history(turn.history, &words[..said], turn.user_text);
        let unsaid = words[said..].join(" ");
        kind.template().render(&[
            ("robot_name", &self.robot_name),
            ("context", if turn.context.is_empty() { "(not given)" } else { turn.context }),
            ("history", &format_history(&history)),
            ("unsaid", &prompts::quote(&unsaid)),
            ("user_text", &prompts::quote(turn.user_text)),
        ])
    }
}

/// The conversation as it really went: earlier turns, the robot's words actually spoken in this
/// turn marked as interrupted, and the user's interruption.
pub fn spoken_history(earlier: &[Turn], spoken: &[&str], user_text: &str) -> Vec<Turn> {
    let mut h = earlier.to_vec();
    let robot = if spoken.is_empty() { INTERRUPTED.to_string() } else { format!("{} {INTERRUPTED}", spoken.join(" ")) };
    h.push(Turn { role: Role::Robot, text: robot });
    h.push(Turn { role: Role::User, text: user_text.to_string() });
    h
}

/// One line a turn, "robot: ..." / "user: ...", each text quoted as data.
pub fn format_history(turns: &[Turn]) -> String {
    turns
        .iter()
        .map(|t| {
            let who = match t.role {
                Role::Robot => "robot",
                Role::User => "user",
            };
            format!("{who}: {}", prompts::quote(&t.text))
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "Great! The flashlight is now on our list. Next, I suggest a parachute. It can be used as a shelter and for signaling.";

    #[test]
    fn resume_backs_up_to_last_punctuation() {
        let w = robot_words(TEXT);
        // "Next, I suggest [a]" : 11 words said -> resume at "I" (after "Next,")
        assert_eq!(w[resume_point(&w, 11)], "I");
        // right after "list." -> resume at "Next,"
        assert_eq!(w[resume_point(&w, 8)], "Next,");
        assert_eq!(resume_point(&w, 0), 0);
        assert_eq!(resume_point(&w, 1), 1, "'Great!' was spoken whole");
        assert_eq!(resume_point(&["no", "punctuation", "here"], 2), 0);
        assert_eq!(resume_point(&w, 999), w.len(), "said past the end: clamp");
    }

    #[test]
    fn acknowledgements_vary_and_are_seeded() {
        let mut a = Responder::new(7);
        let mut b = Responder::new(7);
        let xs: Vec<_> = (0..12).map(|_| a.acknowledgement(Intent::Agreement)).collect();
        let ys: Vec<_> = (0..12).map(|_| b.acknowledgement(Intent::Agreement)).collect();
        assert_eq!(xs, ys);
        assert!(xs.windows(2).all(|p| p[0] != p[1]));
        let distinct: std::collections::HashSet<_> = xs.iter().collect();
        assert!(distinct.len() >= 3);
        assert!(ASSISTANCE_ACKS.contains(&Responder::new(1).acknowledgement(Intent::Assistance)));
    }

    #[test]
    fn template_plans() {
        let mut r = Responder::new(1);
        let turn = Interrupted {
            context: "desert survival",
            history: &[],
            robot_text: TEXT,
            said_words: 11,
            user_text: "okay",
        };
        let w = robot_words(TEXT);
        let p = r.plan(Strategy::Continue, Some(Intent::Agreement), &turn);
        assert_eq!(p.resume_from, Some(9));
        let p = r.plan(Strategy::AckAndWrapUp, Some(Intent::Disruptive), &turn);
        let say = p.say.unwrap().text;
        assert!(say.contains("I suggest a parachute."), "{say}");
        assert!(p.yields && p.resume_from.is_none());
        let p = r.plan(Strategy::ClarifyAndContinue, Some(Intent::Clarification), &turn);
        assert!(p.say.as_ref().unwrap().text.ends_with("I suggest a parachute."));
        assert_eq!(w[p.resume_from.unwrap()], "It");
        let req = p.llm_request.unwrap();
        let user = &req.messages[1].content;
        assert!(user.contains("Next, I suggest [interrupted]"), "{user}");
        assert!(!user.contains("I suggest a parachute. It"), "history holds only spoken words");
        let p = r.plan(Strategy::YieldImmediately, Some(Intent::Disruptive), &turn);
        assert!(p.yields && p.say.is_some() && p.llm_request.is_some());
        assert!(
            r.plan(Strategy::FinishUp, None, &turn)
                == Plan {
                    strategy: Strategy::FinishUp,
                    nod: false,
                    say: None,
                    resume_from: None,
                    yields: false,
                    llm_request: None
                }
        );
    }
}
