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
mkdir -p runs
# the in-domain and out-of-domain slices of data/test.jsonl (its `domain` field)
for d in in out; do
  python3 -c "import json,sys
for l in open('data/test.jsonl'):
    if l.strip() and json.loads(l).get('domain') == sys.argv[1]: print(l.rstrip())" "$d" > "runs/test-$d.jsonl"
done
eval_model() { # DIR OUTPREFIX [extra eval args]
  local dir=$1 out=$2; shift 2
  nice -n 10 "$bin" eval --data data/test.jsonl --model "$dir" --json "$@" > "$out-text.json"
  nice -n 10 "$bin" eval --data data/test.jsonl --model "$dir" --json --audio "$audio" "$@" > "$out-audio.json"
  for d in in out; do
    nice -n 10 "$bin" eval --data "runs/test-$d.jsonl" --model "$dir" --json "$@" > "$out-$d-text.json"
  done
}
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(robustness ablation-with-unsaid ablation-no-timing ablation-audio-only scratch vocab-trained)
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
