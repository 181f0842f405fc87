"""The known-map optimum's quality and solve time on the shipped maps (``permqn.planners.tour``).

    python bench/tour_quality.py [--effort 20] [--seed 0]

Prints, per shipped map up to the solver's cell cap, the tour's steps_ratio (steps / (n_free - 1))
from the first free cell in row-major order, beside an LKH-3 tour of the same open-path problem
(measured once with LKH-3, a solver we do not ship: its licence is non-commercial) and the simple
lower bound, and the solve's CPU time (numba's compilation excluded: a warm-up solve runs first).
"""

from __future__ import annotations

import argparse
import time

from common import format_info, machine_info  # (puts the repository root on sys.path)

import numpy as np

from permqn.common.maps import load_map, shipped_map
from permqn.planners.tour import DEFAULT_EFFORT, solve_tour

#: steps_ratio of LKH-3's open-path tour from the first free cell (reference figures, not recomputed).
LKH3 = {"empty-32-32": 1.004, "random-32-32-10": 1.038, "random-32-32-20": 1.089, "empty-64-64": 1.000,
        "random-64-64-20": 1.095, "lak307d": 1.009}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--effort", type=int, default=DEFAULT_EFFORT)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    solve_tour(np.zeros((4, 4), dtype=bool), (0, 0))  # compile (or load the cached kernels)
    print(f"{format_info(machine_info())}; effort {args.effort}, seed {args.seed}")
    print("| map | n_free | steps_ratio | LKH-3 | within 3 % | lower bound | CPU s |")
    print("| --- | ---: | ---: | ---: | --- | ---: | ---: |")
    for name, lkh in LKH3.items():
        grid = load_map(shipped_map(name))
        base = tuple(int(v) for v in np.argwhere(~grid)[0])
        t0 = time.process_time()
        tour = solve_tour(grid, base, effort=args.effort, seed=args.seed)
        cpu = time.process_time() - t0
        bound = tour.lower_bound / max(tour.n_free - 1, 1)
        ok = "yes" if tour.steps_ratio <= 1.03 * lkh else "no"
        print(f"| {name} | {tour.n_free} | {tour.steps_ratio:.3f} | {lkh:.3f} | {ok} | {bound:.3f} | {cpu:.1f} |")


if __name__ == "__main__":
    main()
