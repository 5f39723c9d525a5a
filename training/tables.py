#!/usr/bin/env python3
"""Prints the model-card rows for the runs under runs/ (from training/ablations.sh and the
MiniLM reference): test macro-F1 text only / text + audio, in-domain / out-of-domain, stop P/R."""
import json
import os
import sys

root = sys.argv[1] if len(sys.argv) > 1 else "runs"


def load(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def row(name, prefix):
    t, a = load(prefix + "-text.json"), load(prefix + "-audio.json")
    i, o = load(prefix + "-in-text.json"), load(prefix + "-out-text.json")
    if t is None:
        return
    cells = [name, f"{t['macro_f1']:.4f}", f"{a['macro_f1']:.4f}" if a else "-"]
    if i and o:
        cells += [f"{i['macro_f1']:.4f}", f"{o['macro_f1']:.4f}", f"{(i['macro_f1'] - o['macro_f1']) * 100:.1f}"]
    else:
        cells += ["-", "-", "-"]
    sd = t["stop_detection"]
    cells += [f"{sd['precision']:.4f}", f"{sd['recall']:.4f}", f"{t['policy_success']['model']:.4f}"]
    print("| " + " | ".join(cells) + " |")


print("| model | test macro-F1 text | text + audio | in-domain | out-of-domain | gap (pts) | stop P | stop R | policy |")
print("|---|---|---|---|---|---|---|---|---|")
for name in sorted(os.listdir(root)):
    p = os.path.join(root, name, "eval-test")
    if os.path.isfile(p + "-text.json"):
        row(name, p)
rob = os.path.join(root, "robustness")
if os.path.isdir(rob):
    print("\n| WER | macro-F1 text | macro-F1 text + audio | stop R text | stop R text + audio |")
    print("|---|---|---|---|---|")
    for w in ["0", "0.05", "0.15", "0.30"]:
        t, a = load(f"{rob}/wer-{w}-text.json"), load(f"{rob}/wer-{w}-audio.json")
        if t and a:
            print(f"| {w} | {t['macro_f1']:.4f} | {a['macro_f1']:.4f} | {t['stop_detection']['recall']:.4f} | "
                  f"{a['stop_detection']['recall']:.4f} |")
