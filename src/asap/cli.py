"""The ``asap`` command line: reproduce the studies, identify models, sweep, benchmark."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence

from asap.bench import format_report, run_bench
from asap.compilation import DEFAULT_CACHE_DIR, backend_started, configure_cpu
from asap.identification import identify_fish
from asap.studies import fish
from asap.studies.registry import STUDIES, get_study
from asap.studies.settings import ESTIMATORS
from asap.sweep import run_sweep, summary_text
from asap.version import __version__

EXIT_OK, EXIT_FAILED_RUNS, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
"""The exit statuses of ``asap``: done; done, but some runs failed; a usage or input
error (nothing was computed); interrupted (what was finished is kept)."""


def _reproduce(args: argparse.Namespace) -> int:
    study = get_study(args.study)
    given = {
        "quick": args.quick or None,
        "seeds": args.seeds,
        "orders": None if args.orders is None else tuple(args.orders),
        "rate_limits": args.rate_limits,
        "configuration": args.configuration,
        "estimator": args.estimator,
        "cost": args.cost,
    }
    refused = [name for name, value in given.items() if value is not None
               and name not in study.options]
    if refused:
        flags = ", ".join("--" + name.replace("_", "-") for name in refused)
        takes = ", ".join("--" + name.replace("_", "-") for name in study.options) or "none"
        raise ValueError(f"{flags} does not apply to the {study.name} study (it takes: {takes})")
    options = {name: value for name, value in given.items() if value is not None}
    summary = study.run(args.out, progress=not args.no_progress, **options)
    print(summary["markdown"])
    print(f"results written to {args.out}")
    return EXIT_OK


def _identify(args: argparse.Namespace) -> int:
    report = identify_fish(
        args.data, validate_dir=args.validate, out_dir=args.out, progress=not args.no_progress
    )
    print(json.dumps(report.get("summary", {}), indent=2))
    print(f"results written to {args.out}")
    return EXIT_OK


def _sweep(args: argparse.Namespace) -> int:
    cache_dir = None if args.no_cache else (args.cache_dir or DEFAULT_CACHE_DIR)
    try:
        summary = run_sweep(
            args.config, args.out, workers=args.workers, scheduler=args.scheduler,
            progress=not args.no_progress, retry_failed=args.retry_failed, cache_dir=cache_dir,
            command=shlex.join(["asap", "sweep", args.config, "--out", args.out]),
        )
    except KeyboardInterrupt:
        # every batch that came back is saved; the same command resumes from there
        print(f"asap: interrupted; the runs done so far are in {args.out} (the same command "
              "resumes the sweep)", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(summary_text(summary, args.out))
    # the epilog's status 1: a script that runs a sweep learns that runs failed
    return EXIT_FAILED_RUNS if summary["failed"] else EXIT_OK


def _bench(args: argparse.Namespace) -> int:
    if args.threads < 0:
        raise ValueError(f"--threads must be 0 (XLA's default) or positive, got {args.threads}")
    if args.threads and backend_started():
        # only when called in a process that has computed already (tests, notebooks)
        print("asap bench: JAX's CPU backend has started in this process; --threads cannot "
              "apply, the report gives the pool the cycles ran with", file=sys.stderr)
    elif args.threads:
        # a real-time process: before anything starts JAX's CPU backend
        configure_cpu(args.threads)
    command = ["asap", "bench", "--systems", *args.systems, "--orders", *map(str, args.orders),
               "--threads", str(args.threads)]
    for flag, on in (("--quick", args.quick), ("--studies", args.studies)):
        command += [flag] if on else []
    for flag, value in (("--cycles", args.cycles), ("--baseline", args.baseline),
                        ("--duration", args.duration), ("--json", args.json)):
        command += [] if value is None else [flag, str(value)]
    results = run_bench(
        args.json, systems=args.systems, orders=args.orders, quick=args.quick,
        cycles=args.cycles, studies=args.studies, baseline=args.baseline,
        duration=args.duration, progress=not args.no_progress, command=shlex.join(command),
    )
    print(format_report(results))
    if args.json:
        print(f"results written to {args.json}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asap", description="Adaptive single-action control: studies and tools.",
        epilog="Exit status: 0 done, 1 some runs failed, 2 usage or input error, "
        "130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"asap {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    rep = sub.add_parser(
        "reproduce", help="run one of the studies and write its results",
        description="Run a study and write its metrics, summary, figures and runs into OUT. "
        "The studies: " + "; ".join(f"{s.name}: {s.summary}" for s in STUDIES.values())
        + ".",
    )
    rep.add_argument("study", choices=sorted(STUDIES))
    rep.add_argument("--out", required=True, help="output folder")
    rep.add_argument("--quick", action="store_true", help="a short version (for CI)")
    rep.add_argument(
        "--seeds", type=int, default=None, help="mixed-sign seeds per zeta (default 10, quick 1)"
    )
    rep.add_argument(
        "--orders", type=int, nargs="+", default=None, choices=[1, 2],
        help="SAC orders (default: 2, the paper's controller; the cart-pendulum runs both)",
    )
    rep.add_argument(
        "--rate-limits", type=float, nargs="+", default=None, metavar="RATE",
        help="glider: largest input rates (rp1 m/s, m0 kg/s) of slow actuators",
    )
    rep.add_argument(
        "--configuration", default=None, choices=["paper", "actuator-aware"],
        help="glider: SAC's configuration (default: the paper's with instant actuators, "
        "actuator-aware with --rate-limits)",
    )
    rep.add_argument(
        "--estimator", default=None, choices=sorted(ESTIMATORS),
        help="glider, fish: the estimator (default: the paper's RLS; scaled: in the "
        "parameters relative to their initial estimates)",
    )
    rep.add_argument(
        "--cost", default=None, choices=list(fish.COSTS),
        help="fish: SAC's cost (default: the paper's, on the positions; heading: with a "
        "terminal term on the heading as well)",
    )
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.set_defaults(func=_reproduce)

    ident = sub.add_parser(
        "identify", help="identify a model from measured runs",
        description="Fit the robotic fish's averaged model to measured swimming runs "
        "(filtered least squares, then output error), validate it, and run the online RLS "
        "over the runs; writes the fit, its scores and figures into OUT.",
    )
    ident.add_argument("model", choices=["fish"])
    ident.add_argument("--data", required=True, help="folder of runs to fit")
    ident.add_argument("--validate", default=None, help="folder of runs to validate on")
    ident.add_argument("--out", required=True, help="output folder")
    ident.add_argument("--no-progress", action="store_true")
    ident.set_defaults(func=_identify)

    sw = sub.add_parser(
        "sweep", help="a grid of closed-loop runs (TOML file), batched, on a Dask cluster",
        description="Run the grid of CONFIG in batches (one compiled program per batch) on a "
        "local Dask cluster or an existing one. Started again with the same --out, it skips "
        "the runs already done.",
    )
    sw.add_argument("config", help="sweep file (TOML), e.g. examples/sweep.toml")
    sw.add_argument("--out", required=True, help="output folder (also the resume state)")
    sw.add_argument(
        "--workers", type=int, default=None,
        help="worker processes of the local cluster (default: one per core, at most 4); "
        "0 runs in this process without Dask",
    )
    sw.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="use the Dask scheduler at ADDRESS (e.g. tcp://host:8786)")
    sw.add_argument("--retry-failed", action="store_true",
                    help="run again the runs recorded as failed")
    sw.add_argument("--cache-dir", default=None,
                    help="JAX's persistent compilation cache on the workers (default "
                    "~/.cache/asap/xla, as the studies)")
    sw.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.set_defaults(func=_sweep)

    bench = sub.add_parser(
        "bench", help="time controller cycles, compile times, horizon growth (and NMPC)",
        description="Median and p95 of one controller cycle after compilation (glider and "
        "fish, orders 1 and 2, adaptive and not), compile times, the prediction accuracy "
        "they run at, the growth with the horizon, optionally whole studies and the NMPC "
        "baseline; a table, and JSON with --json.",
    )
    bench.add_argument("--json", default=None, metavar="FILE", help="write the results here")
    bench.add_argument("--baseline", choices=["nmpc"], default=None,
                       help="also run the CasADi/IPOPT NMPC and second-order SAC side by side")
    bench.add_argument("--duration", type=float, default=None, metavar="S",
                       help="length of each NMPC scenario in s (default 60)")
    bench.add_argument("--quick", action="store_true",
                       help="for tests/CI: few cycles, short horizons, no studies")
    bench.add_argument("--studies", action="store_true",
                       help="also run the whole studies (minutes) and record their wall time")
    bench.add_argument("--systems", nargs="+", default=["glider", "fish"],
                       choices=["glider", "fish"], help="systems to time")
    bench.add_argument("--orders", type=int, nargs="+", default=[1, 2], choices=[1, 2],
                       help="SAC orders to time")
    bench.add_argument("--cycles", type=int, default=None,
                       help="timed cycles per configuration (default 300, quick 30)")
    bench.add_argument("--threads", type=int, default=1,
                       help="XLA CPU threads of the timing process, with synchronous "
                            "dispatch (default 1, as a real-time loop runs; 0: XLA's and "
                            "JAX's defaults, one thread per core and asynchronous "
                            "dispatch); studies run in fresh processes with the defaults")
    bench.add_argument("--no-progress", action="store_true", help="print only the report")
    bench.set_defaults(func=_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``asap`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit
    status ([`EXIT_OK`][asap.cli.EXIT_OK], [`EXIT_FAILED_RUNS`][asap.cli.EXIT_FAILED_RUNS],
    [`EXIT_INPUT`][asap.cli.EXIT_INPUT], [`EXIT_INTERRUPTED`][asap.cli.EXIT_INTERRUPTED])."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("asap: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ValueError, TypeError, OSError) as exc:
        # a user's input (an argument, a file, a folder), refused with what was expected
        print(f"asap: error: {exc}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
