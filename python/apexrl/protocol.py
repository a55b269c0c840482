"""The env protocol's messages, byte for byte as ``proto/src/env_protocol`` defines them.

Every message starts with a 16-byte header, little-endian: magic ``APXE``, u16 version,
u8 kind, u8 reserved (0), u64 ``seq`` (a question's number; its answer carries the same).
The layout of each body is documented on the Rust side, the one definition; the
cross-process test ``env_bridge`` encodes the same messages on both sides and fails when
they drift. Decoding checks what the Rust side checks and raises :class:`ProtocolError`.
"""

import json
import math
import struct

import numpy as np

MAGIC = b"APXE"
VERSION = 2
HEADER_LEN = 16
MAX_ENVS = 4096
MAX_TERMS = 64
MAX_TEXT = 4096
MAX_SPEC = 1 << 20

SPEC_REQUEST, SPEC, RESET, STEP, OBSERVATIONS, STEPPED, FAILURE = range(1, 8)
KIND_NAMES = {
    SPEC_REQUEST: "SpecRequest",
    SPEC: "Spec",
    RESET: "Reset",
    STEP: "Step",
    OBSERVATIONS: "Observations",
    STEPPED: "Stepped",
    FAILURE: "Failure",
}

# How one env's step went.
OK, FAILED, SAFETY_STOP = 0, 1, 2

_HEADER = struct.Struct("<4sHBBQ")
# The body's fixed-size fields, compiled once each.
_STRUCTS = {}


class ProtocolError(ValueError):
    """A message that is not what the protocol allows, with the reason."""


def header(kind, seq):
    return _HEADER.pack(MAGIC, VERSION, kind, 0, seq)


def peek(data):
    """The kind and ``seq`` of any message; raises on a bad header."""
    if len(data) < HEADER_LEN:
        raise ProtocolError(f"truncated message: the header needs {HEADER_LEN} bytes, it has {len(data)}")
    magic, version, kind, _, seq = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise ProtocolError(f"not an apex env protocol message (magic {magic!r})")
    if version != VERSION:
        raise ProtocolError(f"protocol version {version}, this package speaks {VERSION}")
    if kind not in KIND_NAMES:
        raise ProtocolError(f"unknown message kind {kind}")
    return kind, seq


class _Reader:
    def __init__(self, data, kind):
        got, self.seq = peek(data)
        if got != kind:
            raise ProtocolError(f"expected a {KIND_NAMES[kind]} message, got {KIND_NAMES[got]}")
        self.data, self.pos = data, HEADER_LEN

    def take(self, n, field):
        end = self._end(n, field)
        out = self.data[self.pos:end]
        self.pos = end
        return out

    def _end(self, n, field):
        end = self.pos + n
        if end > len(self.data):
            raise ProtocolError(f"truncated message: {field} needs {end} bytes, message has {len(self.data)}")
        return end

    def unpack(self, fmt, field):
        s = _STRUCTS.get(fmt) or _STRUCTS.setdefault(fmt, struct.Struct("<" + fmt))
        end = self._end(s.size, field)
        values = s.unpack_from(self.data, self.pos)
        self.pos = end
        return values

    def floats(self, n, field):
        end = self._end(4 * n, field)
        v = np.frombuffer(self.data, dtype="<f4", count=n, offset=self.pos)
        self.pos = end
        if not all_finite(v):
            raise ProtocolError(f"{field} holds a non-finite value at index {int(np.argmin(np.isfinite(v)))}")
        return v

    def flags(self, n, field, top=1):
        v = np.frombuffer(self.take(n, field), dtype=np.uint8)
        if (v > top).any():
            raise ProtocolError(f"{field} holds a value above {top}")
        return v

    def finish(self):
        if self.pos != len(self.data):
            raise ProtocolError(f"message is {len(self.data)} bytes, its header and counts say {self.pos}")


def all_finite(v):
    """Whether every value of the 1-d array ``v`` is finite: one dot product, which NaN and
    infinities spoil (and an overflow, which the element-wise check then clears)."""
    return math.isfinite(v.dot(v)) or bool(np.isfinite(v).all())


def _exactly(got, expected, field):
    if got != expected:
        raise ProtocolError(f"{field} is {got}, this server has {expected}")


def _text(s, limit=MAX_TEXT):
    raw = s.encode("utf-8")
    if len(raw) > limit:
        raw = raw[:limit].decode("utf-8", "ignore").encode("utf-8")
    return struct.pack("<I", len(raw)) + raw


def _read_text(r, field, limit):
    (n,) = r.unpack("I", field)
    if n > limit:
        raise ProtocolError(f"{field} = {n} bytes is out of range")
    try:
        return r.take(n, field).decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{field} is not UTF-8 text") from None


# The questions (actor -> server).

def encode_spec_request(seq):
    return header(SPEC_REQUEST, seq)


def decode_spec_request(data):
    r = _Reader(data, SPEC_REQUEST)
    r.finish()
    return r.seq


def encode_reset(seq, seed):
    return header(RESET, seq) + struct.pack("<BQ", seed is not None, seed or 0)


def decode_reset(data):
    """``(seq, seed or None)``."""
    r = _Reader(data, RESET)
    seeded = int(r.flags(1, "seeded")[0])
    (seed,) = r.unpack("Q", "seed")
    r.finish()
    return r.seq, (seed if seeded else None)


def _encode_rows(kind, seq, values, n, width, field):
    """A body of ``n`` rows of ``width`` floats: u32 n, u16 width, f32 × n·width."""
    v = np.asarray(values, dtype="<f4").reshape(-1)
    _exactly(v.size, n * width, field)
    return header(kind, seq) + struct.pack("<IH", n, width) + v.tobytes()


def _decode_rows(data, kind, n, width, width_field, field):
    r = _Reader(data, kind)
    (got,) = r.unpack("I", "envs")
    _exactly(got, n, "envs")
    (w,) = r.unpack("H", width_field)
    _exactly(w, width, width_field)
    rows = r.floats(n * width, field).reshape(n, width)
    r.finish()
    return r.seq, rows


def _part(first, n, dims):
    """Envs ``first..first + n`` must be a part of the server's, ``n`` at least 1."""
    if n == 0:
        raise ProtocolError("envs = 0 is out of range")
    if first + n > dims.envs:
        raise ProtocolError(f"first env = {first} is out of range")


def _read_part(r, dims):
    first, n = r.unpack("II", "first env")
    _part(first, n, dims)
    return first, n


def encode_step(seq, first, actions, dims):
    """The actions of envs ``first..`` (``n x act_dim``)."""
    v = np.asarray(actions, dtype="<f4").reshape(-1)
    n = v.size // max(dims.act, 1)
    _exactly(v.size, n * dims.act, "actions")
    _part(first, n, dims)
    return header(STEP, seq) + struct.pack("<IIH", first, n, dims.act) + v.tobytes()


def decode_step(data, dims):
    """``(seq, first, actions)``: the actions of envs ``first..first + n``, ``n x act_dim``
    float32."""
    r = _Reader(data, STEP)
    first, n = _read_part(r, dims)
    (a,) = r.unpack("H", "act_dim")
    _exactly(a, dims.act, "act_dim")
    actions = r.floats(n * a, "actions").reshape(n, a)
    r.finish()
    return r.seq, first, actions


# The answers (server -> actor).

class Dims:
    """The sizes answers are checked against: the server's spec."""

    def __init__(self, envs, obs, act, terms):
        self.envs, self.obs, self.act, self.terms = envs, obs, act, terms

    @classmethod
    def of(cls, spec):
        return cls(spec["num_envs"], len(spec["observation_space"]["low"]),
                   len(spec["action_space"]["low"]), len(spec.get("reward_terms", [])))


def bounds(values):
    """A box's bounds as the spec's JSON spells them: infinite ones as "inf" / "-inf"."""
    out = []
    for x in np.asarray(values, dtype=np.float32).reshape(-1).tolist():
        if math.isnan(x):
            raise ProtocolError("a bound is NaN")
        out.append("inf" if x == math.inf else "-inf" if x == -math.inf else x)
    return out


def encode_spec(seq, spec):
    text = json.dumps(spec, separators=(",", ":"), allow_nan=False)
    return header(SPEC, seq) + _text(text, MAX_SPEC)


def decode_spec(data):
    r = _Reader(data, SPEC)
    text = _read_text(r, "spec", MAX_SPEC)
    r.finish()
    return r.seq, json.loads(text)


def encode_observations(seq, obs, dims):
    return _encode_rows(OBSERVATIONS, seq, obs, dims.envs, dims.obs, "obs")


def decode_observations(data, dims):
    return _decode_rows(data, OBSERVATIONS, dims.envs, dims.obs, "obs_dim", "obs")


_COLUMNS = ("obs", "next_obs", "reward", "terms", "terminated", "truncated", "status")
_COLUMN_TYPES = [(f, "<f4") for f in _COLUMNS[:4]] + [(f, np.uint8) for f in _COLUMNS[4:]]


def encode_stepped(seq, first, s, dims):
    """The answer to a step of envs ``first..first + n``. ``s``: a dict of its columns (``obs``,
    ``next_obs``, ``reward``, ``terms``, ``terminated``, ``truncated``, ``status``; ``n`` rows
    each) and ``failures``, a list of ``(env, step, message)`` in env order, one per failed
    row, ``env`` counted among all the server's envs."""
    cols = [np.asarray(s[f], dtype=t) for f, t in _COLUMN_TYPES]
    n, d, k = cols[2].size, dims.obs, dims.terms
    _part(first, n, dims)
    for field, col, size in zip(_COLUMNS, cols, (n * d, n * d, n, n * k, n, n, n)):
        _exactly(col.size, size, field)
    parts = [header(STEPPED, seq), struct.pack("<IIHH", first, n, d, k)]
    parts += [col.tobytes() for col in cols]
    parts.append(struct.pack("<I", len(s["failures"])))
    for env, step, message in s["failures"]:
        parts.append(struct.pack("<IQ", env, step) + _text(message))
    return b"".join(parts)


def decode_stepped(data, dims):
    """``(seq, first, columns)``, as :func:`encode_stepped` takes them."""
    r = _Reader(data, STEPPED)
    first, n = _read_part(r, dims)
    (d,) = r.unpack("H", "obs_dim")
    _exactly(d, dims.obs, "obs_dim")
    (k,) = r.unpack("H", "terms")
    _exactly(k, dims.terms, "terms")
    s = {"obs": r.floats(n * d, "obs"), "next_obs": r.floats(n * d, "next_obs"),
         "reward": r.floats(n, "reward"), "terms": r.floats(n * k, "terms"),
         "terminated": r.flags(n, "terminated"), "truncated": r.flags(n, "truncated"),
         "status": r.flags(n, "status", top=SAFETY_STOP)}
    failed = [first + i for i in range(n) if s["status"][i] == FAILED]
    (count,) = r.unpack("I", "failures")
    _exactly(count, len(failed), "failures")
    s["failures"] = []
    for want in failed:
        env, step = r.unpack("IQ", "failure")
        if env != want:
            raise ProtocolError(f"failure env = {env} is out of range")
        s["failures"].append((env, step, _read_text(r, "failure message", MAX_TEXT)))
    r.finish()
    for i in range(n):
        ended = (s["terminated"][i], s["truncated"][i])
        if (s["status"][i] == FAILED and ended != (0, 0)) or (s["status"][i] == SAFETY_STOP and ended[1] != 1):
            raise ProtocolError(f"status = {i} is out of range")
    return r.seq, first, s


def encode_failure(seq, message):
    return header(FAILURE, seq) + _text(message)


def decode_failure(data):
    r = _Reader(data, FAILURE)
    text = _read_text(r, "message", MAX_TEXT)
    r.finish()
    return r.seq, text
