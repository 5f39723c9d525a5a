#!/usr/bin/env python3
"""Validate writer files (data/raw/writer-*/SETTING.jsonl): one robot turn per line, each with
1-4 alternative interruptions. Prints counts and the share of ASR-style user text.
Usage: check_raw.py FILE [FILE...]   (exit 1 on the first malformed line, naming file and line)"""
import json, re, sys, collections

LABELS = {"cooperative-agreement", "cooperative-assistance", "cooperative-clarification", "disruptive"}

def fail(path, n, msg):
    print(f"{path}:{n}: {msg}", file=sys.stderr)
    sys.exit(1)

def main(paths):
    labels = collections.Counter()
    turns = cases = lower_nopunct = hist = 0
    robots, users = set(), set()
    for path in paths:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    o = json.loads(line)
                except json.JSONDecodeError as e:
                    fail(path, n, f"not JSON: {e}")
                for k in ("setting", "context", "robot_text", "interruptions"):
                    if k not in o:
                        fail(path, n, f"missing field {k!r}")
                words = o["robot_text"].split()
                if not 12 <= len(words) <= 140:
                    fail(path, n, f"robot_text has {len(words)} words (want 12-140)")
                h = o.get("history", [])
                if not isinstance(h, list) or any(t.get("role") not in ("robot", "user") or not t.get("text") for t in h):
                    fail(path, n, "history must be a list of {role: robot|user, text}")
                hist += bool(h)
                ints = o["interruptions"]
                if not isinstance(ints, list) or not 1 <= len(ints) <= 4:
                    fail(path, n, "interruptions must be a list of 1-4 objects")
                turns += 1
                robots.add(o["robot_text"])
                for i in ints:
                    sw = i.get("said_words")
                    if not isinstance(sw, int) or not 1 <= sw < len(words):
                        fail(path, n, f"said_words {sw!r} must be an integer in 1..{len(words)-1}")
                    if i.get("label") not in LABELS:
                        fail(path, n, f"label {i.get('label')!r} is not one of {sorted(LABELS)}")
                    u = i.get("user_text", "")
                    if not isinstance(u, str) or not u.strip():
                        fail(path, n, "empty user_text")
                    labels[i["label"]] += 1
                    users.add(u)
                    cases += 1
                    if u == u.lower() and not re.search(r"[.,!?;:]", u):
                        lower_nopunct += 1
    print(f"turns {turns}, cases {cases}, distinct robot {len(robots)}, distinct user {len(users)}")
    print(f"turns with history {hist/max(turns,1):.0%}; user text lower-case without punctuation {lower_nopunct/max(cases,1):.0%}")
    for k in sorted(LABELS):
        print(f"  {k}: {labels[k]} ({labels[k]/max(cases,1):.0%})")

if __name__ == "__main__":
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr); sys.exit(2)
    main(sys.argv[1:])
