//! Where the robot is in its utterance: words said and planned speech left, from per-word
//! timings when the host gives them, else from the speaking rate.

/// Default speaking rate: 3.0 words per second, about 180 words per minute.
pub const DEFAULT_WORDS_PER_S: f64 = 3.0;

/// Timing of the robot's speech within one turn.
#[derive(Debug, Clone, PartialEq)]
pub enum SpeechClock {
    /// Constant speaking rate, words per second.
    Rate(f64),
    /// Start time of each word, in seconds from the start of the turn (non-decreasing), and the
    /// end time of the last word.
    WordTimes { starts: Vec<f64>, end: f64 },
}

impl SpeechClock {
    /// Words fully or partly spoken `elapsed_s` seconds into the turn (a word counts once it has
    /// started), at most `total_words`.
    pub fn said_words(&self, elapsed_s: f64, total_words: usize) -> usize {
        if elapsed_s.is_nan() || elapsed_s <= 0.0 {
            return 0;
        }
        match self {
            SpeechClock::Rate(rate) => {
                let n = (elapsed_s * rate).round();
                (n.max(0.0) as usize).min(total_words)
            }
            SpeechClock::WordTimes { starts, .. } => {
                starts.iter().take_while(|&&s| s < elapsed_s).count().min(total_words)
            }
        }
    }

    /// Planned speech left after `said` words have been spoken at `elapsed_s`.
    pub fn remaining_s(&self, elapsed_s: f64, said: usize, total_words: usize) -> f64 {
        match self {
            SpeechClock::Rate(rate) => total_words.saturating_sub(said) as f64 / rate,
            SpeechClock::WordTimes { end, .. } => (end - elapsed_s.max(0.0)).max(0.0),
        }
    }

    /// Seconds from the start of the turn at which word `index` starts.
    pub fn word_start(&self, index: usize) -> f64 {
        match self {
            SpeechClock::Rate(rate) => index as f64 / rate,
            SpeechClock::WordTimes { starts, end } => starts.get(index).copied().unwrap_or(*end),
        }
    }

    /// Duration of the whole utterance.
    pub fn duration(&self, total_words: usize) -> f64 {
        match self {
            SpeechClock::Rate(rate) => total_words as f64 / rate,
            SpeechClock::WordTimes { end, .. } => *end,
        }
    }
}

/// Estimated seconds to speak `words` words at `rate` words per second.
pub fn speaking_time(words: usize, rate: f64) -> f64 {
    words as f64 / rate
}

/// Number of timing features.
pub const N_TIMING: usize = 6;

/// The timing features of one interruption, on fixed scales: elapsed s / 10, remaining s / 10,
/// overlap duration s / 3 (0 when unknown), user word count / 10, robot speaking rate words/s / 3,
/// fraction of the robot's words already said.
pub fn timing_features(
    elapsed_s: f64,
    remaining_s: f64,
    overlap_s: Option<f64>,
    user_words: usize,
    words_per_s: f64,
    said_words: usize,
    total_words: usize,
) -> [f32; N_TIMING] {
    let clip = |x: f64| x.clamp(0.0, 100.0) as f32;
    [
        clip(elapsed_s / 10.0),
        clip(remaining_s / 10.0),
        clip(overlap_s.unwrap_or(0.0) / 3.0),
        clip(user_words as f64 / 10.0),
        clip(words_per_s / 3.0),
        if total_words == 0 { 0.0 } else { said_words as f32 / total_words as f32 },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_clock() {
        let c = SpeechClock::Rate(3.0);
        assert_eq!(c.said_words(2.0, 20), 6);
        assert_eq!(c.said_words(100.0, 20), 20);
        assert_eq!(c.said_words(-1.0, 20), 0);
        assert!((c.remaining_s(2.0, 6, 20) - 14.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn word_time_clock() {
        let c = SpeechClock::WordTimes { starts: vec![0.0, 0.4, 0.9, 1.5], end: 2.0 };
        assert_eq!(c.said_words(0.5, 4), 2);
        assert_eq!(c.said_words(0.4, 4), 1);
        assert!((c.remaining_s(0.5, 2, 4) - 1.5).abs() < 1e-12);
        assert_eq!(c.word_start(2), 0.9);
        assert_eq!(c.word_start(9), 2.0);
    }
}
