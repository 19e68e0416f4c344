"""Only the memory-bandwidth part of ``nlospipe bench WORKLOAD`` (no simulation, no solves).

Copies 1 GiB float64 arrays with numpy (one core) and with the threaded numba copy, builds the
workload's P as ``bench`` does, and times forward and adjoint with our kernel and with scipy.

    flock /tmp/nlospipe-cpu.lock .venv/bin/python scripts/bench_bandwidth.py paper --json run/bench/bandwidth-paper.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from nlospipe.machine import machine_description
from nlospipe.stages.bench import bandwidth_lines, measure_bandwidth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workload", nargs="?", default="paper", help="small, paper or fine (default: paper)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per measurement; the best counts")
    parser.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")
    parser.add_argument("--json", type=Path, default=None, help="also write the record to this JSON file")
    args = parser.parse_args()
    if args.threads is not None:
        import numba

        numba.set_num_threads(args.threads)
    bw = measure_bandwidth(args.workload, repeats=args.repeats)
    print(f"nlospipe bandwidth {args.workload} on {machine_description()}")
    for line in bandwidth_lines(bw):
        print(line)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"workload": args.workload, "machine": machine_description(),
                                         "bandwidth": bw}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
