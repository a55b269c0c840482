"""``serve``: N gymnasium-style envs of one process, stepped as a batch for one apex actor.

The actor (``apex-actor --env ext:NAME``) claims a server of ``NAME`` on this host, asks for
its spec, resets it and steps it with one action per env; every answer holds all N envs.
The server keeps gymnasium's semantics: ``terminated`` apart from ``truncated``, and an env
whose episode ends is reset in the same step (its final observation is the transition's
``next_obs``, the new episode's first is what the actor acts on next). A step that raises,
or returns a wrong shape or a non-finite value, is no transition: the server resets that env
and tells the actor which env failed, at which step, and why; the others go on.
"""

import math
import os
import signal
import sys
import threading

import numpy as np

from . import protocol as p
from .transport import ServerPort


class SafetyStop(Exception):
    """Raise from ``step`` to end an episode for safety (counted by the actor, never a crash);
    or set ``info["safety_stop"] = True`` to end it with a transition, as a truncation."""


def _size(space, what):
    shape = getattr(space, "shape", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if shape is None or low is None or high is None:
        raise TypeError(f"the {what} space must be a Box (shape, low, high), not {space!r}")
    return int(np.prod(shape)), np.asarray(low, np.float32).reshape(-1), np.asarray(high, np.float32).reshape(-1)


class Batch:
    """``num_envs`` envs made by ``make_env``, stepped in turn with same-step autoreset."""

    def __init__(self, make_env, num_envs, max_episode_steps=None, reward_terms=()):
        if not 1 <= num_envs <= p.MAX_ENVS:
            raise ValueError(f"num_envs = {num_envs} is not in 1..={p.MAX_ENVS}")
        self.envs = [make_env() for _ in range(num_envs)]
        first = self.envs[0]
        if hasattr(first, "num_envs") and hasattr(first, "single_observation_space"):
            raise TypeError("make_env made a vector env: pass a function that makes one env, and num_envs")
        self.d, self.obs_low, self.obs_high = _size(first.observation_space, "observation")
        self.a, self.act_low, self.act_high = _size(first.action_space, "action")
        self.act_shape = first.action_space.shape
        spec = getattr(first, "spec", None)
        self.limit = max_episode_steps or getattr(spec, "max_episode_steps", None)
        if not self.limit:
            raise ValueError("the env has no time limit: pass max_episode_steps=")
        self.terms = list(reward_terms)
        self.dims = p.Dims(num_envs, self.d, self.a, len(self.terms))
        self.steps = [0] * num_envs
        self.obs = np.zeros((num_envs, self.d), np.float32)
        # One answer's columns, filled in place at every step (the answer's bytes are a copy).
        k = len(self.terms)
        self.out = {
            "obs": np.zeros((num_envs, self.d), np.float32), "next_obs": np.zeros((num_envs, self.d), np.float32),
            "reward": np.zeros(num_envs, np.float32), "terms": np.zeros((num_envs, k), np.float32),
            "terminated": np.zeros(num_envs, np.uint8), "truncated": np.zeros(num_envs, np.uint8),
            "status": np.zeros(num_envs, np.uint8), "failures": [],
        }

    def _observation(self, o, i, step=None):
        """``o`` as a flat float32 row, or a ValueError naming env ``i`` and its step (``None``:
        its reset)."""
        o = np.asarray(o, dtype=np.float32).reshape(-1)
        when = lambda: "reset" if step is None else f"step {step}"
        if o.size != self.d:
            raise ValueError(f"env {i} {when()} returned an observation of {o.size} values, its space has {self.d}")
        # A sum is NaN or infinite when an element is (and, short of 1e38, only then).
        if not math.isfinite(o.sum()) and not np.isfinite(o).all():
            raise ValueError(f"env {i} {when()} returned a non-finite observation {o.tolist()}")
        return o

    def _reset_one(self, i, seed):
        o, _ = self.envs[i].reset(seed=seed)
        self.obs[i] = self._observation(o, i)
        self.steps[i] = 0

    def reset(self, seed):
        for i in range(len(self.envs)):
            self._reset_one(i, None if seed is None else seed + i)
        return self.obs.copy()

    def step(self, actions):
        out, steps, shape = self.out, self.steps, self.act_shape
        next_obs, obs, reward = out["next_obs"], out["obs"], out["reward"]
        for column in ("reward", "terms", "terminated", "truncated", "status"):
            out[column].fill(0)
        out["failures"] = []
        for i, env in enumerate(self.envs):
            steps[i] += 1
            try:
                o, r, terminated, truncated, info = env.step(actions[i].reshape(shape))
                next_obs[i] = self._observation(o, i, steps[i])
                r = float(r)
                if not math.isfinite(r):
                    raise ValueError(f"reward {r} is not finite")
                if self.terms:
                    terms = [float(info.get(f"reward_{t}", 0.0)) for t in self.terms]
                    if not all(math.isfinite(t) for t in terms):
                        raise ValueError(f"a reward term is not finite: {dict(zip(self.terms, terms))}")
                    out["terms"][i] = terms
            except Exception as e:  # the env's own error, whatever it is: that env's episode ends
                out["status"][i] = p.FAILED
                out["failures"].append((i, steps[i], f"{type(e).__name__}: {e}"))
                self._reset_one(i, None)
                obs[i] = next_obs[i] = self.obs[i]
                continue
            safety = not terminated and bool(info.get("safety_stop", False))
            truncated = bool(truncated) or safety or (not terminated and steps[i] >= self.limit)
            reward[i] = r
            if terminated:
                out["terminated"][i] = 1
            if truncated:
                out["truncated"][i] = 1
            if safety:
                out["status"][i] = p.SAFETY_STOP
            if terminated or truncated:
                self._reset_one(i, None)
            else:
                self.obs[i] = next_obs[i]
            obs[i] = self.obs[i]
        return out

    def close(self):
        for env in self.envs:
            close = getattr(env, "close", None)
            if close is not None:
                close()


def _answer(batch, spec, data):
    """The answer to one question (its bytes); a question the server cannot serve is answered
    with a Failure that says why."""
    seq = 0
    try:
        kind, seq = p.peek(data)
        if kind == p.SPEC_REQUEST:
            return p.encode_spec(p.decode_spec_request(data), spec)
        if kind == p.RESET:
            seq, seed = p.decode_reset(data)
            return p.encode_observations(seq, batch.reset(seed), batch.dims)
        if kind == p.STEP:
            seq, actions = p.decode_step(data, batch.dims)
            return p.encode_stepped(seq, batch.step(actions), batch.dims)
        raise p.ProtocolError(f"a server is not asked {p.KIND_NAMES[kind]}")
    except Exception as e:
        return p.encode_failure(seq, f"{type(e).__name__}: {e}")


def serve(make_env, num_envs=1, name="default", *, max_episode_steps=None, reward_terms=(),
          aux_target_dims=None, description=None, stop=None):
    """Serves ``num_envs`` envs made by ``make_env`` as ``ext:<name>`` to an apex actor on this
    host, until ``stop`` (a ``threading.Event``) is set or Ctrl-C.

    ``make_env`` makes one env with gymnasium's ``reset(seed=)`` and ``step(action)`` and
    ``Box`` spaces. ``max_episode_steps`` defaults to the env's own time limit
    (``env.spec.max_episode_steps``); ``reward_terms`` names the terms a step reports as
    ``info["reward_<name>"]``; ``aux_target_dims`` are the observation dims OFENet predicts
    (default all).
    """
    batch = Batch(make_env, num_envs, max_episode_steps, reward_terms)
    first = batch.envs[0]
    about = description or str(getattr(getattr(first, "spec", None), "id", None) or type(first).__name__)
    port = ServerPort(name)
    spec = {
        "protocol": p.VERSION,
        "description": about,
        "num_envs": num_envs,
        "observation_space": {"low": p.bounds(batch.obs_low), "high": p.bounds(batch.obs_high)},
        "action_space": {"low": p.bounds(batch.act_low), "high": p.bounds(batch.act_high)},
        "max_episode_steps": int(batch.limit),
        "reward_terms": list(batch.terms),
        "aux_target_dims": None if aux_target_dims is None else [int(x) for x in aux_target_dims],
        "pid": os.getpid(),
    }
    stop = stop or threading.Event()
    # SIGTERM (systemd, a supervisor, `kill`) ends the loop like Ctrl-C: the server's
    # shared-memory files go with it instead of staying behind for the next one to clean.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set()) if main else None
    print(f"apexrl: serving {about} as ext:{name}: {num_envs} envs, server {port.id}", file=sys.stderr, flush=True)
    try:
        while not stop.is_set():
            got = port.next_request(0.25)
            if got is not None:
                request, data = got
                port.answer(request, _answer(batch, spec, data))
    except KeyboardInterrupt:
        pass
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
        port.close()
        batch.close()
