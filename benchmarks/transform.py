"""Benchmark of the BNBW transform: knots, matrices, analysis and synthesis timed separately.

Run: python benchmarks/transform.py [--sizes 1000,10000,100000,1000000] [--repeat 5] [--sections 1]
Prints a Markdown table (the best of the repeats, in seconds) for order 4 and 3 levels, with
numpy's sort of the same values (unsorted) timed alongside and the ratio of the total to it:
issue 16's target is ``hartley_judd`` + ``analyze`` + ``synthesize`` of 10^6 values <= 20x the sort.
With ``--sections S`` each size is split into S sequences of nearly equal length, transformed
together by one ``bnbw.Bases`` (as the mesh scheme does with its sections).
"""
import argparse
import platform
import time

import numpy as np

from meshmark import bnbw


def best_time(function, repeat):
    times = []
    result = None
    for _ in range(repeat):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return min(times), result


def build(knots, order, levels):
    """A basis with every operator built (Bases builds Q and the Cholesky factors on first use)."""
    basis = bnbw.Bases(knots, order, levels)
    for step in basis._levels:
        step.q_entries, step.p_cholesky, step.q_cholesky
    return basis


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000,100000,1000000")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--order", type=int, default=4)
    parser.add_argument("--levels", type=int, default=3)
    parser.add_argument("--sections", type=int, default=1)
    args = parser.parse_args()
    print(f"order {args.order}, {args.levels} levels, {args.sections} sequence(s), best of {args.repeat}; "
          f"{platform.processor() or platform.machine()}, numpy {np.__version__}\n")
    print("| values | knots (s) | matrices (s) | analysis (s) | synthesis (s) | total (s) | sort (s) | total / sort "
          "| max rel. error |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(0)
    for n in (int(s) for s in args.sizes.split(",")):
        raw = rng.lognormal(size=n)
        parts = [np.sort(part) for part in np.array_split(raw, args.sections)]
        t_sort, _ = best_time(lambda: np.sort(raw), max(args.repeat, 5))
        values = np.concatenate(parts)
        t_knots, knots = best_time(lambda: [bnbw.hartley_judd(part, args.order) for part in parts], args.repeat)
        t_build, basis = best_time(lambda: build(knots, args.order, args.levels), args.repeat)
        t_analysis, coeffs = best_time(lambda: basis.analyze(values), args.repeat)
        t_synthesis, back = best_time(lambda: basis.synthesize(coeffs), args.repeat)
        error = np.abs(back - values).max() / np.abs(values).max()
        total = t_knots + t_build + t_analysis + t_synthesis
        print(f"| {n:,} | {t_knots:.4f} | {t_build:.4f} | {t_analysis:.4f} | {t_synthesis:.4f} "
              f"| {total:.4f} | {t_sort:.4f} | {total / t_sort:.0f} x | {error:.1e} |")


if __name__ == "__main__":
    main()
