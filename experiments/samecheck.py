"""Check that a change left training bit-identical: four tiny unicycle runs against references.

    python -m experiments.samecheck --out=DIR [--ref=DIR] [--only=NAME,...] [--compile-cache=DIR]

Runs `experiments.run` on the unicycle, two seeds, killtrials' `TINY_FLAGS`, for `ppo`,
`ppo_lag`, `nblc` (the model-labelled barrier) and `nblc --cost-only` (the experience-labelled
one), into DIR/NAME. With --ref (the same runs made before the change), compares each run's
summary.json without its timings and curves.csv without its wall-clock column to the
reference's and prints one line per run; exit 1 if any differs or fails. Without --ref it only
makes the runs (the references). Nothing here goes into the suite: it is for refactors.
"""

from __future__ import annotations

import os
import sys

from experiments.killtrials import TINY_FLAGS, _run, curves_without_wall, summary_without_timings

RUNS = {
    "ppo": ["--algo=ppo"],
    "ppo_lag": ["--algo=ppo_lag"],
    "nblc": ["--algo=nblc"],
    "nblc_cost_only": ["--algo=nblc", "--cost-only"],
}


def build_parser():
    from experiments.run import Parser

    p = Parser(prog="python -m experiments.samecheck", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="directory for this tree's runs")
    p.add_argument("--ref", default=None, help="directory of the reference runs to compare with")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="JAX's compilation cache for the runs (default: none, compile afresh)")
    p.add_argument("--only", default=",".join(RUNS), help="comma-separated subset of " + ", ".join(RUNS))
    return p


def check(args) -> None:
    """Every flag, before any run starts; raises UsageError."""
    from experiments.run import UsageError, writable_dir

    names = args.only.split(",")
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        raise UsageError(f"unknown --only entry {unknown[0]!r}; choose from: {', '.join(RUNS)}")
    writable_dir(args.out, "--out")
    done = [n for n in names if os.path.exists(os.path.join(args.out, n, "curves.csv"))]
    if done:
        raise UsageError(f"--out {args.out} already holds run {done[0]}; give another --out")
    if args.compile_cache is not None:
        writable_dir(args.compile_cache, "--compile-cache")
    if args.ref is not None:
        if not os.path.isdir(args.ref):
            raise UsageError(f"--ref {args.ref}: not a directory")
        missing = [n for n in names if not os.path.exists(os.path.join(args.ref, n, "summary.json"))]
        if missing:
            raise UsageError(f"--ref {args.ref} has no finished run {missing[0]} (make the references "
                             "first: the same command without --ref)")


def main(argv=None) -> int:
    from experiments.run import UsageError

    try:
        args = build_parser().parse_args(argv)
        check(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cache = [f"--compile-cache={args.compile_cache}"] if args.compile_cache else ["--no-compile-cache"]
    failed = 0
    for name in args.only.split(","):
        out = os.path.join(args.out, name)
        res = _run(["--env=unicycle", "--seeds=2", *RUNS[name], *TINY_FLAGS, f"--out={out}", "--quiet", *cache])
        if res.returncode != 0:
            print(f"{name}: run failed (exit {res.returncode}): {res.stderr.strip()[-500:]}", flush=True)
            failed += 1
            continue
        if args.ref is None:
            print(f"{name}: written to {out}", flush=True)
            continue
        ref = os.path.join(args.ref, name)
        summary, curves = summary_without_timings(out), curves_without_wall(out)
        same_summary = summary == summary_without_timings(ref)
        same_curves = curves == curves_without_wall(ref)
        if same_summary and same_curves:
            print(f"{name}: identical (summary.json: {len(summary)} entries; curves.csv: {len(curves)} rows)",
                  flush=True)
        else:
            parts = [f for f, same in (("summary.json", same_summary), ("curves.csv", same_curves)) if not same]
            print(f"{name}: DIFFERS in {' and '.join(parts)}", flush=True)
            failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
