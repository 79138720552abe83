"""PPO (stable-baselines3) trained briefly through the TMSP safety filter, with Monitor logs and a
callback that logs the filter's accept rate: the wrapper in an SB3 training loop.

    python scripts/train_ppo_filter.py --timesteps 256 --log-dir runs/ppo
"""

from __future__ import annotations

import argparse
import sys
import time

from agents.sb3 import PPOConfig, train_ppo
from tmsp.storage import write_json_atomic
from tmsp_gym.provenance import provenance


def main(argv=None) -> int:
    d = PPOConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default=d.env_id, help=f"(default {d.env_id})")
    p.add_argument("--timesteps", type=int, default=d.total_timesteps, help=f"chunks to train on (default {d.total_timesteps})")
    p.add_argument("--n-steps", type=int, default=d.n_steps, help=f"PPO rollout length (default {d.n_steps})")
    p.add_argument("--chunk-len", type=int, default=d.chunk_len, help=f"actions per chunk (default {d.chunk_len})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"(default {d.seed})")
    p.add_argument("--log-dir", default="runs/ppo", help="Monitor and SB3 CSV logs, the model, results.json (default runs/ppo)")
    a = p.parse_args(argv)
    cfg = PPOConfig(env_id=a.env_id, total_timesteps=a.timesteps, n_steps=a.n_steps, batch_size=min(32, a.n_steps),
                    chunk_len=a.chunk_len, seed=a.seed, log_dir=a.log_dir)
    t0 = time.perf_counter()
    result = train_ppo(cfg)
    result.pop("model").save(f"{a.log_dir}/ppo_filtered")
    result["seconds"] = time.perf_counter() - t0
    write_json_atomic(f"{a.log_dir}/results.json", dict(**result, **provenance()))
    f = result["filter"]
    print(f"PPO through the filter: {result['timesteps']} chunks, {result['episodes']} episodes, "
          f"{f['accepted']}/{f['decisions']} accepted, {result['seconds']:.0f} s; logs in {a.log_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
