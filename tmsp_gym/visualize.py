"""Pictures: a frame with proposed trajectories drawn into it, and captions under it."""

from __future__ import annotations

import textwrap

import cv2
import numpy as np

from tmsp.features import project_to_camera


def draw_trajectory(
    frame: np.ndarray, traj: np.ndarray, intrinsics, extrinsics, color=(0, 255, 0), scale: int = 2
) -> np.ndarray:
    """Upscale an RGB frame by ``scale`` and draw the TCP path (filled dots where the gripper is closed)."""
    size = frame.shape[0]
    img = cv2.resize(frame, (size * scale, size * scale), interpolation=cv2.INTER_NEAREST).copy()
    uvd = project_to_camera(traj[:, :3], intrinsics, extrinsics, size)
    pts = np.round(uvd[:, :2] * size * scale).astype(np.int32)
    cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, color, 1, cv2.LINE_AA)
    for (u, v), opening in zip(pts[::2], traj[::2, 7]):
        cv2.circle(img, (int(u), int(v)), 2, color, -1 if opening < 0.5 else 1, cv2.LINE_AA)
    return img


def caption(img: np.ndarray, lines: list[str], width_chars: int = 34) -> np.ndarray:
    """Append a white band with wrapped text under an RGB image."""
    wrapped = [w for line in lines for w in textwrap.wrap(line, width_chars)]
    band = np.full((14 * len(wrapped) + 6, img.shape[1], 3), 255, np.uint8)
    for i, line in enumerate(wrapped):
        cv2.putText(band, line, (4, 14 * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([img, band], axis=0)


def grid(images: list[np.ndarray], columns: int) -> np.ndarray:
    """Tile RGB images (padded to the tallest) into rows of ``columns``."""
    h = max(i.shape[0] for i in images)
    w = images[0].shape[1]
    padded = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0)), constant_values=255) for i in images]
    while len(padded) % columns:
        padded.append(np.full((h, w, 3), 255, np.uint8))
    rows = [np.concatenate(padded[r : r + columns], axis=1) for r in range(0, len(padded), columns)]
    return np.concatenate(rows, axis=0)
