//! Word-level text handling shared by every stage: splitting a robot utterance into the words
//! that timings and resume points count, and normalising a transcript the way an ASR would give
//! it (lower case, punctuation dropped, apostrophes and in-word hyphens kept, fillers kept).

/// Punctuation marks a resume point may back up to (the paper's "last punctuation mark").
pub const RESUME_PUNCTUATION: &[char] = &['.', ',', '!', '?', ';', ':'];

/// Disfluency fillers: kept as words in the text, but not counted as words of a backchannel.
pub const FILLERS: &[&str] = &["um", "uh", "er", "erm", "ah", "hmm", "uhm", "umm", "eh"];

/// The whitespace-separated words of a robot utterance, as spoken: the unit of `said_words`,
/// word timings and resume points.
pub fn robot_words(text: &str) -> Vec<&str> {
    text.split_whitespace().collect()
}

/// Lower-cases `word` and strips everything but letters, digits, apostrophes and inner hyphens.
/// Returns an empty string for a token of punctuation only.
pub fn normalize_word(word: &str) -> String {
    let lowered: String = word
        .chars()
        .map(|c| match c {
            '\u{2019}' | '\u{2018}' | '`' => '\'',
            _ => c,
        })
        .flat_map(char::to_lowercase)
        .filter(|c| c.is_alphanumeric() || *c == '\'' || *c == '-')
        .collect();
    lowered.trim_matches(|c| c == '\'' || c == '-').to_string()
}

/// Normalised words of a transcript: ASR-style lower case without punctuation. Hyphen-joined
/// words stay one word ("mm-hm"); dashes that mark a cut-off ("abo-") are dropped.
pub fn normalize_words(text: &str) -> Vec<String> {
    text.split(|c: char| c.is_whitespace() || c == '/' || c == '\u{2014}' || c == '\u{2013}')
        .map(normalize_word)
        .filter(|w| !w.is_empty())
        .collect()
}

/// The transcript as one normalised string, words separated by single spaces.
pub fn normalize(text: &str) -> String {
    normalize_words(text).join(" ")
}

/// Number of words in a user's speech that count for the backchannel rule: normalised words
/// other than fillers ("um yeah" is one word, "uh-huh" is one word).
pub fn counted_words(text: &str) -> usize {
    normalize_words(text).iter().filter(|w| !FILLERS.contains(&w.as_str())).count()
}

/// True when the word ends with one of [`RESUME_PUNCTUATION`], ignoring closing quotes and
/// brackets ("list.\"" ends a sentence).
pub fn ends_with_resume_punctuation(word: &str) -> bool {
    let trimmed = word.trim_end_matches(['"', '\'', ')', ']', '\u{201d}', '\u{2019}']);
    trimmed.ends_with(RESUME_PUNCTUATION)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalises_like_an_asr() {
        assert_eq!(normalize("Yeah, that's FINE!"), "yeah that's fine");
        assert_eq!(normalize("Mm-hm."), "mm-hm");
        assert_eq!(normalize("what abo-"), "what abo");
        assert_eq!(normalize("Luna\u{2019}s  list -- twelve?"), "luna's list twelve");
        assert_eq!(normalize("..."), "");
    }

    #[test]
    fn counts_words_without_fillers() {
        assert_eq!(counted_words("um yeah"), 1);
        assert_eq!(counted_words("uh-huh"), 1);
        assert_eq!(counted_words("yeah okay sure"), 3);
        assert_eq!(counted_words(""), 0);
        assert_eq!(counted_words(" , . "), 0);
    }

    #[test]
    fn resume_punctuation() {
        assert!(ends_with_resume_punctuation("list."));
        assert!(ends_with_resume_punctuation("Next,"));
        assert!(ends_with_resume_punctuation("said:\""));
        assert!(!ends_with_resume_punctuation("parachute"));
        assert!(!ends_with_resume_punctuation("-"));
    }
}
