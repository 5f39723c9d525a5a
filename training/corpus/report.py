#!/usr/bin/env python3
"""Corpus statistics for data/README.md: counts per split, setting and label; agreement between
the teacher passes and the writers (Cohen's kappa, overall and per class one-vs-rest); the
disagreements. Usage: report.py  (reads data/{train,dev,test}.jsonl)"""
import collections
import json
import os
import re

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
INTENTS = ["cooperative-agreement", "cooperative-assistance", "cooperative-clarification", "disruptive"]
SHORT = {"cooperative-agreement": "agreement", "cooperative-assistance": "assistance",
         "cooperative-clarification": "clarification", "disruptive": "disruptive"}


def load(split):
    with open(os.path.join(ROOT, "data", f"{split}.jsonl"), encoding="utf-8") as f:
        return [json.loads(l) for l in f if l.strip()]


def kappa(a, b, labels=INTENTS):
    n = len(a)
    po = sum(x == y for x, y in zip(a, b)) / n
    ca, cb = collections.Counter(a), collections.Counter(b)
    pe = sum(ca[l] * cb[l] for l in labels) / (n * n)
    return (po - pe) / (1 - pe) if pe < 1 else 1.0


def binary(xs, cls):
    return [x == cls for x in xs]


def main():
    splits = {s: load(s) for s in ("train", "dev", "test")}
    allc = [c for s in splits.values() for c in s]
    out = []
    out.append(f"cases {len(allc)}; distinct robot utterances {len({c['robot_text'] for c in allc})}; "
               f"distinct user utterances {len({c['user_text'] for c in allc})}; settings {len({c['setting'] for c in allc})}")
    lower = sum(1 for c in allc if c["user_text"] == c["user_text"].lower() and not re.search(r"[.,!?;:]", c["user_text"]))
    out.append(f"user text lower-case without punctuation: {lower / len(allc):.1%}; cases with earlier turns: "
               f"{sum(1 for c in allc if c.get('history')) / len(allc):.1%}")
    out.append("")
    out.append("| split | cases | " + " | ".join(SHORT[l] for l in INTENTS) + " |")
    out.append("|---|---|" + "---|" * 4)
    for s, cs in list(splits.items()) + [("all", allc)]:
        cnt = collections.Counter(c["label"] for c in cs)
        out.append(f"| {s} | {len(cs)} | " + " | ".join(f"{cnt[l]} ({cnt[l] / len(cs):.0%})" for l in INTENTS) + " |")
    out.append("")
    test = splits["test"]
    out.append(f"test: {sum(c['domain'] == 'out' for c in test)} out-of-domain cases (settings never in train or dev), "
               f"{sum(c['domain'] == 'in' for c in test)} in-domain cases (held-out robot turns of train settings)")
    out.append("")
    out.append("| setting | split | cases | " + " | ".join(SHORT[l] for l in INTENTS) + " |")
    out.append("|---|---|---|" + "---|" * 4)
    by = collections.defaultdict(list)
    for s, cs in splits.items():
        for c in cs:
            by[c["setting"]].append((s, c))
    for setting in sorted(by):
        rows = by[setting]
        where = "/".join(sorted({s for s, _ in rows}, key=["train", "dev", "test"].index))
        cnt = collections.Counter(c["label"] for _, c in rows)
        out.append(f"| {setting} | {where} | {len(rows)} | " + " | ".join(str(cnt[l]) for l in INTENTS) + " |")
    out.append("")
    a = [c["teacher"][0]["label"] for c in allc]
    b = [c["teacher"][1]["label"] for c in allc]
    w = [c["writer_label"] for c in allc]
    final = [c["label"] for c in allc]
    out.append("| pair | agreement | kappa | " + " | ".join(f"kappa {SHORT[l]}" for l in INTENTS) + " |")
    out.append("|---|---|---|" + "---|" * 4)
    for name, x, y in [("teacher A vs teacher B", a, b), ("teacher A vs writer", a, w), ("teacher B vs writer", b, w),
                       ("majority label vs writer", final, w)]:
        per = [kappa(binary(x, l), binary(y, l), [True, False]) for l in INTENTS]
        agree = sum(p == q for p, q in zip(x, y)) / len(x)
        out.append(f"| {name} | {agree:.1%} | {kappa(x, y):.3f} | " + " | ".join(f"{k:.3f}" for k in per) + " |")
    out.append("")
    unanimous = sum(1 for c in allc if len(c["soft_label"]) == 1)
    teachers_split = sum(1 for x, y in zip(a, b) if x != y)
    both_vs_writer = sum(1 for x, y, z in zip(a, b, w) if x == y != z)
    three_way = sum(1 for x, y, z in zip(a, b, w) if len({x, y, z}) == 3)
    out.append(f"all three votes agree: {unanimous} ({unanimous / len(allc):.1%}); the two teachers disagree: {teachers_split} "
               f"(label = the vote the writer shares, or the writer's when all three differ: {three_way}); both teachers "
               f"agree against the writer: {both_vs_writer} (label = the teachers'). Every case is kept, with its votes as "
               f"soft_label.")
    print("\n".join(out))


if __name__ == "__main__":
    main()
