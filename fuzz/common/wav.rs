//! The WAV decoder and the acoustic pipeline (resample, frames, VAD, summary).
//! (shared by the fuzz target and tests/fuzz_regressions.rs)

pub fn run(data: &[u8]) {
    let Ok(audio) = bargein::features::audio::decode_wav(data) else { return };
    assert!(audio.samples.iter().all(|s| s.is_finite()), "decoded samples are finite");
    // long clips are legal but slow to fuzz: the features of the first 10 s
    let n = audio.samples.len().min(audio.rate as usize * 10);
    let Ok(s16) = bargein::features::audio::resample_to_16k(&audio.samples[..n], audio.rate) else { return };
    if let Some(a) = bargein::pipeline::audio_input(&s16, &Default::default(), None) {
        assert!(a.onset_s.is_finite() && a.end_s >= a.onset_s);
    }
}
