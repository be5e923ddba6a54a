"""``softscope report``: a run directory -> one self-contained HTML report."""

from __future__ import annotations

import argparse
from typing import Any

NAME = "report"
HELP = "write a self-contained HTML report of a run directory (figures embedded; opens offline)"
EXAMPLES = """
softscope report run/                    # writes run/report.html
softscope report run/ --out ~/reports/beam-3.html --json
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="a softscope run directory")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="where to write the report (default RUN_DIR/report.html)")


def run(args: argparse.Namespace, ctx: Any) -> int:
    from softscope.report import write_report

    ctx.info(f"writing the report of {args.run_dir}")
    path = write_report(args.run_dir, args.out)
    ctx.emit({"report": str(path), "bytes": path.stat().st_size},
             f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")
    return 0
