"""Expert driving data: `planner` (routes on the road graph), `expert` (the batched JAX driver),
`dataset` (sharded .npz + manifest, window samplers, latents), `collect` (`vanderer collect`).

Submodules are imported explicitly (`from vanderer_jax.data import dataset`), so importing the
package stays cheap."""

__all__ = ["collect", "dataset", "expert", "planner"]
