"""``serve``: N gymnasium-style envs of one process, stepped as a batch for one apex actor.

The actor (``apex-actor --env ext:NAME``) claims a server of ``NAME`` on this host, asks for
its spec, resets it and steps it with one action per env; every answer holds all N envs,
stepped with gymnasium's semantics (``batch``). A step that raises, or returns a wrong shape
or a non-finite value, is no transition: the server starts that env anew and tells the actor
which env failed, at which step, and why; the others go on.
"""

import os
import signal
import sys
import threading
import time

from . import batch as envs
from . import protocol as p
from .transport import ServerPort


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
            seq, first, actions = p.decode_step(data, batch.dims)
            return p.encode_stepped(seq, first, batch.step(actions, first), batch.dims)
        raise p.ProtocolError(f"a server is not asked {p.KIND_NAMES[kind]}")
    except Exception as e:
        return p.encode_failure(seq, f"{type(e).__name__}: {e}")


class _Timed:
    """An env whose steps are timed (``serve(..., costs=True)``)."""

    def __init__(self, env, costs):
        self.env, self.costs = env, costs

    def step(self, action):
        t = time.perf_counter()
        try:
            return self.env.step(action)
        finally:
            self.costs["envs"] += time.perf_counter() - t

    def __getattr__(self, name):
        return getattr(self.env, name)


def _say_costs(costs, answers):
    """Where the server's time went, per answer."""
    if not answers:
        return
    us = {k: 1e6 * v / answers for k, v in costs.items()}
    own = us["answer"] - us["envs"]
    print(f"apexrl: {answers} answers; per answer, the envs' own steps took {us['envs']:.0f} us, apexrl's "
          f"batch and codec around them {own:.0f} us, iceoryx2 (take the question, answer it, wake the actor) "
          f"{us['transport']:.0f} us: apexrl added {100 * (own + us['transport']) / max(us['envs'], 1e-9):.1f} % "
          f"to the envs' own time; it waited for questions {costs['waiting']:.1f} s in all",
          file=sys.stderr, flush=True)


def serve(make_env, num_envs=None, name="default", *, max_episode_steps=None, reward_terms=(),
          aux_target_dims=None, description=None, stop=None, costs=False):
    """Serves ``num_envs`` envs made by ``make_env`` as ``ext:<name>`` to an apex actor on this
    host, until ``stop`` (a ``threading.Event``) is set or Ctrl-C.

    ``make_env`` makes one env with gymnasium's ``reset(seed=)`` and ``step(action)`` and
    ``Box`` spaces, called ``num_envs`` times (default 1); or it makes one ``gymnasium.vector``
    env with ``autoreset_mode`` ``SAME_STEP`` or ``DISABLED`` (``num_envs`` is then its own).
    ``max_episode_steps`` defaults to the env's own time limit
    (``env.spec.max_episode_steps``); ``reward_terms`` names the terms a step reports as
    ``info["reward_<name>"]``; ``aux_target_dims`` are the observation dims OFENet predicts
    (default all). ``costs`` (or the environment variable ``APEXRL_COSTS=1``) times the
    server's work and says at its end where its time went: the envs' own steps, apexrl's work
    around them, iceoryx2, and waiting for the actor.
    """
    batch = envs.make(make_env, num_envs, max_episode_steps, reward_terms)
    timed = costs or os.environ.get("APEXRL_COSTS") == "1"
    spent = dict.fromkeys(("envs", "answer", "transport", "waiting"), 0.0)
    if timed and isinstance(batch, envs.Envs):
        batch.envs = [_Timed(e, spent) for e in batch.envs]
    first, num_envs = batch.envs[0], batch.dims.envs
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
        "partial_steps": batch.partial_steps,
        "pid": os.getpid(),
    }
    stop = stop or threading.Event()
    # SIGTERM (systemd, a supervisor, `kill`) ends the loop like Ctrl-C: the server's
    # shared-memory files go with it instead of staying behind for the next one to clean.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set()) if main else None
    print(f"apexrl: serving {about} as ext:{name}: {num_envs} envs, server {port.id}", file=sys.stderr, flush=True)
    answers, clock = 0, time.perf_counter
    try:
        while not stop.is_set():
            t0 = clock()
            got = port.take()
            if got is None:
                port.wait(0.25)
                spent["waiting"] += clock() - t0
                continue
            request, data = got
            t1 = clock()
            answer = _answer(batch, spec, data)
            t2 = clock()
            port.answer(request, answer)
            if timed:
                answers += 1
                spent["answer"] += t2 - t1
                spent["transport"] += clock() - t2 + t1 - t0
    except KeyboardInterrupt:
        pass
    finally:
        if timed:
            _say_costs(spent, answers)
        if main:
            signal.signal(signal.SIGTERM, previous)
        port.close()
        batch.close()
