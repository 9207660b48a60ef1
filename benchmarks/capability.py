"""Capability-map speed: cold computation per resolution, cache load, IK solves per second.

    .venv/bin/python -m benchmarks.capability [--resolutions 0.2,0.1,0.05] [--directions 50]

(`-m` from the repository root, so that `runtime` is the package, whatever else lies in
benchmarks/.)

Targets (issue 4): the Panda map at 0.05 m / 50 directions in under 3 minutes cold on 2 cores,
under 1 s from the cache. Cold runs use a fresh temporary cache, so nothing is reused.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np

from runtime.robots import capability
from runtime.robots.kinematics import IkSettings, load_robot

TARGET_COLD_S = 180.0
TARGET_CACHED_S = 1.0


def peak_rss_mib() -> float:
    """Largest resident set of this process or any reaped worker, MiB (Linux reports KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def ik_rate(robot: str, count: int = 20000) -> dict:
    """Single-try IK solves per second on one core, on poses the arm can take."""
    arm = load_robot(robot)
    rng = np.random.default_rng(0)
    q = arm.random_q(rng, count)
    poses = arm.fk_batch(q)
    settings = IkSettings(restarts=0)
    start = time.perf_counter()
    result = arm.solve_ik(poses[:, :3, 3], poses[:, :3, :3], settings=settings, rng=rng)
    seconds = time.perf_counter() - start
    return {"solves": count, "seconds": seconds, "per_s": count / seconds,
            "success": float(result.success.mean())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--resolutions", default="0.2,0.1,0.05")
    parser.add_argument("--directions", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args()
    resolutions = sorted((float(v) for v in args.resolutions.split(",")), reverse=True)

    rows = []
    with tempfile.TemporaryDirectory() as cache:
        os.environ["SHOPFLOOR_CACHE"] = cache
        for res in resolutions:
            print(f"cold map {args.robot} at {res:g} m ...", file=sys.stderr)
            start = time.perf_counter()
            cmap = capability.load_or_compute(args.robot, resolution=res,
                                              directions=args.directions, workers=args.workers)
            cold = time.perf_counter() - start
            start = time.perf_counter()
            capability.load_or_compute(args.robot, resolution=res, directions=args.directions)
            cached = time.perf_counter() - start
            rows.append({
                "resolution": res,
                "directions": args.directions,
                "voxels_tried": cmap.meta["candidates"],
                "voxels_reachable": cmap.reachable_voxels(),
                "ik_tries": cmap.meta["ik_tries"],
                "cold_s": cold,
                "cpu_s": cmap.meta["cpu_seconds"],
                "tries_per_cpu_s": cmap.meta["ik_tries"] / max(cmap.meta["cpu_seconds"], 1e-9),
                "cached_s": cached,
                "peak_rss_mib": peak_rss_mib(),
                "regions": cmap.regions(),
            })
    rate = ik_rate(args.robot)
    if args.json:
        print(json.dumps({"maps": rows, "ik": rate, "load_avg": os.getloadavg()}, indent=2))
        return 0
    header = (f"{'res m':>6} {'N':>4} {'voxels':>7} {'reach':>7} {'IK tries':>9} {'cold s':>7} "
              f"{'CPU s':>7} {'tries/CPU s':>11} {'cache s':>8} {'peak MiB':>8}  best/suit/unsuit")
    print(header)
    print("-" * len(header))
    for r in rows:
        g = r["regions"]
        print(f"{r['resolution']:>6g} {r['directions']:>4} {r['voxels_tried']:>7} "
              f"{r['voxels_reachable']:>7} {r['ik_tries']:>9} {r['cold_s']:>7.1f} "
              f"{r['cpu_s']:>7.1f} {r['tries_per_cpu_s']:>11.0f} {r['cached_s']:>8.3f} "
              f"{r['peak_rss_mib']:>8.0f}  "
              f"{g['best']:.2f}/{g['suitable']:.2f}/{g['unsuitable']:.2f}")
    print(f"\nIK, one core, single try from the mid-range seed: {rate['per_s']:.0f} solves/s "
          f"({rate['success']:.0%} of {rate['solves']} reachable poses solved)")
    finest = rows[-1]
    print(f"targets at {finest['resolution']:g} m: cold {finest['cold_s']:.1f} s "
          f"(target < {TARGET_COLD_S:.0f} s), cached {finest['cached_s']:.3f} s "
          f"(target < {TARGET_CACHED_S:.0f} s); load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
