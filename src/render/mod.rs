//! Rendering corpus audio: each user utterance synthesised with espeak-ng in a varied voice,
//! mixed with the robot's own voice as crosstalk (the robot is still talking during the
//! overlap) and background noise, written as WAV at 16, 22.05, 44.1 or 48 kHz, mono or stereo,
//! with the true speech onset recorded. Deterministic under a seed (per case: the seed and the
//! case id). Offline tooling beside the runtime path.
//!
//! The mix of one case: `pre_roll` seconds of robot speech (the words just before the
//! interruption point, continuing over the user) and noise, then the user's speech, then a short
//! tail. The robot's voice sits `crosstalk_db` below the user's speech level (RMS over voiced
//! stretches), the noise `snr_db` below it. Questions (a "?" or a question word first) are spoken
//! with a question mark so espeak-ng's intonation rises.
//!
//! Negative clips for the VAD: robot speech and noise without the user, and noise alone.

use crate::data::Case;
use crate::features::audio::{decode_wav, resample, write_wav_i16, AudioError};
use crate::features::text::robot_words;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Accents (espeak-ng voices) of the users.
pub const ACCENTS: &[&str] =
    &["en-us", "en-gb", "en-gb-scotland", "en-gb-x-rp", "en-gb-x-gbclan", "en-gb-x-gbcwmd", "en-029", "en-us"];
/// Voice variants: male and female.
pub const MALE: &[&str] = &["m1", "m2", "m3", "m4", "m5", "m6", "m7"];
pub const FEMALE: &[&str] = &["f1", "f2", "f3", "f4", "f5"];
/// The robot's voice (the paper's Luna has a feminine voice).
pub const ROBOT_VOICE: &str = "en-us+f2";
pub const RATES: &[u32] = &[16_000, 22_050, 44_100, 48_000];

/// Why rendering failed.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("espeak-ng could not be run ({0}); install it (Debian: apt-get install espeak-ng)")]
    NoEspeak(String),
    #[error("espeak-ng failed for {text:?}: {reason}")]
    Espeak { text: String, reason: String },
    #[error(transparent)]
    Audio(#[from] AudioError),
    #[error("case {id}: {reason}")]
    Case { id: String, reason: String },
}

/// Settings of a render run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderConfig {
    pub seed: u64,
    /// Signal-to-noise ratios to draw from (dB); `None` in the list means no noise.
    pub snrs_db: Vec<Option<f32>>,
    /// Robot crosstalk level below the user's speech, drawn uniformly from this range (dB).
    pub crosstalk_db: (f32, f32),
    /// Share of cases with robot crosstalk.
    pub crosstalk_share: f32,
    /// Seconds of audio before the user's onset, drawn from this range.
    pub pre_roll_s: (f64, f64),
    pub tail_s: f64,
    /// Share of stereo files.
    pub stereo_share: f32,
    pub espeak: String,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            seed: 1,
            snrs_db: vec![None, Some(30.0), Some(20.0), Some(10.0), Some(5.0)],
            crosstalk_db: (10.0, 22.0),
            crosstalk_share: 0.8,
            pre_roll_s: (0.5, 1.2),
            tail_s: 0.3,
            stereo_share: 0.25,
            espeak: "espeak-ng".into(),
        }
    }
}

/// What was rendered for one clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rendered {
    pub id: String,
    /// WAV file name, relative to the output folder.
    pub audio: String,
    pub rate: u32,
    pub channels: u16,
    /// True onset of the user's speech in the file (seconds); `None` for negative clips.
    pub onset_s: Option<f64>,
    /// End of the user's speech (seconds).
    pub end_s: Option<f64>,
    pub duration_s: f64,
    pub voice: String,
    pub wpm: u32,
    pub pitch: u32,
    pub snr_db: Option<f32>,
    pub crosstalk_db: Option<f32>,
    pub noise: String,
}

fn seed_for(seed: u64, id: &str) -> u64 {
    // FNV-1a over the id, mixed with the seed
    let mut h: u64 = 0xcbf29ce484222325 ^ seed.wrapping_mul(0x9E3779B97F4A7C15);
    for b in id.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// Synthesises `text` with espeak-ng; returns mono samples and their rate.
pub fn espeak(bin: &str, text: &str, voice: &str, wpm: u32, pitch: u32) -> Result<(Vec<f32>, u32), RenderError> {
    let out = Command::new(bin)
        .args(["-v", voice, "-s", &wpm.to_string(), "-p", &pitch.to_string(), "--stdout", "--", text])
        .output()
        .map_err(|e| RenderError::NoEspeak(e.to_string()))?;
    if !out.status.success() {
        return Err(RenderError::Espeak {
            text: text.into(),
            reason: String::from_utf8_lossy(&out.stderr).into_owned(),
        });
    }
    let audio = decode_wav(&out.stdout).map_err(|reason| RenderError::Espeak { text: text.into(), reason })?;
    Ok((audio.samples, audio.rate))
}

/// Index of the first sample of `x` whose 10 ms RMS reaches `rel_db` below the clip's loudest
/// 10 ms window: the speech onset of a clean signal.
pub fn clean_onset(x: &[f32], rate: u32, rel_db: f32) -> Option<usize> {
    let w = (rate as usize / 100).max(1);
    let rms: Vec<f32> = x.chunks(w).map(|c| (c.iter().map(|v| v * v).sum::<f32>() / c.len() as f32).sqrt()).collect();
    let peak = rms.iter().copied().fold(0.0, f32::max);
    if peak <= 0.0 {
        return None;
    }
    let thr = peak * 10f32.powf(-rel_db / 20.0);
    let k = rms.iter().position(|&r| r >= thr)?;
    // refine inside the window: first sample above the threshold amplitude
    let start = k * w;
    let fine = x[start..(start + w).min(x.len())].iter().position(|v| v.abs() >= thr).unwrap_or(0);
    Some(start + fine)
}

fn active_rms(x: &[f32], rate: u32) -> f32 {
    let w = (rate as usize / 50).max(1);
    let mut frames: Vec<f32> = x.chunks(w).map(|c| c.iter().map(|v| v * v).sum::<f32>() / c.len() as f32).collect();
    frames.sort_by(|a, b| b.total_cmp(a));
    let top = &frames[..(frames.len() / 2).max(1)];
    (top.iter().sum::<f32>() / top.len() as f32).sqrt()
}

/// Seeded noise of a colour: white, pink (Kellet's filter) or brown (leaky integrator).
pub fn noise(kind: &str, n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut white = || rng.random_range(-1.0f32..1.0);
    match kind {
        "pink" => {
            let (mut b0, mut b1, mut b2) = (0.0f32, 0.0f32, 0.0f32);
            (0..n)
                .map(|_| {
                    let w = white();
                    b0 = 0.99765 * b0 + w * 0.0990460;
                    b1 = 0.96300 * b1 + w * 0.2965164;
                    b2 = 0.57000 * b2 + w * 1.0526913;
                    (b0 + b1 + b2 + w * 0.1848) * 0.2
                })
                .collect()
        }
        "brown" => {
            let mut y = 0.0f32;
            (0..n)
                .map(|_| {
                    y = 0.995 * y + 0.1 * white();
                    y
                })
                .collect()
        }
        _ => (0..n).map(|_| white()).collect(),
    }
}

/// Renders one case into `out_dir`.
pub fn render_case(case: &Case, cfg: &RenderConfig, out_dir: &Path) -> Result<Rendered, RenderError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed_for(cfg.seed, &case.id));
    let female = rng.random_bool(0.5);
    let accent = ACCENTS[rng.random_range(0..ACCENTS.len())];
    let variant =
        if female { FEMALE[rng.random_range(0..FEMALE.len())] } else { MALE[rng.random_range(0..MALE.len())] };
    let voice = format!("{accent}+{variant}");
    let wpm = rng.random_range(135..=205u32);
    let pitch = rng.random_range(25..=75u32);
    let mut text = case.user_text.trim().to_string();
    if text.is_empty() {
        return Err(RenderError::Case { id: case.id.clone(), reason: "empty user_text".into() });
    }
    if crate::respond::is_question(&text) && !text.ends_with('?') {
        text = text.trim_end_matches(['.', ',', '!', '-']).to_string() + "?";
    }
    let (user, sr) = espeak(&cfg.espeak, &text, &voice, wpm, pitch)?;
    let onset_in_user = clean_onset(&user, sr, 40.0).unwrap_or(0);
    let end_in_user = user.len() - clean_onset(&user.iter().rev().copied().collect::<Vec<_>>(), sr, 40.0).unwrap_or(0);
    let user = &user[onset_in_user..end_in_user.max(onset_in_user + 1)];
    let user_level = active_rms(user, sr).max(1e-6);
    let gain = rng.random_range(0.25f32..0.9) / user.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    let pre = rng.random_range(cfg.pre_roll_s.0..cfg.pre_roll_s.1);
    let pre_n = (pre * sr as f64) as usize;
    let tail_n = (cfg.tail_s * sr as f64) as usize;
    let total = pre_n + user.len() + tail_n;
    let mut mix = vec![0.0f32; total];
    for (i, v) in user.iter().enumerate() {
        mix[pre_n + i] = v * gain;
    }
    let speech_level = user_level * gain;
    // robot crosstalk: the robot's words from shortly before the interruption point on
    let mut crosstalk_db = None;
    if rng.random::<f32>() < cfg.crosstalk_share {
        let words = robot_words(&case.robot_text);
        let said = case.said().min(words.len());
        let from = said.saturating_sub(4);
        let robot_text = if from < words.len() { words[from..].join(" ") } else { case.robot_text.clone() };
        let (robot, rsr) = espeak(&cfg.espeak, &robot_text, ROBOT_VOICE, 175, 50)?;
        let robot = if rsr != sr { resample(&robot, rsr, sr)? } else { robot };
        let db = rng.random_range(cfg.crosstalk_db.0..cfg.crosstalk_db.1);
        let g = speech_level * 10f32.powf(-db / 20.0) / active_rms(&robot, sr).max(1e-6);
        // the robot talks from the start of the clip: by the user's onset it has said about
        // the last words before the interruption point, and it goes on over the user
        for (m, v) in mix.iter_mut().zip(&robot) {
            *m += v * g;
        }
        crosstalk_db = Some(db);
    }
    let snr_db = cfg.snrs_db[rng.random_range(0..cfg.snrs_db.len())];
    let noise_kind = ["white", "pink", "brown"][rng.random_range(0..3)];
    if let Some(snr) = snr_db {
        let nz = noise(noise_kind, total, &mut rng);
        let nr = (nz.iter().map(|v| v * v).sum::<f32>() / nz.len() as f32).sqrt().max(1e-9);
        let g = speech_level * 10f32.powf(-snr / 20.0) / nr;
        for (m, v) in mix.iter_mut().zip(&nz) {
            *m += v * g;
        }
    }
    let peak = mix.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    if peak > 0.99 {
        let s = 0.99 / peak;
        mix.iter_mut().for_each(|v| *v *= s);
    }
    finish(
        case.id.clone(),
        mix,
        sr,
        Some((pre_n, pre_n + user.len())),
        &mut rng,
        cfg,
        out_dir,
        voice,
        wpm,
        pitch,
        snr_db,
        crosstalk_db,
        if snr_db.is_some() { noise_kind } else { "none" },
    )
}

#[allow(clippy::too_many_arguments)]
fn finish(
    id: String,
    mix: Vec<f32>,
    sr: u32,
    span: Option<(usize, usize)>,
    rng: &mut ChaCha8Rng,
    cfg: &RenderConfig,
    out_dir: &Path,
    voice: String,
    wpm: u32,
    pitch: u32,
    snr_db: Option<f32>,
    crosstalk_db: Option<f32>,
    noise: &str,
) -> Result<Rendered, RenderError> {
    let rate = RATES[rng.random_range(0..RATES.len())];
    let out = if rate != sr { resample(&mix, sr, rate)? } else { mix };
    let stereo = rng.random::<f32>() < cfg.stereo_share;
    let (data, channels) = if stereo {
        let pan = rng.random_range(0.7f32..1.0);
        (out.iter().flat_map(|v| [v * pan, v * (2.0 - pan)]).map(|v| v.clamp(-1.0, 1.0)).collect::<Vec<f32>>(), 2u16)
    } else {
        (out.clone(), 1u16)
    };
    let name = format!("{}.wav", sanitize(&id));
    write_wav_i16(out_dir.join(&name), &data, channels, rate)?;
    Ok(Rendered {
        id,
        audio: name,
        rate,
        channels,
        onset_s: span.map(|(a, _)| a as f64 / sr as f64),
        end_s: span.map(|(_, b)| b as f64 / sr as f64),
        duration_s: out.len() as f64 / rate as f64,
        voice,
        wpm,
        pitch,
        snr_db,
        crosstalk_db,
        noise: noise.into(),
    })
}

fn sanitize(id: &str) -> String {
    id.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// Renders a negative clip of `seconds`: robot speech (`robot_text`) with noise, or noise alone
/// when `robot_text` is `None`, at `snr_db` relative to a nominal user speech level.
pub fn render_negative(
    id: &str,
    robot_text: Option<&str>,
    seconds: f64,
    snr_db: f32,
    cfg: &RenderConfig,
    out_dir: &Path,
) -> Result<Rendered, RenderError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed_for(cfg.seed, id));
    let sr = 22_050u32;
    let total = (seconds * sr as f64) as usize;
    let nominal = 0.1f32; // a user's speech level (RMS) the SNR and crosstalk refer to
    let mut mix = vec![0.0f32; total];
    let mut crosstalk_db = None;
    if let Some(text) = robot_text {
        let (robot, rsr) = espeak(&cfg.espeak, text, ROBOT_VOICE, 175, 50)?;
        let robot = if rsr != sr { resample(&robot, rsr, sr)? } else { robot };
        let db = rng.random_range(cfg.crosstalk_db.0..cfg.crosstalk_db.1);
        let g = nominal * 10f32.powf(-db / 20.0) / active_rms(&robot, sr).max(1e-6);
        let mut j = 0;
        while j < total {
            for v in &robot {
                if j >= total {
                    break;
                }
                mix[j] += v * g;
                j += 1;
            }
            j += (rng.random_range(0.2f64..0.8) * sr as f64) as usize;
        }
        crosstalk_db = Some(db);
    }
    let kind = ["white", "pink", "brown"][rng.random_range(0..3)];
    let nz = noise(kind, total, &mut rng);
    let nr = (nz.iter().map(|v| v * v).sum::<f32>() / nz.len().max(1) as f32).sqrt().max(1e-9);
    let g = nominal * 10f32.powf(-snr_db / 20.0) / nr;
    for (m, v) in mix.iter_mut().zip(&nz) {
        *m += v * g;
    }
    finish(
        id.to_string(),
        mix,
        sr,
        None,
        &mut rng,
        cfg,
        out_dir,
        ROBOT_VOICE.into(),
        175,
        50,
        Some(snr_db),
        crosstalk_db,
        kind,
    )
}

/// Renders `cases` into `out_dir` on `threads` threads, in order.
pub fn render_all(
    cases: &[Case],
    cfg: &RenderConfig,
    out_dir: &Path,
    threads: usize,
) -> Vec<Result<Rendered, RenderError>> {
    let threads = threads.max(1);
    let mut results: Vec<Option<Result<Rendered, RenderError>>> = (0..cases.len()).map(|_| None).collect();
    let chunk = cases.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (cs, rs) in cases.chunks(chunk).zip(results.chunks_mut(chunk)) {
            s.spawn(move || {
                for (c, r) in cs.iter().zip(rs.iter_mut()) {
                    *r = Some(render_case(c, cfg, out_dir));
                }
            });
        }
    });
    results.into_iter().map(|r| r.expect("every case rendered")).collect()
}

/// Where rendered cases are listed: `DIR/rendered.jsonl`.
pub fn manifest_path(out_dir: &Path) -> PathBuf {
    out_dir.join("rendered.jsonl")
}
