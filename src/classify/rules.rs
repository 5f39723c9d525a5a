//! A transparent rule-based classifier: lexicons of backchannels, agreement, question and
//! disagreement cues, plus the overlap between the user's words and what the robot said or was
//! about to say. It is the floor every learned model is compared to, and the classifier used when
//! no model is available. Every rule adds a fixed score to one intent; the scores go through a
//! softmax.

use super::{Classifier, ClassifyError, Input, Probs};
use crate::features::text::{normalize_word, normalize_words, FILLERS};

const BACKCHANNELS: &[&str] = &[
    "yeah",
    "yes",
    "yep",
    "yup",
    "ya",
    "yah",
    "okay",
    "ok",
    "mm-hm",
    "mhm",
    "mm",
    "mmhm",
    "uh-huh",
    "uh-hum",
    "uhhum",
    "right",
    "sure",
    "alright",
    "cool",
    "nice",
    "great",
    "good",
    "exactly",
    "true",
    "totally",
    "absolutely",
    "definitely",
    "fine",
    "perfect",
    "gotcha",
    "wow",
    "oh",
    "ah",
    "aha",
    "indeed",
    "correct",
    "agreed",
    "i",
    "see",
    "got",
    "it",
    "huh-uh",
];

const AGREEMENT_PHRASES: &[&str] = &[
    "good idea",
    "great idea",
    "makes sense",
    "make sense",
    "sounds good",
    "sounds great",
    "sounds fine",
    "i agree",
    "agree with",
    "go on",
    "keep going",
    "go ahead",
    "carry on",
    "that's fine",
    "thats fine",
    "that's right",
    "thats right",
    "that's true",
    "fair enough",
    "i like that",
    "i like it",
    "love that",
    "no yeah",
    "no no that's",
    "of course",
    "for sure",
    "i see",
    "that works",
    "works for me",
    "good point",
    "you're right",
    "youre right",
    "i'm with you",
    "i'll take",
    "i'm writing",
    "writing that down",
    "noted",
    "continue",
    "got it",
    "that's good",
    "not bad",
    "oh nice",
    "oh cool",
    "me too",
];

const DISRUPT_START: &[&str] = &[
    "no", "nope", "nah", "but", "wait", "stop", "actually", "hold", "hang", "enough", "listen", "look", "skip", "next",
    "instead", "forget", "never", "except", "however", "although",
];

const DISRUPT_PHRASES: &[&str] = &[
    "i don't think",
    "i dont think",
    "i disagree",
    "don't agree",
    "dont agree",
    "we don't have",
    "we dont have",
    "no time",
    "hurry",
    "move on",
    "let's",
    "lets",
    "can we",
    "could we",
    "can you",
    "could you",
    "i want",
    "i need",
    "i'd rather",
    "tell me",
    "what about",
    "how about",
    "what do you think",
    "never mind",
    "nevermind",
    "forget it",
    "not now",
    "that's wrong",
    "thats wrong",
    "not true",
    "i think we should",
    "we should",
    "let me",
    "hold on",
    "hang on",
    "shut up",
    "be quiet",
    "too long",
    "just tell",
    "skip it",
    "not that",
    "rather than",
    "instead of",
    "doesn't matter",
    "who cares",
    "whatever",
    "i'm done",
];

const REPEAT_REQUESTS: &[&str] = &[
    "sorry",
    "pardon",
    "come again",
    "say that again",
    "say again",
    "what was that",
    "repeat",
    "didn't catch",
    "didnt catch",
    "didn't hear",
    "didnt hear",
    "what did you say",
    "you said",
    "did you say",
    "do you mean",
    "you mean",
    "what does",
    "what's that mean",
    "what is that",
    "meaning",
];

const WH_WORDS: &[&str] = &["what", "which", "who", "whom", "whose", "where", "when", "why", "how", "huh"];

const AUX_WORDS: &[&str] = &[
    "is", "are", "was", "were", "do", "does", "did", "can", "could", "would", "should", "will", "shall", "have", "has",
    "may", "isn't", "aren't", "don't", "doesn't", "didn't", "wasn't",
];

const HESITATIONS: &[&str] =
    &["um", "uh", "er", "erm", "umm", "uhm", "called", "the", "a", "an", "like", "what's", "whats"];

const STOPWORDS: &[&str] = &[
    "the", "a", "an", "and", "or", "of", "to", "in", "on", "at", "for", "with", "is", "are", "was", "were", "be", "it",
    "its", "it's", "that", "this", "these", "those", "i", "you", "we", "they", "he", "she", "me", "my", "your", "our",
    "so", "do", "does", "did", "what", "which", "who", "how", "why", "when", "where", "yeah", "yes", "no", "not", "oh",
    "okay", "ok", "just", "like", "about", "then", "there", "here", "can", "could", "would", "should", "will", "um",
    "uh", "er", "hmm", "right", "sure", "really", "mean", "one", "some", "any", "but", "if", "as", "by", "from", "up",
    "out", "have", "has", "had", "get", "got", "go", "well", "all", "very", "too", "also", "more", "than", "thing",
    "things", "that's", "what's", "i'm", "don't", "is", "be",
];

/// The rule-based classifier. Its weights are fixed, documented constants.
#[derive(Debug, Clone, Default)]
pub struct RulesClassifier;

fn contains_phrase(text: &str, phrase: &str) -> bool {
    // whole-word phrase match on the normalised, space-joined transcript
    let padded = format!(" {text} ");
    padded.contains(&format!(" {phrase} "))
}

fn content_words(words: &[String]) -> Vec<&str> {
    words.iter().map(String::as_str).filter(|w| !STOPWORDS.contains(w) && !FILLERS.contains(w) && w.len() > 1).collect()
}

/// Crude stem so that "items" matches "item" and "flashlights" matches "flashlight".
fn stem(w: &str) -> &str {
    w.strip_suffix("'s")
        .or_else(|| w.strip_suffix("es").filter(|s| s.len() > 3))
        .or_else(|| w.strip_suffix('s').filter(|s| s.len() > 2))
        .unwrap_or(w)
}

impl RulesClassifier {
    /// The unnormalised scores of the four intents (in `Intent::ALL` order).
    pub fn scores(&self, input: &Input<'_>) -> [f32; 4] {
        const AGR: usize = 0;
        const ASS: usize = 1;
        const CLA: usize = 2;
        const DIS: usize = 3;
        // disruptive is the most common intent in the paper's study
        let mut s = [0.0f32, -0.5, 0.0, 0.5];

        // two-token spellings of one-word backchannels ("uh huh", "mm hm")
        let mut words = normalize_words(input.user_text);
        for i in (1..words.len()).rev() {
            let pair = format!("{} {}", words[i - 1], words[i]);
            if matches!(pair.as_str(), "uh huh" | "mm hm" | "mm hmm" | "uh hum" | "m hm") {
                words[i - 1] = "uh-huh".into();
                words.remove(i);
            }
        }
        let core: Vec<&str> = words.iter().map(String::as_str).filter(|w| !FILLERS.contains(w)).collect();
        if core.is_empty() {
            s[AGR] += 1.0;
            return s;
        }
        let joined = core.join(" ");
        let first = core[0];
        let raw = input.user_text.trim();
        let is_question = raw.ends_with('?')
            || raw.contains("? ")
            || WH_WORDS.contains(&first)
            || (AUX_WORDS.contains(&first) && core.len() >= 2);

        // pure backchannel ("yeah", "mm-hm", "okay sure")
        let all_backchannel = core.iter().all(|w| BACKCHANNELS.contains(w));
        let impatient = core.len() >= 2
            && core.windows(2).any(|p| p[0] == p[1] && matches!(p[0], "okay" | "ok" | "alright" | "fine" | "yes"));
        if impatient {
            s[DIS] += 3.0;
        } else if all_backchannel && core.len() <= 4 && !is_question {
            s[AGR] += 3.5;
        }

        let agreement_hits = AGREEMENT_PHRASES.iter().filter(|p| contains_phrase(&joined, p)).count();
        if agreement_hits > 0 && !impatient {
            s[AGR] += 2.0 + 0.5 * agreement_hits.min(3) as f32;
        }
        // "got it, next": closing the topic
        if (contains_phrase(&joined, "got it") || contains_phrase(&joined, "okay"))
            && (contains_phrase(&joined, "next") || contains_phrase(&joined, "move on"))
        {
            s[DIS] += 3.0;
            s[AGR] -= 2.0;
        }

        let bare_no = matches!(first, "no" | "nope" | "nah")
            && !core
                .iter()
                .skip(1)
                .take(3)
                .any(|w| matches!(*w, "yeah" | "yes" | "that's" | "thats" | "fine" | "problem" | "worries"));
        if bare_no {
            s[DIS] += 3.0;
        } else if DISRUPT_START.contains(&first) && !matches!(first, "no" | "nope" | "nah") {
            s[DIS] += 2.0;
        }
        if core.iter().take(3).any(|w| *w == "but") {
            s[DIS] += 1.5;
        }
        let disrupt_hits = DISRUPT_PHRASES.iter().filter(|p| contains_phrase(&joined, p)).count();
        s[DIS] += 1.5 * disrupt_hits.min(3) as f32;

        let repeat_hits = REPEAT_REQUESTS.iter().filter(|p| contains_phrase(&joined, p)).count();
        if repeat_hits > 0 {
            s[CLA] += 2.5 + 0.5 * repeat_hits.min(2) as f32;
        }

        // lexical overlap with the robot's said and unsaid words
        let said: Vec<String> = input.said.iter().map(|w| normalize_word(w)).collect();
        let unsaid_head: Vec<String> = input.unsaid.iter().take(12).map(|w| normalize_word(w)).collect();
        let said_stems: Vec<&str> = said.iter().map(|w| stem(w)).collect();
        let unsaid_stems: Vec<&str> = unsaid_head.iter().map(|w| stem(w)).collect();
        let content = content_words(&words);
        let n_content = content.len().max(1) as f32;
        let in_said = content.iter().filter(|w| said_stems.contains(&stem(w))).count() as f32;
        let in_unsaid =
            content.iter().filter(|w| unsaid_stems.contains(&stem(w)) && !said_stems.contains(&stem(w))).count() as f32;

        if is_question {
            s[CLA] += 1.5;
            if !content.is_empty() && in_said / n_content >= 0.5 {
                // a question about what was just said
                s[CLA] += 2.0;
                if core.len() <= 3 {
                    s[CLA] += 1.0; // echo question: "twelve?"
                }
            } else if content.len() >= 2 && in_said == 0.0 && in_unsaid == 0.0 {
                // a question that brings a new item or topic
                s[DIS] += 1.5;
            }
        } else {
            if in_unsaid > 0.0 && in_unsaid / n_content >= 0.5 {
                s[ASS] += 3.0; // completes what the robot was about to say
            }
            let hesitating = said.iter().rev().take(2).any(|w| HESITATIONS.contains(&w.as_str()))
                || input.said.last().is_some_and(|w| w.ends_with("...") || w.ends_with('-'));
            if hesitating && !content.is_empty() && core.len() <= 5 && !bare_no {
                s[ASS] += 2.5; // supplies the word the robot is searching for
            }
            if core.len() >= 6 && agreement_hits == 0 {
                s[DIS] += 1.0; // a longer statement of one's own
            }
        }
        s
    }
}

impl Classifier for RulesClassifier {
    fn name(&self) -> &str {
        "rules"
    }

    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        Ok(Probs::from_logits(self.scores(input)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::Intent;
    use crate::features::text::robot_words;

    fn top(robot: &str, said: usize, user: &str) -> Intent {
        let words = robot_words(robot);
        let input = Input {
            context: "",
            history: &[],
            said: &words[..said],
            unsaid: &words[said..],
            user_text: user,
            elapsed_s: said as f64 / 3.0,
            remaining_s: (words.len() - said) as f64 / 3.0,
            acoustic: None,
        };
        RulesClassifier.classify(&input).unwrap().top().0
    }

    const R: &str = "We should take the parachute. It gives shade and we can use twelve square \
                     metres of it as a shelter, and the, um, what's it called, the compass next.";

    #[test]
    fn textbook_cases() {
        assert_eq!(top(R, 5, "yeah"), Intent::Agreement);
        assert_eq!(top(R, 5, "mm-hm"), Intent::Agreement);
        assert_eq!(top(R, 5, "no yeah that's fine"), Intent::Agreement);
        assert_eq!(top(R, 5, "no"), Intent::Disruptive);
        assert_eq!(top(R, 5, "right, but what about water"), Intent::Disruptive);
        assert_eq!(top(R, 13, "twelve?"), Intent::Clarification);
        assert_eq!(top(R, 5, "sorry what"), Intent::Clarification);
        assert_eq!(top(R, 5, "okay okay"), Intent::Disruptive);
        assert_eq!(top(R, 5, "go on"), Intent::Agreement);
        assert_eq!(top(R, 5, "got it next"), Intent::Disruptive);
        assert_eq!(top(R, 24, "compass"), Intent::Assistance);
    }
}
