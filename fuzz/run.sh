#!/usr/bin/env bash
# Fuzz the entry points with libFuzzer through cargo-fuzz, on the stable toolchain.
#   fuzz/run.sh smoke        # every target for SMOKE_S seconds (default 12): the CI smoke
#   fuzz/run.sh long         # every target for 1,000,000 executions or 30 minutes, whichever first
#   fuzz/run.sh long TARGET  # one target
# cargo-fuzz passes nightly-only flags (-Z...); RUSTC_BOOTSTRAP=1 lets the stable compiler take
# them. No sanitizer (--sanitizer none): the project has no unsafe code outside its
# dependencies, and panics, hangs (-timeout=1 s per input) and memory (-rss_limit_mb) are what
# is checked. Findings land in fuzz/artifacts/TARGET/.
set -euo pipefail
cd "$(dirname "$0")"
export RUSTC_BOOTSTRAP=1
mode=${1:-smoke}
targets=${2:-"case_file llm_response session_events serve_line wav_features"}
if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "cargo-fuzz is missing: cargo install cargo-fuzz --locked" >&2
  exit 1
fi
cargo fuzz build -O --sanitizer none
for t in $targets; do
  mkdir -p "corpus/$t"
  case "$mode" in
    smoke) limits=(-max_total_time="${SMOKE_S:-12}") ;;
    long) limits=(-runs=1000000 -max_total_time=1800) ;;
    *) echo "usage: fuzz/run.sh smoke|long [TARGET]" >&2; exit 2 ;;
  esac
  echo "== $t ($mode)"
  cargo fuzz run -O --sanitizer none "$t" "corpus/$t" "seeds/$t" -- \
    "${limits[@]}" -timeout=1 -rss_limit_mb=1024 -max_len=65536 -print_final_stats=1 2>&1 |
    grep -E '^(stat::number_of_executed_units|stat::peak_rss_mb|Done|==[0-9]+== ERROR|thread .* panicked|SUMMARY|INFO: Running with)' || true
  if find "artifacts/$t" -maxdepth 1 \( -name 'crash-*' -o -name 'timeout-*' -o -name 'oom-*' \) 2>/dev/null | grep -q .; then
    echo "fuzz target $t found a failing input: see fuzz/artifacts/$t" >&2
    exit 1
  fi
done
