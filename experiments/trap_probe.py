"""Does the policy get trapped anywhere in a town? Every lane end, driven in closed loop.

For every lane of each town whose end node has a way on besides the U-turn (every junction, and
also the corners and hairpins that `junction_exits.py`'s >= 2-exit approaches leave out), the car
starts on the lane's centre, its oldest context pose `--start-before` m (default 40) before the
lane's end node, and the policy drives it alone (NoMaD*: our DP, one sample per call, replanning
every call as in a run) for `--calls` calls, `--repeats` times with other keys. A drive is
**trapped** when the car moved less than `--min-move` m over its last `--window` calls (it cruises
at ~5 m per call): pressed into a curb, or stopped.

Per town: lanes, drives, trapped drives and the nodes they were trapped nearest; the per-drive
rows in the JSON. One `jit(vmap)` over all of a town's drives (town03, 376 drives of 32 calls: ~7
min on the 2-core AMD EPYC VM). With 16 calls 18 of town03's drives were flagged, with 32 calls 8:
the others were cars still turning slowly through a corner; the cars pinned at a curb (5 of the
8 drives into node 0's wedge) stay.

The probe exists because the 300-call PF runs and the plan measures at the expert's junction
states (`junction_exits.py`, `turn_clips.py`) all missed a town03 fine-tune that drove into the
acute wedge of the node-0 hairpin and stayed there for the rest of 3 of 20 runs at the paper's
length (docs/results.md, per-town fine-tunes).

    python experiments/trap_probe.py --towns town03 --tag base_t03_c32
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402


def probe_lanes(town) -> list[int]:
    """Lanes whose end node has a way on besides the U-turn (`_junctions.qualifying_lanes` with one
    exit: corners and hairpins too), long enough to hold the context poses behind the car."""
    return J.qualifying_lanes(town, min_exits=1)


def moved_last(poses: np.ndarray, window: int) -> np.ndarray:
    """(..., calls, >= 2) car poses at the end of each call -> (...,) metres between the car's
    position `window` calls before the end and at the end."""
    p = np.asarray(poses)[..., :2]
    return np.linalg.norm(p[..., -1, :] - p[..., -1 - window, :], axis=-1)


WHO = {"random": "the policy drives alone (NoMaD*, one sample per call)",
       "vanderer": "VANDERER drives (guided, its memory empty at the start)"}


def markdown(rows, town_names, args, info) -> str:
    lines = [f"# Where the policy gets trapped (`{args.preset}` preset{', ' + args.tag if args.tag else ''})", "",
             f"Every lane whose end node has a way on: the car starts {args.start_before:g} m before the lane's "
             f"end node and {WHO[args.method]} for {args.calls} calls, "
             f"{args.repeats} keys per lane. Trapped: moved less than {args.min_move:g} m over the last "
             f"{args.window} calls. Weights: {args.weights or 'shipped'}."
             + (f" Lanes into nodes {args.nodes} only." if args.nodes else "")
             + f" Wall time {info['seconds']:.0f} s.", "",
             "| town | lanes | drives | trapped | share | nodes trapped at (drives) |", "|---|---|---|---|---|---|"]
    for t in town_names + ["all"]:
        rs = [r for r in rows if t == "all" or r["town"] == t]
        if not rs:
            continue
        trapped = [r for r in rs if r["trapped"]]
        nodes: dict = {}
        for r in trapped:
            k = f"{r['town'][-2:]}:{r['trapped_node']}" if t == "all" else str(r["trapped_node"])
            nodes[k] = nodes.get(k, 0) + 1
        where = ", ".join(f"{k} ({v})" for k, v in sorted(nodes.items(), key=lambda kv: -kv[1])) or "-"
        lanes = len({(r["town"], r["lane"]) for r in rs})
        lines.append(f"| {t} | {lanes} | {len(rs)} | {len(trapped)} | {len(trapped) / len(rs):.3f} | {where} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--random-init", action="store_true", help="untrained nets (smoke test only)")
    p.add_argument("--calls", type=int, default=32, help="policy calls per drive")
    p.add_argument("--repeats", type=int, default=4, help="drives (keys) per lane")
    p.add_argument("--start-before", type=float, default=40.0,
                   help="metres from the car's start to the lane's end node")
    p.add_argument("--window", type=int, default=4, help="calls over which a trapped car moves < --min-move")
    p.add_argument("--min-move", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", default="random", choices=("random", "vanderer"),
                   help="who drives: random = NoMaD* (the policy alone), vanderer = guided, its memory "
                        "empty at the start")
    p.add_argument("--nodes", default=None,
                   help="only the lanes that end at these nodes (comma-separated ids), e.g. 0 for town03's hairpin")
    p.add_argument("--tag", default="")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "trap_probe"))
    args = p.parse_args(argv)
    if args.calls < 2 or args.repeats < 1 or not 1 <= args.window < args.calls or args.min_move <= 0:
        p.error("--calls >= 2, --repeats >= 1, 1 <= --window < --calls and --min-move > 0")
    if args.start_before <= J.CONTEXT_POSES * J.CALL_SPACING_M:
        p.error(f"--start-before must leave room for the context poses (> {J.CONTEXT_POSES * J.CALL_SPACING_M:g} m)")
    try:
        nodes = None if args.nodes is None else {int(n) for n in args.nodes.split(",") if n.strip()}
    except ValueError:
        p.error(f"--nodes takes comma-separated node ids, got {args.nodes!r}")
    from vanderer_jax.data.collect import parse_towns

    town_names = parse_towns(args.towns)

    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    import junction_exits as JE
    from vanderer_jax import pretrained
    from vanderer_jax.cli import enable_compilation_cache
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env, towns

    enable_compilation_cache()
    t0 = time.time()
    base = get_preset(args.preset).replace(guidance={"strategy": args.method})
    env = make_env(tuple(town_names), base.env)
    drive, rows = None, []
    for ti, name in enumerate(tqdm(town_names, desc="trap probe", unit="town")):
        town = towns.get_town(name)
        cfg = base
        if args.random_init:
            params = pretrained.random_params(base, jax.random.key(0), args.method)
        else:
            # the loaded cfg carries the trained VAE's latent scale factor: the policy must see
            # its latents scaled as in training (the preset's default is 1.0)
            params, cfg, _ = pretrained.load_params(base, args.method, town=name, weights_dir=args.weights)
        if drive is None:
            drive = JE.build_drive({args.method: cfg}, env, args.calls)[args.method]
        # the state's oldest context pose is CONTEXT_POSES calls behind it: start there
        lanes = probe_lanes(town)
        if nodes is not None:
            lanes = [i for i in lanes if int(town.lane_edge[i][1]) in nodes]
        if not lanes:
            continue
        dist = args.start_before - J.CONTEXT_POSES * J.CALL_SPACING_M
        states = [J.make_state(town, lane, dist=dist) for lane in lanes]
        starts = np.repeat(np.stack([s.context[0] for s in states]), args.repeats, axis=0)
        keys = jax.random.split(jax.random.fold_in(jax.random.key(args.seed), ti), len(starts))
        poses = np.asarray(drive(params, ti, jnp.asarray(starts), keys))  # (B, calls, 3)
        moved = moved_last(poses, args.window)
        for k in range(len(starts)):
            st = states[k // args.repeats]
            final = poses[k, -1, :2]
            rows.append({"town": name, "lane": st.lane, "from_node": st.from_node, "node": st.node,
                         "repeat": k % args.repeats, "trapped": bool(moved[k] < args.min_move),
                         "moved_last_m": round(float(moved[k]), 3), "final_pose": poses[k, -1].round(2).tolist(),
                         "trapped_node": int(np.argmin(np.linalg.norm(town.nodes - final, axis=1)))})
    info = {"seconds": time.time() - t0, "drives": len(rows)}
    stem = f"{args.out}_{args.preset}" + (f"_{args.tag}" if args.tag else "")
    J.write_results(stem, {"args": vars(args), "info": info, "drives": rows}, markdown(rows, town_names, args, info))
    return rows


if __name__ == "__main__":
    main()
