"""One guided step of VANDERER and of every baseline / ablation, as ONE jitted pure function.

`guided_step(params, cfg, frames, memory, key) -> (waypoints, memory, info)` (`step.py`; jitted
by `make_guided_step`) looks the strategy up in the registry (`vanderer_jax/strategies.py`) and
runs its step:

  vanderer.py   VANDERER (Fig. 3: context, N noises, denoise, imagine, score, top-r refit for L
                iterations with a variance gate, sample, execute, reset every P) and the
                strategies that swap one of its parts: no_frm, no_dp, vanderer_nomad, oracle_wm,
                oracle_novelty
  baselines.py  NoMaD* (random), NoMaD, best-of-N: greedy, DP-RND (rnd), oracle_path
  gradient.py   gradient ascent on a soft novelty w.r.t. the noise mean (grad)
  scores.py     how candidates are scored: imagined VCM, RND error, rendered futures, geometry
  blocks.py     the shared pytrees and building blocks, the input checks

The sampler (`cfg.policy.sampler`) is deterministic DDIM by default: the initial noise x_T alone
decides a candidate's plan, so the executed noise, drawn from the refitted distribution, goes
through the same map as the candidates did and CEM moves the executed plan. With the literal
"ddpm" sampler the per-step chain noise decides the mode at K = 10 (x_{K-1} = 0.155 x0_hat +
0.031 x_T + 0.987 z), so CEM over x_T cannot steer it; it is kept for the literal comparison.

The oracles need the environment (static) and its state: `guided_step(..., env=env,
env_state=state)`. They read the evaluation-only pose, so they are upper bounds, never methods.

Memory is a fixed-shape pytree, so one compile serves every call and `vmap` batches environments;
`init_memory(params, cfg)` builds it with the strategy's own fields (`Memory.own`).
A new strategy is a step function in one file and one line in `strategies.py` (README: "Adding a
strategy").
"""

from vanderer_jax.guidance.blocks import (  # noqa: F401
    GuidanceParams, Memory, StepInfo, actions_to_waypoints, candidate_spread, context_frames_raw, context_latents,
    encode_frames, end_poses, geometric_novelty, imagine_final_latents, imagine_latents,
    noise_to_waypoints, nomad_noise_to_waypoints, path_points, push_context, score_novelty, soft_novelty,
    unvisited_cells_crossed, validate_inputs)
from vanderer_jax.guidance.step import (  # noqa: F401
    guided_step, init_memory, make_guided_step, needs_env, step_function)
