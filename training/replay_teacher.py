#!/usr/bin/env python3
"""An OpenAI-compatible chat-completions server on loopback that answers classification
requests with recorded teacher labels: for measuring the cascade (fallback rate, accuracy
gained) without a live LLM.

The teacher labels are one of the corpus's independent teacher passes (data/labels/pass-A or
pass-B, by case id). A request is matched to its case by the quoted user text and the robot's
said words in the prompt (prompts/classify.md). Unmatched requests get "no answer".

Note: each teacher pass is one of the three votes behind the gold label, so the accuracy the
cascade gains with these answers is an upper bound for an LLM of the teachers' quality.

    python3 training/replay_teacher.py --cases data/dev.jsonl --labels data/labels/pass-B --port 8765
    BARGEIN_LLM_URL=http://127.0.0.1:8765/v1 BARGEIN_LLM_MODEL=replay \
        bargein eval --data data/dev.jsonl --classifier cascade --fallback-below 0.7
"""

import argparse
import glob
import json
import os
import sys
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def load(cases_path, labels_dir):
    labels = {}
    for f in sorted(glob.glob(os.path.join(labels_dir, "*.jsonl"))):
        with open(f, encoding="utf-8") as fh:
            for line in fh:
                if line.strip():
                    d = json.loads(line)
                    labels[d["id"]] = d["label"]
    index = {}
    with open(cases_path, encoding="utf-8") as fh:
        for line in fh:
            if not line.strip():
                continue
            c = json.loads(line)
            words = c["robot_text"].split()
            said = c.get("said_words")
            if said is None:
                said = min(len(words), max(0, int(round(c["elapsed_s"] * 3.0))))
            key = (c["user_text"], " ".join(words[:said]))
            if c["id"] in labels:
                index.setdefault(key, labels[c["id"]])
    return index


def field(text, prefix):
    for line in text.splitlines():
        if line.startswith(prefix):
            try:
                return json.loads(line[len(prefix):])
            except json.JSONDecodeError:
                return None
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", required=True)
    ap.add_argument("--labels", required=True, help="folder of {id, label} JSONL files")
    ap.add_argument("--port", type=int, default=8765)
    args = ap.parse_args()
    index = load(args.cases, args.labels)
    stats = {"asked": 0, "matched": 0}

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

        def do_POST(self):
            n = int(self.headers.get("Content-Length", "0"))
            body = json.loads(self.rfile.read(n) or b"{}")
            user = next((m["content"] for m in body.get("messages", []) if m.get("role") == "user"), "")
            key = (field(user, "User said (overlapping the robot): "), field(user, "Robot had already said: "))
            label = index.get(key)
            stats["asked"] += 1
            stats["matched"] += label is not None
            out = json.dumps({
                "choices": [{"message": {"role": "assistant", "content": label or "no answer"}}],
                "usage": {"prompt_tokens": len(user) // 4, "completion_tokens": 4},
            }).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(out)))
            self.end_headers()
            self.wfile.write(out)

    server = ThreadingHTTPServer(("127.0.0.1", args.port), Handler)
    print(f"replaying {len(index)} teacher labels on http://127.0.0.1:{args.port}/v1", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    print(f"asked {stats['asked']}, matched {stats['matched']}", file=sys.stderr)


if __name__ == "__main__":
    main()
