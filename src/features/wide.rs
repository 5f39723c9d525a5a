//! The sparse features of the student's linear companion (`wide.json` of a model directory): the
//! evidence a bag-of-features linear model reads best, as named strings, so that another runtime
//! can reproduce them from this list alone.
//!
//! All on normalised words ([`normalize_words`]; fillers kept), recipe `v1`:
//! - `u:W` each distinct word of the user (and `u:?` when the transcript has a `?`, the same
//!   rule as the student's `?` token), `ub:A_B` each pair of consecutive user words (the `?`
//!   counts as the last word);
//! - `first:W`, `last:W` the user's first and last word, `len:N` the number of user words (at
//!   most 8), or `empty` when the user said no word;
//! - `s:W` each of the last [`SAID`] words the robot said, `n:W` each of the next [`UNSAID`]
//!   words it had yet to say, `said_q` when the last said word ends with a `?`;
//! - `ov:N` how many user words are anywhere in the robot's utterance (at most 5), `ovs:N` in its
//!   last [`TAIL`] said words and `ovn:N` in its next [`UNSAID`] words (at most 4 each);
//! - `rem:N` whole seconds of planned speech left (at most 6).
//!
//! A feature counts once per interruption, whatever its number of occurrences.

use super::text::{normalize_parts, normalize_words};

/// The name of this feature recipe (kept in `config.json`, so that a model trained on another
/// recipe is not fed this one).
pub const RECIPE: &str = "bargein-wide v1 (src/features/wide.rs)";
/// Said words the `s:` features look at.
pub const SAID: usize = 6;
/// Said words the `ovs:` count looks at.
pub const TAIL: usize = 10;
/// Unsaid words the `n:` features and the `ovn:` count look at.
pub const UNSAID: usize = 6;

/// The features of one interruption, sorted and without repeats. `said` and `unsaid` are the
/// robot's words as spoken (the unit of `said_words`), `remaining_s` its planned speech left.
pub fn wide_features(user_text: &str, said: &[&str], unsaid: &[&str], remaining_s: f64) -> Vec<String> {
    let mut user = normalize_words(user_text);
    if user_text.contains('?') {
        user.push("?".into());
    }
    let said_words = normalize_parts(said);
    let unsaid_words = normalize_parts(unsaid);
    let head: Vec<&String> = unsaid_words.iter().take(UNSAID).collect();
    let tail: Vec<&String> = said_words.iter().rev().take(TAIL).collect();
    let mut f: Vec<String> = user.iter().map(|w| format!("u:{w}")).collect();
    f.extend(user.windows(2).map(|p| format!("ub:{}_{}", p[0], p[1])));
    match (user.first(), user.last()) {
        (Some(a), Some(b)) => {
            f.push(format!("first:{a}"));
            f.push(format!("last:{b}"));
            f.push(format!("len:{}", user.len().min(8)));
        }
        _ => f.push("empty".into()),
    }
    f.extend(said_words.iter().rev().take(SAID).map(|w| format!("s:{w}")));
    f.extend(head.iter().map(|w| format!("n:{w}")));
    if said.last().is_some_and(|w| w.trim_end_matches(['"', '\'', ')', '\u{201d}']).ends_with('?')) {
        f.push("said_q".into());
    }
    let anywhere = user.iter().filter(|w| said_words.contains(w) || unsaid_words.contains(w));
    f.push(format!("ov:{}", anywhere.count().min(5)));
    f.push(format!("ovs:{}", user.iter().filter(|w| tail.contains(w)).count().min(4)));
    f.push(format!("ovn:{}", user.iter().filter(|w| head.contains(w)).count().min(4)));
    f.push(format!("rem:{}", (remaining_s.max(0.0) as usize).min(6)));
    f.sort();
    f.dedup();
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words(s: &str) -> Vec<&str> {
        s.split_whitespace().collect()
    }

    #[test]
    fn features_of_an_echo_question() {
        let said = words("The next available appointment is in three weeks.");
        let unsaid = words("Would you like me to book it now, or wait for a cancellation?");
        let f = wide_features("Three weeks? That's way too long.", &said, &unsaid, 4.6);
        for want in [
            "u:three",
            "u:?",
            "ub:three_weeks",
            "ub:long_?",
            "first:three",
            "last:?",
            "len:7",
            "s:weeks",
            "s:in",
            "n:would",
            "n:book",
            "ov:2",
            "ovs:2",
            "ovn:0",
            "rem:4",
        ] {
            assert!(f.contains(&want.to_string()), "{want} missing from {f:?}");
        }
        // six said words, not seven; no said question; sorted without repeats
        assert!(!f.contains(&"s:next".to_string()) && !f.contains(&"said_q".to_string()));
        assert!(f.windows(2).all(|p| p[0] < p[1]));
    }

    #[test]
    fn empty_user_and_a_said_question() {
        let said = words("Shall I book one?");
        let f = wide_features("", &said, &[], 0.0);
        assert_eq!(
            f,
            ["empty", "ov:0", "ovn:0", "ovs:0", "rem:0", "s:book", "s:i", "s:one", "s:shall", "said_q"]
                .map(String::from)
                .to_vec()
        );
    }

    #[test]
    fn overlap_counts_the_whole_utterance() {
        let said = words("one two three four five six seven eight nine ten eleven twelve");
        let unsaid = words("a b c d e f g h i j k l m n extinction");
        let f = wide_features("twelve one extinction", &said, &unsaid, 9.5);
        // twelve is in the tail, one only further back, extinction only far ahead
        assert!(f.contains(&"ov:3".to_string()), "{f:?}");
        assert!(
            f.contains(&"ovs:1".to_string()) && f.contains(&"ovn:0".to_string()) && f.contains(&"rem:6".to_string())
        );
    }
}
