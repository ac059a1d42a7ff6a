"""The VANDERER town environment: a brax `Env` over MJX physics and the JAX renderer.

One `step` = one **policy call**: the first `cfg.exec_waypoints` of the given waypoints (all of
them if fewer) are tracked by the PID controller for `cfg.substeps` simulation steps inside one
`lax.scan` (`mjx.step` per substep, actuator controls = the controller's world-frame command);
then the ego frame is rendered at the new pose.

Conventions
-----------
* World frame: metres, x east, y north, yaw counter-clockwise from +x (towns.py).
* Action: waypoints `(H, 2)` (or flat `(2H,)`), metres, in the **robot frame of the pose at the
  start of the call** (x forward, y left), as the diffusion policy emits them. They are turned
  into world coordinates once per call, so the car tracks what the policy saw.
* `State.obs = {"rgb": uint8 (S, S, 3)}` -- nothing else (a map-free agent sees only the camera).
* `State.reward` = area newly covered during the call (m^2); `State.done` = 0 (runs are a fixed
  number of calls; wrap with brax's EpisodeWrapper for episodes).
* `State.metrics` (cumulative over the run, float32): `area_m2`, `path_length_m`, `apl_m`,
  `collisions` (collision onsets), `policy_calls`, `pf_percent` (DESIGN.md section 3),
  `contact_percent` (the share of simulation steps that end in collision: PF counts a contact
  once however long it lasts).
* `State.info` (for drivers and evaluation, never for the policy): `pose` (3,) [x, y, yaw],
  `substep_xy` (substeps, 2) the car position after every simulation step of the last call,
  `coverage` (CoverageState), `in_collision` (bool, exact footprint test at the current pose),
  `collision_onsets` (int32, during the last call), `town` (int32 index into `env.town_names`),
  `bad_action` (bool: the waypoints were not finite; the car then brakes where it is),
  `substep_pose` (substeps, 3) the pose after every simulation step and `substep_onset`
  (substeps,) bool, whether a collision began at that step, `substep_contact` (substeps,) bool,
  whether the car was in collision after it (for the collision analysis).
* `State.pipeline_state` is an `EnvCore` holding everything `step` reads (MJX data, controller
  state, coverage, collision latch, town index). brax's AutoResetWrapper restores only
  `pipeline_state` and `obs`, so keeping all dynamic state there makes auto-reset exact;
  `info` and `metrics` are outputs derived from it.

Towns and batching
------------------
All town-dependent arrays live in `TownTables`, stacked over the env's towns and indexed by the
town index carried in the state: the renderer's World, the collision proxies
(`Town.collision_boxes`: the collidable boxes' footprints, long slabs split into short pieces),
the start-pose table and the coverage grid origin/size. The MJX model itself is the same for every
town: mjcf's car, options and contact parameters with the static geoms cut down (via `MjSpec`)
to the ground and `cfg.contact_boxes` collision slots. Before every `mjx.step` the slots are
filled with the proxies nearest to the car (exact point-to-rectangle distance), so the slot
selection is the broad phase. mjcf's own per-town model differs between towns in static fields
(which collider slots collide), so it cannot be shared by one compile or vmapped across towns;
this one can: one compiled program serves every town, and `jax.vmap` over environments in
different towns works.

Collisions
----------
`in_collision` is an exact 2D separating-axis test of the car's 4.2 x 1.8 m rectangle against
the collision proxies' rectangles (vectorised over boxes). Inside `step` the test runs after every
simulation step against the `NEAR_BOXES` proxies nearest to the car centre (exact unless more
than that many proxies lie within the car's half-diagonal, 2.3 m, of its centre). A collision
*onset* is a simulation step at which the footprint overlaps while the latch is off; the latch
releases only once the footprint, grown by `RELEASE_MARGIN`, is clear again, so a car grinding
along a wall counts one onset, not many. Physically, MJX contacts (mjcf's capsule collider
against the proxy slots) stop the car at the wall: it does not drive through buildings or curbs.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import controller as ctl
from vanderer_jax.env import coverage as cov
from vanderer_jax.env import mjcf, towns

RELEASE_MARGIN = 0.10  # m, the collision latch releases when the car is this far clear
NEAR_BOXES = 16  # proxies nearest to the car centre tested per simulation step (see module doc)
START_SEED = 0  # towns.start_poses seed of the start table


class TownTables(NamedTuple):
    """Town-dependent arrays, stacked over the env's towns (leading axis = town)."""

    world: Any  # render.World pytree, stacked
    boxes: jax.Array  # float32 (T, C, 7) collision proxies [cx, cy, cz, hx, hy, hz, yaw], padded
    box_valid: jax.Array  # bool (T, Bc)
    starts: jax.Array  # float32 (T, NS, 3) start poses [x, y, yaw]
    grid_origin: jax.Array  # float32 (T, 2)
    grid_valid: jax.Array  # int32 (T, 2) (ny, nx) of the town's own coverage grid


@struct.dataclass
class EnvCore:
    """Everything `step` reads: the brax `pipeline_state` of this env."""

    data: mjx.Data
    ctrl: ctl.PIDState
    coverage: cov.CoverageState
    latch: jax.Array  # bool (), collision latch (see module docstring)
    town: jax.Array  # int32 ()


# --------------------------------------------------------------------------------------------
# Pure geometry
# --------------------------------------------------------------------------------------------


def _rect_gaps(car: jax.Array, car_half: jax.Array, boxes: jax.Array) -> jax.Array:
    """SAT separation of the car rectangle vs box rectangles.

    car: (3,) [x, y, yaw]; car_half (2,); boxes (B, 7). Returns (B,) the largest gap over the 4
    candidate axes: < 0 iff the rectangles overlap (with positive area)."""
    cy, sy = jnp.cos(car[2]), jnp.sin(car[2])
    bc, bs = jnp.cos(boxes[:, 6]), jnp.sin(boxes[:, 6])
    # axes: car x, car y, box x, box y -> (B, 4, 2)
    ca = jnp.broadcast_to(jnp.array([[cy, sy], [-sy, cy]]), (boxes.shape[0], 2, 2))
    ba = jnp.stack([jnp.stack([bc, bs], -1), jnp.stack([-bs, bc], -1)], 1)
    axes = jnp.concatenate([ca, ba], 1)
    d = boxes[:, None, :2] - car[None, None, :2]  # (B, 1, 2)
    dist = jnp.abs(jnp.sum(d * axes, -1))  # (B, 4)
    r_car = (car_half[0] * jnp.abs(jnp.sum(axes * ca[:, :1], -1))
             + car_half[1] * jnp.abs(jnp.sum(axes * ca[:, 1:2], -1)))
    r_box = (boxes[:, None, 3] * jnp.abs(jnp.sum(axes * ba[:, :1], -1))
             + boxes[:, None, 4] * jnp.abs(jnp.sum(axes * ba[:, 1:2], -1)))
    return jnp.max(dist - r_car - r_box, -1)


def footprint_overlap(car: jax.Array, car_half: jax.Array, boxes: jax.Array, valid: jax.Array,
                      margin: float = 0.0) -> jax.Array:
    """Does the car rectangle at `car` [x, y, yaw], grown by `margin`, overlap a valid box?"""
    gaps = _rect_gaps(car, car_half + margin, boxes)
    return jnp.any((gaps < 0.0) & valid)


def point_box_distance(xy: jax.Array, boxes: jax.Array) -> jax.Array:
    """(B,) distance from a point to each box rectangle (0 inside)."""
    d = xy[None] - boxes[:, :2]
    c, s = jnp.cos(boxes[:, 6]), jnp.sin(boxes[:, 6])
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    qx = jnp.maximum(jnp.abs(lx) - boxes[:, 3], 0.0)
    qy = jnp.maximum(jnp.abs(ly) - boxes[:, 4], 0.0)
    return jnp.hypot(qx, qy)


# --------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------


class VandererEnv(Env):
    """MJX town exploration env (brax API). See the module docstring for every convention."""

    def __init__(self, town: str | Sequence[str] | None = None, cfg: EnvConfig | None = None,
                 horizon: int = 8):
        cfg = cfg or EnvConfig()
        if not isinstance(cfg, EnvConfig):
            raise ValueError(f"VandererEnv: cfg must be an EnvConfig, got {type(cfg).__name__}")
        if town is None:
            town = cfg.town
        names = (town,) if isinstance(town, str) else tuple(town)
        if not names:
            raise ValueError("VandererEnv: give at least one town")
        for n in names:
            if n not in towns.TOWN_NAMES:
                raise ValueError(f"VandererEnv: unknown town {n!r}; valid towns: {', '.join(towns.TOWN_NAMES)}")
        if horizon < 1:
            raise ValueError(f"VandererEnv: horizon must be >= 1, got {horizon}")
        self.cfg = cfg
        self.town_names = names
        self.horizon = int(horizon)
        self.pid_params = ctl.params_from_config(cfg)
        self._obs_size = None
        town_objs = [towns.get_town(n) for n in names]
        self._build_physics(town_objs[0])
        self.tables = self._build_tables(town_objs)

    # -- construction (numpy, outside jit) ---------------------------------------------------

    def _build_physics(self, town0: towns.Town) -> None:
        """One MJX model for every town: mjcf's car, options and contact parameters, with the
        static geoms reduced to the ground and `cfg.contact_boxes` collision slots."""
        k = self.cfg.contact_boxes
        if k > mjcf.MAX_COLLIDERS:
            raise ValueError(f"EnvConfig.contact_boxes={k} exceeds mjcf.MAX_COLLIDERS={mjcf.MAX_COLLIDERS}")
        spec = mujoco.MjSpec.from_string(mjcf.build_mjcf(town0, self.cfg))
        geoms = list(spec.worldbody.geoms)
        if len(geoms) != 1 + mjcf.MAX_BOXES + mjcf.MAX_COLLIDERS:
            raise ValueError(f"mjcf world geoms: expected ground + {mjcf.MAX_BOXES} boxes + "
                             f"{mjcf.MAX_COLLIDERS} colliders, got {len(geoms)}")
        slots = geoms[1 + mjcf.MAX_BOXES: 1 + mjcf.MAX_BOXES + k]
        for g in geoms[1:1 + mjcf.MAX_BOXES] + geoms[1 + mjcf.MAX_BOXES + k:]:
            spec.delete(g)  # visual boxes are the renderer's business; unused collider slots go
        for g in slots:
            g.conaffinity = 1
            g.pos = [0.0, 0.0, mjcf.PAD_Z]
        m = spec.compile()
        m.opt.timestep = self.cfg.sim_dt
        nid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "max_geom_pairs")
        if nid >= 0:
            m.numeric_data[nid] = k  # our nearest-proxy selection is the broad phase
        self._slots = np.arange(1, 1 + k)
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ("car_x", "car_y", "car_yaw")]
        aid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ("act_vx", "act_vy", "act_wz")]
        if min(jid) < 0 or min(aid) < 0:
            raise ValueError("mjcf model lacks the car joints car_x/car_y/car_yaw or actuators act_vx/act_vy/act_wz")
        self._qadr = np.array([m.jnt_qposadr[j] for j in jid])
        self._vadr = np.array([m.jnt_dofadr[j] for j in jid])
        self._act = np.array(aid)
        car_gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "car_geom")
        self._car_half = jnp.asarray(m.geom_size[car_gid, :2], jnp.float32)
        self.mj_model = m
        self.sys = mjx.put_model(m)
        self._data0 = mjx.make_data(self.sys)

    def _build_tables(self, town_objs: list) -> TownTables:
        from vanderer_jax.env import render  # the renderer of the world engineer

        cfg = self.cfg
        ext_all = [towns.SPECS[n]().extent for n in towns.TOWN_NAMES]
        # one coverage grid shape for every town (so compiled code and batches are shared)
        gside = int(np.ceil(max(ext_all) / cfg.cell_size))
        self.grid_shape = (gside, gside)
        col = [np.asarray(t.collision_boxes, np.float32) for t in town_objs]
        bmax = max(1, max(len(b) for b in col))
        boxes = np.zeros((len(town_objs), bmax, 7), np.float32)
        boxes[..., 2] = mjcf.PAD_Z
        boxes[..., 3:6] = 0.05
        valid = np.zeros((len(town_objs), bmax), bool)
        starts, origin, gvalid = [], [], []
        for i, (t, b) in enumerate(zip(town_objs, col)):
            boxes[i, :len(b)] = b
            valid[i, :len(b)] = True
            starts.append(t.start_poses(START_SEED, cfg.num_start_poses))
            o, (ny, nx) = cov.grid_for_extent((0.0, 0.0, t.extent, t.extent), cfg.cell_size)
            origin.append(o)
            gvalid.append((ny, nx))
        worlds = [render.world_from_town(t) for t in town_objs]
        try:
            world = jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *worlds)
        except ValueError as e:  # pragma: no cover - the renderer promises fixed shapes
            raise ValueError(f"render.world_from_town gave different pytree shapes for {self.town_names}: {e}")
        return TownTables(world=world, boxes=jnp.asarray(boxes), box_valid=jnp.asarray(valid),
                          starts=jnp.asarray(np.stack(starts)),
                          grid_origin=jnp.asarray(np.stack(origin)),
                          grid_valid=jnp.asarray(np.array(gvalid, np.int32)))

    # -- brax API -----------------------------------------------------------------------------

    @property
    def num_towns(self) -> int:
        return len(self.town_names)

    @property
    def observation_size(self):
        if self._obs_size is None:  # brax's convention: shapes from an abstract reset
            shapes = jax.eval_shape(self.reset, jax.random.PRNGKey(0))
            self._obs_size = {k: v.shape for k, v in shapes.obs.items()}
        return dict(self._obs_size)

    @property
    def action_size(self) -> int:
        return 2 * self.horizon

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Seconds per policy call."""
        return self.cfg.sim_dt * self.cfg.substeps

    def _table(self, town: jax.Array) -> TownTables:
        if self.num_towns == 1:  # static shortcut: no gather
            return jax.tree.map(lambda x: x[0], self.tables)
        return jax.tree.map(lambda x: x[town], self.tables)

    def _town_index(self, town_index) -> jax.Array:
        if isinstance(town_index, str):
            if town_index not in self.town_names:
                raise ValueError(f"town {town_index!r} is not one of this env's towns {self.town_names}")
            town_index = self.town_names.index(town_index)
        if isinstance(town_index, (int, np.integer)) and not 0 <= int(town_index) < self.num_towns:
            raise ValueError(f"town_index {town_index} out of range for {self.num_towns} towns")
        return jnp.clip(jnp.asarray(town_index, jnp.int32), 0, self.num_towns - 1)

    def reset(self, rng: jax.Array, town_index=None) -> State:
        """Start at a lane start pose drawn with `rng` from the town's start table.

        `town_index` (int, traced int or town name): which of the env's towns; None -> town 0 for
        a one-town env, else drawn uniformly with `rng`."""
        k_town, k_pose = jax.random.split(rng)
        if town_index is None:
            town = (jnp.zeros((), jnp.int32) if self.num_towns == 1
                    else jax.random.randint(k_town, (), 0, self.num_towns))
        else:
            town = self._town_index(town_index)
        tab = self._table(town)
        i = jax.random.randint(k_pose, (), 0, tab.starts.shape[0])
        return self.reset_at(tab.starts[i], town)

    def reset_at(self, pose: jax.Array, town_index=0) -> State:
        """Start at an explicit pose [x, y, yaw] (e.g. `towns.get_town(n).start_poses(seed)[0]`)."""
        pose = jnp.asarray(pose, jnp.float32)
        if pose.shape != (3,):
            raise ValueError(f"reset_at: pose must be (3,) [x, y, yaw], got {pose.shape}")
        town = self._town_index(town_index)
        tab = self._table(town)
        d = self._data0
        qpos = d.qpos.at[self._qadr].set(pose)
        d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), ctrl=jnp.zeros_like(d.ctrl))
        c = cov.init_coverage(tab.grid_origin, tab.grid_valid, self.grid_shape, self.cfg.cell_size)
        c = cov.mark_point(c, pose[:2])
        latch = footprint_overlap(pose, self._car_half, tab.boxes, tab.box_valid)
        core = EnvCore(data=d, ctrl=ctl.init_pid_state(), coverage=c, latch=latch, town=town)
        obs = {"rgb": self._render(tab, pose)}
        info = self._info(core, pose, jnp.broadcast_to(pose[:2], (self.cfg.substeps, 2)),
                          latch, jnp.zeros((), jnp.int32))
        info["bad_action"] = jnp.zeros((), bool)
        info["substep_pose"] = jnp.broadcast_to(pose, (self.cfg.substeps, 3))
        info["substep_onset"] = jnp.zeros((self.cfg.substeps,), bool)
        info["substep_contact"] = jnp.broadcast_to(latch, (self.cfg.substeps,))
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=core, obs=obs, reward=zero, done=zero,
                     metrics=cov.metrics(c), info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One policy call: track the waypoints for `substeps` simulation steps, render."""
        wps = self._check_action(action)
        core: EnvCore = state.pipeline_state
        tab = self._table(core.town)
        p = self.pid_params
        dt = self.cfg.sim_dt
        pose0 = self._pose(core.data)
        n_exec = min(self.cfg.exec_waypoints, wps.shape[0])
        targets = ctl.robot_to_world(pose0, ctl.tracked_targets(wps, n_exec, self.cfg.tracking, self.cfg.spline_points))
        # non-finite waypoints (a diverged policy) make the car brake and stop where it is
        finite = jnp.all(jnp.isfinite(targets))
        targets = jnp.where(finite, targets, pose0[None, :2])
        area0 = cov.area_m2(core.coverage)

        def substep(carry, _):
            d, cs, c, latch = carry
            pose = self._pose(d)
            speed = d.qvel[self._vadr[0]] * jnp.cos(pose[2]) + d.qvel[self._vadr[1]] * jnp.sin(pose[2])
            cmd, cs = ctl.pid_control(p, cs, pose, speed, targets, dt)
            d = d.replace(ctrl=d.ctrl.at[self._act].set(cmd))
            near_b, near_ok = self._nearest(tab, pose[:2])
            d = mjx.step(self._physics_for(near_b, near_ok), d)
            new = self._pose(d)
            # the footprint tests see the nearest proxies (all within reach of a 0.4 m step)
            hit = footprint_overlap(new, self._car_half, near_b, near_ok)
            clear = ~footprint_overlap(new, self._car_half, near_b, near_ok, RELEASE_MARGIN)
            onset = hit & ~latch
            latch = hit | (latch & ~clear)
            c = cov.update_coverage(c, pose[:2], new[:2])
            return (d, cs, c, latch), (new, onset, hit)

        carry0 = (core.data, ctl.begin_call(core.ctrl), core.coverage, core.latch)
        (d, cs, c, latch), (poses, onsets, hits) = jax.lax.scan(substep, carry0, None, length=self.cfg.substeps)
        xy = poses[:, :2]
        n_onsets = jnp.sum(onsets).astype(jnp.int32)
        c = cov.record_call(c, n_onsets, jnp.sum(hits), self.cfg.substeps)
        core = EnvCore(data=d, ctrl=cs, coverage=c, latch=latch, town=core.town)
        pose = self._pose(d)
        obs = {"rgb": self._render(tab, pose)}
        hit_now = footprint_overlap(pose, self._car_half, tab.boxes, tab.box_valid)
        info = dict(state.info)  # keep what wrappers put there
        info.update(self._info(core, pose, xy, hit_now, n_onsets))
        info["bad_action"] = ~finite
        info["substep_pose"], info["substep_onset"], info["substep_contact"] = poses, onsets, hits
        return state.replace(pipeline_state=core, obs=obs, reward=cov.area_m2(c) - area0,
                             done=jnp.zeros_like(state.done), metrics=cov.metrics(c), info=info)

    # -- helpers --------------------------------------------------------------------------------

    def _check_action(self, action) -> jax.Array:
        a = jnp.asarray(action)
        if a.ndim == 1 and a.shape[0] % 2 == 0 and a.shape[0] > 0:
            a = a.reshape(-1, 2)
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
            raise ValueError(f"VandererEnv.step: waypoints must be (H, 2) or (2H,) robot-frame metres "
                             f"for ONE env (batch with VmapWrapper / jax.vmap), got shape {jnp.shape(action)}")
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"VandererEnv.step: waypoints must be floating point, got {a.dtype}")
        return a.astype(jnp.float32)

    def _pose(self, d: mjx.Data) -> jax.Array:
        return d.qpos[self._qadr]

    def _nearest(self, tab: TownTables, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The `NEAR_BOXES` collision proxies nearest to the car centre (sorted by distance)."""
        dist = jnp.where(tab.box_valid, point_box_distance(xy, tab.boxes), jnp.inf)
        n = min(max(NEAR_BOXES, self.cfg.contact_boxes), tab.boxes.shape[0])
        _, idx = jax.lax.top_k(-dist, n)
        return tab.boxes[idx], tab.box_valid[idx]

    def _physics_for(self, near_b: jax.Array, near_ok: jax.Array) -> mjx.Model:
        """The MJX model with its contact slots holding the proxies nearest to the car."""
        k = self.cfg.contact_boxes
        pad = jnp.array([0.0, 0.0, mjcf.PAD_Z, 0.05, 0.05, 0.05, 0.0], jnp.float32)
        b = jnp.where(near_ok[:k, None], near_b[:k], pad)
        half = b[:, 3:6]
        z = jnp.zeros(k)
        quat = jnp.stack([jnp.cos(b[:, 6] / 2), z, z, jnp.sin(b[:, 6] / 2)], -1)
        aabb = jnp.concatenate([jnp.zeros((k, 3)), half], -1)
        m = self.sys
        s = self._slots
        return m.replace(geom_pos=m.geom_pos.at[s].set(b[:, :3]),
                         geom_size=m.geom_size.at[s].set(half),
                         geom_quat=m.geom_quat.at[s].set(quat),
                         geom_rbound=m.geom_rbound.at[s].set(jnp.linalg.norm(half, axis=-1)),
                         geom_aabb=m.geom_aabb.at[s].set(aabb))

    def _render(self, tab: TownTables, pose: jax.Array) -> jax.Array:
        from vanderer_jax.env import render

        cam_pos, cam_yaw = mjcf.camera_pose(pose[0], pose[1], pose[2], self.cfg)
        return render.render_rgb(tab.world, cam_pos, cam_yaw, self.cfg)

    def _info(self, core: EnvCore, pose, xy, hit, onsets) -> dict:
        return {"pose": pose, "substep_xy": xy, "coverage": core.coverage, "in_collision": hit,
                "collision_onsets": onsets, "town": core.town}

    # -- extras -----------------------------------------------------------------------------------

    def in_collision(self, state: State) -> jax.Array:
        """Exact 2D footprint test of the car at the state's current pose (bool)."""
        core: EnvCore = state.pipeline_state
        tab = self._table(core.town)
        return footprint_overlap(self._pose(core.data), self._car_half, tab.boxes, tab.box_valid)

    def render_pose(self, town_index, pose: jax.Array) -> jax.Array:
        """Render the ego view at any car pose [x, y, yaw] in town `town_index` (pure, vmappable;
        for oracle diagnostics and figures -- not an observation of the running env)."""
        tab = self._table(self._town_index(town_index))
        return self._render(tab, jnp.asarray(pose, jnp.float32))

    def pose(self, state: State) -> jax.Array:
        return self._pose(state.pipeline_state.data)


def make_env(town: str | Sequence[str] | None = None, cfg: EnvConfig | None = None,
             horizon: int = 8) -> VandererEnv:
    """`VandererEnv(town, cfg)`; `town` defaults to `cfg.town`."""
    return VandererEnv(town, cfg, horizon=horizon)
