"""The N envs one server holds, stepped as a batch with gymnasium's semantics.

Either N envs that ``make_env`` makes one at a time (:class:`Envs`, stepped in turn), or one
``gymnasium.vector`` env that ``make_env`` makes (:class:`VectorEnv`, stepped as it steps
itself). Both keep ``terminated`` apart from ``truncated`` and reset an env whose episode
ends in the same step: the transition's ``next_obs`` is the final observation, the new
episode's first is what the actor acts on next. A step that raises, or returns a wrong shape
or a non-finite value, is no transition (status ``FAILED``, with a message naming the env and
the step); the env starts anew.

Each ``step`` steps the envs ``first..first + n`` that its ``n`` actions are for (all of them,
or a half while the actor computes the other half's actions; a vector env steps all its envs
at once) and fills their rows of the answer's columns in place (``out``), which
``protocol.encode_stepped`` copies into the answer's bytes.
"""

import math

import numpy as np

from . import protocol as p


class SafetyStop(Exception):
    """Raise from ``step`` to end an episode for safety (counted by the actor, never a crash);
    or set ``info["safety_stop"] = True`` to end it with a transition, as a truncation."""


def _size(space, what):
    shape = getattr(space, "shape", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if shape is None or low is None or high is None:
        raise TypeError(f"the {what} space must be a Box (shape, low, high), not {space!r}")
    return int(np.prod(shape)), np.asarray(low, np.float32).reshape(-1), np.asarray(high, np.float32).reshape(-1)


def is_vector(env):
    return hasattr(env, "num_envs") and hasattr(env, "single_observation_space")


def make(make_env, num_envs=None, max_episode_steps=None, reward_terms=()):
    """The batch ``make_env`` makes: :class:`VectorEnv` when it makes a vector env (called
    once; ``num_envs`` is the vector env's own), else :class:`Envs` of ``num_envs`` (default 1)."""
    first = make_env()
    if is_vector(first):
        if num_envs not in (None, first.num_envs):
            raise ValueError(f"make_env made a vector env of {first.num_envs} envs, but num_envs = {num_envs}")
        return VectorEnv(first, max_episode_steps, reward_terms)
    return Envs(make_env, first, 1 if num_envs is None else num_envs, max_episode_steps, reward_terms)


class _Columns:
    """Sizes, bounds and the answer's columns, shared by both kinds of batch."""

    def __init__(self, n, obs_space, act_space, spec, max_episode_steps, reward_terms):
        if not 1 <= n <= p.MAX_ENVS:
            raise ValueError(f"num_envs = {n} is not in 1..={p.MAX_ENVS}")
        self.d, self.obs_low, self.obs_high = _size(obs_space, "observation")
        self.a, self.act_low, self.act_high = _size(act_space, "action")
        self.act_shape = act_space.shape
        self.limit = max_episode_steps or getattr(spec, "max_episode_steps", None)
        if not self.limit:
            raise ValueError("the env has no time limit: pass max_episode_steps=")
        self.terms = list(reward_terms)
        self.dims = p.Dims(n, self.d, self.a, len(self.terms))
        self.steps = [0] * n
        self.out = {
            "obs": np.zeros((n, self.d), np.float32), "next_obs": np.zeros((n, self.d), np.float32),
            "reward": np.zeros(n, np.float32), "terms": np.zeros((n, len(self.terms)), np.float32),
            "terminated": np.zeros(n, np.uint8), "truncated": np.zeros(n, np.uint8),
            "status": np.zeros(n, np.uint8),
        }
        # What each env acts on next: the answer's obs column itself.
        self.obs = self.out["obs"]
        self._parts = {}

    def _clear(self, first, n):
        """The columns' rows of envs ``first..first + n``, zeroed where a step may leave them."""
        part = self._parts.get((first, n))
        if part is None:
            part = self._parts[(first, n)] = {k: v[first:first + n] for k, v in self.out.items()}
        for column in ("terminated", "truncated", "status"):
            part[column].fill(0)
        if self.terms:
            part["terms"].fill(0)
        part["failures"] = []
        self.part = part
        return part

    def _observation(self, o, i, step=None):
        """``o`` as a flat float32 row, or a ValueError naming env ``i`` and its step (``None``:
        its reset)."""
        o = np.asarray(o, dtype=np.float32).reshape(-1)
        when = "reset" if step is None else f"step {step}"
        if o.size != self.d:
            raise ValueError(f"env {i} {when} returned an observation of {o.size} values, its space has {self.d}")
        if not np.isfinite(o).all():
            raise ValueError(f"env {i} {when} returned a non-finite observation {o.tolist()}")
        return o

    def _fail(self, i, j, message):
        """Env ``i`` (row ``j`` of this step's) failed."""
        out = self.part
        out["status"][j] = p.FAILED
        out["reward"][j] = 0.0
        out["terminated"][j] = out["truncated"][j] = 0
        out["failures"].append((i, self.steps[i], message))

    def _non_finite(self, failed):
        """The rows of this step, but those in ``failed``, whose next observation or reward is
        not finite (one check for the step; the rows only when it fails)."""
        out = self.part
        if p.all_finite(out["next_obs"].ravel()) and p.all_finite(out["reward"]):
            return []
        bad = ~(np.isfinite(out["next_obs"]).all(axis=1) & np.isfinite(out["reward"]))
        return [j for j in np.flatnonzero(bad).tolist() if j not in failed]


class Envs(_Columns):
    """``num_envs`` envs (``first`` and more made by ``make_env``), stepped in turn."""

    partial_steps = True

    def __init__(self, make_env, first, num_envs, max_episode_steps=None, reward_terms=()):
        super().__init__(num_envs, first.observation_space, first.action_space, getattr(first, "spec", None),
                         max_episode_steps, reward_terms)
        self.envs = [first] + [make_env() for _ in range(num_envs - 1)]

    def _reset_one(self, i, seed):
        o, _ = self.envs[i].reset(seed=seed)
        self.obs[i] = self._observation(o, i)
        self.steps[i] = 0

    def reset(self, seed):
        for i in range(len(self.envs)):
            self._reset_one(i, None if seed is None else seed + i)
        return self.obs.copy()

    def step(self, actions, first=0):
        n, d = len(actions), self.d
        out, steps, limit, terms = self._clear(first, n), self.steps, self.limit, self.terms
        next_obs, reward, terminated, truncated = out["next_obs"], out["reward"], out["terminated"], out["truncated"]
        failed, special = {}, []
        # What a plain loop over the envs does, each row written as it comes; the rows that need
        # more are noted, and the step's values checked once below. Row j is env first + j.
        for j, (env, a) in enumerate(zip(self.envs[first:first + n], actions.reshape((n,) + tuple(self.act_shape)))):
            i = first + j
            steps[i] += 1
            try:
                o, r, term, trunc, info = env.step(a)
                if getattr(o, "size", None) == d:
                    next_obs[j] = o
                else:  # a list, or another shape: checked, and refused naming the env
                    next_obs[j] = self._observation(o, i, steps[i])
                reward[j] = r
            except Exception as e:  # the env's own error, whatever it is: that env's episode ends
                failed[j] = f"{type(e).__name__}: {e}"
                continue
            if term or trunc or steps[i] >= limit or terms or info.get("safety_stop"):
                special.append((j, term, trunc, info))
        for j, term, trunc, info in special:
            if j in failed:
                continue
            try:
                if terms:
                    out["terms"][j] = [float(info.get(f"reward_{t}", 0.0)) for t in terms]
            except Exception as e:
                failed[j] = f"{type(e).__name__}: a reward term: {e}"
                continue
            safety = not term and bool(info.get("safety_stop", False))
            if term:
                terminated[j] = 1
            if trunc or safety or (not term and steps[first + j] >= limit):
                truncated[j] = 1
            if safety:
                out["status"][j] = p.SAFETY_STOP
        for j in self._non_finite(failed):
            failed[j] = (f"ValueError: env {first + j} step {steps[first + j]} returned a non-finite observation "
                         f"or reward (reward {float(reward[j])}, observation {next_obs[j].tolist()})")
        if terms and not np.isfinite(out["terms"]).all():
            for j in np.flatnonzero(~np.isfinite(out["terms"]).all(axis=1)).tolist():
                failed.setdefault(j, f"ValueError: a reward term is not finite: {dict(zip(terms, out['terms'][j].tolist()))}")
            out["terms"][~np.isfinite(out["terms"])] = 0.0
        obs = out["obs"]
        for j in sorted(failed):
            self._fail(first + j, j, failed[j])
            self._reset_one(first + j, None)
            next_obs[j] = obs[j]
        obs[:] = next_obs
        for j, term, trunc, _ in special:
            if j not in failed and (terminated[j] or truncated[j]):
                self._reset_one(first + j, None)
        return out

    def close(self):
        for env in self.envs:
            close = getattr(env, "close", None)
            if close is not None:
                close()


def _rows(info, key, n):
    """``info[key]`` of a vector env's step as ``n`` values, with the rows it holds (its
    ``_key`` mask); ``None`` when absent."""
    if key not in info:
        return None
    values = np.asarray(info[key]).reshape(-1)
    mask = np.asarray(info.get("_" + key, np.ones(n, bool)), bool).reshape(-1)
    return values if values.size == n else None, mask


class VectorEnv(_Columns):
    """A ``gymnasium.vector`` env, stepped as it steps itself. It must reset its envs in the
    same step (``autoreset_mode=SAME_STEP``) or not at all (``DISABLED``: the batch resets it
    whole); its ``NEXT_STEP`` default makes a step that is no transition. A vector env cannot
    start one of its envs anew on its own: when one fails (the step raised: all of them) or
    passes the time limit, the whole vector env is reset, and every env whose episode this cuts
    short ends with a truncation."""

    partial_steps = False

    def __init__(self, env, max_episode_steps=None, reward_terms=()):
        mode = getattr(env, "metadata", {}).get("autoreset_mode", "NextStep")
        mode = str(getattr(mode, "value", mode))
        if mode not in ("SameStep", "Disabled"):
            raise TypeError(
                f"the vector env resets its envs with autoreset_mode {mode}: a step after an episode's end "
                "would be no transition; make it with vector_kwargs={'autoreset_mode': "
                "gymnasium.vector.AutoresetMode.SAME_STEP} (or DISABLED)")
        self.same_step = mode == "SameStep"
        # A SyncVectorEnv built from envs has no spec of its own: its first env's time limit.
        spec = getattr(env, "spec", None) or getattr((getattr(env, "envs", None) or [None])[0], "spec", None)
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space,
                         spec, max_episode_steps, reward_terms)
        self.env, self.envs = env, [env]

    def _start(self, seed, mask=None):
        """Resets the envs of ``mask`` (all: ``None``; a ``DISABLED`` vector env resets some)."""
        options = None if mask is None else {"reset_mask": mask}
        o, _ = self.env.reset(seed=seed, options=options)
        o = np.asarray(o, np.float32).reshape(self.dims.envs, -1)
        for i in range(self.dims.envs) if mask is None else np.flatnonzero(mask).tolist():
            self.obs[i] = self._observation(o[i], i)
            self.steps[i] = 0

    def reset(self, seed):
        self._start(seed)
        return self.obs.copy()

    def step(self, actions, first=0):
        n = self.dims.envs
        if first != 0 or len(actions) != n:
            raise ValueError(f"a vector env steps all its {n} envs at once, not {len(actions)} from env {first}")
        out = self._clear(0, n)
        next_obs, reward, terminated, truncated = out["next_obs"], out["reward"], out["terminated"], out["truncated"]
        self.steps = [s + 1 for s in self.steps]
        try:
            o, r, term, trunc, info = self.env.step(actions.reshape((n,) + tuple(self.act_shape)))
            o = np.asarray(o, np.float32)
            if o.size != n * self.d:
                raise ValueError(f"the vector env returned {o.size} observation values, its {n} envs have {n * self.d}")
            o = o.reshape(n, self.d)
            reward[:] = np.asarray(r, np.float64).reshape(n)
            terminated[:] = np.asarray(term, bool).reshape(n)
            truncated[:] = np.asarray(trunc, bool).reshape(n)
        except Exception as e:  # one env's error is all of theirs: the vector env starts anew
            for i in range(n):
                self._fail(i, i, f"{type(e).__name__}: {e}")
            self._start(None)
            next_obs[:] = self.obs
            return out
        next_obs[:] = o
        final = _rows(info, "final_obs", n) if self.same_step else None
        if final is not None:
            values, mask = final
            for i in np.flatnonzero(mask).tolist():
                next_obs[i] = np.asarray(values[i], np.float32).reshape(-1)
        # A step's own info is `final_info` for the envs that ended it (the rest is the reset's).
        infos = (info, info.get("final_info", {}))
        ended = terminated.astype(bool) | truncated.astype(bool)
        for t, name in enumerate(self.terms):
            for source, rows in ((infos[0], ~ended), (infos[1], ended)):
                got = _rows(source, f"reward_{name}", n)
                if got is not None and got[0] is not None:
                    pick = rows & got[1]
                    out["terms"][pick, t] = got[0][pick].astype(np.float32)
        stopped = np.zeros(n, bool)
        for source, rows in ((infos[0], ~ended), (infos[1], ended)):
            got = _rows(source, "safety_stop", n)
            if got is not None and got[0] is not None:
                stopped |= rows & got[1] & got[0].astype(bool) & ~terminated.astype(bool)
        truncated[stopped] = 1
        out["status"][stopped] = p.SAFETY_STOP
        failed = self._non_finite(())
        if self.terms and not np.isfinite(out["terms"]).all():
            failed += [i for i in np.flatnonzero(~np.isfinite(out["terms"]).all(axis=1)).tolist() if i not in failed]
            out["terms"][~np.isfinite(out["terms"])] = 0.0
        for i in failed:
            self._fail(i, i, f"ValueError: env {i} step {self.steps[i]} returned a non-finite value "
                          f"(reward {float(reward[i])}, observation {next_obs[i].tolist()})")
        # Past the time limit, or stopped for safety, without the vector env having reset it.
        over = (np.array([s >= self.limit for s in self.steps]) | stopped) & ~ended & (out["status"] != p.FAILED)
        truncated[over] = 1
        self.obs[:] = o
        if self.same_step and (failed or over.any()):
            # It cannot start one env anew: all of them, the episodes this cuts short truncated.
            for i in range(n):
                if out["status"][i] != p.FAILED and not ended[i]:
                    truncated[i] = 1
            self._start(None)
        elif self.same_step:
            for i in np.flatnonzero(ended).tolist():
                self.obs[i] = self._observation(o[i], i)
                self.steps[i] = 0
        else:
            cut = ended | over
            cut[failed] = True
            if cut.any():
                self._start(None, cut)
        for i in failed:
            next_obs[i] = self.obs[i]
        return out

    def close(self):
        close = getattr(self.env, "close", None)
        if close is not None:
            close()
