//! The Rust acoustic frames against an independent numpy implementation of the same recipe
//! (tests/reference/logmel.py): log-mel and energy within 1e-3 on the same WAVs. Needs python3
//! with numpy (installed by .ci/run).

use bargein::features::acoustic::frames;
use bargein::features::audio::{read_wav, write_wav_i16};
use std::path::PathBuf;
use std::process::Command;

fn signals() -> Vec<(&'static str, Vec<f32>)> {
    let sr = 16_000.0f64;
    let n = 32_000;
    let mut seed = 12345u64;
    let mut rnd = move || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (seed >> 40) as f64 / (1u64 << 24) as f64 * 2.0 - 1.0
    };
    // a voiced, gliding harmonic "vowel" with breath noise and a pause
    let vowel: Vec<f32> = (0..n)
        .map(|i| {
            let t = i as f64 / sr;
            let f0 = 140.0 + 40.0 * (2.0 * std::f64::consts::PI * 1.5 * t).sin();
            let phase = 2.0
                * std::f64::consts::PI
                * (140.0 * t
                    - 40.0 / (2.0 * std::f64::consts::PI * 1.5) * ((2.0 * std::f64::consts::PI * 1.5 * t).cos() - 1.0));
            let _ = f0;
            let harmonics: f64 = (1..8).map(|h| (h as f64 * phase).sin() / h as f64).sum();
            let gate = if (0.9..1.2).contains(&t) { 0.0 } else { 1.0 };
            (0.25 * harmonics * gate + 0.01 * rnd()) as f32
        })
        .collect();
    let noise: Vec<f32> = (0..n).map(|_| (0.3 * rnd()) as f32).collect();
    let quiet: Vec<f32> = (0..8000).map(|i| (0.001 * (i as f64 * 0.05).sin()) as f32).collect();
    vec![("vowel", vowel), ("noise", noise), ("quiet", quiet)]
}

#[test]
fn log_mel_and_energy_match_numpy_reference() {
    let dir = std::env::temp_dir().join(format!("bargein-ref-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/logmel.py");
    for (name, x) in signals() {
        let wav = dir.join(format!("{name}.wav"));
        write_wav_i16(&wav, &x, 1, 16_000).unwrap();
        // Rust reads the same quantised file the reference reads
        let audio = read_wav(&wav).unwrap();
        let ours = frames(&audio.samples);
        let out =
            Command::new("python3").arg(&script).arg(&wav).output().expect("python3 runs (install python3 and numpy)");
        assert!(out.status.success(), "reference failed: {}", String::from_utf8_lossy(&out.stderr));
        let reference: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let ref_mel = reference["log_mel"].as_array().unwrap();
        let ref_energy = reference["energy_db"].as_array().unwrap();
        assert_eq!(ours.len(), ref_mel.len(), "{name}: frame count");
        let mut max_mel = 0.0f64;
        let mut max_energy = 0.0f64;
        for (f, (rm, re)) in ours.iter().zip(ref_mel.iter().zip(ref_energy)) {
            for (a, b) in f.log_mel.iter().zip(rm.as_array().unwrap()) {
                max_mel = max_mel.max((*a as f64 - b.as_f64().unwrap()).abs());
            }
            max_energy = max_energy.max((f.energy_db as f64 - re.as_f64().unwrap()).abs());
        }
        assert!(max_mel <= 1e-3, "{name}: log-mel differs by {max_mel}");
        assert!(max_energy <= 1e-3, "{name}: energy differs by {max_energy}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
