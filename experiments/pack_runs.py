"""Pack a runs folder's JSONs (and decisions.npz files) into the archive that ships beside it: FOLDER -> FOLDER.txz.

    python experiments/pack_runs.py experiments/results/runs_cpu_300

The experiment scripts unpack the archive's missing runs into the folder on their own
(`_common.unpack_runs`), so a fresh clone's `--report-only` finds every shipped run.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import pack_runs  # noqa: E402

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="runs folders, e.g. experiments/results/runs_cpu")
    for folder in ap.parse_args().folders:
        out = pack_runs(folder)
        n = len([f for f in os.listdir(folder) if f.endswith(".json")])
        print(f"{out}: {n} runs, {os.path.getsize(out) / 1e6:.2f} MB")
