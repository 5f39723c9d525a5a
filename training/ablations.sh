#!/usr/bin/env bash
# Reproduces the ablation, vocabulary and robustness figures of models/default/README.md:
# trains each configuration named on the command line (default: all below) into runs/NAME
# (git-ignored; skipped when runs/NAME/metrics.json exists) and evaluates it on data/test.jsonl,
# text only and text + audio, into runs/NAME/eval-test-{text,audio}.json; `robustness` evaluates
# models/default under synthetic ASR noise (5, 15, 30% WER) with and without audio.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release/bargein
[ -x "$bin" ] || cargo build --release
audio=data/audio/test/rendered.jsonl
eval_model() { # DIR OUTPREFIX [extra eval args]
  local dir=$1 out=$2; shift 2
  nice -n 10 "$bin" eval --data data/test.jsonl --model "$dir" --json "$@" > "$out-text.json"
  nice -n 10 "$bin" eval --data data/test.jsonl --model "$dir" --json --audio "$audio" "$@" > "$out-audio.json"
}
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(robustness ablation-no-unsaid ablation-no-timing ablation-audio-only scratch vocab-trained)
mkdir -p runs
for name in "${names[@]}"; do
  if [ "$name" = robustness ]; then
    mkdir -p runs/robustness
    for wer in 0 0.05 0.15 0.30; do
      eval_model models/default "runs/robustness/wer-$wer" --noise "$wer"
    done
    continue
  fi
  if [ ! -f "runs/$name/metrics.json" ]; then
    nice -n 10 "$bin" train --config "training/$name.toml" --out "runs/$name" 2>&1 | grep -v '^step ' > "runs/$name.log"
  fi
  eval_model "runs/$name" "runs/$name/eval-test"
done
