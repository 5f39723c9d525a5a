//! Voice activity detection on acoustic frames, with hangover, and the overlap onset.
//!
//! Per frame, speech is likely when its speech-band level (250-4000 Hz, `Frame::band_db`)
//! clears an adaptive threshold: the higher of the
//! background floor (10th percentile of recent non-speech frame energies) plus `margin_db`, and
//! the level of the loud part of the background (90th percentile: the robot's own voice leaking
//! into the microphone, babble, music) plus `leak_margin_db` — and the frame is voiced, or clears
//! the threshold by `strong_db`. The robot's voice at a lower level than the user's therefore
//! raises the bar instead of passing it. A speech segment starts when `confirm` of the last
//! `confirm_window` frames are likely speech (its onset is the first of them, placed at the
//! frame's centre minus `onset_lead_s`) and ends after `hangover` frames that are not.

use crate::features::acoustic::SAMPLE_RATE;
use crate::features::acoustic::{frame_start_s, Frame, WIN};
use serde::{Deserialize, Serialize};

/// VAD thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VadConfig {
    pub margin_db: f32,
    pub leak_margin_db: f32,
    pub strong_db: f32,
    pub voicing_gate: f32,
    /// Frames of background history kept (10 ms each).
    pub history: usize,
    /// Frames at the start used only to learn the background.
    pub warmup: usize,
    pub confirm: usize,
    pub confirm_window: usize,
    pub hangover: usize,
    /// Seconds subtracted from the first speech frame's centre to place the onset.
    pub onset_lead_s: f64,
    /// Frames quieter than this (dBFS) are never speech.
    pub min_db: f32,
    /// On a confirmed start, step back over up to this many frames whose level is still
    /// within `backtrack_db` of the threshold (the weak start of a word).
    pub backtrack: usize,
    pub backtrack_db: f32,
}

impl Default for VadConfig {
    fn default() -> Self {
        VadConfig {
            margin_db: 6.0,
            leak_margin_db: 5.0,
            strong_db: 6.0,
            voicing_gate: 0.4,
            history: 200,
            warmup: 20,
            confirm: 5,
            confirm_window: 6,
            hangover: 25,
            onset_lead_s: 0.0,
            min_db: -60.0,
            backtrack: 15,
            backtrack_db: 4.0,
        }
    }
}

/// A change of speech state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "vad", rename_all = "snake_case")]
pub enum VadEvent {
    SpeechStart { frame: usize, t_s: f64 },
    SpeechEnd { frame: usize, t_s: f64 },
}

/// Streaming VAD: one call per frame, no allocation after construction.
#[derive(Debug, Clone)]
pub struct Vad {
    cfg: VadConfig,
    background: Vec<f32>,
    bg_next: usize,
    bg_len: usize,
    sorted: Vec<f32>,
    recent: Vec<bool>,
    /// Band level and threshold of the last frames, for backtracking.
    levels: Vec<(f32, f32)>,
    frame: usize,
    in_speech: bool,
    quiet_run: usize,
    threshold: f32,
}

impl Vad {
    pub fn new(cfg: VadConfig) -> Vad {
        let history = cfg.history.max(1);
        let window = cfg.confirm_window.max(cfg.confirm).max(1);
        Vad {
            background: vec![0.0; history],
            sorted: Vec::with_capacity(history),
            recent: vec![false; window],
            levels: vec![(f32::NEG_INFINITY, f32::INFINITY); 32],
            bg_next: 0,
            bg_len: 0,
            frame: 0,
            in_speech: false,
            quiet_run: 0,
            threshold: f32::INFINITY,
            cfg,
        }
    }

    /// True while inside a speech segment.
    pub fn in_speech(&self) -> bool {
        self.in_speech
    }

    /// The energy threshold now in force (dBFS).
    pub fn threshold_db(&self) -> f32 {
        self.threshold
    }

    fn percentile(&mut self, q: f32) -> f32 {
        self.sorted.clear();
        self.sorted.extend_from_slice(&self.background[..self.bg_len]);
        let k = (((self.bg_len - 1) as f32) * q).round() as usize;
        let (_, v, _) = self.sorted.select_nth_unstable_by(k, f32::total_cmp);
        *v
    }

    fn update_threshold(&mut self) {
        if self.bg_len == 0 {
            self.threshold = f32::INFINITY;
            return;
        }
        let floor = self.percentile(0.1);
        let loud = self.percentile(0.9);
        self.threshold = (floor + self.cfg.margin_db).max(loud + self.cfg.leak_margin_db);
    }

    fn learn(&mut self, energy: f32) {
        self.background[self.bg_next] = energy;
        self.bg_next = (self.bg_next + 1) % self.background.len();
        self.bg_len = (self.bg_len + 1).min(self.background.len());
    }

    /// Onset time (seconds) of a segment whose first speech frame is `i`.
    pub fn onset_time(&self, i: usize) -> f64 {
        (frame_start_s(i) + WIN as f64 / SAMPLE_RATE / 2.0 - self.cfg.onset_lead_s).max(0.0)
    }

    /// Feeds the next frame; returns whether it is likely speech and any state change.
    pub fn push(&mut self, f: &Frame) -> (bool, Option<VadEvent>) {
        let i = self.frame;
        self.frame += 1;
        if i < self.cfg.warmup {
            self.learn(f.band_db);
            self.update_threshold();
            return (false, None);
        }
        let e = f.band_db;
        let likely = f.energy_db >= self.cfg.min_db
            && e > self.threshold
            && (f.voicing >= self.cfg.voicing_gate || e > self.threshold + self.cfg.strong_db);
        let w = self.recent.len();
        self.recent[i % w] = likely;
        let nl = self.levels.len();
        self.levels[i % nl] = (e, self.threshold);
        let mut event = None;
        if self.in_speech {
            if likely {
                self.quiet_run = 0;
            } else {
                self.quiet_run += 1;
                if self.quiet_run >= self.cfg.hangover {
                    self.in_speech = false;
                    let first_quiet = i + 1 - self.quiet_run;
                    event = Some(VadEvent::SpeechEnd { frame: first_quiet, t_s: frame_start_s(first_quiet) });
                    self.quiet_run = 0;
                }
            }
        } else {
            if !likely {
                self.learn(e);
                self.update_threshold();
            }
            let filled = i + 1 - self.cfg.warmup >= w;
            let count = self.recent.iter().filter(|x| **x).count();
            if filled && count >= self.cfg.confirm {
                // the onset is the first likely frame of the window
                let mut start = (i + 1 - w..=i).find(|j| self.recent[j % w]).unwrap_or(i);
                let limit = start.saturating_sub(self.cfg.backtrack.min(nl - w - 1)).max(self.cfg.warmup);
                while start > limit {
                    let (level, thr) = self.levels[(start - 1) % nl];
                    if level > thr - self.cfg.backtrack_db {
                        start -= 1;
                    } else {
                        break;
                    }
                }
                self.in_speech = true;
                self.quiet_run = 0;
                event = Some(VadEvent::SpeechStart { frame: start, t_s: self.onset_time(start) });
            }
        }
        (likely || self.in_speech, event)
    }
}

impl Default for Vad {
    fn default() -> Self {
        Vad::new(VadConfig::default())
    }
}

/// Runs the VAD over a clip's frames; returns the events.
pub fn segments(frames: &[Frame], cfg: &VadConfig) -> Vec<VadEvent> {
    let mut vad = Vad::new(cfg.clone());
    frames.iter().filter_map(|f| vad.push(f).1).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::acoustic::frames;
    use crate::features::acoustic::tests::noise;

    fn vowel(n: usize, f0: f32, amp: f32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                (1..6)
                    .map(|h| amp / h as f32 * (2.0 * std::f32::consts::PI * f0 * h as f32 * i as f32 / 16_000.0).sin())
                    .sum()
            })
            .collect()
    }

    #[test]
    fn silence_has_no_speech() {
        let ev = segments(&frames(&vec![0.0; 48_000]), &VadConfig::default());
        assert!(ev.is_empty());
    }

    #[test]
    fn finds_a_vowel_in_noise_with_its_onset() {
        let mut x = noise(48_000, 0.01, 3);
        let v = vowel(16_000, 150.0, 0.1);
        for (i, s) in v.iter().enumerate() {
            x[16_000 + i] += s;
        }
        let ev = segments(&frames(&x), &VadConfig::default());
        let VadEvent::SpeechStart { t_s, .. } = ev[0] else { panic!("{ev:?}") };
        assert!((t_s - 1.0).abs() < 0.03, "onset {t_s}");
        assert!(matches!(ev[1], VadEvent::SpeechEnd { t_s, .. } if (t_s - 2.0).abs() < 0.05));
        assert_eq!(ev.len(), 2);
    }

    #[test]
    fn quieter_voice_in_the_background_is_not_speech() {
        // a "robot" vowel at -20 dB under a user's level, on and off over a low noise floor,
        // present from the start (the warm-up hears it), never triggers
        let mut x = noise(64_000, 0.002, 5);
        for k in 0..4 {
            let v = vowel(9_000, 210.0, 0.01);
            for (i, s) in v.iter().enumerate() {
                x[k * 16_000 + 2_000 + i] += s;
            }
        }
        let ev = segments(&frames(&x), &VadConfig::default());
        assert!(ev.is_empty(), "{ev:?}");
    }
}
