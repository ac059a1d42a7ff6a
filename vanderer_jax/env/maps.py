"""Top-down town maps (numpy + OpenCV): roads, coloured buildings, landmarks, trajectories.

The map image has north up: image row 0 is y = extent, column 0 is x = 0 (see towns.py for the
world frame). A trajectory is drawn as a red path with a green start star and a blue end star,
like the paper's Fig. 4.
"""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

from vanderer_jax.env import towns as _towns


def world_to_px(town: _towns.Town, xy, size_px: int) -> np.ndarray:
    """World (..., 2) metres -> map pixel (..., 2) float (column, row), north up."""
    xy = np.asarray(xy, np.float64)
    s = size_px / town.extent
    return np.stack([xy[..., 0] * s, (town.extent - xy[..., 1]) * s], -1)


def _star(img, c, r, color):
    pts = []
    for k in range(10):
        a = -math.pi / 2 + k * math.pi / 5
        rr = r if k % 2 == 0 else r * 0.42
        pts.append((c[0] + rr * math.cos(a), c[1] + rr * math.sin(a)))
    pts = np.round(np.array(pts) * 16).astype(np.int32)
    cv2.fillPoly(img, [pts], color, lineType=cv2.LINE_AA, shift=4)
    cv2.polylines(img, [pts], True, (255, 255, 255), 1, lineType=cv2.LINE_AA, shift=4)


def _check_points(name, a, last):
    a = np.asarray(a, np.float64)
    if a.ndim != 1 or a.shape[0] not in (2, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"draw_map: {name} must be a finite (2,) or (3,) point/pose, got shape {a.shape}")
    return a[:2] if not last else a


def draw_map(town: _towns.Town, path=None, start=None, end=None, size_px: int = 800) -> np.ndarray:
    """uint8 RGB (size_px, size_px, 3) top-down map of `town`, optionally with a trajectory.

    path: (n, 2+) world positions (metres) drawn as a red polyline; start / end: (2,) or (3,)
    positions (a pose's yaw is ignored) marked with a green / blue star. Without `start`/`end`,
    a given path's first / last points are starred.
    """
    if not isinstance(town, _towns.Town):
        raise ValueError(f"draw_map expects a towns.Town, got {type(town).__name__}")
    if not (64 <= int(size_px) <= 8192):
        raise ValueError(f"draw_map: size_px must be in [64, 8192], got {size_px}")
    size_px = int(size_px)
    g = town.ground[::-1]  # row 0 = north
    img = cv2.resize(g, (size_px, size_px), interpolation=cv2.INTER_AREA)
    img = np.ascontiguousarray(img)
    S = 16  # subpixel shift factor (4 bits)
    b = town.boxes
    order = np.argsort(b[:, 2] + b[:, 5], kind="stable")  # low first, tall on top
    corners = _towns.box_corners_2d(b)
    for i in order:
        kind = town.box_kind[i]
        if kind == _towns.KIND_SIDEWALK:
            continue
        col = tuple(int(round(255 * c)) for c in town.box_rgb[i])
        px = np.round(world_to_px(town, corners[i], size_px) * S).astype(np.int32)
        if kind == _towns.KIND_CROWN:
            c = world_to_px(town, b[i, :2], size_px)
            r = max(1.5, b[i, 3] * 1.1 * size_px / town.extent)
            cv2.circle(img, tuple(int(v) for v in np.round(c * S)), int(r * S), col, -1, cv2.LINE_AA, 4)
            cv2.circle(img, tuple(int(v) for v in np.round(c * S)), int(r * S), (30, 60, 25), 1, cv2.LINE_AA, 4)
            continue
        cv2.fillConvexPoly(img, px, col, lineType=cv2.LINE_AA, shift=4)
        shade = tuple(int(0.45 * v) for v in col)
        cv2.polylines(img, [px], True, shade, 1, lineType=cv2.LINE_AA, shift=4)
    lw = max(2, size_px // 300)
    if path is not None:
        p = np.asarray(path, np.float64)
        if p.ndim != 2 or p.shape[1] < 2 or len(p) < 1 or not np.all(np.isfinite(p[:, :2])):
            raise ValueError(f"draw_map: path must be a finite (n, 2+) array, got shape {p.shape}")
        q = np.round(world_to_px(town, p[:, :2], size_px) * S).astype(np.int32)
        cv2.polylines(img, [q], False, (220, 20, 20), lw, lineType=cv2.LINE_AA, shift=4)
        if start is None:
            start = p[0, :2]
        if end is None:
            end = p[-1, :2]
    r = max(6, size_px // 60)
    if start is not None:
        _star(img, world_to_px(town, _check_points("start", start, False)[:2], size_px), r, (20, 200, 40))
    if end is not None:
        _star(img, world_to_px(town, _check_points("end", end, False)[:2], size_px), r, (30, 70, 235))
    return img


def save_png(img: np.ndarray, path: str) -> str:
    """Write an RGB uint8 image (H, W, 3) to `path` as PNG; returns the path."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"save_png expects uint8 (H, W, 3) RGB, got {img.dtype} {img.shape}")
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise ValueError(f"save_png: could not write {path}")
    return path
