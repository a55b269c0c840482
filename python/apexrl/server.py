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
            seq, actions = p.decode_step(data, batch.dims)
            return p.encode_stepped(seq, batch.step(actions), batch.dims)
        raise p.ProtocolError(f"a server is not asked {p.KIND_NAMES[kind]}")
    except Exception as e:
        return p.encode_failure(seq, f"{type(e).__name__}: {e}")


def serve(make_env, num_envs=None, name="default", *, max_episode_steps=None, reward_terms=(),
          aux_target_dims=None, description=None, stop=None):
    """Serves ``num_envs`` envs made by ``make_env`` as ``ext:<name>`` to an apex actor on this
    host, until ``stop`` (a ``threading.Event``) is set or Ctrl-C.

    ``make_env`` makes one env with gymnasium's ``reset(seed=)`` and ``step(action)`` and
    ``Box`` spaces, called ``num_envs`` times (default 1); or it makes one ``gymnasium.vector``
    env with ``autoreset_mode`` ``SAME_STEP`` or ``DISABLED`` (``num_envs`` is then its own).
    ``max_episode_steps`` defaults to the env's own time limit
    (``env.spec.max_episode_steps``); ``reward_terms`` names the terms a step reports as
    ``info["reward_<name>"]``; ``aux_target_dims`` are the observation dims OFENet predicts
    (default all).
    """
    batch = envs.make(make_env, num_envs, max_episode_steps, reward_terms)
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
