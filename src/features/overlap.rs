//! How the user's words relate to the robot's: the cue that tells a user who completes the
//! robot's sentence (assistance: the words it was about to say) from one who repeats what it
//! just said to query it (clarification) or talks about something else (disruptive).
//!
//! All on normalised words ([`normalize_words`]), fillers left out of the user's words; fixed
//! scales so that another runtime can reproduce them:
//! 0. share of the user's words found in the last [`TAIL`] words the robot said;
//! 1. share found in the next [`HEAD`] words it had yet to say;
//! 2. share found in the last `4 * TAIL` words it said (the sentence or two before);
//! 3. length of the common prefix of the user's words and the unsaid words, / 3, at most 1
//!    (the user says the robot's next words);
//! 4. longest run of consecutive user words that occurs in the said tail, / 3, at most 1
//!    (the user echoes a phrase);
//! 5. longest run that occurs in the unsaid head, / 3, at most 1.
//!
//! All zero when the user said no counted word.

use super::text::{normalize_parts, normalize_words, FILLERS};

/// Number of overlap features.
pub const N_OVERLAP: usize = 6;
/// Said words the tail features look at.
pub const TAIL: usize = 10;
/// Unsaid words the head features look at.
pub const HEAD: usize = 6;

/// The names of the features on their scales, in order (for the model's feature recipe).
pub const NAMES: [&str; N_OVERLAP] = [
    "user_in_said_tail10_share",
    "user_in_unsaid_head6_share",
    "user_in_said_last40_share",
    "prefix_of_unsaid/3",
    "run_in_said_tail10/3",
    "run_in_unsaid_head6/3",
];

/// Longest run of consecutive `user` words that appears as consecutive words of `robot`.
fn longest_run(user: &[String], robot: &[String]) -> usize {
    let mut best = 0;
    for i in 0..user.len() {
        for j in 0..robot.len() {
            let mut k = 0;
            while i + k < user.len() && j + k < robot.len() && user[i + k] == robot[j + k] {
                k += 1;
            }
            best = best.max(k);
        }
    }
    best
}

/// The overlap features of one interruption: `said` and `unsaid` are the robot's words as spoken
/// (before and after the user started), `user_text` the transcript.
pub fn overlap_features(user_text: &str, said: &[&str], unsaid: &[&str]) -> [f32; N_OVERLAP] {
    let user: Vec<String> = normalize_words(user_text).into_iter().filter(|w| !FILLERS.contains(&w.as_str())).collect();
    if user.is_empty() {
        return [0.0; N_OVERLAP];
    }
    let said = normalize_parts(&said[said.len().saturating_sub(TAIL * 4)..]);
    let tail = &said[said.len().saturating_sub(TAIL)..];
    let unsaid = normalize_parts(&unsaid[..unsaid.len().min(HEAD * 2)]);
    let head = &unsaid[..unsaid.len().min(HEAD)];
    let share = |set: &[String]| user.iter().filter(|w| set.contains(w)).count() as f32 / user.len() as f32;
    let prefix = user.iter().zip(&unsaid).take_while(|(u, r)| u == r).count();
    let scaled = |n: usize| (n as f32 / 3.0).min(1.0);
    [
        share(tail),
        share(head),
        share(&said),
        scaled(prefix),
        scaled(longest_run(&user, tail)),
        scaled(longest_run(&user, head)),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn split(s: &str) -> Vec<&str> {
        s.split_whitespace().collect()
    }

    #[test]
    fn completion_echo_and_unrelated() {
        let said = split("Most executions in the United States use");
        let unsaid = split("lethal injection, but many prisons have struggled to get the drugs.");
        // the user says the robot's next words: assistance
        let f = overlap_features("Lethal injection", &said, &unsaid);
        assert_eq!(f, [0.0, 1.0, 0.0, 2.0 / 3.0, 0.0, 2.0 / 3.0]);
        // the user echoes the said tail: a query about it
        let f = overlap_features("um, the United States?", &said, &unsaid);
        assert_eq!(f[0], 1.0);
        assert_eq!(f[1], 0.0);
        assert_eq!(f[4], 1.0);
        assert_eq!(f[3], 0.0);
        // unrelated words and an empty transcript
        assert_eq!(overlap_features("can we stop for lunch", &said, &unsaid), [0.0; N_OVERLAP]);
        assert_eq!(overlap_features("uh", &said, &unsaid), [0.0; N_OVERLAP]);
        assert_eq!(overlap_features("yes", &[], &[]), [0.0; N_OVERLAP]);
    }

    #[test]
    fn shares_count_only_the_tail_and_head() {
        let said: Vec<String> = (0..30).map(|i| format!("w{i}")).collect();
        let said: Vec<&str> = said.iter().map(String::as_str).collect();
        // w0 is said but far before the tail; w25 is in the tail
        let f = overlap_features("w0 w25", &said, &[]);
        assert_eq!((f[0], f[2]), (0.5, 1.0));
        assert!(f.iter().all(|v| (0.0..=1.0).contains(v)));
    }
}
