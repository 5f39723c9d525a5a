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

/// The normalised words of a list of words as spoken (a robot's said or unsaid words): each
/// normalised as by [`normalize_words`], in order.
pub fn normalize_parts(parts: &[&str]) -> Vec<String> {
    parts.iter().flat_map(|w| normalize_words(w)).collect()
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

/// Seeded synthetic ASR noise at word error rate `wer` (0..1): each word is, with probability
/// `wer`, substituted (60%: a letter dropped, doubled or changed, as a misrecognition), deleted
/// (25%) or followed by an inserted short word (15%: "uh", "um", "the", "a", "and"); case and
/// punctuation are always lost when `wer > 0`, as many recognisers give them.
pub fn asr_noise(text: &str, wer: f64, rng: &mut impl rand::Rng) -> String {
    if wer <= 0.0 {
        return text.to_string();
    }
    const INSERTS: &[&str] = &["uh", "um", "the", "a", "and"];
    const VOWELS: &[char] = &['a', 'e', 'i', 'o', 'u'];
    let mut out: Vec<String> = Vec::new();
    for w in normalize_words(text) {
        if !rng.random_bool(wer.min(1.0)) {
            out.push(w);
            continue;
        }
        let op = rng.random::<f64>();
        if op < 0.6 {
            let mut chars: Vec<char> = w.chars().collect();
            let i = rng.random_range(0..chars.len());
            match rng.random_range(0..3) {
                0 if chars.len() > 1 => {
                    chars.remove(i);
                }
                1 => chars.insert(i, chars[i]),
                _ => chars[i] = VOWELS[rng.random_range(0..VOWELS.len())],
            }
            out.push(chars.into_iter().collect());
        } else if op < 0.85 {
            // deleted
        } else {
            out.push(w);
            out.push(INSERTS[rng.random_range(0..INSERTS.len())].to_string());
        }
    }
    out.join(" ")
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

    #[test]
    fn asr_noise_is_seeded_and_scales_with_wer() {
        use rand::SeedableRng;
        let text = "Could you tell me how many of the twelve items we still need to pick, please?";
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut b = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        assert_eq!(asr_noise(text, 0.3, &mut a), asr_noise(text, 0.3, &mut b));
        assert_eq!(asr_noise(text, 0.0, &mut a), text);
        let clean = normalize_words(text);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let changed = |wer: f64, rng: &mut rand_chacha::ChaCha8Rng| {
            (0..200)
                .map(|_| {
                    let noisy = normalize_words(&asr_noise(text, wer, rng));
                    clean.iter().zip(&noisy).filter(|(x, y)| x != y).count() + clean.len().abs_diff(noisy.len())
                })
                .sum::<usize>()
        };
        let (low, high) = (changed(0.05, &mut rng), changed(0.3, &mut rng));
        assert!(high > 3 * low, "{low} vs {high}");
        assert_eq!(asr_noise("Hello, World!", 1e-9, &mut rng), "hello world");
    }
}
