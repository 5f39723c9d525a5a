#!/usr/bin/env python3
"""Check a teacher's label file against its input: every input id labelled exactly once with one
of the four labels. Usage: check_labels.py INPUT.jsonl LABELS.jsonl"""
import collections
import json
import sys

INTENTS = {"cooperative-agreement", "cooperative-assistance", "cooperative-clarification", "disruptive"}


def main(inp, out):
    want = [json.loads(l)["id"] for l in open(inp, encoding="utf-8") if l.strip()]
    got = collections.Counter()
    labels = collections.Counter()
    try:
        lines = open(out, encoding="utf-8").read().splitlines()
    except FileNotFoundError:
        lines = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            o = json.loads(line)
        except json.JSONDecodeError as e:
            sys.exit(f"{out}:{n}: not JSON: {e}")
        if o.get("label") not in INTENTS:
            sys.exit(f"{out}:{n}: label {o.get('label')!r} is not one of {sorted(INTENTS)}")
        got[o.get("id")] += 1
        labels[o["label"]] += 1
    missing = [i for i in want if got[i] == 0]
    dup = [i for i, c in got.items() if c > 1]
    extra = [i for i in got if i not in set(want)]
    print(f"labelled {sum(got.values())} of {len(want)}; missing {len(missing)}; duplicates {len(dup)}; unknown ids {len(extra)}")
    for k in sorted(INTENTS):
        print(f"  {k}: {labels[k]}")
    if missing:
        print(f"next unlabelled: {missing[0]}")
    if dup or extra:
        print(f"fix: duplicates {dup[:5]}, unknown {extra[:5]}")
        sys.exit(1)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
