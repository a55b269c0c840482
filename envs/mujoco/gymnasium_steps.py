"""gymnasium's env steps per second on one core, the protocol of `apex bench envs`: random uniform
float32 actions, reset on termination or truncation, the env as `gymnasium.make` builds it.

usage: gymnasium_steps.py ENV_ID STEPS REPS WARMUP [block|sample] [ENVS]
  block (default): actions drawn in blocks with NumPy, so only the env is timed;
                   prints `RESULT gymnasium env ENV_ID <steps/s>`
  sample: the usual loop, `env.step(env.action_space.sample())`;
          prints `RESULT gymnasium-sample env ENV_ID <steps/s>`
  ENVS (default 1): that many envs stepped in turn in this one process, as apexrl's server
          steps them (`scripts/bench-env-bridge`'s plain loop); steps/s count all of them, and
          the line says `env-xENVS` for `env`
"""
import os
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np


def main():
    env_id, steps, reps, warmup = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    sample = len(sys.argv) > 5 and sys.argv[5] == "sample"
    count = int(sys.argv[6]) if len(sys.argv) > 6 else 1
    os.chdir(tempfile.gettempdir())  # MuJoCo writes MUJOCO_LOG.TXT where it runs
    envs = [gym.make(env_id) for _ in range(count)]
    rng = np.random.default_rng(0)
    space = envs[0].action_space
    for i, env in enumerate(envs):
        env.reset(seed=i)

    def run(n):
        if sample:
            actions = ([space.sample() for _ in envs] for _ in range(n))
        else:
            actions = rng.uniform(space.low, space.high, size=(n, count, space.low.size)).astype(np.float32)
        for row in actions:
            for env, a in zip(envs, row):
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    env.reset()

    run(warmup)
    for _ in range(reps):
        t = time.perf_counter()
        run(steps)
        name = "gymnasium-sample" if sample else "gymnasium"
        what = "env" if count == 1 else f"env-x{count}"
        print(f"RESULT {name} {what} {env_id} {steps * count / (time.perf_counter() - t):.0f}", flush=True)


if __name__ == "__main__":
    main()
