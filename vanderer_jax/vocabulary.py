"""The names that configs choose from and the kernels implement (VCM costs, patch descriptors,
matching kernels). Imports nothing, so that `config` validates against them without loading JAX
(the CLI refuses bad input before JAX loads) and `matching` does not depend on `config`."""

# the VCM's pair costs (`matching.pair_cost_fn`; README: "The visual curiosity module")
COSTS = ("paper", "match_fraction", "unmatched_far", "aligned_l2")
# What one latent patch is described by when patches are matched (`matching.patch_descriptors`):
# "patch" its own c channels (the paper's per-patch descriptor, on our 4-channel latents),
# "neighbourhood" the c channels of its 3x3 neighbourhood (9c), "position" its channels plus its
# (row, col) position scaled to [0, POSITION_WEIGHT] (c + 2). MASt3R's descriptors come from a
# ViT and carry context and position; our VAE latents carry neither.
DESCRIPTORS = ("patch", "neighbourhood", "position")
# how the VCM's matching runs (same values): "gemm" the nearest-neighbour searches as GEMMs over
# tiles of entries, "direct" the per-pair difference kernel, "auto" GEMM for "unmatched_far" and
# "aligned_l2" and direct for the others (`matching.novelty`; docs/performance.md has the timings)
MATCHING_KERNELS = ("auto", "gemm", "direct")
