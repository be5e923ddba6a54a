"""Wall time of ``softscope demo`` from nothing (no cache): render, calibrate, track,
invert, diagnose, export, report, rerun. Target: under 3 minutes on a 2-core machine.

    python3 benchmarks/demo.py [--effect gravity] [--keep DIR]

Prints the time of each stage, the recovered parameters against the truth, and last
``demo: total_s=<t> synth_s=<t> pipeline_s=<t> named=<effects> target_s=180``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--effect", default="gravity")
    ap.add_argument("--keep", metavar="DIR", help="write the demo here (default: a temp dir)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    from softscope.commands.demo import main as demo

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.keep) if a.keep else Path(tmp) / "demo"
        t0 = time.time()
        doc = demo(out, effect=a.effect, workers=a.workers)
        total = time.time() - t0
    st = doc["provenance"]["stages"]
    print(f"{'stage':<10} {'wall_s':>8}")
    print(f"{'synth':<10} {doc['demo']['synth_s']:8.1f}")
    for k, v in st.items():
        if "wall_s" in v:
            print(f"{k:<10} {v['wall_s']:8.1f}")
    print(doc["summary"])
    found = [f["effect"] for f in (doc.get("diagnosis") or {}).get("found", [])]
    print(f"demo: total_s={total:.1f} synth_s={doc['demo']['synth_s']:.1f} "
          f"pipeline_s={total - doc['demo']['synth_s']:.1f} named={'+'.join(found) or 'none'} "
          f"target_s=180")


if __name__ == "__main__":
    main()
