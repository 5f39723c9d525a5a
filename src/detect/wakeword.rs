//! Wakeword spotting in a transcript: whole words only, case- and punctuation-insensitive,
//! multi-word wakewords ("hey robot") matched as word sequences.

use crate::features::text::normalize_words;

/// Finds configured wakewords in transcripts.
#[derive(Debug, Clone, Default)]
pub struct WakewordSpotter {
    /// Each wakeword as its normalised words.
    phrases: Vec<Vec<String>>,
}

impl WakewordSpotter {
    pub fn new<I, S>(words: I) -> WakewordSpotter
    where
        I: IntoIterator<Item = S>,
        S: AsRef<str>,
    {
        let mut phrases: Vec<Vec<String>> =
            words.into_iter().map(|w| normalize_words(w.as_ref())).filter(|p| !p.is_empty()).collect();
        phrases.sort();
        phrases.dedup();
        WakewordSpotter { phrases }
    }

    /// The first wakeword (in the transcript's word order) that occurs as whole words, joined by
    /// spaces; possessives count ("luna's" is "luna").
    pub fn find(&self, transcript: &str) -> Option<String> {
        let words: Vec<String> = normalize_words(transcript)
            .into_iter()
            .map(|w| w.strip_suffix("'s").map(str::to_string).unwrap_or(w))
            .collect();
        for start in 0..words.len() {
            for phrase in &self.phrases {
                if words.len() - start >= phrase.len() && words[start..start + phrase.len()] == phrase[..] {
                    return Some(phrase.join(" "));
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spotter() -> WakewordSpotter {
        WakewordSpotter::new(["Luna", "stop", "hey robot"])
    }

    #[test]
    fn whole_words_any_case_and_punctuation() {
        let s = spotter();
        assert_eq!(s.find("LUNA, what about water?").as_deref(), Some("luna"));
        assert_eq!(s.find("okay... Stop!").as_deref(), Some("stop"));
        assert_eq!(s.find("luna's pick is odd").as_deref(), Some("luna"));
        assert_eq!(s.find("hey, robot").as_deref(), Some("hey robot"));
    }

    #[test]
    fn not_inside_other_words() {
        let s = spotter();
        assert_eq!(s.find("lunatic idea"), None);
        assert_eq!(s.find("the lunar module"), None);
        assert_eq!(s.find("unstoppable"), None);
        assert_eq!(s.find("bus stops here"), None);
        assert_eq!(s.find("hey robots"), None);
        assert_eq!(s.find(""), None);
    }
}
