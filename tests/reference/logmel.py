#!/usr/bin/env python3
"""Independent reference for bargein's acoustic frames, written from the recipe in
src/features/acoustic.rs (numpy only): log-mel, energy (dBFS) per frame of a 16 kHz mono WAV.

Usage: logmel.py IN.wav   -> prints JSON {"log_mel": [[80 floats] per frame], "energy_db": [...]}
"""
import json
import sys
import wave

import numpy as np

SR, WIN, HOP, NFFT, NMELS = 16000, 400, 160, 1024, 80


def read_wav(path):
    with wave.open(path, "rb") as w:
        if w.getframerate() != SR:
            sys.exit(f"{path}: expected {SR} Hz, got {w.getframerate()}")
        width, channels, n = w.getsampwidth(), w.getnchannels(), w.getnframes()
        raw = w.readframes(n)
    if width != 2:
        sys.exit(f"{path}: expected 16-bit PCM")
    x = np.frombuffer(raw, dtype="<i2").astype(np.float64) / 32768.0
    return x.reshape(-1, channels).mean(axis=1)


def hz_to_mel(f):
    return 2595.0 * np.log10(1.0 + f / 700.0)


def mel_to_hz(m):
    return 700.0 * (10.0 ** (m / 2595.0) - 1.0)


def mel_bank():
    points = mel_to_hz(np.linspace(0.0, hz_to_mel(SR / 2), NMELS + 2))
    freqs = np.arange(NFFT // 2 + 1) * SR / NFFT
    bank = np.zeros((NMELS, freqs.size))
    for k in range(NMELS):
        lo, c, hi = points[k], points[k + 1], points[k + 2]
        rising = (freqs > lo) & (freqs < c)
        falling = (freqs >= c) & (freqs < hi)
        bank[k, rising] = (freqs[rising] - lo) / (c - lo)
        bank[k, falling] = (hi - freqs[falling]) / (hi - c)
    return bank


def main(path):
    x = read_wav(path)
    n_frames = 0 if len(x) < WIN else 1 + (len(x) - WIN) // HOP
    window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(WIN) / WIN)
    bank = mel_bank()
    log_mel, energy = [], []
    for i in range(n_frames):
        frame = x[i * HOP: i * HOP + WIN]
        power = np.abs(np.fft.rfft(frame * window, n=NFFT)) ** 2
        log_mel.append(np.log(np.maximum(bank @ power, 1e-10)).tolist())
        rms = np.sqrt(np.mean(frame ** 2))
        energy.append(max(20 * np.log10(rms * np.sqrt(2)), -120.0) if rms > 0 else -120.0)
    print(json.dumps({"log_mel": log_mel, "energy_db": energy}))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
