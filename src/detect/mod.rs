//! Detection: the rules that decide an overlap before (or instead of) the intent classifier —
//! wakewords, the finish-up window at the end of a turn, and the minimum elapsed time.

pub mod vad;
mod wakeword;

pub use wakeword::WakewordSpotter;

use serde::{Deserialize, Serialize};

/// Thresholds and words of the detection rules (DESIGN §2). All have the paper's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectConfig {
    /// The robot's name(s); any of them in overlapping speech makes the robot yield.
    pub robot_names: Vec<String>,
    /// Further wakewords ("stop" by default).
    pub stop_words: Vec<String>,
    /// Common ASR spellings of the wakewords ("luna" heard as "lunar", "loona").
    pub asr_spellings: Vec<String>,
    /// Less planned speech left than this (seconds) and the robot just finishes.
    pub finish_up_s: f64,
    /// Overlap earlier than this in the robot's turn (seconds) is ignored; 0 disables.
    pub min_elapsed_s: f64,
}

impl Default for DetectConfig {
    fn default() -> Self {
        DetectConfig {
            robot_names: vec!["Luna".into()],
            stop_words: vec!["stop".into()],
            asr_spellings: vec!["lunah".into(), "loona".into(), "luuna".into()],
            finish_up_s: 2.0,
            min_elapsed_s: 1.0,
        }
    }
}

/// What the detection rules make of one overlap.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "rule", rename_all = "kebab-case")]
pub enum Detection {
    /// The overlap contains a wakeword: yield at once, no classifier.
    Wakeword { word: String },
    /// Less than `finish_up_s` of planned speech left: keep talking to the end.
    FinishUp,
    /// Too early in the turn: ignore.
    TooEarly,
    /// No words in the transcript: nothing to handle, the robot keeps talking.
    NoWords,
    /// None of the rules applies: the classifier decides.
    Classify,
}

/// Applies the detection rules in the order of DESIGN §2: wakeword, finish-up, minimum elapsed.
#[derive(Debug, Clone)]
pub struct Detector {
    config: DetectConfig,
    spotter: WakewordSpotter,
}

impl Detector {
    pub fn new(config: DetectConfig) -> Detector {
        let spotter =
            WakewordSpotter::new(config.robot_names.iter().chain(&config.stop_words).chain(&config.asr_spellings));
        Detector { config, spotter }
    }

    pub fn config(&self) -> &DetectConfig {
        &self.config
    }

    /// The wakeword heard in `transcript`, if any (whole words, case and punctuation ignored).
    pub fn wakeword(&self, transcript: &str) -> Option<String> {
        self.spotter.find(transcript)
    }

    /// True when planned speech left is inside the finish-up window.
    pub fn in_finish_up(&self, remaining_s: f64) -> bool {
        remaining_s < self.config.finish_up_s
    }

    /// True when the overlap came too early in the turn to handle.
    pub fn too_early(&self, elapsed_s: f64) -> bool {
        elapsed_s < self.config.min_elapsed_s
    }

    /// The rule that decides this overlap, or [`Detection::Classify`].
    pub fn detect(&self, transcript: &str, elapsed_s: f64, remaining_s: f64) -> Detection {
        if let Some(word) = self.wakeword(transcript) {
            return Detection::Wakeword { word };
        }
        if self.in_finish_up(remaining_s) {
            return Detection::FinishUp;
        }
        if self.too_early(elapsed_s) {
            return Detection::TooEarly;
        }
        if crate::features::text::normalize_words(transcript).is_empty() {
            return Detection::NoWords;
        }
        Detection::Classify
    }
}

impl Default for Detector {
    fn default() -> Self {
        Detector::new(DetectConfig::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_order_and_boundaries() {
        let d = Detector::default();
        assert_eq!(d.detect("Luna, stop", 0.2, 0.5), Detection::Wakeword { word: "luna".into() });
        assert_eq!(d.detect("what about water", 3.0, 1.99), Detection::FinishUp);
        assert_eq!(d.detect("what about water", 3.0, 2.0), Detection::Classify);
        assert_eq!(d.detect("what about water", 0.99, 5.0), Detection::TooEarly);
        assert_eq!(d.detect("what about water", 1.0, 5.0), Detection::Classify);
        assert_eq!(d.detect("  ...  ", 3.0, 5.0), Detection::NoWords);
    }

    #[test]
    fn min_elapsed_zero_disables() {
        let d = Detector::new(DetectConfig { min_elapsed_s: 0.0, ..DetectConfig::default() });
        assert_eq!(d.detect("what", 0.0, 5.0), Detection::Classify);
    }

    #[test]
    fn thresholds_are_configurable() {
        let d = Detector::new(DetectConfig {
            finish_up_s: 3.0,
            robot_names: vec!["Pepper".into()],
            ..DetectConfig::default()
        });
        assert_eq!(d.detect("hey", 3.0, 2.5), Detection::FinishUp);
        assert!(matches!(d.detect("pepper wait", 3.0, 9.0), Detection::Wakeword { .. }));
        assert_eq!(d.detect("luna wait", 3.0, 9.0), Detection::Classify);
    }
}
