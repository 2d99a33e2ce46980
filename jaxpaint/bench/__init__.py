"""Benchmarks (`jaxpaint bench ...`)."""

from __future__ import annotations


def run_bench(args) -> int:
    if args.kind == "speed":
        from .speed import main

        return main(args)
    if args.kind == "accuracy":
        from .accuracy import main

        return main(args)
    if args.kind == "stability":
        from .stability import main

        return main(args)
    if args.kind == "report":
        from .report import main

        return main(args)
    raise SystemExit(f"unknown benchmark {args.kind!r}")
