//! The session's microphone path: audio chunks in, speech onsets and ends out (the VAD), and
//! the acoustic summary of the current stretch of speech for the classifier.

use crate::detect::vad::{Vad, VadConfig, VadEvent};
use crate::features::acoustic::{frame_start_s, Frame, FrameExtractor};
use crate::features::audio::Resampler16k;
use crate::features::summary::{summarize, AcousticSummary};
use std::collections::VecDeque;

/// Longest chunk accepted in one event, seconds.
pub const MAX_CHUNK_S: f64 = 10.0;
/// Frames of one stretch of speech kept for its summary (10 s at 100 frames per second).
const MAX_SEGMENT_FRAMES: usize = 1000;
/// Frames kept from before an onset was confirmed (the VAD backtracks to the true onset).
const LOOKBACK: usize = 64;

/// A change of the user's speech state, in host time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SpeechChange {
    Started { t: f64 },
    Ended { t: f64 },
}

/// Streaming VAD and features over the host's microphone chunks. The chunks are taken to be
/// contiguous: the first chunk's `t` anchors the stream, later times follow the sample count.
pub struct AudioFront {
    rate: u32,
    resampler: Option<Resampler16k>,
    fx: FrameExtractor,
    vad: Vad,
    t0: f64,
    frames_seen: usize,
    lookback: VecDeque<(usize, Frame)>,
    segment: Vec<Frame>,
    in_segment: bool,
    buf16: Vec<f32>,
    frames: Vec<Frame>,
}

impl AudioFront {
    pub fn new(t0: f64, rate: u32, vad: VadConfig) -> Result<AudioFront, String> {
        let resampler = if rate == 16_000 { None } else { Some(Resampler16k::new(rate).map_err(|e| e.to_string())?) };
        Ok(AudioFront {
            rate,
            resampler,
            fx: FrameExtractor::new(),
            vad: Vad::new(vad),
            t0,
            frames_seen: 0,
            lookback: VecDeque::with_capacity(LOOKBACK + 1),
            segment: Vec::new(),
            in_segment: false,
            buf16: Vec::new(),
            frames: Vec::new(),
        })
    }

    pub fn rate(&self) -> u32 {
        self.rate
    }

    /// Checks a chunk before anything changes.
    pub fn check(samples: &[f32], rate: u32) -> Result<(), String> {
        if !(1000..=768_000).contains(&rate) {
            return Err(format!("sample rate {rate} Hz is outside 1000..768000 Hz"));
        }
        if samples.len() as f64 > MAX_CHUNK_S * rate as f64 {
            return Err(format!("a chunk of {} samples at {rate} Hz is longer than {MAX_CHUNK_S} s", samples.len()));
        }
        Ok(())
    }

    /// Feeds one chunk; returns the onsets and ends the VAD found in it, in order.
    pub fn push(&mut self, samples: &[f32]) -> Vec<SpeechChange> {
        self.buf16.clear();
        match self.resampler.as_mut() {
            None => self.buf16.extend(samples.iter().map(|s| if s.is_finite() { s.clamp(-1.0, 1.0) } else { 0.0 })),
            Some(r) => {
                let clean: Vec<f32> =
                    samples.iter().map(|s| if s.is_finite() { s.clamp(-1.0, 1.0) } else { 0.0 }).collect();
                if r.push(&clean, &mut self.buf16).is_err() {
                    self.buf16.clear();
                }
            }
        }
        self.frames.clear();
        self.fx.push(&self.buf16, &mut self.frames);
        let mut changes = Vec::new();
        let frames = std::mem::take(&mut self.frames);
        for f in &frames {
            let i = self.frames_seen;
            self.frames_seen += 1;
            let (_, event) = self.vad.push(f);
            self.lookback.push_back((i, *f));
            if self.lookback.len() > LOOKBACK {
                self.lookback.pop_front();
            }
            match event {
                Some(VadEvent::SpeechStart { frame, .. }) => {
                    self.segment.clear();
                    self.segment.extend(self.lookback.iter().filter(|(j, _)| *j >= frame).map(|(_, f)| *f));
                    self.in_segment = true;
                    changes.push(SpeechChange::Started { t: self.t0 + self.vad.onset_time(frame) });
                }
                Some(VadEvent::SpeechEnd { frame, .. }) => {
                    self.in_segment = false;
                    changes.push(SpeechChange::Ended { t: self.t0 + frame_start_s(frame) });
                }
                None => {
                    if self.in_segment && self.segment.len() < MAX_SEGMENT_FRAMES {
                        self.segment.push(*f);
                    }
                }
            }
        }
        self.frames = frames;
        changes
    }

    /// Host time up to which audio has been framed.
    pub fn now(&self) -> f64 {
        self.t0 + frame_start_s(self.frames_seen)
    }

    /// The acoustic summary of the latest stretch of speech (the one going on, or the last).
    pub fn summary(&self) -> Option<AcousticSummary> {
        if self.segment.is_empty() {
            return None;
        }
        summarize(&self.segment, None)
    }
}
