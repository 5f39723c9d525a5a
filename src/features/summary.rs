//! The fixed-length acoustic summary of one stretch of user speech: a few "acoustic tokens" the
//! model takes beside the word tokens, and the per-utterance prosody figures.
//!
//! The speech frames are cut into [`N_TOKENS`] equal segments (frames repeat when there are fewer
//! than that). Each token has [`TOKEN_DIM`] values, all on fixed scales written here so that
//! another runtime can reproduce them:
//! - 0..20: the segment's mean log-mel in 20 bands of 4 mel bins, `(logmel + 8) / 4`;
//! - 20: mean energy `(dBFS + 40) / 20`; 21: energy standard deviation / 10;
//! - 22: mean pitch of voiced frames in semitones above 100 Hz / 12 (0 when none);
//!   23: its standard deviation / 12; 24: voiced fraction; 25: mean spectral flux;
//! - 26..32, the same in every token (utterance level): duration s / 2, speech-rate proxy
//!   (energy peaks in voiced stretches per second) / 5, pitch slope over the last 500 ms in
//!   semitones per second / 20 (questions rise), loudness relative to the robot's level in dB / 20
//!   (0 when unknown), overall voiced fraction, 1 if the robot's level was known else 0.

use super::acoustic::{Frame, N_MELS};
use serde::Serialize;

pub const N_TOKENS: usize = 4;
pub const TOKEN_DIM: usize = 32;
const BANDS: usize = 20;

/// Utterance-level prosody.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Prosody {
    pub duration_s: f32,
    pub speech_rate: f32,
    pub pitch_slope_st_per_s: f32,
    pub loudness_vs_robot_db: Option<f32>,
    pub voiced_fraction: f32,
    pub mean_energy_db: f32,
}

/// The acoustic input of the model for one utterance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AcousticSummary {
    pub tokens: [[f32; TOKEN_DIM]; N_TOKENS],
    pub prosody: Prosody,
}

fn semitones(hz: f32) -> f32 {
    12.0 * (hz / 100.0).log2()
}

fn mean_std(values: impl Iterator<Item = f32> + Clone) -> (f32, f32) {
    let n = values.clone().count();
    if n == 0 {
        return (0.0, 0.0);
    }
    let mean = values.clone().sum::<f32>() / n as f32;
    let var = values.map(|v| (v - mean) * (v - mean)).sum::<f32>() / n as f32;
    (mean, var.sqrt())
}

/// Energy peaks in voiced stretches: local maxima at least 4 dB above the lowest energy within
/// ±80 ms, at least 80 ms apart.
fn syllable_peaks(frames: &[Frame]) -> usize {
    let e: Vec<f32> = frames.iter().map(|f| f.energy_db).collect();
    let mut last: Option<usize> = None;
    let mut count = 0;
    for i in 1..e.len().saturating_sub(1) {
        if !(e[i] > e[i - 1] && e[i] >= e[i + 1] && frames[i].voiced()) {
            continue;
        }
        let lo = i.saturating_sub(8);
        let hi = (i + 9).min(e.len());
        let min = e[lo..hi].iter().copied().fold(f32::INFINITY, f32::min);
        if e[i] - min >= 4.0 && last.is_none_or(|l| i - l >= 8) {
            count += 1;
            last = Some(i);
        }
    }
    count
}

/// Least-squares slope (semitones per second) of the voiced pitch over the last 50 frames.
fn final_pitch_slope(frames: &[Frame]) -> f32 {
    let start = frames.len().saturating_sub(50);
    let pts: Vec<(f32, f32)> = frames[start..]
        .iter()
        .enumerate()
        .filter(|(_, f)| f.voiced())
        .map(|(i, f)| (i as f32 * 0.01, semitones(f.pitch_hz)))
        .collect();
    if pts.len() < 5 {
        return 0.0;
    }
    let n = pts.len() as f32;
    let mx = pts.iter().map(|p| p.0).sum::<f32>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f32>() / n;
    let sxx: f32 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    if sxx <= 0.0 {
        return 0.0;
    }
    pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f32>() / sxx
}

/// Summarises the frames of one stretch of user speech. `robot_level_db` is the robot's own
/// voice level at the microphone, when the host knows it. `None` for no frames.
pub fn summarize(frames: &[Frame], robot_level_db: Option<f32>) -> Option<AcousticSummary> {
    if frames.is_empty() {
        return None;
    }
    let n = frames.len();
    let voiced: Vec<&Frame> = frames.iter().filter(|f| f.voiced()).collect();
    let duration_s = n as f32 * 0.01;
    let (mean_energy_db, _) = mean_std(frames.iter().map(|f| f.energy_db));
    let prosody = Prosody {
        duration_s,
        speech_rate: syllable_peaks(frames) as f32 / duration_s,
        pitch_slope_st_per_s: final_pitch_slope(frames),
        loudness_vs_robot_db: robot_level_db.map(|r| mean_energy_db - r),
        voiced_fraction: voiced.len() as f32 / n as f32,
        mean_energy_db,
    };
    let mut tokens = [[0f32; TOKEN_DIM]; N_TOKENS];
    for (k, tok) in tokens.iter_mut().enumerate() {
        // segment k of N_TOKENS, at least one frame
        let a = (k * n / N_TOKENS).min(n - 1);
        let b = ((k + 1) * n / N_TOKENS).max(a + 1).min(n);
        let seg = &frames[a..b];
        let m = seg.len() as f32;
        let per = N_MELS / BANDS;
        for (band, slot) in tok[..BANDS].iter_mut().enumerate() {
            let sum: f32 = seg.iter().map(|f| f.log_mel[band * per..(band + 1) * per].iter().sum::<f32>()).sum();
            *slot = (sum / (m * per as f32) + 8.0) / 4.0;
        }
        let (e_mean, e_std) = mean_std(seg.iter().map(|f| f.energy_db));
        tok[20] = (e_mean + 40.0) / 20.0;
        tok[21] = e_std / 10.0;
        let (p_mean, p_std) = mean_std(seg.iter().filter(|f| f.voiced()).map(|f| semitones(f.pitch_hz)));
        tok[22] = p_mean / 12.0;
        tok[23] = p_std / 12.0;
        tok[24] = seg.iter().filter(|f| f.voiced()).count() as f32 / m;
        tok[25] = seg.iter().map(|f| f.flux).sum::<f32>() / m;
        tok[26] = duration_s / 2.0;
        tok[27] = prosody.speech_rate / 5.0;
        tok[28] = prosody.pitch_slope_st_per_s / 20.0;
        tok[29] = prosody.loudness_vs_robot_db.unwrap_or(0.0) / 20.0;
        tok[30] = prosody.voiced_fraction;
        tok[31] = if robot_level_db.is_some() { 1.0 } else { 0.0 };
    }
    Some(AcousticSummary { tokens, prosody })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::acoustic::frames;

    /// A harmonic tone whose pitch glides from f0 to f1 over the clip.
    fn glide(f0: f64, f1: f64, secs: f64) -> Vec<f32> {
        let n = (16_000.0 * secs) as usize;
        let mut phase = 0.0f64;
        (0..n)
            .map(|i| {
                let f = f0 + (f1 - f0) * i as f64 / n as f64;
                phase += 2.0 * std::f64::consts::PI * f / 16_000.0;
                (0.2 * (phase.sin() + 0.5 * (2.0 * phase).sin())) as f32
            })
            .collect()
    }

    #[test]
    fn rising_pitch_has_positive_slope() {
        let up = summarize(&frames(&glide(150.0, 250.0, 1.0)), None).unwrap();
        let down = summarize(&frames(&glide(250.0, 150.0, 1.0)), None).unwrap();
        assert!(up.prosody.pitch_slope_st_per_s > 5.0, "{:?}", up.prosody);
        assert!(down.prosody.pitch_slope_st_per_s < -5.0, "{:?}", down.prosody);
        assert!(up.prosody.voiced_fraction > 0.9);
        assert!((up.prosody.duration_s - 0.98).abs() < 0.011);
    }

    #[test]
    fn tokens_are_finite_and_robot_level_is_masked() {
        let f = frames(&glide(120.0, 130.0, 0.3));
        let s = summarize(&f, Some(-40.0)).unwrap();
        assert!(s.tokens.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(s.tokens[0][31], 1.0);
        let s = summarize(&f[..2], None).unwrap();
        assert_eq!(s.tokens[3][31], 0.0);
        assert!(s.tokens.iter().flatten().all(|v| v.is_finite()));
        assert!(summarize(&[], None).is_none());
    }
}
