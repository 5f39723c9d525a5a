#!/usr/bin/env python3
"""Round-trip latency of `bargein serve` over stdin/stdout, one request at a time (standard
library only): N robot turns of five events each; the asr_final of each turn makes a decision.

usage: python3 examples/serve_latency.py [--bargein target/release/bargein] [--classifier student|rules] [--turns 300]
Prints p50 / p99 in milliseconds of the decision (asr_final) and of the other events, measured
from writing the request to reading its reply (client overhead included).
"""
import argparse
import json
import subprocess
import time

TEXT = "Now add the garlic to the pan. Keep the heat at medium, and stir it for about thirty seconds, until it smells nutty."


def quantile(xs, f):
    xs = sorted(xs)
    return xs[int(f * (len(xs) - 1))]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bargein", default="target/release/bargein")
    p.add_argument("--classifier", default="student", choices=["student", "rules"])
    p.add_argument("--turns", type=int, default=300)
    args = p.parse_args()
    proc = subprocess.Popen([args.bargein, "serve", "--classifier", args.classifier],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    if json.loads(proc.stdout.readline()).get("type") != "ready":
        raise SystemExit("bargein serve did not start")
    other, decide = [], []
    for k in range(args.turns):
        t0 = k * 20.0
        events = [
            {"event": "robot_turn_started", "t": t0, "text": TEXT},
            {"event": "user_speech_started", "t": t0 + 3.0},
            {"event": "user_speech_ended", "t": t0 + 3.5},
            {"event": "asr_final", "t": t0 + 3.8, "text": "thirty seconds"},
            {"event": "robot_turn_finished", "t": t0 + 12.0},
        ]
        for e in events:
            start = time.perf_counter()
            proc.stdin.write(json.dumps(dict(e, v=1)) + "\n")
            proc.stdin.flush()
            reply = json.loads(proc.stdout.readline())
            ms = (time.perf_counter() - start) * 1000
            if reply["type"] != "steps":
                raise SystemExit(f"unexpected reply: {reply}")
            (decide if e["event"] == "asr_final" else other).append(ms)
    proc.stdin.close()
    proc.wait()
    print(json.dumps({
        "classifier": args.classifier,
        "turns": args.turns,
        "decision_ms": {"p50": quantile(decide, 0.5), "p99": quantile(decide, 0.99)},
        "other_event_ms": {"p50": quantile(other, 0.5), "p99": quantile(other, 0.99)},
    }))


if __name__ == "__main__":
    main()
