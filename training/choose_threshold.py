#!/usr/bin/env python3
"""Chooses the cascade's confidence threshold (fallback_below) on dev, with recorded teacher
answers standing in for the LLM (training/replay_teacher.py), and reports dev and test.

Rule: the largest threshold whose dev fallback rate (share of interruptions sent to the LLM)
stays within --budget (default 0.25: at most one interruption in four waits for the LLM).

    python3 training/choose_threshold.py --model models/default [--write]

--write stores the chosen value as `fallback_below` in MODEL/config.json (atomically).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start_replay(cases, labels, port):
    p = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "training", "replay_teacher.py"),
         "--cases", cases, "--labels", labels, "--port", str(port)],
        stderr=subprocess.PIPE, text=True)
    p.stderr.readline()  # "replaying N teacher labels ..."
    return p


def evaluate(binary, model, data, threshold, port):
    env = dict(os.environ, BARGEIN_LLM_URL=f"http://127.0.0.1:{port}/v1", BARGEIN_LLM_MODEL="replay")
    out = subprocess.run(
        [binary, "eval", "--data", data, "--model", model, "--classifier", "cascade",
         "--fallback-below", str(threshold), "--llm-deadline-ms", "5000", "--json"],
        env=env, check=True, capture_output=True, text=True).stdout
    r = json.loads(out)
    return {
        "threshold": threshold,
        "macro_f1": r["macro_f1"],
        "accuracy": r["accuracy"],
        "policy_success": r["policy_success"]["model"],
        "stop_precision": r["stop_detection"]["precision"],
        "stop_recall": r["stop_detection"]["recall"],
        "fallback_rate": r["cascade"]["fallback_rate"],
        "llm_answered": r["cascade"]["llm_answered_in_time"],
    }


def row(r):
    return ("| {threshold:.2f} | {fallback_rate:.3f} | {macro_f1:.4f} | {accuracy:.4f} | {policy_success:.4f} | "
            "{stop_precision:.3f} / {stop_recall:.3f} |").format(**r)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/default")
    ap.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "bargein"))
    ap.add_argument("--labels", default="data/labels/pass-B")
    ap.add_argument("--budget", type=float, default=0.25)
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    grid = [0.0] + [round(0.40 + 0.02 * i, 2) for i in range(26)] + [1.0]
    replay = start_replay("data/dev.jsonl", args.labels, args.port)
    try:
        time.sleep(0.3)
        dev = [evaluate(args.binary, args.model, "data/dev.jsonl", t, args.port) for t in grid]
    finally:
        replay.terminate()
    ok = [r for r in dev if r["fallback_rate"] <= args.budget]
    chosen = max(ok, key=lambda r: r["threshold"])
    print(f"dev sweep ({args.labels} answers; budget {args.budget}):")
    print("| threshold | fallback rate | macro-F1 | accuracy | policy | stop P / R |")
    print("|---|---|---|---|---|---|")
    for r in dev:
        print(row(r) + (" **chosen**" if r is chosen else ""))
    replay = start_replay("data/test.jsonl", args.labels, args.port + 1)
    try:
        time.sleep(0.3)
        test = [evaluate(args.binary, args.model, "data/test.jsonl", t, args.port + 1)
                for t in (0.0, chosen["threshold"], 1.0)]
    finally:
        replay.terminate()
    print("\ntest (student alone / chosen threshold / LLM always):")
    print("| threshold | fallback rate | macro-F1 | accuracy | policy | stop P / R |")
    print("|---|---|---|---|---|---|")
    for r in test:
        print(row(r))
    if args.write:
        path = os.path.join(args.model, "config.json")
        with open(path, encoding="utf-8") as fh:
            cfg = json.load(fh)
        cfg["fallback_below"] = chosen["threshold"]
        fd, tmp = tempfile.mkstemp(dir=args.model, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(cfg, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
        print(f"\nwrote fallback_below = {chosen['threshold']} to {path}")


if __name__ == "__main__":
    main()
