"""An imitation-learning chunk policy: behaviour cloning of the scripted expert from the camera frame
and the instruction.

The expert's chunk is a fixed function of a few numbers (where the named object is, its grasp yaw,
where it has to go), so the policy clones those: two language-conditioned heatmaps over the frozen
image features locate the target and the destination in the frame, a ray through the chosen pixel
meets the table plane, and a small head reads the grasp yaw there. The chunk is then made by the
expert's own keyframe interpolation. It knows the task family (which env it runs in) but not which
object is meant: that it must read from the words and the pixels, and that is where it errs.

Asked again after a rejection, it samples another location from its heatmaps (``temperature``), never
one it already proposed for the same frame: its heatmaps are peaked, so a plain draw mostly repeats the
rejected chunk, and a filter in reject mode would then reject the same chunk until the proposal cap.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from agents.expert import ScriptedExpert, grasp_yaw, keyframes_to_chunk, plan_keyframes
from tmsp.encoders import ImageEncoder, TextEncoder
from tmsp.storage import write_json_atomic
from tmsp_gym.make import get_instruction, make_env
from tmsp_gym.policy import Chunk
from tmsp_gym.sim import render_frame

GRID = 16  # heatmap side: the encoder's stride-8 map of a 128x128 frame
OBJECT_CENTRE_Z = 0.02  # every object's centre rests this high above the table
WEIGHTS, META = "bc.safetensors", "bc.json"


@dataclass
class BCConfig:
    """Training hyperparameters of ``BCNet`` (``hidden`` is its channel width)."""
    hidden: int = 64  # channel width of the network
    epochs: int = 60  # training epochs
    lr: float = 2e-3  # learning rate
    batch_size: int = 32  # samples per optimiser step
    seed: int = 0  # training seed

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.epochs < 1 or self.lr <= 0 or self.batch_size < 1:
            raise ValueError(f"hidden, epochs, batch_size must be >= 1 and lr > 0, got {asdict(self)}")


# ----- the network -----------------------------------------------------------------------------
class BCNet(nn.Module):
    """Frozen features -> target and destination heatmap logits (B, 2, G, G), yaw (B, 2), dest z (B,)."""

    def __init__(self, cfg: BCConfig, text_dim: int = 384, fine_dim: int = 40, mid_dim: int = 112):
        super().__init__()
        h = cfg.hidden
        self.cfg = cfg
        self.pixels = nn.Sequential(nn.Conv2d(fine_dim + mid_dim + 3 + 2, h, 1), nn.GELU(), nn.Conv2d(h, h, 3, padding=1))
        self.film = nn.Linear(text_dim, 2 * 2 * h)  # (gamma, beta) for each of the two heads
        self.heat = nn.Conv2d(h, 1, 1)
        self.yaw = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, 2))
        self.dest_z = nn.Sequential(nn.Linear(text_dim, h), nn.GELU(), nn.Linear(h, 1))
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, GRID), torch.linspace(-1, 1, GRID), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None])  # (1, 2, G, G)

    def forward(self, fine, mid, rgb, text):
        """fine (B, 40, 16, 16), mid (B, 112, 8, 8), rgb (B, 3, 32, 32), text (B, 384) sentence features."""
        b = len(fine)
        mid = nn.functional.interpolate(mid, size=GRID, mode="nearest")
        rgb = nn.functional.adaptive_avg_pool2d(rgb, GRID)
        x = self.pixels(torch.cat([fine, mid, rgb, self.coords.expand(b, -1, -1, -1)], dim=1))  # (B, h, G, G)
        gamma, beta = self.film(text).view(b, 2, 2, -1, 1, 1).unbind(1)  # each (B, 2 heads, h, 1, 1)
        conditioned = nn.functional.gelu(x[:, None] * (1 + gamma) + beta)  # (B, 2, h, G, G)
        logits = self.heat(conditioned.flatten(0, 1)).view(b, 2, GRID, GRID)
        attn = torch.softmax(logits[:, 0].flatten(1), dim=1).view(b, 1, GRID, GRID)
        target_feat = (conditioned[:, 0] * attn).sum(dim=(2, 3))  # (B, h)
        return logits, self.yaw(target_feat), self.dest_z(text)[:, 0]


# ----- geometry --------------------------------------------------------------------------------
def project(xyz: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Pixel (u, v) of world point ``xyz`` (3,): intrinsics (3, 3), world -> camera extrinsics (3, 4)."""
    cam = extrinsics[:, :3] @ np.asarray(xyz, dtype=np.float64) + extrinsics[:, 3]
    uv = intrinsics @ cam
    return uv[:2] / uv[2]


def pixel_to_plane(uv: np.ndarray, z: float, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """The world point at height ``z`` seen at pixel ``uv`` (OpenCV camera, world -> camera extrinsics)."""
    rot, t = extrinsics[:, :3].astype(np.float64), extrinsics[:, 3].astype(np.float64)
    centre = -rot.T @ t
    ray = rot.T @ np.linalg.solve(intrinsics.astype(np.float64), np.array([uv[0], uv[1], 1.0]))
    s = (z - centre[2]) / ray[2] if abs(ray[2]) > 1e-9 else 0.0
    return centre + s * ray


def untried_cells(logits: np.ndarray, tried, temperature: float, rng: np.random.Generator,
                  uses_destination: bool = True) -> tuple[int, int]:
    """A (target, destination) pair of flat cells drawn from the product of the two heatmaps' softmaxes
    at ``temperature``, leaving out every pair that would land where a pair in ``tried`` did: both
    cells in the tried cells' 3x3 windows (``local_soft_argmax`` pulls a neighbour of a peak back onto
    it). Without a destination (pick: it is not used) only the target cell counts. Raises if nothing
    is left."""
    side = logits.shape[-1]
    joint = (logits[0].reshape(-1, 1) + logits[1].reshape(1, -1)) / temperature  # (G*G, G*G)
    for target, dest in tried:
        near_target = _window(target, side)
        joint[np.ix_(near_target, _window(dest, side) if uses_destination else np.arange(joint.shape[1]))] = -np.inf
    if not np.isfinite(joint).any():
        raise ValueError(f"every one of the {joint.size} cell pairs was tried already")
    p = np.exp(joint - joint.max()).reshape(-1)
    return divmod(int(rng.choice(p.size, p=p / p.sum())), joint.shape[1])


def _window(cell: int, side: int) -> np.ndarray:
    """Flat indices of the 3x3 window around ``cell`` on a side x side grid (clipped at the edges)."""
    r, c = divmod(cell, side)
    rows, cols = np.arange(max(r - 1, 0), min(r + 2, side)), np.arange(max(c - 1, 0), min(c + 2, side))
    return (rows[:, None] * side + cols[None, :]).reshape(-1)


def local_soft_argmax(logits: np.ndarray, cell: int) -> np.ndarray:
    """Sub-cell (x, y) in grid units around ``cell``: a softmax over its 3x3 neighbourhood, so two
    objects are never averaged into the table between them."""
    r, c = divmod(cell, GRID)
    r0, r1, c0, c1 = max(r - 1, 0), min(r + 2, GRID), max(c - 1, 0), min(c + 2, GRID)
    window = logits[r0:r1, c0:c1]
    w = np.exp(window - window.max())
    w /= w.sum()
    ys, xs = np.mgrid[r0:r1, c0:c1]
    return np.array([(w * xs).sum() + 0.5, (w * ys).sum() + 0.5])


# ----- the policy ------------------------------------------------------------------------------
def sentence_features(text_encoder, instructions: list[str]) -> torch.Tensor:
    """(B, 384) sentence features: the text encoder's token features averaged over real tokens."""
    tokens, mask = text_encoder.encode(instructions)
    m = mask[..., None].float()
    return (tokens * m).sum(1) / m.sum(1).clamp_min(1.0)  # (B, 384) mean over real tokens


class BCPolicy:
    """Behaviour-cloned chunk policy for the TMSP* tasks (``pd_ee_pose``), reading the frame."""

    control_mode = "pd_ee_pose"

    def __init__(self, env, net: BCNet, rng: np.random.Generator | None = None, temperature: float = 1.0,
                 image_encoder=None, text_encoder=None):
        self.expert = ScriptedExpert(env)  # for the start pose and the env checks only
        self.env, self.net = env, net.eval()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.temperature = float(temperature)
        self.image_encoder = image_encoder if image_encoder is not None else ImageEncoder()
        self.text_encoder = text_encoder if text_encoder is not None else TextEncoder()
        self._tried_frame: np.ndarray | None = None  # the frame the cells in _tried were proposed for
        self._tried: list[tuple[int, int]] = []

    @classmethod
    def from_pretrained(cls, env, path: str | Path | None = None, **kwargs) -> BCPolicy:
        """Load the BC network from ``path`` (the default checkpoint if None) and bind it to ``env``."""
        return cls(env, load_bc(path), **kwargs)

    @torch.no_grad()
    def infer(self, frame: np.ndarray, instruction: str):
        """Run the network on one (H, W, 3) frame.

        Returns heatmap logits (2, G, G) for target and destination, the yaw vector (2,) (cos, sin of
        4 x yaw) and the destination height in metres.
        """
        feats = self.image_encoder(frame[None])
        text = sentence_features(self.text_encoder, [instruction])
        logits, yaw, dest_z = self.net(feats["fine"], feats["mid"], feats["rgb"], text)
        return logits[0].numpy(), yaw[0].numpy(), float(dest_z[0])

    def choose_cell(self, logits: np.ndarray, sample: bool) -> int:
        """Flat heatmap cell: the argmax, or with ``sample`` a draw from the softmax at ``temperature``."""
        flat = logits.reshape(-1)
        if not sample:
            return int(np.argmax(flat))
        p = np.exp((flat - flat.max()) / self.temperature)
        return int(self.rng.choice(len(p), p=p / p.sum()))

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None) -> Chunk:
        """Render the current frame and propose from it; the heatmap mode first, a sample once re-asked."""
        frame, k, e = render_frame(self.env)
        if self._tried_frame is None or not np.array_equal(frame, self._tried_frame):
            self._tried_frame, self._tried = frame, []  # a new state: nothing proposed for it yet
        # The first proposal is the mode; re-asked, it samples a location not yet proposed here.
        chunk = self.propose_for_frame(frame, k, e, get_instruction(self.env), sample=feedback is not None,
                                       tried=self._tried)
        self._tried.append(chunk.info["cells"])
        return chunk

    def propose_for_frame(self, frame: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray,
                          instruction: str, sample: bool, tried: Sequence[tuple[int, int]] = ()) -> Chunk:
        """The chunk for an already rendered frame of the env's current state (the data engine
        renders each scene once and asks several times). With ``sample``, the (target, destination)
        cells are drawn; with ``tried`` too, never where a pair in it landed (``untried_cells``).
        The chunk's info has the ``cells`` it used."""
        logits, yaw_vec, dest_z = self.infer(frame, instruction)
        family = self.env.unwrapped.task_spec().family
        if sample and tried:
            cells = untried_cells(logits, tried, self.temperature, self.rng, uses_destination=family != "pick")
        else:  # independent draws (or the modes), as the data engine's candidates were made
            cells = self.choose_cell(logits[0], sample), self.choose_cell(logits[1], sample)
        scale = frame.shape[0] / GRID
        target_uv = local_soft_argmax(logits[0], cells[0]) * scale
        dest_uv = local_soft_argmax(logits[1], cells[1]) * scale
        target = pixel_to_plane(target_uv, OBJECT_CENTRE_Z, intrinsics, extrinsics)
        destination = pixel_to_plane(dest_uv, dest_z, intrinsics, extrinsics)
        yaw = math.atan2(yaw_vec[1], yaw_vec[0]) / 4.0
        plan = plan_keyframes(family, target, yaw, destination)
        return keyframes_to_chunk(self.expert.start_keyframe(), plan, "bc", dict(target=target.tolist(), cells=cells))


# ----- data and training -----------------------------------------------------------------------
def collect_bc_data(env_ids: list[str], seeds: list[int], progress: bool = False) -> dict[str, Any]:
    """Frames, cameras, instructions and the expert's plan parameters for each (env, seed) scene."""
    rows: dict[str, list] = {k: [] for k in ("frame", "target_uv", "dest_uv", "yaw", "dest_z", "instruction", "family")}
    for env_id in env_ids:
        env = make_env(env_id)
        try:
            for seed in tqdm(seeds, desc=f"bc data {env_id}", disable=not progress):
                env.reset(seed=seed)
                frame, k, e = render_frame(env)
                base: Any = env.unwrapped  # a ManiSkill BaseEnv
                task = base.task_spec()
                target = task.target_actor.pose.p[0].cpu().numpy()
                rows["frame"].append(frame)
                rows["target_uv"].append(project(target, k, e) / frame.shape[0])
                rows["dest_uv"].append(project(task.destination, k, e) / frame.shape[0])
                rows["yaw"].append(grasp_yaw(task.target_actor, task.target.shape))
                rows["dest_z"].append(float(task.destination[2]))
                rows["instruction"].append(get_instruction(env))
                rows["family"].append(task.family)
        finally:
            env.close()
    out = {k: np.asarray(v) for k, v in rows.items() if k not in ("instruction", "family")}
    return dict(**out, instruction=rows["instruction"], family=rows["family"])


def _targets(data: dict) -> dict[str, torch.Tensor]:
    cells = []
    for key in ("target_uv", "dest_uv"):
        uv = np.clip(data[key], 0.0, 1.0 - 1e-6)
        cells.append(np.floor(uv[:, 1] * GRID) * GRID + np.floor(uv[:, 0] * GRID))
    yaw = np.asarray(data["yaw"]) * 4.0
    return dict(
        cells=torch.as_tensor(np.stack(cells, 1), dtype=torch.long),  # (N, 2)
        uv=torch.as_tensor(np.stack([data["target_uv"], data["dest_uv"]], 1), dtype=torch.float32),  # (N, 2, 2)
        yaw=torch.as_tensor(np.stack([np.cos(yaw), np.sin(yaw)], 1), dtype=torch.float32),
        dest_z=torch.as_tensor(data["dest_z"], dtype=torch.float32),
    )


def bc_loss(net: BCNet, inputs: dict, targets: dict) -> torch.Tensor:
    """Cell cross-entropy + weighted L1 on the heatmaps' expected uv + MSE on yaw vector and dest z."""
    logits, yaw, dest_z = net(inputs["fine"], inputs["mid"], inputs["rgb"], inputs["text"])
    flat = logits.flatten(2)  # (B, 2, G*G)
    ce = nn.functional.cross_entropy(flat.flatten(0, 1), targets["cells"].flatten())
    p = torch.softmax(flat, dim=-1).view_as(logits)
    grid_x = (torch.arange(GRID) + 0.5) / GRID
    expected = torch.stack([(p.sum(2) * grid_x).sum(-1), (p.sum(3) * grid_x).sum(-1)], -1)  # (B, 2, 2) uv
    return ce + 20.0 * nn.functional.l1_loss(expected, targets["uv"]) + nn.functional.mse_loss(yaw, targets["yaw"]) \
        + 100.0 * nn.functional.mse_loss(dest_z, targets["dest_z"])


def encode_bc_inputs(data: dict, image_encoder, text_encoder, batch: int = 32) -> dict[str, torch.Tensor]:
    """Frozen image features (fine, mid, rgb) of every frame, in batches, and (N, 384) sentence features."""
    parts: dict[str, list] = {"fine": [], "mid": [], "rgb": []}
    with torch.no_grad():
        for i in range(0, len(data["frame"]), batch):
            out = image_encoder(data["frame"][i : i + batch])
            for k in parts:
                parts[k].append(out[k])
        text = sentence_features(text_encoder, list(data["instruction"]))
    return dict(**{k: torch.cat(v) for k, v in parts.items()}, text=text)


def train_bc(data: dict, cfg: BCConfig, image_encoder=None, text_encoder=None,
             progress: bool = False) -> tuple[BCNet, dict[str, Any]]:
    """Fit a BCNet to collected scenes; returns it and the per-epoch training loss."""
    inputs = encode_bc_inputs(data, image_encoder or ImageEncoder(), text_encoder or TextEncoder())
    targets = _targets(data)
    torch.manual_seed(cfg.seed)
    net = BCNet(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(cfg.seed)
    n, losses = len(targets["yaw"]), []
    bar = tqdm(range(cfg.epochs), desc="train bc", unit="epoch", disable=not progress)
    for _ in bar:
        net.train()
        perm, total = torch.randperm(n, generator=gen), 0.0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            loss = bc_loss(net, {k: v[idx] for k, v in inputs.items()}, {k: v[idx] for k, v in targets.items()})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / n)
        bar.set_postfix(loss=f"{losses[-1]:.3f}")
    return net.eval(), dict(train_loss=losses)


# ----- checkpoint ------------------------------------------------------------------------------
# Package data, as tmsp.predictor.DEFAULT_CHECKPOINT: the same path in a checkout and an installed wheel.
DEFAULT_BC = Path(str(resources.files("agents") / "checkpoints" / "bc-default"))


def save_bc(folder: str | Path, net: BCNet, metadata: dict[str, Any]) -> None:
    """Write the weights (safetensors) and a JSON of the config plus ``metadata`` atomically to ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(folder / (WEIGHTS + ".tmp")))
    os.replace(folder / (WEIGHTS + ".tmp"), folder / WEIGHTS)
    write_json_atomic(folder / META, dict(config=asdict(net.cfg), **metadata))


def load_bc(folder: str | Path | None = None) -> BCNet:
    """The BC network of ``folder`` (default: the shipped checkpoint) in eval mode; raise if files are missing."""
    folder = Path(folder) if folder is not None else DEFAULT_BC
    if not (folder / WEIGHTS).is_file() or not (folder / META).is_file():
        raise FileNotFoundError(f"no BC checkpoint in {folder} (expected {WEIGHTS} and {META}); train one with scripts/train_bc.py")
    net = BCNet(BCConfig(**json.loads((folder / META).read_text())["config"]))
    net.load_state_dict(load_file(str(folder / WEIGHTS)))
    return net.eval()
