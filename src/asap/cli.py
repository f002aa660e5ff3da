"""The ``asap`` command line: reproduce the studies, identify models, benchmark."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _reproduce(args: argparse.Namespace) -> int:
    if args.study == "cart-pendulum":
        from asap.studies.cart_pendulum import markdown_summary, run_cart_pendulum_study

        summary = run_cart_pendulum_study(args.out, progress=not args.no_progress)
        print(markdown_summary(summary))
        print(f"results written to {args.out}")
        return 0
    from asap.studies.glider import run_glider_study

    summary = run_glider_study(
        args.out, quick=args.quick, seeds=args.seeds, orders=tuple(args.orders),
        progress=not args.no_progress, rate_limits=args.rate_limits,
    )
    print(summary["markdown"])
    print(f"results written to {args.out}")
    return 0


def _identify(args: argparse.Namespace) -> int:
    from asap.identification import identify_fish

    report = identify_fish(
        args.data, validate_dir=args.validate, out_dir=args.out, progress=not args.no_progress
    )
    print(json.dumps(report.get("summary", {}), indent=2))
    print(f"results written to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asap", description="Adaptive single-action control: studies and tools."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    rep = sub.add_parser("reproduce", help="run one of the studies and write its results")
    rep.add_argument("study", choices=["cart-pendulum", "glider"])
    rep.add_argument("--out", required=True, help="output folder")
    rep.add_argument("--quick", action="store_true", help="a short version (for CI)")
    rep.add_argument(
        "--seeds", type=int, default=None, help="mixed-sign seeds per zeta (default 10, quick 1)"
    )
    rep.add_argument(
        "--orders", type=int, nargs="+", default=[2], choices=[1, 2], help="SAC orders"
    )
    rep.add_argument(
        "--rate-limits", type=float, nargs="+", default=None, metavar="RATE",
        help="glider: largest input rates (rp1 m/s, m0 kg/s) of slow actuators",
    )
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.set_defaults(func=_reproduce)

    ident = sub.add_parser("identify", help="identify a model from measured runs")
    ident.add_argument("model", choices=["fish"])
    ident.add_argument("--data", required=True, help="folder of runs to fit")
    ident.add_argument("--validate", default=None, help="folder of runs to validate on")
    ident.add_argument("--out", required=True, help="output folder")
    ident.add_argument("--no-progress", action="store_true")
    ident.set_defaults(func=_identify)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"asap: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
