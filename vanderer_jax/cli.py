"""`vanderer` command line: thin dispatch to the modules that own each subcommand.

Each subcommand lives in its own module, which defines `add_arguments(parser)` and
`run(args) -> int`. Modules are imported only when their subcommand runs, so `vanderer --help`
is instant and one broken subcommand cannot break the others. A module that sets
`LAZY_JAX = True` imports JAX itself, after checking its arguments (and enables the compilation
cache then, with `enable_compilation_cache`); for the others `main` enables it before `run`.

Every subcommand's `--help` shows the defaults. Ctrl-C anywhere ends `vanderer` with exit code 130
and one line on stderr (`vanderer explore` first writes what it has done so far).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.abc
import importlib.machinery
import io
import os
import sys

# name -> (module, one-line help)
SUBCOMMANDS = {
    "explore": ("vanderer_jax.explore_cli", "explore a town with a policy and the shipped weights"),
    "collect": ("vanderer_jax.data.collect", "collect expert driving data (frames + poses) in the towns"),
    "train": ("vanderer_jax.train.cli", "train the VAE, the diffusion policies or the world model"),
    "show": ("vanderer_jax.env.show", "draw a town's top-down map (and an ego view) to a PNG"),
    "bench-kernels": ("vanderer_jax.bench_kernels", "time the jitted DDPM / matching / CEM kernels on this machine"),
    "list": ("vanderer_jax.list_cli", "list the towns, methods and presets (and which presets ship weights)"),
}

# What mujoco.mjx prints (with print, to stdout) when it is imported without NVIDIA warp, which
# the CPU and MJX-on-JAX paths never use.
_WARP_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as dist_version

        return dist_version("vanderer-jax")
    except PackageNotFoundError:
        import vanderer_jax

        return getattr(vanderer_jax, "__version__", "unknown")


class _QuietLoader(importlib.abc.Loader):
    """Runs a module's import with stdout captured, passing on every line but the warp notices."""

    def __init__(self, loader):
        self.loader = loader

    def __getattr__(self, name):  # get_code, get_resource_reader, ...: the wrapped loader's
        return getattr(self.loader, name)

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self.loader.exec_module(module)
        finally:
            kept = [ln for ln in buf.getvalue().splitlines(keepends=True) if not ln.startswith(_WARP_NOISE)]
            sys.stdout.write("".join(kept))


class _QuietWarpImport(importlib.abc.MetaPathFinder):
    """Finds `mujoco.mjx.warp` as usual, but imports it through `_QuietLoader`."""

    NAME = "mujoco.mjx.warp"

    def find_spec(self, name, path, target=None):
        if name != self.NAME:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def silence_warp_notice() -> None:
    """Drop mujoco.mjx's "Failed to import warp" lines (an import hook; mujoco is untouched)."""
    if not any(isinstance(f, _QuietWarpImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietWarpImport())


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


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's defaults formatter, without "(default: None)" / "(default: False)" noise and
    without repeating a default that the help text already states."""

    def _get_help_string(self, action):
        help_ = action.help or ""
        if any(action.default is x for x in (None, False, argparse.SUPPRESS)) or "default" in help_.lower():
            return help_
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vanderer",
        description="vanderer-jax: map-free visual exploration with a curiosity-guided diffusion policy.",
    )
    parser.add_argument("--version", action="version", version=f"vanderer-jax {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = argv[0] if argv and not argv[0].startswith("-") else None
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print(f"vanderer{' ' + name if name else ''}: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str]) -> int:
    silence_warp_notice()
    parser = build_parser()
    if not argv:
        parser.print_help()
        return 0
    if argv[0].startswith("-"):  # --help, --version (they exit), or an unknown option
        try:
            parser.parse_args(argv)
        except SystemExit as e:
            return int(e.code or 0)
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
    sub = argparse.ArgumentParser(prog=f"vanderer {name}", description=help_, formatter_class=HelpFormatter)
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    if not getattr(module, "LAZY_JAX", False):
        enable_compilation_cache()
    try:
        return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"vanderer {name}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
