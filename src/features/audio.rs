//! Audio in: WAV decoding (hound) to mono f32, and resampling to 16 kHz (rubato).
//!
//! Decoding accepts 8/16/24/32-bit integer and 32-bit float PCM, any channel count (downmixed by
//! averaging), sample rates from 1 kHz to 768 kHz. Non-finite float samples are replaced by 0
//! (and counted); a data chunk shorter than its header declares is read as far as it goes and
//! reported. Files longer than [`MAX_SECONDS`] are refused before their samples are read.

use rubato::audioadapter_buffers::direct::SequentialSliceOfVecs;
use rubato::{Fft, FixedSync, Resampler};
use std::path::{Path, PathBuf};

/// The rate every feature is computed at.
pub const TARGET_RATE: u32 = 16_000;
/// Lowest and highest sample rates accepted.
pub const MIN_RATE: u32 = 1_000;
pub const MAX_RATE: u32 = 768_000;
/// Longest audio accepted (seconds): bounds memory.
pub const MAX_SECONDS: f64 = 15.0 * 60.0;
/// Most channels accepted.
pub const MAX_CHANNELS: u16 = 64;

/// Audio could not be read.
#[derive(Debug, thiserror::Error)]
pub enum AudioError {
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("resampler: {0}")]
    Resample(String),
}

/// Decoded audio: mono samples in [-1, 1] at `rate`.
#[derive(Debug, Clone, PartialEq)]
pub struct Audio {
    pub samples: Vec<f32>,
    pub rate: u32,
    /// Channels in the file before the downmix.
    pub channels: u16,
    /// Samples that were NaN or infinite and were set to 0.
    pub non_finite: usize,
    /// True when the data chunk ended before the length its header declared.
    pub truncated: bool,
}

impl Audio {
    pub fn duration_s(&self) -> f64 {
        self.samples.len() as f64 / self.rate as f64
    }
}

fn check_rate(rate: u32) -> Result<(), String> {
    if !(MIN_RATE..=MAX_RATE).contains(&rate) {
        return Err(format!("sample rate {rate} Hz is outside {MIN_RATE}..{MAX_RATE} Hz"));
    }
    Ok(())
}

/// Reads a WAV file to mono.
pub fn read_wav(path: impl AsRef<Path>) -> Result<Audio, AudioError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| AudioError::Io { path: path.to_path_buf(), source })?;
    decode_wav(&bytes).map_err(|reason| AudioError::Invalid { path: path.to_path_buf(), reason })
}

/// Decodes WAV bytes to mono; the error is a reason without the file name.
pub fn decode_wav(bytes: &[u8]) -> Result<Audio, String> {
    if bytes.is_empty() {
        return Err("empty file".into());
    }
    let reader =
        hound::WavReader::new(std::io::Cursor::new(bytes)).map_err(|e| format!("not a readable WAV file: {e}"))?;
    let spec = reader.spec();
    check_rate(spec.sample_rate)?;
    if spec.channels == 0 || spec.channels > MAX_CHANNELS {
        return Err(format!("{} channels (1..{MAX_CHANNELS} accepted)", spec.channels));
    }
    let declared_frames = reader.duration() as u64;
    let max_frames = (MAX_SECONDS * spec.sample_rate as f64) as u64;
    // the header may declare more than the file holds: bound by what is really there
    let bytes_per_frame = (spec.bits_per_sample as u64).div_ceil(8).max(1) * spec.channels as u64;
    let present_frames = (bytes.len() as u64) / bytes_per_frame;
    if declared_frames.min(present_frames) > max_frames {
        return Err(format!(
            "{:.0} s of audio is longer than the {MAX_SECONDS:.0} s accepted",
            declared_frames.min(present_frames) as f64 / spec.sample_rate as f64
        ));
    }
    let channels = spec.channels as usize;
    if spec.sample_format == hound::SampleFormat::Int && spec.bits_per_sample == 16 {
        // fast path for the common format: the samples straight from the data chunk
        let offset = reader.into_inner().position() as usize;
        let data = &bytes[offset.min(bytes.len())..];
        let frames = (data.len() / (2 * channels)).min(declared_frames as usize);
        let scale = 1.0 / (32768.0 * channels as f32);
        let mono: Vec<f32> = data[..frames * 2 * channels]
            .chunks_exact(2 * channels)
            .map(|fr| fr.chunks_exact(2).map(|b| i16::from_le_bytes([b[0], b[1]]) as f32).sum::<f32>() * scale)
            .collect();
        let truncated = (frames as u64) < declared_frames;
        return Ok(Audio { samples: mono, rate: spec.sample_rate, channels: spec.channels, non_finite: 0, truncated });
    }
    let mut mono = Vec::with_capacity(declared_frames.min(present_frames) as usize);
    let mut acc = 0.0f32;
    let mut k = 0usize;
    let mut non_finite = 0usize;
    let mut truncated = false;
    let mut push = |x: f32, mono: &mut Vec<f32>| {
        acc += x;
        k += 1;
        if k == channels {
            mono.push(acc / channels as f32);
            acc = 0.0;
            k = 0;
        }
    };
    match (spec.sample_format, spec.bits_per_sample) {
        (hound::SampleFormat::Float, 32) => {
            for s in reader.into_samples::<f32>() {
                match s {
                    Ok(x) if x.is_finite() => push(x.clamp(-1.0, 1.0), &mut mono),
                    Ok(_) => {
                        non_finite += 1;
                        push(0.0, &mut mono)
                    }
                    Err(_) => {
                        truncated = true;
                        break;
                    }
                }
            }
        }
        (hound::SampleFormat::Int, bits @ (8 | 16 | 24 | 32)) => {
            let scale = 1.0 / (1u64 << (bits - 1)) as f32;
            for s in reader.into_samples::<i32>() {
                match s {
                    Ok(x) => push(x as f32 * scale, &mut mono),
                    Err(_) => {
                        truncated = true;
                        break;
                    }
                }
            }
        }
        (fmt, bits) => return Err(format!("unsupported sample format: {bits}-bit {fmt:?}")),
    }
    if (mono.len() as u64) < declared_frames {
        truncated = true;
    }
    Ok(Audio { samples: mono, rate: spec.sample_rate, channels: spec.channels, non_finite, truncated })
}

/// Writes mono or interleaved multi-channel f32 samples as a 16-bit PCM WAV, atomically.
pub fn write_wav_i16(path: impl AsRef<Path>, interleaved: &[f32], channels: u16, rate: u32) -> Result<(), AudioError> {
    let path = path.as_ref();
    let mut buf = std::io::Cursor::new(Vec::with_capacity(interleaved.len() * 2 + 44));
    let spec =
        hound::WavSpec { channels, sample_rate: rate, bits_per_sample: 16, sample_format: hound::SampleFormat::Int };
    let invalid = |e: hound::Error| AudioError::Invalid { path: path.to_path_buf(), reason: e.to_string() };
    {
        let mut w = hound::WavWriter::new(&mut buf, spec).map_err(invalid)?;
        for &x in interleaved {
            w.write_sample((x.clamp(-1.0, 1.0) * 32767.0).round() as i16).map_err(invalid)?;
        }
        w.finalize().map_err(invalid)?;
    }
    crate::data::atomic_write(path, buf.get_ref())
        .map_err(|e| AudioError::Invalid { path: path.to_path_buf(), reason: e.to_string() })
}

/// Largest `rate / gcd(rate, 16000)` for which the synchronous FFT resampler is used; rates
/// with a less simple ratio (e.g. 44101 Hz) use rubato's asynchronous sinc resampler.
const MAX_FFT_RATIO_TERM: u32 = 4096;

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// A streaming resampler between any two accepted rates (16 kHz for features) with its start-up
/// delay removed: push input in chunks of any size, collect output; [`Resampler16k::finish`]
/// flushes the tail. The output does not depend on how the input was split into chunks.
pub struct Resampler16k {
    inner: Option<Box<dyn Resampler<f32>>>,
    chunk_in: usize,
    pending: Vec<f32>,
    in_buf: Vec<Vec<f32>>,
    out_buf: Vec<Vec<f32>>,
    to_trim: usize,
    ratio: f64,
    consumed: u64,
    produced: u64,
}

impl Resampler16k {
    /// From `rate` to 16 kHz.
    pub fn new(rate: u32) -> Result<Resampler16k, AudioError> {
        Resampler16k::between(rate, TARGET_RATE)
    }

    /// From `rate` to `target`.
    pub fn between(rate: u32, target: u32) -> Result<Resampler16k, AudioError> {
        check_rate(rate).map_err(AudioError::Resample)?;
        check_rate(target).map_err(AudioError::Resample)?;
        if rate == target {
            return Ok(Resampler16k {
                inner: None,
                chunk_in: 0,
                pending: Vec::new(),
                in_buf: Vec::new(),
                out_buf: Vec::new(),
                to_trim: 0,
                ratio: 1.0,
                consumed: 0,
                produced: 0,
            });
        }
        let g = gcd(rate, target);
        let inner: Box<dyn Resampler<f32>> = if rate / g <= MAX_FFT_RATIO_TERM && target / g <= MAX_FFT_RATIO_TERM {
            Box::new(
                Fft::<f32>::new(rate as usize, target as usize, 1024, 1, FixedSync::Input)
                    .map_err(|e| AudioError::Resample(e.to_string()))?,
            )
        } else {
            let params = rubato::SincInterpolationParameters {
                sinc_len: 128,
                f_cutoff: Some(0.95),
                interpolation: rubato::SincInterpolationType::Cubic,
                oversampling_factor: 128,
                window: rubato::WindowFunction::BlackmanHarris2,
            };
            Box::new(
                rubato::Async::<f32>::new_sinc(
                    target as f64 / rate as f64,
                    1.0,
                    &params,
                    1024,
                    1,
                    rubato::FixedAsync::Input,
                )
                .map_err(|e| AudioError::Resample(e.to_string()))?,
            )
        };
        let chunk_in = inner.input_frames_next();
        let out_max = inner.output_frames_max();
        let to_trim = inner.output_delay();
        Ok(Resampler16k {
            inner: Some(inner),
            chunk_in,
            pending: Vec::with_capacity(chunk_in * 2),
            in_buf: vec![vec![0.0; chunk_in]],
            out_buf: vec![vec![0.0; out_max]],
            to_trim,
            ratio: target as f64 / rate as f64,
            consumed: 0,
            produced: 0,
        })
    }

    /// Resamples `input`, appending 16 kHz samples to `out`.
    pub fn push(&mut self, input: &[f32], out: &mut Vec<f32>) -> Result<(), AudioError> {
        self.consumed += input.len() as u64;
        let Some(inner) = self.inner.as_mut() else {
            out.extend_from_slice(input);
            self.produced += input.len() as u64;
            return Ok(());
        };
        let mut rest = input;
        loop {
            let need = self.chunk_in - self.pending.len();
            if rest.len() < need {
                self.pending.extend_from_slice(rest);
                return Ok(());
            }
            self.pending.extend_from_slice(&rest[..need]);
            rest = &rest[need..];
            self.in_buf[0].copy_from_slice(&self.pending);
            self.pending.clear();
            Self::run(
                inner.as_mut(),
                &self.in_buf,
                &mut self.out_buf,
                None,
                &mut self.to_trim,
                out,
                &mut self.produced,
            )?;
        }
    }

    fn run(
        inner: &mut dyn Resampler<f32>,
        in_buf: &[Vec<f32>],
        out_buf: &mut [Vec<f32>],
        partial: Option<usize>,
        to_trim: &mut usize,
        out: &mut Vec<f32>,
        produced: &mut u64,
    ) -> Result<(), AudioError> {
        let input =
            SequentialSliceOfVecs::new(in_buf, 1, in_buf[0].len()).map_err(|e| AudioError::Resample(e.to_string()))?;
        let frames_out = out_buf[0].len();
        let mut output =
            SequentialSliceOfVecs::new_mut(out_buf, 1, frames_out).map_err(|e| AudioError::Resample(e.to_string()))?;
        let indexing =
            rubato::Indexing { input_offset: 0, output_offset: 0, partial_len: partial, active_channels_mask: None };
        let (_, n) = inner
            .process_into_buffer(&input, &mut output, Some(&indexing))
            .map_err(|e| AudioError::Resample(e.to_string()))?;
        let skip = (*to_trim).min(n);
        *to_trim -= skip;
        out.extend_from_slice(&out_buf[0][skip..n]);
        *produced += (n - skip) as u64;
        Ok(())
    }

    /// Flushes what is buffered; afterwards the output holds round(input × 16000 / rate) samples.
    pub fn finish(&mut self, out: &mut Vec<f32>) -> Result<(), AudioError> {
        let expected = (self.consumed as f64 * self.ratio).round() as u64;
        let Some(inner) = self.inner.as_mut() else {
            return Ok(());
        };
        let mut guard = 0;
        while self.produced < expected && guard < 64 {
            let partial = self.pending.len();
            self.in_buf[0][..partial].copy_from_slice(&self.pending);
            self.in_buf[0][partial..].fill(0.0);
            self.pending.clear();
            let before = out.len();
            Self::run(
                inner.as_mut(),
                &self.in_buf,
                &mut self.out_buf,
                Some(partial),
                &mut self.to_trim,
                out,
                &mut self.produced,
            )?;
            let _ = before;
            guard += 1;
        }
        if self.produced > expected {
            let extra = (self.produced - expected) as usize;
            out.truncate(out.len().saturating_sub(extra));
            self.produced = expected;
        }
        Ok(())
    }
}

/// Resamples a whole clip to 16 kHz.
pub fn resample_to_16k(samples: &[f32], rate: u32) -> Result<Vec<f32>, AudioError> {
    resample(samples, rate, TARGET_RATE)
}

/// Resamples a whole clip from `rate` to `target`.
pub fn resample(samples: &[f32], rate: u32, target: u32) -> Result<Vec<f32>, AudioError> {
    let mut r = Resampler16k::between(rate, target)?;
    let mut out = Vec::with_capacity((samples.len() as f64 * target as f64 / rate as f64) as usize + 1024);
    r.push(samples, &mut out)?;
    r.finish(&mut out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tone(freq: f32, rate: u32, secs: f32, amp: f32) -> Vec<f32> {
        (0..(rate as f32 * secs) as usize)
            .map(|i| amp * (2.0 * std::f32::consts::PI * freq * i as f32 / rate as f32).sin())
            .collect()
    }

    fn wav_bytes(samples: &[f32], channels: u16, rate: u32, bits: u16, float: bool) -> Vec<u8> {
        let mut buf = std::io::Cursor::new(Vec::new());
        let spec = hound::WavSpec {
            channels,
            sample_rate: rate,
            bits_per_sample: bits,
            sample_format: if float { hound::SampleFormat::Float } else { hound::SampleFormat::Int },
        };
        let mut w = hound::WavWriter::new(&mut buf, spec).unwrap();
        for &x in samples {
            if float {
                w.write_sample(x).unwrap();
            } else {
                let max = ((1i64 << (bits - 1)) - 1) as f32;
                w.write_sample((x * max).round() as i32).unwrap();
            }
        }
        w.finalize().unwrap();
        buf.into_inner()
    }

    #[test]
    fn decodes_every_format_and_downmixes() {
        let x = tone(440.0, 8000, 0.1, 0.5);
        for (bits, float) in [(8, false), (16, false), (24, false), (32, false), (32, true)] {
            let a = decode_wav(&wav_bytes(&x, 1, 8000, bits, float)).unwrap();
            assert_eq!(a.samples.len(), x.len());
            let tol = if bits == 8 { 0.01 } else { 1e-4 };
            let err = a.samples.iter().zip(&x).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(err < tol, "{bits} bit: {err}");
        }
        // stereo: left = x, right = -x -> silence
        let inter: Vec<f32> = x.iter().flat_map(|v| [*v, -*v]).collect();
        let a = decode_wav(&wav_bytes(&inter, 2, 8000, 16, false)).unwrap();
        assert_eq!((a.channels, a.samples.len()), (2, x.len()));
        assert!(a.samples.iter().all(|v| v.abs() < 1e-4));
    }

    #[test]
    fn bad_wavs_are_errors_not_panics() {
        assert!(decode_wav(b"").unwrap_err().contains("empty"));
        assert!(decode_wav(b"RIFF\x10\x00\x00\x00WAVEfmt ").is_err());
        assert!(decode_wav(b"hello world, this is not audio at all").is_err());
        let with_rate = |rate: u32| {
            let mut b = wav_bytes(&[0.0; 10], 1, 8000, 16, false);
            b[24..28].copy_from_slice(&rate.to_le_bytes());
            b[28..32].copy_from_slice(&(rate * 2).to_le_bytes()); // byte rate, 16-bit mono
            b
        };
        assert!(decode_wav(&with_rate(0)).is_err(), "0 Hz");
        let absurd = with_rate(4_000_000);
        let e = decode_wav(&absurd).unwrap_err();
        assert!(e.contains("sample rate 4000000 Hz"), "{e}");
        // data chunk shorter than declared
        let full = wav_bytes(&tone(100.0, 8000, 0.1, 0.5), 1, 8000, 16, false);
        let cut = decode_wav(&full[..full.len() - 101]).unwrap();
        assert!(cut.truncated && cut.samples.len() < 800);
        // NaN and inf samples
        let nan = decode_wav(&wav_bytes(&[0.5, f32::NAN, f32::INFINITY, -0.5], 1, 8000, 32, true)).unwrap();
        assert_eq!((nan.non_finite, nan.samples.clone()), (2, vec![0.5, 0.0, 0.0, -0.5]));
        // one sample
        assert_eq!(decode_wav(&wav_bytes(&[0.25], 1, 16000, 16, false)).unwrap().samples.len(), 1);
    }

    #[test]
    fn eight_channels_clipping_and_long_files() {
        // 8 channels: channel k carries k/8 of a DC level; the downmix is their mean
        let frames = 100;
        let inter: Vec<f32> = (0..frames).flat_map(|_| (0..8).map(|k| k as f32 / 8.0)).collect();
        let a = decode_wav(&wav_bytes(&inter, 8, 16_000, 16, false)).unwrap();
        assert_eq!((a.channels, a.samples.len()), (8, frames));
        assert!((a.samples[50] - 3.5 / 8.0).abs() < 1e-3);
        // clipped float input stays in [-1, 1]
        let a = decode_wav(&wav_bytes(&[3.0, -7.5, 0.5], 1, 16_000, 32, true)).unwrap();
        assert_eq!(a.samples, vec![1.0, -1.0, 0.5]);
        let fr = crate::features::acoustic::frames(&vec![1.0; 4000]);
        assert!(fr.iter().all(|f| f.energy_db.is_finite() && f.energy_db <= 3.1));
        // a 10-minute file decodes; a 16-minute one is refused before its samples are read
        let ten = wav_bytes(&vec![0.1; 8_000 * 600], 1, 8_000, 16, false);
        let a = decode_wav(&ten).unwrap();
        assert_eq!(a.samples.len(), 8_000 * 600);
        let frames_16k = crate::features::acoustic::frames(&resample_to_16k(&a.samples[..8_000 * 10], 8_000).unwrap());
        assert_eq!(frames_16k.len(), 998);
        let mut long = wav_bytes(&[0.0; 16], 1, 8_000, 16, false);
        let declared = (8_000u32 * 16 * 60) * 2;
        long[40..44].copy_from_slice(&declared.to_le_bytes());
        long.resize(44 + declared as usize, 0);
        assert!(decode_wav(&long).unwrap_err().contains("longer than"));
    }

    #[test]
    fn resampled_tone_keeps_frequency_and_level() {
        let x = tone(1000.0, 44_100, 1.0, 0.5);
        let y = resample_to_16k(&x, 44_100).unwrap();
        assert_eq!(y.len(), 16_000);
        // level: RMS of the middle, in dB, against 0.5/sqrt(2)
        let mid = &y[2000..14000];
        let rms = (mid.iter().map(|v| v * v).sum::<f32>() / mid.len() as f32).sqrt();
        let db = 20.0 * (rms / (0.5 / 2f32.sqrt())).log10();
        assert!(db.abs() < 0.5, "level off by {db} dB");
        // frequency by zero crossings with interpolation
        let mut crossings = Vec::new();
        for i in 1..mid.len() {
            if mid[i - 1] < 0.0 && mid[i] >= 0.0 {
                crossings.push(i as f64 - 1.0 + (-mid[i - 1] / (mid[i] - mid[i - 1])) as f64);
            }
        }
        let periods = crossings.len() - 1;
        let f = periods as f64 * 16_000.0 / (crossings[periods] - crossings[0]);
        assert!((f - 1000.0).abs() < 1.0, "{f} Hz");
    }

    #[test]
    fn chunking_does_not_change_the_output() {
        let x = tone(440.0, 22_050, 0.5, 0.3);
        let whole = resample_to_16k(&x, 22_050).unwrap();
        let mut r = Resampler16k::new(22_050).unwrap();
        let mut out = Vec::new();
        let mut i = 0;
        let mut step = 1;
        while i < x.len() {
            let j = (i + step).min(x.len());
            r.push(&x[i..j], &mut out).unwrap();
            i = j;
            step = step * 7 % 1500 + 1;
        }
        r.finish(&mut out).unwrap();
        assert_eq!(out, whole);
    }

    #[test]
    fn odd_rates_use_the_sinc_resampler() {
        let x = tone(300.0, 44_101, 0.3, 0.5);
        let y = resample_to_16k(&x, 44_101).unwrap();
        assert_eq!(y.len(), (x.len() as f64 * 16_000.0 / 44_101.0).round() as usize);
        assert!(Resampler16k::new(0).is_err());
        assert!(Resampler16k::new(10_000_000).is_err());
    }
}
