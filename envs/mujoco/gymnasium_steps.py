"""gymnasium's env steps per second on one core, the protocol of `apex bench envs`: random uniform
float32 actions, reset on termination or truncation, the env as `gymnasium.make` builds it.

usage: gymnasium_steps.py ENV_ID STEPS REPS WARMUP [block|sample]
  block (default): actions drawn in blocks with NumPy, so only the env is timed;
                   prints `RESULT gymnasium env ENV_ID <steps/s>`
  sample: the usual loop, `env.step(env.action_space.sample())`;
          prints `RESULT gymnasium-sample env ENV_ID <steps/s>`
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
    os.chdir(tempfile.gettempdir())  # MuJoCo writes MUJOCO_LOG.TXT where it runs
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    env.reset(seed=0)

    def run(n):
        if sample:
            actions = (env.action_space.sample() for _ in range(n))
        else:
            actions = rng.uniform(low, high, size=(n, low.size)).astype(np.float32)
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    run(warmup)
    for _ in range(reps):
        t = time.perf_counter()
        run(steps)
        name = "gymnasium-sample" if sample else "gymnasium"
        print(f"RESULT {name} env {env_id} {steps / (time.perf_counter() - t):.0f}", flush=True)


if __name__ == "__main__":
    main()
