"""gymnasium's own trajectory for the bridge's parity test: reads JSON {env_id,
max_episode_steps, seed, actions} on stdin, resets with the seed, steps the actions (float32,
as the bridge passes them), starts a new episode with reset() where one ends, and prints the
float32 bit patterns of what it saw: the first observation, then per step the observation
the step ended in, the reward, the flags, and the observation to act on next."""

import json
import sys

import gymnasium as gym
import numpy as np


def bits(x):
    return np.asarray(x, dtype=np.float32).reshape(-1).view(np.uint32).tolist()


def main():
    a = json.load(sys.stdin)
    env = gym.make(a["env_id"], max_episode_steps=a["max_episode_steps"])
    obs, _ = env.reset(seed=a["seed"])
    out = {"first": bits(obs), "steps": []}
    for action in a["actions"]:
        obs, r, term, trunc, _ = env.step(np.asarray(action, dtype=np.float32))
        step = {"next_obs": bits(obs), "reward": bits([r])[0], "terminated": bool(term), "truncated": bool(trunc)}
        if term or trunc:
            obs, _ = env.reset()
        step["obs"] = bits(obs)
        out["steps"].append(step)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
