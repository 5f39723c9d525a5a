//! Real WAV files through the acoustic path: the committed rendered fixtures (16-48 kHz, mono and
//! stereo, crosstalk and noise) and a fresh espeak-ng render (needs espeak-ng, which .ci/run
//! installs).

use bargein::data::read_cases;
use bargein::features::audio::{read_wav, resample_to_16k};
use bargein::pipeline::audio_input;
use bargein::render::{render_case, RenderConfig};
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn fixtures_onsets_are_found_near_the_truth() {
    let manifest = root().join("tests/fixtures/audio/rendered.jsonl");
    let cases = read_cases(&manifest).unwrap();
    assert_eq!(cases.len(), 11);
    let mut errors = Vec::new();
    let mut rates = std::collections::BTreeSet::new();
    for c in &cases {
        let a = read_wav(root().join("tests/fixtures/audio").join(c.audio.as_ref().unwrap())).unwrap();
        rates.insert((a.rate, a.channels));
        let x = resample_to_16k(&a.samples, a.rate).unwrap();
        let input = audio_input(&x, &Default::default(), None).unwrap_or_else(|| panic!("{}: no speech found", c.id));
        let truth = c.extra["render"]["onset_s"].as_f64().unwrap();
        errors.push((input.onset_s - truth).abs());
        assert!(input.summary.tokens.iter().flatten().all(|v| v.is_finite()));
        assert!(input.end_s > input.onset_s);
    }
    assert!(rates.len() >= 4, "several rates and channel counts: {rates:?}");
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    assert!(median <= 0.030, "median onset error {median}");
    assert!(errors.iter().all(|e| *e <= 0.15), "{errors:?}");
}

#[test]
fn render_is_deterministic_and_records_the_onset() {
    let cases = read_cases(root().join("tests/fixtures/cases.jsonl")).unwrap();
    let dir = std::env::temp_dir().join(format!("bargein-render-{}", std::process::id()));
    let (a, b) = (dir.join("a"), dir.join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let cfg = RenderConfig { seed: 4, ..RenderConfig::default() };
    for c in &cases[..4] {
        let ra = render_case(c, &cfg, &a).expect("espeak-ng renders (install espeak-ng)");
        let rb = render_case(c, &cfg, &b).unwrap();
        assert_eq!(ra, rb);
        let bytes_a = std::fs::read(a.join(&ra.audio)).unwrap();
        assert_eq!(bytes_a, std::fs::read(b.join(&rb.audio)).unwrap(), "same seed, same file");
        assert!(bargein::render::RATES.contains(&ra.rate));
        let onset = ra.onset_s.unwrap();
        let end = ra.end_s.unwrap();
        assert!(onset >= cfg.pre_roll_s.0 - 1e-9 && onset <= cfg.pre_roll_s.1 + 1e-9, "{onset}");
        assert!(end > onset && end < ra.duration_s);
        let audio = read_wav(a.join(&ra.audio)).unwrap();
        assert_eq!((audio.rate, audio.channels), (ra.rate, ra.channels));
        assert!((audio.duration_s() - ra.duration_s).abs() < 0.01);
    }
    let other = render_case(&cases[0], &RenderConfig { seed: 5, ..RenderConfig::default() }, &a).unwrap();
    let first = render_case(&cases[0], &cfg, &b).unwrap();
    assert!(
        other.voice != first.voice || other.wpm != first.wpm || other.rate != first.rate,
        "a different seed varies the voice"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
