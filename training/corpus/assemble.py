#!/usr/bin/env python3
"""Assemble the corpus from the writers' files (data/raw/writer-*/SETTING.jsonl).

  assemble.py teacher-inputs   writes data/labels/inputs/writer-N.jsonl: every case without the
                               writer's label or tag, for the teacher passes
  assemble.py build            merges writer and teacher labels into data/{train,dev,test}.jsonl

Nothing here writes sentences: it splits robot turns into cases, computes timing from the word
counts at a per-turn speaking rate, assigns splits, and counts votes.

Timing: each robot turn gets a speaking rate drawn from N(2.9, 0.25) words/s clipped to
[2.3, 3.5], seeded by the turn's text; elapsed_s = said_words / rate plus up to 150 ms of
onset jitter; remaining_s = (words - said_words) / rate.

Splits: the settings marked `test` in settings.tsv are test only (out of domain). Of the other
settings' robot turns, a hash of the robot text sends 8% to test (the in-domain slice), 10% to
dev and the rest to train, so no robot utterance crosses splits.
"""
import collections
import glob
import hashlib
import json
import os
import random
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
RAW = os.path.join(ROOT, "data", "raw")
LABELS = os.path.join(ROOT, "data", "labels")
INTENTS = ["cooperative-agreement", "cooperative-assistance", "cooperative-clarification", "disruptive"]


def settings():
    out = {}
    with open(os.path.join(ROOT, "training", "corpus", "settings.tsv"), encoding="utf-8") as f:
        next(f)
        for line in f:
            name, split, writer, desc = line.rstrip("\n").split("\t")
            out[name] = {"split": split, "writer": int(writer), "description": desc}
    return out


def h(text):
    return int(hashlib.sha256(text.encode("utf-8")).hexdigest()[:12], 16)


def cases():
    """Every case, in a stable order, with its writer label and timing."""
    out = []
    for path in sorted(glob.glob(os.path.join(RAW, "writer-*", "*.jsonl"))):
        writer = os.path.basename(os.path.dirname(path))
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                turn = json.loads(line)
                words = turn["robot_text"].split()
                rng = random.Random(h(turn["robot_text"]))
                rate = min(3.5, max(2.3, rng.gauss(2.9, 0.25)))
                for k, it in enumerate(turn["interruptions"]):
                    said = it["said_words"]
                    jitter = rng.uniform(0.0, 0.15)
                    out.append({
                        "id": f"{turn['setting']}-{n:04d}-{k}",
                        "setting": turn["setting"],
                        "writer": writer,
                        "context": turn["context"],
                        "history": turn.get("history") or [],
                        "robot_text": turn["robot_text"],
                        "said_words": said,
                        "elapsed_s": round(said / rate + jitter, 3),
                        "remaining_s": round((len(words) - said) / rate, 3),
                        "user_text": it["user_text"],
                        "writer_label": it["label"],
                        "kind": it.get("kind", ""),
                    })
    ids = [c["id"] for c in out]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    return out


def atomic_write(path, lines):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        for obj in lines:
            f.write(json.dumps(obj, ensure_ascii=False) + "\n")
    os.replace(tmp, path)


def teacher_inputs():
    by_writer = collections.defaultdict(list)
    for c in cases():
        words = c["robot_text"].split()
        by_writer[c["writer"]].append({
            "id": c["id"],
            "context": c["context"],
            "history": c["history"],
            "said": " ".join(words[: c["said_words"]]),
            "unsaid": " ".join(words[c["said_words"]:]),
            "elapsed_s": c["elapsed_s"],
            "user_text": c["user_text"],
        })
    for writer, rows in sorted(by_writer.items()):
        # shuffle so that a teacher never sees a turn's alternatives side by side
        random.Random(h(writer)).shuffle(rows)
        atomic_write(os.path.join(LABELS, "inputs", f"{writer}.jsonl"), rows)
        print(f"{writer}: {len(rows)} cases")


def read_votes():
    """pass name -> id -> label, from data/labels/pass-*/writer-*.jsonl."""
    votes = {}
    for d in sorted(glob.glob(os.path.join(LABELS, "pass-*"))):
        name = os.path.basename(d)
        votes[name] = {}
        for path in sorted(glob.glob(os.path.join(d, "*.jsonl"))):
            with open(path, encoding="utf-8") as f:
                for n, line in enumerate(f, 1):
                    if not line.strip():
                        continue
                    o = json.loads(line)
                    if o.get("label") not in INTENTS:
                        sys.exit(f"{path}:{n}: label {o.get('label')!r} is not one of the four")
                    if o["id"] in votes[name]:
                        sys.exit(f"{path}:{n}: {o['id']} labelled twice")
                    votes[name][o["id"]] = o["label"]
    return votes


def build():
    st = settings()
    votes = read_votes()
    teacher_of = json.load(open(os.path.join(LABELS, "teachers.json"), encoding="utf-8"))
    splits = collections.defaultdict(list)
    for c in cases():
        passes = [p for p in sorted(votes) if c["id"] in votes[p]]
        if len(passes) < 2:
            sys.exit(f"{c['id']}: only {len(passes)} teacher labels")
        tv = [votes[p][c["id"]] for p in passes]
        all_votes = tv + [c["writer_label"]]
        # majority of all votes (the teachers' and the writer's); the writer breaks ties
        count = collections.Counter(all_votes)
        top = max(count.values())
        leaders = [l for l, v in count.items() if v == top]
        label = leaders[0] if len(leaders) == 1 else c["writer_label"]
        soft = {l: round(all_votes.count(l) / len(all_votes), 4) for l in INTENTS if l in all_votes}
        s = sum(soft.values())
        if abs(s - 1) > 1e-6:
            soft[label] = round(soft[label] + 1 - s, 4)
        split = st[c["setting"]]["split"]
        if split == "train-only":
            # settings added after the splits were drawn (writers 8-31): all to train, so that
            # dev and test stay exactly the cases every earlier figure was measured on
            split = "train"
        elif split != "test":
            r = h(c["robot_text"]) % 100
            split = "test" if r < 8 else "dev" if r < 18 else "train"
        case = {
            "id": c["id"], "context": c["context"], "history": c["history"], "robot_text": c["robot_text"],
            "elapsed_s": c["elapsed_s"], "said_words": c["said_words"], "remaining_s": c["remaining_s"],
            "user_text": c["user_text"], "label": label, "soft_label": soft,
            "setting": c["setting"], "domain": "out" if st[c["setting"]]["split"] == "test" else "in",
            "writer": c["writer"], "writer_label": c["writer_label"],
            "teacher": [{"pass": p, "by": teacher_of[p][c["writer"]], "label": votes[p][c["id"]]} for p in passes],
            "kind": c["kind"],
        }
        if not case["history"]:
            del case["history"]
        splits[split].append(case)
    for name, rows in splits.items():
        atomic_write(os.path.join(ROOT, "data", f"{name}.jsonl"), rows)
        print(f"{name}: {len(rows)}")


if __name__ == "__main__":
    {"teacher-inputs": teacher_inputs, "build": build}.get(sys.argv[1] if len(sys.argv) > 1 else "", lambda: sys.exit(__doc__))()
