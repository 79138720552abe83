"""Side-by-side video of one seeded episode with the TMSP filter off (left) and on (right): each
proposal's planned trajectory drawn on the frame with p_success and the verdict, then the motion.

    python scripts/filter_video.py --env-id TMSPPick-v1 --policy noisy_expert --seed 700003 \
        --out docs/figures/filter_side_by_side.mp4 --still docs/figures/filter_verdicts.png
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

from agents.factories import PROJECT_POLICIES, policy_factory
from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging
from tmsp_gym.bench_report import ProposalLog
from tmsp_gym.benchmark import BenchConfig, run_episode
from tmsp_gym.envs import TASK_FAMILIES

HOLD_FRAMES = 12  # how long a verdict stays on screen (frames at 10 fps)


class FrameRecorder(gym.Wrapper):
    """Renders the base camera every ``every`` env steps while the filter executes a chunk."""

    def __init__(self, env, every: int = 2):
        super().__init__(env)
        self.every, self._count = every, 0
        self.frames: list[np.ndarray] = []

    def step(self, action):
        out = self.env.step(action)
        self._count += 1
        if self._count % self.every == 0:
            from tmsp_gym.sim import render_frame

            self.frames.append(np.kron(render_frame(self.env)[0], np.ones((2, 2, 1), np.uint8)))
        return out


def record_episode(env, predictor, make_policy, seed, threshold, budget, max_proposals) -> tuple[list, list]:
    """The benchmark's episode loop (``run_episode``), watched: a verdict still per proposal, then
    the frames of its execution."""
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    recorder = FrameRecorder(env)
    filtered = TMSPSafetyFilter(recorder, predictor, threshold=threshold, config=FilterConfig(max_rejections=None))
    policy = make_policy(env, np.random.default_rng(seed))
    frames, verdicts = [], []

    def watch(proposal, record, frame_before):
        still = verdict_frame(filtered, proposal, record, frame_before)
        verdicts.append(still)
        frames.extend([still] * HOLD_FRAMES + [_pad_caption(f, still.shape) for f in recorder.frames])
        recorder.frames = []

    cfg = BenchConfig(budget=budget, max_proposals=max_proposals, progress=False)
    run_episode(filtered, policy, seed, cfg, ProposalLog(), watch=watch)
    return frames, verdicts


def verdict_frame(filtered, proposal, record, frame) -> np.ndarray:
    from tmsp_gym.visualize import caption, draw_trajectory

    k, e = filtered.adapter.camera()
    ok = record["executed"]
    img = draw_trajectory(frame, np.asarray(proposal.ee_trajectory), k, e, color=(0, 200, 0) if ok else (230, 30, 30))
    verdict = "EXECUTE" if ok else "REJECT"
    outcome = "" if not ok else (" -> success" if record["chunk_success"] else " -> failed")
    return caption(img, [f'"{filtered.adapter.instruction()}"', f"p={record['p_success']:.2f} (thr {record['threshold']:.2f}) {verdict}{outcome}",
                         f"proposal: {proposal.mode}"])


def _pad_caption(frame: np.ndarray, shape) -> np.ndarray:
    out = np.full(shape, 255, np.uint8)
    out[: frame.shape[0], : frame.shape[1]] = frame
    return out


def _pad_to(frame: np.ndarray, height: int) -> np.ndarray:
    return np.pad(frame, ((0, height - frame.shape[0]), (0, 0), (0, 0)), constant_values=255)


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--env-id", default="TMSPPick-v1", help="task")
    p.add_argument("--policy", default="noisy_expert", metavar="NAME|SPEC",
                   help=f"proposing policy: one of {', '.join(PROJECT_POLICIES)} or package.module:factory")
    p.add_argument("--seed", type=int, default=700_003, help="episode seed")
    p.add_argument("--budget", type=int, default=3, help="executed chunks per episode")
    p.add_argument("--max-proposals", type=int, default=6, help="step() calls per episode")
    p.add_argument("--out", default="runs/filter_side_by_side.mp4", help="video path")
    p.add_argument("--still", default=None, help="also write the filter-on verdicts as one PNG")
    a = p.parse_args(argv)
    if a.env_id not in gym.registry:
        p.error(f"--env-id {a.env_id!r} is not a registered env (the TMSP tasks: {', '.join(TASK_FAMILIES.values())})")
    if a.budget < 1 or a.max_proposals < a.budget:
        p.error(f"--budget must be >= 1 and --max-proposals >= --budget, got {a.budget} and {a.max_proposals}")
    setup_logging(a.verbose)
    prepare_outputs(a.out, a.still)
    import os

    import cv2
    import imageio

    from tmsp import TMSPPredictor
    from tmsp_gym import make_env
    from tmsp_gym.visualize import grid

    make_policy = policy_factory(a.policy)
    predictor = TMSPPredictor.from_pretrained()
    env = make_env(a.env_id, cpu_gym_wrapper=True)
    off, _ = record_episode(env, predictor, make_policy, a.seed, 0.0, a.budget, a.max_proposals)
    on, verdicts = record_episode(env, predictor, make_policy, a.seed, None, a.budget, a.max_proposals)
    env.close()
    n = max(len(off), len(on))
    off += [off[-1]] * (n - len(off))
    on += [on[-1]] * (n - len(on))
    height = max(f.shape[0] for f in off + on)
    off, on = [_pad_to(f, height) for f in off], [_pad_to(f, height) for f in on]
    gap = np.full((height, 8, 3), 255, np.uint8)
    tmp = a.out + ".tmp.mp4"
    with imageio.get_writer(tmp, fps=10, macro_block_size=1) as writer:
        for left, right in zip(off, on):
            # imageio's stub types Writer.__enter__ as returning _BaseReaderWriter, which lacks append_data
            writer.append_data(np.concatenate([left, gap, right], axis=1))  # type: ignore[attr-defined]
    os.replace(tmp, a.out)
    if a.still:
        still = grid([_pad_to(v, max(x.shape[0] for x in verdicts)) for v in verdicts], len(verdicts))
        cv2.imwrite(a.still + ".tmp.png", cv2.cvtColor(still, cv2.COLOR_RGB2BGR))
        os.replace(a.still + ".tmp.png", a.still)
    print(f"filter_video: {n} frames -> {a.out} (left: filter off, right: filter on)")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
