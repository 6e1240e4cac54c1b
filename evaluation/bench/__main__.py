"""``python -m evaluation.bench [--quick] [--out FILE] [--only a,b]``: as ``fusionlab bench``."""

from __future__ import annotations

import argparse
from pathlib import Path

from .run import run_bench

parser = argparse.ArgumentParser(description="Speed benchmark of every component, with ratios "
                                             "against simple references run alongside.")
parser.add_argument("--quick", action="store_true", help="small inputs")
parser.add_argument("--out", type=Path, default=None, help="also write JSON here")
parser.add_argument("--only", default=None, help="comma-separated component names")
a = parser.parse_args()
run_bench(quick=a.quick, out=a.out, components=a.only.split(",") if a.only else None)
