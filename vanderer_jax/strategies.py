"""The registry of exploration strategies: one declaration per strategy, read by everything else.

Each `Strategy` says what the strategy is called in tables and in `vanderer list`, which shipped
nets it loads, whether it scores candidates with the visual curiosity module (so that the VCM's
config fields matter to it), which guidance fields only it reads, its command-line aliases and
whether its step reads the simulator (the oracles), what turns its noise into plans, and where
its step function and its memory's initialiser are ("module:function", in `vanderer_jax/guidance/`). `config`, `pretrained`,
`sweep`, `guidance`, the CLI and `experiments/` look strategies up here instead of keeping their
own tables.

A new strategy is one entry in `_DECLARED` and its step function (README: "Adding a strategy").

This module imports nothing from the package, so that `config` can validate names against it.
"""

from __future__ import annotations

from dataclasses import dataclass

# the shipped nets a strategy can load (the VAE always loads)
NETS = ("policy", "world_model", "nomad")
PROPOSALS = ("policy", "nomad", "actions")
_G = "vanderer_jax.guidance."


@dataclass(frozen=True)
class Strategy:
    name: str
    label: str  # tables and figures
    help: str  # one line for `vanderer list`
    nets: tuple[str, ...]  # shipped nets it loads, besides the VAE
    vcm: bool  # scores with the visual curiosity module (guidance.cost, .descriptor, ... matter)
    own_fields: tuple[str, ...] = ()  # GuidanceConfig fields that no other strategy reads
    aliases: tuple[str, ...] = ()  # other names on the command line
    reads_env: bool = False  # its step reads the simulator (an oracle)
    random_nets: tuple[str, ...] = ()  # nets that are random by design, never loaded ("rnd")
    # what turns a noise into a candidate plan: our diffusion policy, NoMaD's, or none (the noise
    # is the normalised action itself)
    proposal: str = "policy"
    # the step function, "module:function" (guidance.guided_step imports it when first used)
    step: str = ""
    # `init_memory(params, cfg) -> Memory`, "module:function": the memory of its first call with
    # the strategy's own fields (default: the shared memory with the latent cache)
    init_memory: str = _G + "blocks:init_memory"

    def __post_init__(self):
        bad = [n for n in self.nets if n not in NETS]
        if bad:
            raise ValueError(f"Strategy {self.name!r}: unknown nets {bad}; shipped nets are {NETS}")
        if self.proposal not in PROPOSALS:
            raise ValueError(f"Strategy {self.name!r}: proposal must be one of {PROPOSALS}, got {self.proposal!r}")
        for f in ("step", "init_memory"):
            if getattr(self, f).count(":") != 1:
                raise ValueError(f"Strategy {self.name!r}: {f} must be 'module:function', got {getattr(self, f)!r}")


_DECLARED = (
    Strategy("vanderer", "VANDERER",
             "VANDERER (ours): CEM over the diffusion policy's initial noise, scored by visual novelty (VCM)",
             ("policy", "world_model"), vcm=True, step=_G + "vanderer:vanderer"),
    Strategy("greedy", "greedy (w/o guidance)",
             "the best of N policy samples by visual novelty; no CEM, no persistence",
             ("policy", "world_model"), vcm=True, aliases=("no_guidance",), step=_G + "baselines:greedy"),
    Strategy("random", "NoMaD*", "NoMaD*: one diffusion-policy sample per call, no guidance",
             ("policy",), vcm=False, aliases=("nomad_star",), step=_G + "baselines:random"),
    Strategy("rnd", "DP-RND", "DP-RND: N policy samples scored by online Random Network Distillation error",
             ("policy", "world_model"), vcm=False, own_fields=("rnd_steps", "rnd_lr"), aliases=("dp_rnd",),
             random_nets=("rnd",), step=_G + "baselines:rnd", init_memory=_G + "baselines:init_rnd_memory"),
    Strategy("no_frm", "w/o FRM",
             "ablation: VANDERER with index-aligned per-patch L2 instead of reciprocal matching",
             ("policy", "world_model"), vcm=True, step=_G + "vanderer:no_frm"),
    Strategy("no_dp", "w/o DP", "ablation: Gaussian action candidates and CEM over actions (no diffusion policy)",
             ("world_model",), vcm=True, proposal="actions", step=_G + "vanderer:no_dp"),
    Strategy("nomad", "NoMaD", "NoMaD baseline: EfficientNet policy, the first of its samples",
             ("nomad",), vcm=False, own_fields=("nomad_samples",), proposal="nomad", step=_G + "baselines:nomad",
             init_memory=_G + "baselines:init_nomad_memory"),
    Strategy("grad", "gradient guidance",
             "gradient ascent on visual novelty w.r.t. the noise mean (differentiable variant)",
             ("policy", "world_model"), vcm=True, own_fields=("grad_steps", "grad_lr", "soft_temperature"),
             step=_G + "gradient:grad"),
    Strategy("vanderer_nomad", "VANDERER on NoMaD's policy (extra)",
             "VANDERER's CEM + VCM over the NoMaD policy's initial noise", ("nomad", "world_model"), vcm=True,
             proposal="nomad", step=_G + "vanderer:vanderer_nomad", init_memory=_G + "vanderer:init_nomad_pair_memory"),
    Strategy("oracle_wm", "oracle world model (diagnostic)",
             "diagnostic: candidates' futures rendered by the simulator instead of predicted",
             ("policy",), vcm=True, reads_env=True, step=_G + "vanderer:oracle_wm"),
    Strategy("oracle_novelty", "oracle novelty (diagnostic)",
             "diagnostic: candidates scored by true geometric novelty",
             ("policy",), vcm=False, own_fields=("visited_capacity",), reads_env=True,
             step=_G + "vanderer:oracle_novelty", init_memory=_G + "vanderer:init_visited_memory"),
    Strategy("oracle_path", "oracle unvisited path cells (diagnostic)",
             "diagnostic upper bound: greedy on the not-yet-visited 4 m cells each path crosses",
             ("policy",), vcm=False, reads_env=True, step=_G + "baselines:oracle_path"),
)

REGISTRY: dict[str, Strategy] = {s.name: s for s in _DECLARED}
NAMES: tuple[str, ...] = tuple(REGISTRY)
ALIASES: dict[str, str] = {a: s.name for s in _DECLARED for a in s.aliases}
# what the simulator-reading steps are called (guidance refuses them without an env)
ORACLES: tuple[str, ...] = tuple(s.name for s in _DECLARED if s.reads_env)


def _check_unique() -> None:
    names = [s.name for s in _DECLARED] + [a for s in _DECLARED for a in s.aliases]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"strategy names and aliases must be unique; used twice: {dup}")


_check_unique()


def get(name: str) -> Strategy:
    """The strategy called `name` (or one of its aliases); a ValueError lists the valid names."""
    s = REGISTRY.get(ALIASES.get(name, name))
    if s is None:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join(NAMES)} "
                         f"(aliases: {', '.join(f'{a}={t}' for a, t in ALIASES.items())})")
    return s


def label(name: str) -> str:
    """The name tables and figures use; an unregistered name stands for itself."""
    s = REGISTRY.get(name)
    return s.label if s else name
