"""`vanderer show`: a town's top-down map, and the ego view at a pose beside it, as a PNG.

    vanderer show town01 --out town01.png
    vanderer show town03 --out t3.png --pose 300,250,1.57 --size 128
    vanderer show town02 --out t2.png --start-pose 0      # the first start pose of seed 0
    vanderer show all --out docs/img                      # the README images of every town
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("town", help="town01 .. town05, or 'all' for the README images")
    parser.add_argument("--out", required=True, help="PNG file to write (a folder for 'all')")
    parser.add_argument("--pose", default=None, help="x,y,yaw (metres, metres, radians): also render the ego view")
    parser.add_argument("--start-pose", type=int, default=None, metavar="SEED",
                        help="use the town's start pose of this seed as --pose")
    parser.add_argument("--size", type=int, default=128, help="ego view size in pixels")
    parser.add_argument("--map-size", type=int, default=800, help="map side in pixels")


def parse_pose(text: str) -> np.ndarray:
    parts = text.replace(" ", "").split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not np.all(np.isfinite(vals)):
        raise ValueError(f"--pose must be three numbers x,y,yaw, got {text!r}")
    return np.asarray(vals, np.float32)


ROAD_TOLERANCE_M = 0.5  # the drawn asphalt's antialiased edge


def road_distance(town, xy) -> float:
    """Metres from point `xy` to the nearest asphalt (0 on a road or in a junction): the distance
    to each road's centre line less its half width, and to each junction less its asphalt disc
    (the ground raster's: 0.8 x the junction radius)."""
    p = np.asarray(xy, np.float64)[:2]
    best = np.inf
    for line, hw in zip(town.edge_polylines, town.edge_halfwidth):
        a, b = np.asarray(line[:-1], np.float64), np.asarray(line[1:], np.float64)
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        d = np.linalg.norm(a + t[:, None] * ab - p, axis=1).min()
        best = min(best, d - float(hw))
    d_nodes = np.linalg.norm(np.asarray(town.nodes, np.float64) - p, axis=1) - 0.8 * np.asarray(town.node_radius)
    return float(max(0.0, min(best, d_nodes.min())))


def pose_warning(town_name: str, pose) -> str | None:
    """Why a pose is a strange place for the car (outside the town, off the road), or None."""
    from vanderer_jax.env import towns

    town = towns.get_town(town_name)
    x, y = float(pose[0]), float(pose[1])
    if not (0 <= x <= town.extent and 0 <= y <= town.extent):
        return f"pose ({x:g}, {y:g}) lies outside {town_name} (0..{town.extent:g} m)"
    d = road_distance(town, (x, y))
    if d > ROAD_TOLERANCE_M:
        return f"pose ({x:g}, {y:g}) is off the road in {town_name} (nearest asphalt {d:.1f} m away)"
    if towns.car_collides(town, x, y, float(pose[2]), margin=0.0):
        return f"pose ({x:g}, {y:g}, {float(pose[2]):g}) puts the car into a curb or building of {town_name}"
    return None


def compose(town_name: str, pose=None, size: int = 128, map_size: int = 800) -> np.ndarray:
    """The map image, with the ego view at `pose` (scaled up to the map's height) beside it."""
    import cv2

    from vanderer_jax.env import maps, towns

    town = towns.get_town(town_name)
    if pose is None:
        return maps.draw_map(town, size_px=map_size)
    pose = np.asarray(pose, np.float32)
    if not (8 <= size <= 1024 and size % 8 == 0):
        raise ValueError(f"--size must be a multiple of 8 in [8, 1024], got {size}")
    m = maps.draw_map(town, size_px=map_size)
    _arrow(m, town, pose, map_size)  # heading arrow at the pose
    ego = ego_view(town_name, pose, size)
    ego = cv2.resize(ego, (map_size, map_size), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([m, np.full((map_size, 8, 3), 255, np.uint8), ego], 1)


def ego_view(town_name: str, pose, size: int = 128) -> np.ndarray:
    """uint8 (size, size, 3) ego view of a car at pose [x, y, yaw] in the town."""
    from vanderer_jax.config import EnvConfig
    from vanderer_jax.env import render, towns

    cfg = EnvConfig(town=town_name, image_size=int(size))
    world = render.world_from_town(towns.get_town(town_name))
    return np.asarray(render.render_pose(world, np.asarray(pose, np.float32), cfg))


def showcase_pose(town_name: str, candidates: int = 48) -> np.ndarray:
    """A deterministic ego pose that shows the town well: on a lane 20-35 m before a junction,
    choosing (of `candidates`) the view with most building pixels and colours."""
    import jax

    from vanderer_jax.config import EnvConfig
    from vanderer_jax.env import mjcf, render, towns

    town = towns.get_town(town_name)
    cfg = EnvConfig(image_size=64)
    rng = np.random.default_rng(12345)
    poses = []
    for li in rng.choice(len(town.lane_polylines), min(candidates, len(town.lane_polylines)), replace=False):
        pl = town.lane_polylines[li]
        i = max(0, len(pl) - int(rng.integers(20, 36)))
        t = pl[min(i + 1, len(pl) - 1)] - pl[i]
        poses.append([pl[i, 0], pl[i, 1], np.arctan2(t[1], t[0])])
    poses = np.asarray(poses, np.float32)
    world = render.world_from_town(town)

    def one(p):
        cam, yaw = render.camera_from_pose(p, cfg)
        _, ids = render.render_depth_ids(world, cam, yaw, cfg)
        return ids, render.render_rgb(world, cam, yaw, cfg)

    ids, rgb = map(np.asarray, jax.jit(jax.vmap(one))(jnp_asarray(poses)))
    b = ids - mjcf.BOX_GEOM_OFFSET
    building = (b >= 0) & np.isin(b, np.nonzero(town.box_kind != towns.KIND_SIDEWALK)[0])
    colours = np.array([len(np.unique(im.reshape(-1, 3) // 24, axis=0)) for im in rgb])
    score = building.mean((1, 2)).clip(0, 0.45) + 0.004 * colours
    return poses[int(np.argmax(score))]


def jnp_asarray(x):
    import jax.numpy as jnp

    return jnp.asarray(x)


def make_docs_images(out_dir: str, size: int = 128, map_size: int = 640) -> list[str]:
    """docs images: <town>_map.png (map, ego pose arrowed) and <town>_ego.png (2x nearest) each."""
    import os

    import cv2

    from vanderer_jax.env import maps, towns

    written = []
    for name in towns.TOWN_NAMES:
        pose = showcase_pose(name)
        m = maps.draw_map(towns.get_town(name), size_px=map_size)
        _arrow(m, towns.get_town(name), pose, map_size)
        m = (m // 6) * 6 + 3  # posterise slightly: the PNG shrinks ~2x, invisible to the eye
        written.append(maps.save_png(m, os.path.join(out_dir, f"{name}_map.png")))
        ego = ego_view(name, pose, size)
        ego = cv2.resize(ego, (2 * size, 2 * size), interpolation=cv2.INTER_NEAREST)
        written.append(maps.save_png(ego, os.path.join(out_dir, f"{name}_ego.png")))
        print(f"{name}: ego pose {np.round(pose, 2).tolist()}")
    return written


def _arrow(m, town, pose, map_size):
    import cv2

    from vanderer_jax.env import maps

    c = maps.world_to_px(town, pose[:2], map_size)
    tip = maps.world_to_px(town, pose[:2] + 0.04 * town.extent * np.array([np.cos(pose[2]), np.sin(pose[2])]),
                           map_size)
    for col, w in (((255, 255, 255), 5), ((220, 20, 20), 3)):
        cv2.arrowedLine(m, tuple(int(v) for v in c), tuple(int(v) for v in tip), col, w, cv2.LINE_AA,
                        tipLength=0.4)


def run(args: argparse.Namespace) -> int:
    from vanderer_jax.env import maps, towns

    if args.town == "all":
        for p in make_docs_images(args.out, args.size, min(args.map_size, 640)):
            print(f"wrote {p}")
        return 0
    if args.town not in towns.TOWN_NAMES:
        raise ValueError(f"unknown town {args.town!r}; valid towns: {', '.join(towns.TOWN_NAMES)}")
    pose = parse_pose(args.pose) if args.pose is not None else None
    if args.start_pose is not None:
        if pose is not None:
            raise ValueError("give either --pose or --start-pose, not both")
        pose = towns.get_town(args.town).start_poses(args.start_pose, 1)[0]
    elif pose is not None and (warning := pose_warning(args.town, pose)):
        print(f"vanderer show: warning: {warning}", file=sys.stderr)
    img = compose(args.town, pose, args.size, args.map_size)
    maps.save_png(img, args.out)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})" + (f", pose {np.round(pose, 2).tolist()}" if pose is not None else ""))
    return 0
