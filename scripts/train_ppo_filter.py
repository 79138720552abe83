"""PPO (stable-baselines3) trained briefly through the TMSP safety filter, with Monitor logs, SB3's
CSV and TensorBoard logs and a callback that logs the filter's accept rate: the wrapper in an SB3
training loop.

    python scripts/train_ppo_filter.py --timesteps 256 --log-dir runs/ppo
"""

from __future__ import annotations

import sys
import time

import gymnasium as gym

from agents.sb3 import PPOConfig, train_ppo
from tmsp.cli import (
    add_config_options,
    config_from_args,
    make_parser,
    prepare_outputs,
    run_main,
    setup_logging,
)
from tmsp.storage import write_json_atomic
from tmsp_gym.envs import TASK_FAMILIES
from tmsp_gym.provenance import provenance


def main(argv=None) -> int:
    p = make_parser(__doc__)
    add_config_options(p, PPOConfig, skip=("log_dir",))
    p.add_argument("--log-dir", default="runs/ppo", help="Monitor, SB3 CSV and TensorBoard logs, the model, results.json")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.env_id not in gym.registry:
        p.error(f"--env-id {a.env_id!r} is not a registered env (the TMSP tasks: {', '.join(TASK_FAMILIES.values())})")
    setup_logging(a.verbose)
    cfg = config_from_args(PPOConfig, a, batch_size=min(a.batch_size, a.n_steps), log_dir=a.log_dir)
    prepare_outputs(f"{a.log_dir}/results.json")
    t0 = time.perf_counter()
    result = train_ppo(cfg, progress=not a.no_progress)
    result.pop("model").save(f"{a.log_dir}/ppo_filtered")
    result["seconds"] = time.perf_counter() - t0
    write_json_atomic(f"{a.log_dir}/results.json", dict(**result, **provenance()))
    f = result["filter"]
    print(f"PPO through the filter: {result['timesteps']} chunks, {result['episodes']} episodes, "
          f"{f['accepted']}/{f['decisions']} accepted, {result['seconds']:.0f} s; logs in {a.log_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
