"""`make bench`: every benchmark in one run; each writes bench/results/<name>.json, then
docs/figures.md is written from them (bench.report)."""

from __future__ import annotations

import importlib
import json
import sys
import time
from pathlib import Path

BENCHES = [
    "bench_stereo",
    "bench_fusion",
    "bench_pipeline",
    "bench_kiss",
    "bench_memory",
    "bench_calibration",
    "bench_texture",
    "bench_texture_speed",
    "bench_dots",
    "bench_texture_real",
    "bench_mono",
    "bench_mono_speed",
    "bench_loop",
    "bench_fringe",
]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks named in argv (default: all) and write bench/results/summary.json."""
    names = (argv if argv else sys.argv[1:]) or BENCHES
    out = Path(__file__).resolve().parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    failed = []
    for name in names:
        t0 = time.perf_counter()
        print(f"== {name}", flush=True)
        try:
            mod = importlib.import_module(f"bench.{name}")
            mod.main(out)
            summary[name] = {"status": "ok", "seconds": round(time.perf_counter() - t0, 1)}
        except Exception as e:  # report and go on with the next benchmark
            failed.append(name)
            summary[name] = {
                "status": f"failed: {e}",
                "seconds": round(time.perf_counter() - t0, 1),
            }
            print(f"!! {name} failed: {e}", flush=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    from bench import report

    report.main()  # docs/figures.md from the JSON just written
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
