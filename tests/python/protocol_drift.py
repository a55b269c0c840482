"""The env protocol's drift check, Python's half (the Rust half is tests/tests/env_bridge.rs).

Reads, on stdin, JSON of the canonical messages: each with the bytes apex encoded (hex) and
the values they hold. Decodes apex's bytes with apexrl.protocol and checks the values, encodes
the values and checks the bytes (the spec by its decoded JSON: float spelling differs between
the two JSON writers), and prints JSON of its own encodings for apex to decode in turn.
"""

import json
import sys

import numpy as np

from apexrl import protocol as p


def main():
    cases = json.load(sys.stdin)
    dims = p.Dims(**cases["dims"])
    out, problems = {}, []

    def same(what, a, b):
        if a != b:
            problems.append(f"{what}: apex {a!r}, apexrl {b!r}")

    for name, case in cases["messages"].items():
        raw = bytes.fromhex(case["hex"])
        v = case["values"]
        if name == "spec_request":
            same(name, p.decode_spec_request(raw), v["seq"])
            mine = p.encode_spec_request(v["seq"])
        elif name == "spec":
            seq, spec = p.decode_spec(raw)
            same(name, (seq, spec), (v["seq"], v["spec"]))
            mine = p.encode_spec(v["seq"], v["spec"])
            same(name + " (re-decoded)", p.decode_spec(mine), (v["seq"], v["spec"]))
        elif name.startswith("reset"):
            same(name, p.decode_reset(raw), (v["seq"], v["seed"]))
            mine = p.encode_reset(v["seq"], v["seed"])
        elif name.startswith("step") and not name.startswith("stepped"):
            seq, first, actions = p.decode_step(raw, dims)
            same(name, (seq, first, actions.reshape(-1).tolist()), (v["seq"], v["first"], v["actions"]))
            mine = p.encode_step(v["seq"], v["first"], np.array(v["actions"], np.float32), dims)
        elif name == "observations":
            seq, obs = p.decode_observations(raw, dims)
            same(name, (seq, obs.reshape(-1).tolist()), (v["seq"], v["obs"]))
            mine = p.encode_observations(v["seq"], np.array(v["obs"], np.float32), dims)
        elif name.startswith("stepped"):
            seq, first, s = p.decode_stepped(raw, dims)
            got = {k: (s[k].tolist() if k != "failures" else [list(f) for f in s[k]]) for k in s}
            want = {k: v[k] for k in got}
            same(name, (seq, first, got), (v["seq"], v["first"], want))
            cols = {k: np.array(v[k]) for k in ("obs", "next_obs", "reward", "terms", "terminated", "truncated", "status")}
            cols["failures"] = [tuple(f) for f in v["failures"]]
            mine = p.encode_stepped(v["seq"], v["first"], cols, dims)
        elif name == "failure":
            same(name, p.decode_failure(raw), (v["seq"], v["message"]))
            mine = p.encode_failure(v["seq"], v["message"])
        else:
            problems.append(f"{name}: apexrl knows no such message")
            continue
        if name != "spec" and mine != raw:
            problems.append(f"{name}: apex wrote {raw.hex()}, apexrl {mine.hex()}")
        out[name] = mine.hex()
    # What apexrl refuses, as apex does.
    for what, spoil in (("a version", lambda b: b[:4] + b"\x09\x00" + b[6:]), ("a length", lambda b: b + b"\x00")):
        try:
            p.decode_stepped(spoil(bytes.fromhex(cases["messages"]["stepped"]["hex"])), dims)
            problems.append(f"apexrl took a Stepped of another {what}")
        except p.ProtocolError:
            pass
    json.dump({"problems": problems, "encoded": out}, sys.stdout)


if __name__ == "__main__":
    main()
