//! VAD and overlap-onset accuracy on rendered audio: onset error against the recorded true
//! onsets, misses, early false onsets, and false onsets per minute on negative clips.

use super::percentile;
use crate::detect::vad::{segments, VadConfig, VadEvent};
use crate::features::acoustic::frames;
use crate::features::audio::{read_wav, resample_to_16k, AudioError};
use serde::Serialize;
use std::path::Path;

/// One clip to score: its WAV and the true onset (None for a negative clip).
#[derive(Debug, Clone)]
pub struct Clip {
    pub wav: std::path::PathBuf,
    pub onset_s: Option<f64>,
    pub end_s: Option<f64>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct VadReport {
    pub clips: usize,
    /// Clips where an onset was found near the true onset.
    pub detected: usize,
    pub missed: usize,
    /// Speech starts more than 100 ms before the true onset (crosstalk or noise taken for the user).
    pub early_false_onsets: usize,
    pub onset_error_ms: ErrorStats,
    pub negative_clips: usize,
    pub negative_minutes: f64,
    pub false_onsets_per_minute: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ErrorStats {
    /// Median of |error|.
    pub median_abs: f64,
    /// 90th percentile of |error|.
    pub p90_abs: f64,
    /// Median signed error (positive: late).
    pub median_signed: f64,
}

fn starts(wav: &Path, cfg: &VadConfig) -> Result<(Vec<f64>, f64), AudioError> {
    let a = read_wav(wav)?;
    let x = resample_to_16k(&a.samples, a.rate)?;
    let dur = x.len() as f64 / 16_000.0;
    let ev = segments(&frames(&x), cfg);
    Ok((
        ev.iter().filter_map(|e| if let VadEvent::SpeechStart { t_s, .. } = e { Some(*t_s) } else { None }).collect(),
        dur,
    ))
}

/// Scores the VAD on positive clips (with onsets) and negative clips (without).
pub fn evaluate_vad(clips: &[Clip], cfg: &VadConfig) -> Result<VadReport, AudioError> {
    let mut errors = Vec::new();
    let (mut detected, mut missed, mut early, mut negatives, mut neg_s, mut neg_starts) = (0, 0, 0, 0, 0.0, 0usize);
    for clip in clips {
        let (st, dur) = starts(&clip.wav, cfg)?;
        match clip.onset_s {
            Some(onset) => {
                let end = clip.end_s.unwrap_or(dur);
                early += st.iter().filter(|&&t| t < onset - 0.1).count();
                match st.iter().copied().find(|&t| t >= onset - 0.1 && t <= end) {
                    Some(t) => {
                        detected += 1;
                        errors.push(t - onset);
                    }
                    None => missed += 1,
                }
            }
            None => {
                negatives += 1;
                neg_s += dur;
                neg_starts += st.len();
            }
        }
    }
    let abs_ms: Vec<f64> = errors.iter().map(|e| e.abs() * 1e3).collect();
    let signed_ms: Vec<f64> = errors.iter().map(|e| e * 1e3).collect();
    Ok(VadReport {
        clips: clips.len() - negatives,
        detected,
        missed,
        early_false_onsets: early,
        onset_error_ms: ErrorStats {
            median_abs: percentile(&abs_ms, 50.0),
            p90_abs: percentile(&abs_ms, 90.0),
            median_signed: percentile(&signed_ms, 50.0),
        },
        negative_clips: negatives,
        negative_minutes: neg_s / 60.0,
        false_onsets_per_minute: if neg_s > 0.0 { neg_starts as f64 / (neg_s / 60.0) } else { 0.0 },
    })
}
