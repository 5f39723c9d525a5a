#!/usr/bin/env python3
"""ONNX parity check for `bargein export --format onnx`.

Runs model.onnx in onnxruntime on the inputs that the Rust side wrote (cases.json: token ids,
type ids, timing features, acoustic tokens or null, the linear companion's rows when the model
has one (`wide_pad` is then its padding row), and the Rust StudentClassifier's probabilities), once per case (batch 1) and once as one padded batch, and writes a JSON report:
n, n_audio, max_abs_diff, batched_max_abs_diff, argmax_agree, onnxruntime version, and, when the
`onnx` package is installed, the result of its model checker (full check, with shape inference).

usage: parity.py MODEL.onnx CASES.json REPORT.json
Exit status 0 when the report was written (the caller judges the figures), 2 on bad input.
"""
import json
import sys

import numpy as np
import onnxruntime as ort


def feeds(cases, pad_id, acoustic_tokens, acoustic_dim, wide_pad):
    b = len(cases)
    length = max(len(c["input_ids"]) for c in cases)
    ids = np.full((b, length), pad_id, dtype=np.int64)
    types = np.zeros((b, length), dtype=np.int64)
    mask = np.zeros((b, length), dtype=np.float32)
    timing = np.array([c["timing"] for c in cases], dtype=np.float32)
    acoustic = np.zeros((b, acoustic_tokens, acoustic_dim), dtype=np.float32)
    a_mask = np.zeros((b,), dtype=np.float32)
    for i, c in enumerate(cases):
        n = len(c["input_ids"])
        ids[i, :n] = c["input_ids"]
        types[i, :n] = c["type_ids"]
        mask[i, :n] = 1.0
        if c["acoustic"] is not None:
            acoustic[i] = np.array(c["acoustic"], dtype=np.float32)
            a_mask[i] = 1.0
    out = {
        "input_ids": ids,
        "type_ids": types,
        "lex_mask": mask,
        "timing": timing,
        "acoustic": acoustic,
        "acoustic_mask": a_mask,
    }
    if wide_pad is not None:
        width = max(1, max(len(c["wide_rows"]) for c in cases))
        rows = np.full((b, width), wide_pad, dtype=np.int64)
        for i, c in enumerate(cases):
            rows[i, : len(c["wide_rows"])] = c["wide_rows"]
        out["wide_rows"] = rows
    return out


def main(argv):
    if len(argv) != 4:
        print(__doc__, file=sys.stderr)
        return 2
    model_path, cases_path, report_path = argv[1:]
    with open(cases_path, encoding="utf-8") as f:
        data = json.load(f)
    cases = data["cases"]
    if not cases:
        print(f"{cases_path}: no cases", file=sys.stderr)
        return 2
    sess = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    if names != ["logits", "probs"]:
        print(f"{model_path}: outputs are {names}, expected logits, probs", file=sys.stderr)
        return 2
    args = (data["pad_id"], data["acoustic_tokens"], data["acoustic_dim"], data.get("wide_pad"))
    rust = np.array([c["probs"] for c in cases], dtype=np.float64)
    single = np.concatenate([sess.run(["probs"], feeds([c], *args))[0] for c in cases]).astype(np.float64)
    batched = sess.run(["probs"], feeds(cases, *args))[0].astype(np.float64)
    try:
        import onnx

        onnx.checker.check_model(onnx.load(model_path), full_check=True)
        checker = "ok"
    except ImportError:
        checker = "onnx not installed"
    except Exception as e:  # the checker's own error types vary between versions
        checker = f"failed: {e}"
    report = {
        "n": len(cases),
        "n_audio": sum(c["acoustic"] is not None for c in cases),
        "max_abs_diff": float(np.max(np.abs(single - rust))),
        "batched_max_abs_diff": float(np.max(np.abs(batched - rust))),
        "argmax_agree": int(np.sum(np.argmax(single, 1) == np.argmax(rust, 1))),
        "batched_argmax_agree": int(np.sum(np.argmax(batched, 1) == np.argmax(rust, 1))),
        "prob_sum_max_dev": float(np.max(np.abs(single.sum(1) - 1.0))),
        "onnxruntime": ort.__version__,
        "onnx_checker": checker,
    }
    with open(report_path, "w", encoding="utf-8") as f:
        json.dump(report, f)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
