"""A test's env server: gymnasium's ENV_ID served as ext:NAME by apexrl.

usage: serve_gym.py NAME ENV_ID NUM_ENVS [--max-episode-steps N] [--fail] [--slow] [--vector]
                    [--step-ms MS] [--aux-target-dims I,J,...]

--fail spoils two of the envs: env 0 raises at step 37 of every episode, env 1 returns a NaN
observation at step 50 of every episode; the others are gymnasium's own.
--slow paces them as a robot: every step takes 50 ms, and the second reset of each env 20 s
(a person puts the blocks back).
--step-ms MS makes every step take MS ms more (a robot's pace, for scripts/bench-rate-band).
--aux-target-dims names the observation dims OFENet is to predict, in the spec.
--vector serves them as one gymnasium.vector.SyncVectorEnv that resets an env in the step
its episode ends.
"""

import time

import argparse

import gymnasium as gym
import numpy as np

import apexrl


class Spoiled(gym.Wrapper):
    def __init__(self, env, index):
        super().__init__(env)
        self.index, self.t = index, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.t += 1
        if self.index == 0 and self.t == 37:
            raise RuntimeError("the gripper jammed")
        obs, r, term, trunc, info = self.env.step(action)
        if self.index == 1 and self.t == 50:
            obs = np.full_like(obs, np.nan)
        return obs, r, term, trunc, info


class Paced(gym.Wrapper):
    def __init__(self, env, ms):
        super().__init__(env)
        self.s = ms / 1000

    def step(self, action):
        time.sleep(self.s)
        return self.env.step(action)


class Slow(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.resets = 0

    def reset(self, **kwargs):
        self.resets += 1
        if self.resets == 2:
            time.sleep(20)
        return self.env.reset(**kwargs)

    def step(self, action):
        time.sleep(0.05)
        return self.env.step(action)


def main():
    a = argparse.ArgumentParser()
    a.add_argument("name")
    a.add_argument("env_id")
    a.add_argument("num_envs", type=int)
    a.add_argument("--max-episode-steps", type=int)
    a.add_argument("--fail", action="store_true")
    a.add_argument("--slow", action="store_true")
    a.add_argument("--vector", action="store_true")
    a.add_argument("--step-ms", type=float)
    a.add_argument("--aux-target-dims", type=lambda s: [int(x) for x in s.split(",")])
    args = a.parse_args()
    made = iter(range(args.num_envs))

    def make_env():
        kw = {} if args.max_episode_steps is None else {"max_episode_steps": args.max_episode_steps}
        env = gym.make(args.env_id, **kw)
        i = next(made)
        env = Spoiled(env, i) if args.fail else env
        env = Paced(env, args.step_ms) if args.step_ms else env
        return Slow(env) if args.slow else env

    if args.vector:
        same_step = gym.vector.AutoresetMode.SAME_STEP
        vector = lambda: gym.vector.SyncVectorEnv([make_env] * args.num_envs, autoreset_mode=same_step)
        apexrl.serve(vector, name=args.name, aux_target_dims=args.aux_target_dims)
    else:
        apexrl.serve(make_env, num_envs=args.num_envs, name=args.name, aux_target_dims=args.aux_target_dims)


if __name__ == "__main__":
    main()
