"""``sacplanner bench <name> [--json PATH]``: run one benchmark, print its figures and
optionally write them as JSON. Benchmarks are listed in ``sacplanner.benchmarks.BENCHES``."""

from __future__ import annotations

import importlib
import time
from pathlib import Path


def register(sub) -> None:
    from sacplanner.benchmarks import BENCHES

    parser = sub.add_parser("bench", help="run a benchmark and print its figures")
    benches = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, module_name in BENCHES.items():
        module = importlib.import_module(module_name)
        p = benches.add_parser(name, help=module.DESCRIPTION, description=module.DESCRIPTION)
        p.add_argument("--json", type=Path, default=None, help="write the figures here")
        module.add_arguments(p)
        p.set_defaults(func=lambda args, module=module: run(args, module))


def run(args, module) -> int:
    from sacplanner.benchmarks.common import single_thread, write_json

    single_thread()
    t0 = time.perf_counter()
    figures = module.run(args)
    settings = {k: str(v) for k, v in vars(args).items() if k not in ("func", "json")}
    settings["wall_s"] = f"{time.perf_counter() - t0:.1f}"
    # A benchmark with nested figures says how to print them and writes its own JSON schema.
    shown = getattr(module, "flat_figures", lambda figures: figures)(figures)
    width = max(len(k) for k in shown)
    print(f"bench {args.bench}")
    for key, value in shown.items():
        print(f"  {key:<{width}}  {value}")
    if args.json is not None:
        if hasattr(module, "write_json"):
            module.write_json(args.json, figures)
        else:
            write_json(args.json, args.bench, figures, settings)
        print(f"wrote {args.json}")
    return 0
