"""`vanderer` command line: thin dispatch to the modules that own each subcommand.

Each subcommand lives in its own module, which defines `add_arguments(parser)` and
`run(args) -> int`. Modules are imported only when their subcommand runs, so `vanderer --help`
is instant and one broken subcommand cannot break the others.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
SUBCOMMANDS = {
    "explore": ("vanderer_jax.explore_cli", "explore a town with a policy and the shipped weights"),
    "collect": ("vanderer_jax.data.collect", "collect expert driving data (frames + poses) in the towns"),
    "train": ("vanderer_jax.train.cli", "train the VAE, the diffusion policies or the world model"),
    "evaluate": ("vanderer_jax.evaluate_cli", "evaluate trained nets against held-out expert drives"),
    "show": ("vanderer_jax.env.show", "draw a town's top-down map (and an ego view) to a PNG"),
    "bench-kernels": ("vanderer_jax.bench_kernels", "time the jitted DDPM / matching / CEM kernels on this machine"),
}


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache: a second process reuses compiled guided steps."""
    import jax

    cache = os.environ.get("VANDERER_JAX_CACHE", os.path.expanduser("~/.cache/vanderer_jax/xla"))
    try:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    except Exception as e:  # a read-only home must not stop the run
        print(f"note: compilation cache disabled ({e})", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vanderer",
        description="vanderer-jax: map-free visual exploration with a curiosity-guided diffusion policy.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    name = argv[0]
    if name not in SUBCOMMANDS:
        parser.error(f"unknown command {name!r}; choose one of {', '.join(SUBCOMMANDS)}")
    module_name, help_ = SUBCOMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name == module_name:
            print(f"vanderer {name}: not available in this version", file=sys.stderr)
            return 2
        raise
    sub = argparse.ArgumentParser(prog=f"vanderer {name}", description=help_)
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    enable_compilation_cache()
    try:
        return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"vanderer {name}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
