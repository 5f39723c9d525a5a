#!/usr/bin/env python3
"""Replays a scripted conversation (data/sessions/*.json) through `bargein serve`.

A host program in miniature, standard library only: it plays the robot's turns as a simulated
voice at the script's speaking rate, sends the user's speech as ASR events (partials every
`partial_every_s`, a final `asr_latency_s` after the speech ends), reacts to the actions that
come back (pause_speech, speak, resume_from, yield) and prints the timeline. It is the same host
as `bargein simulate`, so the two timelines agree.

usage:
  python3 examples/replay_client.py data/sessions/cooking-coach.json
  python3 examples/replay_client.py SCRIPT --bargein target/release/bargein --classifier rules
  python3 examples/replay_client.py SCRIPT --tcp 127.0.0.1:7878   (a running `bargein serve --tcp`)
  --json prints every step as one JSON object per line (as `bargein simulate --json`),
  --events adds the events sent.
"""
import argparse
import json
import math
import socket
import subprocess
import sys

PROTOCOL_VERSION = 1


class Server:
    """One session: a `bargein serve` child process, or a TCP connection to a running one."""

    def __init__(self, args):
        if args.tcp:
            host, port = args.tcp.rsplit(":", 1)
            self.sock = socket.create_connection((host, int(port)))
            self.w = self.sock.makefile("w", encoding="utf-8", newline="\n")
            self.r = self.sock.makefile("r", encoding="utf-8")
            self.proc = None
        else:
            cmd = [args.bargein, "serve", "--classifier", args.classifier]
            if args.model:
                cmd += ["--model", args.model]
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
            self.w, self.r = self.proc.stdin, self.proc.stdout
        ready = self.read()
        if ready.get("type") != "ready":
            raise SystemExit(f"bargein serve: expected a ready line, got {ready}")
        self.line = 0

    def read(self):
        text = self.r.readline()
        if not text:
            raise SystemExit("bargein serve closed the stream")
        reply = json.loads(text)
        if reply.get("v") != PROTOCOL_VERSION:
            raise SystemExit(f"bargein serve speaks protocol {reply.get('v')}, this client {PROTOCOL_VERSION}")
        return reply

    def request(self, obj):
        self.w.write(json.dumps(dict(obj, v=PROTOCOL_VERSION)) + "\n")
        self.w.flush()
        self.line += 1
        reply = self.read()
        if reply.get("line") != self.line:
            raise SystemExit(f"reply to line {reply.get('line')}, expected {self.line}")
        if reply["type"] == "error":
            raise SystemExit(f"bargein serve: line {self.line}: {reply['code']}: {reply['message']}")
        return reply

    def close(self):
        self.w.close()
        if self.proc:
            self.proc.wait()
        else:
            self.sock.close()


def user_events(turn, start, script):
    """The scripted user's speech of one turn as ASR events, in time order."""
    partial_every = script.get("partial_every_s", 0.25)
    latency = script.get("asr_latency_s", 0.3)
    events = []
    for u in turn.get("user", []):
        t0 = start + u["at"]
        t1 = t0 + u["duration_s"]
        words = u["text"].split()
        events.append({"event": "user_speech_started", "t": t0})
        k = 1
        while True:
            tp = t0 + k * partial_every
            if tp >= t1:
                break
            shown = math.ceil(len(words) * (tp - t0) / u["duration_s"])
            if shown > 0:
                events.append({"event": "asr_partial", "t": tp, "text": " ".join(words[: min(shown, len(words))])})
            k += 1
        events.append({"event": "user_speech_ended", "t": t1})
        events.append({"event": "asr_final", "t": t1 + latency, "text": u["text"]})
    events.sort(key=lambda e: e["t"])
    return events


def describe(step):
    t = step["t"]
    kind = step["type"]
    if kind == "detected":
        return f"{t:7.2f}  DETECT    {step['detected']}"
    if kind == "decided":
        conf = f" ({step['confidence']:.2f})" if step.get("confidence") is not None else ""
        return (f"{t:7.2f}  DECIDE    {step['user_text']!r}: {step.get('intent') or '-'}{conf}"
                f" by {step['decided_by']} -> {step['strategy']}")
    action = step["action"]
    if action == "speak":
        return f"{t:7.2f}  ACTION    speak ({step['purpose']}): {step['text']!r}"
    if action == "resume_from":
        return f"{t:7.2f}  ACTION    resume from word {step['word']}: {step['text']!r}"
    return f"{t:7.2f}  ACTION    {action.replace('_', ' ')}"


def replay(script, server, out, as_json, show_events):
    server.request({"op": "configure", "config": script.get("config", {})})
    rate = script.get("config", {}).get("words_per_s", 3.0)
    gap = script.get("gap_s", 1.0)
    now = 0.0
    for turn in script["turns"]:
        words = len(turn["robot"].split())
        start = now
        pending = user_events(turn, start, script)
        voice = ("playing", 0, start)  # playing from word `from` since time `since`; paused; done
        busy_until = start

        def feed(ev):
            if show_events:
                out(json.dumps(dict(ev, type="event")) if as_json else f"{ev['t']:7.2f}  event     {ev['event']}")
            steps = server.request(ev)["steps"]
            for s in steps:
                out(json.dumps(s) if as_json else describe(s))
            return steps

        feed({"event": "robot_turn_started", "t": start, "text": turn["robot"]})
        last_t = start
        while True:
            finish_t = voice[2] + (words - min(voice[1], words)) / rate if voice[0] == "playing" else None
            next_user_t = pending[0]["t"] if pending else None
            if finish_t is not None and (next_user_t is None or finish_t <= next_user_t):
                voice = ("done",)
                ev = {"event": "robot_turn_finished", "t": finish_t}
            elif next_user_t is not None:
                ev = pending.pop(0)
            else:
                break
            t = ev["t"]
            last_t = max(last_t, t)
            for s in feed(ev):
                if s["type"] != "action":
                    continue
                a = s["action"]
                if a == "pause_speech" and voice[0] == "playing":
                    voice = ("paused",)
                elif a == "speak":
                    busy_until = max(busy_until, t) + s["est_s"]
                    last_t = max(last_t, busy_until)
                elif a == "resume_from":
                    voice = ("playing", s["word"], max(busy_until, t))
                elif a == "yield":
                    voice = ("done",)
        now = max(last_t, busy_until) + gap


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("script")
    p.add_argument("--bargein", default="bargein", help="the bargein binary (default: bargein on PATH)")
    p.add_argument("--classifier", default="student", choices=["student", "rules"])
    p.add_argument("--model", help="student model directory or hub id")
    p.add_argument("--tcp", help="HOST:PORT of a running `bargein serve --tcp` instead of a child process")
    p.add_argument("--json", action="store_true")
    p.add_argument("--events", action="store_true")
    args = p.parse_args()
    try:
        with open(args.script, encoding="utf-8") as f:
            script = json.load(f)
    except (OSError, ValueError) as e:
        raise SystemExit(f"{args.script}: {e}")
    server = Server(args)
    if script.get("title") and not args.json:
        print(f"# {script['title']}")
    replay(script, server, print, args.json, args.events)
    server.close()


if __name__ == "__main__":
    main()
