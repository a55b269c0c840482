"""Initial observations of gymnasium's own MuJoCo env after N seeded resets, for the reset-noise
test (envs/tests/mujoco_parity.rs).

usage: gymnasium_resets.py ENV_ID N OUT.json

Resets `gymnasium.make(ENV_ID)` with seeds 0 .. N-1 and writes {"obs": [[...], ...]}: one
initial observation per seed.
"""
import json
import sys

import gymnasium as gym


def main():
    env_id, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    env = gym.make(env_id)
    obs = [env.reset(seed=seed)[0].tolist() for seed in range(n)]
    with open(out, "w") as f:
        json.dump({"obs": obs}, f)


if __name__ == "__main__":
    main()
