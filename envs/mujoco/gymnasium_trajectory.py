"""Records a trajectory of gymnasium's own MuJoCo env for the parity test (envs/tests/mujoco_parity.rs).

usage: gymnasium_trajectory.py ENV_ID STEPS SEED OUT.json

Resets `gymnasium.make(ENV_ID)` with SEED, then steps a fixed, seeded sequence of float32
actions (uniform in the action box), resetting whenever an episode terminates or is truncated,
until STEPS steps are done. Each episode is written with its initial state (qpos, qvel as the
hex of their float64 bytes, so the Rust side starts from exactly the same bits), its initial
observation, and per step the action (hex of float32 bytes), observation, reward, reward terms,
terminated and truncated.
"""
import json
import sys

import gymnasium as gym
import numpy as np


def main():
    env_id, steps, seed, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    env = gym.make(env_id)
    data = env.unwrapped.data
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    episodes = []

    def start(obs):
        episodes.append({
            "qpos": data.qpos.astype(np.float64).tobytes().hex(),
            "qvel": data.qvel.astype(np.float64).tobytes().hex(),
            "obs": obs.tolist(),
            "steps": [],
        })

    obs, _ = env.reset(seed=seed)
    start(obs)
    for _ in range(steps):
        action = rng.uniform(low, high).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        episodes[-1]["steps"].append({
            "action": action.tobytes().hex(),
            "obs": obs.tolist(),
            "reward": float(reward),
            "terms": {k: float(v) for k, v in info.items() if k.startswith("reward_")},
            "terminated": bool(terminated),
            "truncated": bool(truncated),
        })
        if terminated or truncated:
            obs, _ = env.reset()
            start(obs)
    with open(out, "w") as f:
        json.dump({"env_id": env_id, "episodes": episodes}, f)


if __name__ == "__main__":
    main()
