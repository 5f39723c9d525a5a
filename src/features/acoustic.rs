//! Acoustic frames at 16 kHz: log-mel spectrum, energy, pitch with a voicing probability, and
//! spectral flux, computed in a streaming extractor (push samples in chunks of any size, get
//! frames out; after warm-up no allocation per chunk).
//!
//! The recipe, so another runtime can reproduce it (`tests/reference/logmel.py` does, in numpy):
//! - frames of 400 samples (25 ms) every 160 samples (10 ms); frame `i` covers samples
//!   `[160 i, 160 i + 400)`; only whole frames, no padding at the start;
//! - periodic Hann window `w[n] = 0.5 - 0.5 cos(2 pi n / 400)`;
//! - power spectrum `|rfft(w x, n = 1024)|^2` of the raw samples (in [-1, 1], no scaling);
//! - 80 triangular mel filters on the HTK mel scale `m = 2595 log10(1 + f / 700)`, 82 points
//!   equally spaced in mel from 0 Hz to 8000 Hz, filter `k` rising from point `k` to `k+1` and
//!   falling to `k+2`, evaluated at bin frequencies `j * 16000 / 1024`, peak 1, no area
//!   normalisation;
//! - log-mel `ln(max(mel, 1e-10))`;
//! - energy `20 log10(rms * sqrt(2))` dBFS of the unwindowed frame (a full-scale sine is 0 dBFS),
//!   floored at -120;
//! - pitch by autocorrelation (Boersma 1993): the autocorrelation of the windowed frame (inverse
//!   FFT of the power spectrum without its DC bin) divided by the window's own, searched for its
//!   best peak between 60 and 400 Hz with an octave cost of 0.01 per octave and parabolic
//!   interpolation; voicing = the peak's normalised height in [0, 1]; pitch is 0 for frames with
//!   voicing below 0.45 or energy below -55 dBFS;
//! - spectral flux: mean over the 80 bins of `max(0, logmel_t - logmel_{t-1})` (0 for the first).

use realfft::num_complex::Complex;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use std::sync::Arc;

pub const SAMPLE_RATE: f64 = 16_000.0;
pub const WIN: usize = 400;
pub const HOP: usize = 160;
pub const N_FFT: usize = 1024;
pub const N_MELS: usize = 80;
pub const PITCH_MIN_HZ: f64 = 60.0;
pub const PITCH_MAX_HZ: f64 = 400.0;
pub const VOICING_THRESHOLD: f32 = 0.45;
pub const SILENCE_DBFS: f32 = -55.0;
const LOG_FLOOR: f64 = 1e-10;
const OCTAVE_COST: f64 = 0.01;

/// One 10 ms frame of features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub log_mel: [f32; N_MELS],
    pub energy_db: f32,
    /// Fundamental frequency in Hz; 0 when unvoiced.
    pub pitch_hz: f32,
    /// Voicing probability (normalised autocorrelation peak), 0..1.
    pub voicing: f32,
    pub flux: f32,
    /// Power in the speech band (mel filters centred 250-4000 Hz), dB (uncalibrated: a full-scale
    /// sine in the band is about +46 dB). Low-frequency rumble and hiss outside the band do not
    /// count, which makes it the VAD's level.
    pub band_db: f32,
}

impl Frame {
    pub fn voiced(&self) -> bool {
        self.pitch_hz > 0.0
    }
}

/// Start time of frame `i` in seconds.
pub fn frame_start_s(i: usize) -> f64 {
    (i * HOP) as f64 / SAMPLE_RATE
}

/// The mel filter bank as sparse rows (first bin, weights).
#[derive(Debug, Clone)]
pub struct MelBank {
    pub filters: Vec<(usize, Vec<f64>)>,
    /// Filters whose centre lies in 250-4000 Hz.
    pub speech_band: std::ops::Range<usize>,
}

pub fn hz_to_mel(f: f64) -> f64 {
    2595.0 * (1.0 + f / 700.0).log10()
}

pub fn mel_to_hz(m: f64) -> f64 {
    700.0 * (10f64.powf(m / 2595.0) - 1.0)
}

impl MelBank {
    pub fn new() -> MelBank {
        let top = hz_to_mel(SAMPLE_RATE / 2.0);
        let points: Vec<f64> = (0..N_MELS + 2).map(|i| mel_to_hz(top * i as f64 / (N_MELS + 1) as f64)).collect();
        let bin_hz = SAMPLE_RATE / N_FFT as f64;
        let filters = (0..N_MELS)
            .map(|k| {
                let (lo, c, hi) = (points[k], points[k + 1], points[k + 2]);
                let weights: Vec<(usize, f64)> = (0..=N_FFT / 2)
                    .filter_map(|j| {
                        let f = j as f64 * bin_hz;
                        let w = if f > lo && f < c {
                            (f - lo) / (c - lo)
                        } else if f >= c && f < hi {
                            (hi - f) / (hi - c)
                        } else {
                            0.0
                        };
                        (w > 0.0).then_some((j, w))
                    })
                    .collect();
                let first = weights.first().map_or(0, |(j, _)| *j);
                let last = weights.last().map_or(0, |(j, _)| *j);
                let mut row = vec![0.0; if weights.is_empty() { 0 } else { last - first + 1 }];
                for (j, w) in weights {
                    row[j - first] = w;
                }
                (first, row)
            })
            .collect();
        let first = (0..N_MELS).find(|&k| points[k + 1] >= 250.0).unwrap_or(0);
        let end = (0..N_MELS).find(|&k| points[k + 1] > 4000.0).unwrap_or(N_MELS);
        MelBank { filters, speech_band: first..end }
    }
}

impl Default for MelBank {
    fn default() -> Self {
        MelBank::new()
    }
}

/// Streaming frame extractor over 16 kHz samples.
pub struct FrameExtractor {
    fft: Arc<dyn RealToComplex<f32>>,
    ifft: Arc<dyn ComplexToReal<f32>>,
    window: Vec<f64>,
    /// Normalised autocorrelation of the window, for the pitch correction.
    window_acf: Vec<f64>,
    mel: MelBank,
    buf: Vec<f32>,
    frame_in: Vec<f32>,
    spectrum: Vec<Complex<f32>>,
    acf_spec: Vec<Complex<f32>>,
    acf: Vec<f32>,
    scratch_fwd: Vec<Complex<f32>>,
    scratch_inv: Vec<Complex<f32>>,
    prev_log_mel: Option<[f32; N_MELS]>,
    frames_out: usize,
}

impl FrameExtractor {
    pub fn new() -> FrameExtractor {
        let mut planner = RealFftPlanner::<f32>::new();
        let fft = planner.plan_fft_forward(N_FFT);
        let ifft = planner.plan_fft_inverse(N_FFT);
        let window: Vec<f64> =
            (0..WIN).map(|n| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * n as f64 / WIN as f64).cos()).collect();
        let w0: f64 = window.iter().map(|w| w * w).sum();
        let window_acf =
            (0..WIN).map(|tau| (0..WIN - tau).map(|n| window[n] * window[n + tau]).sum::<f64>() / w0).collect();
        let scratch_fwd = fft.make_scratch_vec();
        let scratch_inv = ifft.make_scratch_vec();
        FrameExtractor {
            spectrum: fft.make_output_vec(),
            acf_spec: fft.make_output_vec(),
            frame_in: fft.make_input_vec(),
            acf: ifft.make_output_vec(),
            fft,
            ifft,
            window,
            window_acf,
            mel: MelBank::new(),
            buf: Vec::with_capacity(WIN + 4096),
            scratch_fwd,
            scratch_inv,
            prev_log_mel: None,
            frames_out: 0,
        }
    }

    /// Frames emitted so far.
    pub fn frames_out(&self) -> usize {
        self.frames_out
    }

    /// Adds 16 kHz samples; appends every whole frame now available to `out`. The internal
    /// buffer never holds more than one frame, so no chunk size makes it grow.
    pub fn push(&mut self, samples: &[f32], out: &mut Vec<Frame>) {
        let mut rest = samples;
        while !rest.is_empty() {
            let take = (WIN - self.buf.len()).min(rest.len());
            self.buf.extend_from_slice(&rest[..take]);
            rest = &rest[take..];
            if self.buf.len() == WIN {
                let frame = self.compute();
                out.push(frame);
                self.buf.copy_within(HOP.., 0);
                self.buf.truncate(WIN - HOP);
            }
        }
    }

    fn compute(&mut self) -> Frame {
        let x = &self.buf[..WIN];
        let mut sq = 0.0f64;
        for (i, (&s, &w)) in x.iter().zip(&self.window).enumerate() {
            let s = s as f64;
            sq += s * s;
            self.frame_in[i] = (s * w) as f32;
        }
        self.frame_in[WIN..].fill(0.0);
        let rms = (sq / WIN as f64).sqrt();
        let energy_db =
            if rms > 0.0 { (20.0 * (rms * std::f64::consts::SQRT_2).log10()).max(-120.0) } else { -120.0 } as f32;
        self.fft
            .process_with_scratch(&mut self.frame_in, &mut self.spectrum, &mut self.scratch_fwd)
            .expect("fixed sizes");
        let mut log_mel = [0f32; N_MELS];
        let mut band = 0.0f64;
        for (k, (first, row)) in self.mel.filters.iter().enumerate() {
            let mut acc = 0.0f64;
            for (j, w) in row.iter().enumerate() {
                acc += w * self.spectrum[first + j].norm_sqr() as f64;
            }
            if self.mel.speech_band.contains(&k) {
                band += acc;
            }
            log_mel[k] = acc.max(LOG_FLOOR).ln() as f32;
        }
        let band_db = (10.0 * (band + 1e-12).log10()) as f32;
        if energy_db < SILENCE_DBFS {
            // too quiet to carry pitch: skip the autocorrelation
            let flux = self.flux(&log_mel);
            self.frames_out += 1;
            return Frame { log_mel, energy_db, pitch_hz: 0.0, voicing: 0.0, flux, band_db };
        }
        // autocorrelation of the windowed frame, DC bin removed
        for (o, s) in self.acf_spec.iter_mut().zip(&self.spectrum) {
            *o = Complex::new(s.norm_sqr(), 0.0);
        }
        self.acf_spec[0] = Complex::new(0.0, 0.0);
        let last = self.acf_spec.len() - 1;
        self.acf_spec[last].im = 0.0;
        self.ifft.process_with_scratch(&mut self.acf_spec, &mut self.acf, &mut self.scratch_inv).expect("fixed sizes");
        let (pitch_hz, voicing) = self.pitch(energy_db);
        let flux = self.flux(&log_mel);
        self.frames_out += 1;
        Frame { log_mel, energy_db, pitch_hz, voicing, flux, band_db }
    }

    /// Spectral flux against the previous frame; remembers this frame.
    fn flux(&mut self, log_mel: &[f32; N_MELS]) -> f32 {
        let flux = match &self.prev_log_mel {
            None => 0.0,
            Some(prev) => log_mel.iter().zip(prev).map(|(a, b)| (a - b).max(0.0)).sum::<f32>() / N_MELS as f32,
        };
        self.prev_log_mel = Some(*log_mel);
        flux
    }

    fn pitch(&self, energy_db: f32) -> (f32, f32) {
        let r0 = self.acf[0] as f64;
        if r0 <= 1e-12 {
            return (0.0, 0.0);
        }
        let lag_min = (SAMPLE_RATE / PITCH_MAX_HZ).floor() as usize;
        let lag_max = ((SAMPLE_RATE / PITCH_MIN_HZ).ceil() as usize).min(WIN - 2);
        let r = |tau: usize| self.acf[tau] as f64 / r0 / self.window_acf[tau];
        // (score, height, interpolated lag) of the best local maximum
        let mut best: Option<(f64, f64, f64)> = None;
        for tau in lag_min.max(1)..=lag_max {
            let (a, b, c) = (r(tau - 1), r(tau), r(tau + 1));
            if b > a && b >= c {
                let denom = a - 2.0 * b + c;
                let shift = if denom.abs() > 1e-12 { (0.5 * (a - c) / denom).clamp(-0.5, 0.5) } else { 0.0 };
                let height = b - 0.25 * (a - c) * shift;
                let lag = tau as f64 + shift;
                let score = height - OCTAVE_COST * (PITCH_MIN_HZ * lag / SAMPLE_RATE).log2();
                if best.is_none_or(|(s, _, _)| score > s) {
                    best = Some((score, height, lag));
                }
            }
        }
        let Some((_, height, lag)) = best else {
            return (0.0, 0.0);
        };
        let voicing = height.clamp(0.0, 1.0) as f32;
        if voicing < VOICING_THRESHOLD || energy_db < SILENCE_DBFS {
            return (0.0, voicing);
        }
        ((SAMPLE_RATE / lag) as f32, voicing)
    }
}

impl Default for FrameExtractor {
    fn default() -> Self {
        FrameExtractor::new()
    }
}

/// All frames of a 16 kHz clip (the same frames the streaming extractor gives).
pub fn frames(samples: &[f32]) -> Vec<Frame> {
    let mut fx = FrameExtractor::new();
    let mut out = Vec::with_capacity(samples.len() / HOP + 1);
    fx.push(samples, &mut out);
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn tone(freq: f64, secs: f64, amp: f64) -> Vec<f32> {
        (0..(SAMPLE_RATE * secs) as usize)
            .map(|i| (amp * (2.0 * std::f64::consts::PI * freq * i as f64 / SAMPLE_RATE).sin()) as f32)
            .collect()
    }

    /// Deterministic white noise in [-amp, amp] (shared by the tests of other stages).
    pub(crate) fn noise(n: usize, amp: f32, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * amp
            })
            .collect()
    }

    #[test]
    fn frame_count_and_times() {
        assert_eq!(frames(&vec![0.0; 399]).len(), 0);
        assert_eq!(frames(&vec![0.0; 400]).len(), 1);
        assert_eq!(frames(&vec![0.0; 16_000]).len(), 98);
        assert_eq!(frame_start_s(100), 1.0);
    }

    #[test]
    fn tone_pitch_within_two_percent() {
        for f0 in [110.0, 220.0, 330.0] {
            let fr = frames(&tone(f0, 0.5, 0.3));
            let mid = &fr[5..fr.len() - 5];
            assert!(mid.iter().all(|f| f.voiced()), "{f0} Hz voiced");
            for f in mid {
                assert!((f.pitch_hz as f64 - f0).abs() / f0 < 0.02, "{f0}: {}", f.pitch_hz);
            }
        }
    }

    #[test]
    fn silence_and_noise() {
        let fr = frames(&vec![0.0; 8000]);
        assert!(fr
            .iter()
            .all(|f| f.energy_db == -120.0 && !f.voiced() && f.log_mel.iter().all(|&m| m == (1e-10f64).ln() as f32)));
        let fr = frames(&noise(16_000, 0.3, 1));
        let voiced = fr.iter().filter(|f| f.voiced()).count();
        assert_eq!(voiced, 0, "white noise has no pitch");
    }

    #[test]
    fn energy_of_full_scale_sine_is_zero_dbfs() {
        let fr = frames(&tone(1000.0, 0.2, 1.0));
        assert!(fr.iter().all(|f| f.energy_db.abs() < 0.05), "{}", fr[3].energy_db);
        let fr = frames(&tone(1000.0, 0.2, 0.1));
        assert!(fr.iter().all(|f| (f.energy_db + 20.0).abs() < 0.05));
    }

    #[test]
    fn streaming_equals_offline_for_any_chunking() {
        let x: Vec<f32> = tone(200.0, 1.0, 0.2).iter().zip(noise(16_000, 0.05, 9)).map(|(a, b)| a + b).collect();
        let whole = frames(&x);
        for step in [1usize, 7, 160, 399, 400, 401, 5000] {
            let mut fx = FrameExtractor::new();
            let mut out = Vec::new();
            for chunk in x.chunks(step) {
                fx.push(chunk, &mut out);
            }
            assert_eq!(out, whole, "chunks of {step}");
        }
    }

    #[test]
    fn mel_bank_covers_the_spectrum() {
        let bank = MelBank::new();
        assert_eq!(bank.filters.len(), N_MELS);
        assert!(bank.filters.iter().all(|(_, row)| !row.is_empty()), "every filter has a bin at n_fft 1024");
        let (first, _) = &bank.filters[0];
        assert!(*first <= 2);
    }
}
