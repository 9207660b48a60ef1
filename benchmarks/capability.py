"""Capability-map speed and agreement: closed-form against numerical IK, in one run.

    .venv/bin/python -m benchmarks.capability [--resolution 0.05] [--directions 50]
        [--workers 2] [--picture docs/img/capability-agreement.png] [--json]

(`-m` from the repository root, so that `runtime` is the package, whatever else lies in
benchmarks/.)

Each cold map is computed in its own subprocess with a fresh temporary cache, so nothing is
reused and the peak memory (largest resident set of that process or any of its workers) is
its own. Then the closed-form map is loaded from the cache, and the two maps are compared
voxel by voxel: the share of voxels whose D agree within +-4, the share with the same region
label (best / suitable / unsuitable / out of reach), and the disagreements by kind.

Targets (issue 28): the default Panda map cold in under 10 s on 2 cores with closed-form IK;
D within +-4 on at least 98 % of voxels and labels on at least 97 %.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.robots import capability

TARGET_COLD_S = 10.0
TARGET_D_SHARE, TARGET_LABEL_SHARE = 0.98, 0.97
D_TOLERANCE = 4.0
LABELS = ("out of reach", "unsuitable", "suitable", "best")


def peak_rss_mib() -> float:
    """Largest resident set of this process or any reaped descendant, MiB (Linux: KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def labels(index: np.ndarray) -> np.ndarray:
    """Region per voxel as 0..3 (out of reach, unsuitable, suitable, best)."""
    return np.digitize(index, [0.0, capability.SUITABLE, capability.BEST], right=True)


def cold_child(args: argparse.Namespace) -> int:
    """In the subprocess: compute one map cold, save it, print its figures as JSON."""
    params = capability.MapParams(resolution=args.resolution, directions=args.directions,
                                  solver=args.child, rolls=args.rolls)
    start = time.perf_counter()
    cmap = capability.compute(args.robot, params, progress=False, workers=args.workers)
    seconds = time.perf_counter() - start
    cmap.save(Path(args.save))
    print(json.dumps({"cold_s": seconds, "cpu_s": cmap.meta["cpu_seconds"],
                      "peak_mib": peak_rss_mib(), "ik_tries": cmap.meta["ik_tries"],
                      "fk_checked": cmap.meta["fk_checked"],
                      "fk_worst": cmap.meta["fk_worst_error"]}))
    return 0


def run_cold(args: argparse.Namespace, solver: str, save: Path, rolls: int = 4) -> dict:
    print(f"cold {solver} map of {args.robot} at {args.resolution:g} m x {args.directions}, "
          f"{rolls} rolls ...", file=sys.stderr)
    cmd = [sys.executable, "-m", "benchmarks.capability", "--child", solver, "--save", str(save),
           "--robot", args.robot, "--resolution", str(args.resolution),
           "--directions", str(args.directions), "--workers", str(args.workers),
           "--rolls", str(rolls)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=3600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def agreement(fast: capability.CapabilityMap, slow: capability.CapabilityMap) -> dict:
    """Voxel-by-voxel comparison over the whole grid and over the voxels either map reaches
    (the stricter figure: the grid's corners are 0 in both by construction)."""
    diff = fast.index.astype(float) - slow.index.astype(float)
    la, ln = labels(fast.index), labels(slow.index)
    within = np.abs(diff) <= D_TOLERANCE
    same = la == ln
    kinds: dict[str, int] = {}
    for a, n in zip(la[~same], ln[~same]):
        key = f"{LABELS[n]} -> {LABELS[a]}"
        kinds[key] = kinds.get(key, 0) + 1
    candidates = int(np.count_nonzero((fast.index > 0) | (slow.index > 0)))
    return {
        "voxels": int(diff.size),
        "voxels_reachable_either": candidates,
        "d_within": float(within.mean()),
        "d_within_reachable": float(within[(fast.index > 0) | (slow.index > 0)].mean()),
        "labels_same": float(same.mean()),
        "labels_same_reachable": float(same[(fast.index > 0) | (slow.index > 0)].mean()),
        "analytic_higher": int(np.count_nonzero(diff > D_TOLERANCE)),
        "analytic_lower": int(np.count_nonzero(diff < -D_TOLERANCE)),
        "mean_diff": float(diff[(fast.index > 0) | (slow.index > 0)].mean()),
        "label_changes": dict(sorted(kinds.items(), key=lambda kv: -kv[1])),
    }


def explain(fast: capability.CapabilityMap, slow: capability.CapabilityMap, robot: str,
            sample: int) -> dict:
    """Why the maps disagree, direction by direction, on a seeded sample of the voxels whose D
    differ by more than 4 or whose labels differ.

    Both solvers are run again on the sampled voxels (the numerical one without its map-wide
    continuation seeds, so it reaches slightly different directions than in its map). Every
    direction reached by one solver only is classified: a closed-form solution that also
    passes the numerical solver's own acceptance test (limits, tolerances, self-collision
    proxy) is one the numerical solver missed; a numerical solution that is not exact (error
    above 1e-6 but within 1 mm / 0.01 rad) is a pose the arm does not quite reach; an exact one
    that the closed form finds when q7 is set to the numerical solution's q7 fell between the
    q7 samples.
    """
    differ = (np.abs(fast.index - slow.index) > D_TOLERANCE) | (labels(fast.index)
                                                                != labels(slow.index))
    cells = np.argwhere(differ)
    rng = np.random.default_rng(28)
    cells = cells[rng.permutation(len(cells))[:sample]]
    centres = fast.origin + fast.resolution * cells
    n = fast.directions
    params = dict(resolution=fast.resolution, directions=n)
    analytic = capability.reach_directions(robot, capability.MapParams(**params,
                                                                       solver="analytic"), centres)
    numerical = capability.reach_directions(robot, capability.MapParams(**params,
                                                                        solver="numerical"),
                                            centres)
    arm = capability.load_robot(robot)
    ik = capability.panda_ik_for(arm)
    frames = capability.approach_frames(capability.fibonacci_sphere(n), 4)
    direction = np.tile(np.arange(n), len(centres))
    pos = np.repeat(centres, n, axis=0)
    tol = capability.IkSettings()

    only_a = np.flatnonzero(analytic.reached & ~numerical.reached)
    rot = frames[analytic.roll[only_a], direction[only_a]]
    pe, re = arm.pinocchio_errors(analytic.q[only_a], pos[only_a], rot)
    accepted = (pe < tol.pos_tol) & (re < tol.rot_tol) & arm.collision_free(analytic.q[only_a])

    only_n = np.flatnonzero(numerical.reached & ~analytic.reached)
    rot = frames[numerical.roll[only_n], direction[only_n]]
    pe, re = arm.pinocchio_errors(numerical.q[only_n], pos[only_n], rot)
    inexact = (pe >= capability.FK_TOL) | (re >= capability.FK_TOL)
    exact = only_n[~inexact]
    between = 0
    for row, r in zip(exact, rot[~inexact]):
        sol = ik.solve(pos[row][None], r[None], numerical.q[row, 6])
        if sol.rows.size and arm.capsules_apart(sol.origins, np.repeat(pos[row][None],
                                                                       len(sol.rows), 0)).any():
            between += 1
    return {
        "voxels_sampled": int(len(cells)),
        "voxels_differing": int(differ.sum()),
        "analytic_only": int(len(only_a)),
        "analytic_only_numerically_valid": int(accepted.sum()),
        "numerical_only": int(len(only_n)),
        "numerical_only_inexact": int(inexact.sum()),
        "numerical_only_between_q7_samples": between,
        "numerical_only_unexplained": int((~inexact).sum()) - between,
    }


def picture(fast: capability.CapabilityMap, slow: capability.CapabilityMap, path: Path) -> None:
    """Where the maps disagree: per column of voxels (top view) and per x-z slice (side)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    diff = fast.index.astype(float) - slow.index.astype(float)
    off = np.abs(diff) > D_TOLERANCE
    relabel = labels(fast.index) != labels(slow.index)
    res = fast.resolution
    coords = [fast.origin[i] + res * np.arange(n) for i, n in enumerate(fast.index.shape)]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    reach = (fast.index > 0) | (slow.index > 0)
    ext_xy = (coords[0][0], coords[0][-1], coords[1][0], coords[1][-1])
    ext_xz = (coords[0][0], coords[0][-1], coords[2][0], coords[2][-1])
    shown = [
        (axes[0], off.sum(axis=2).T, ext_xy, "x", "y", "voxels with |D difference| > 4, along z"),
        (axes[1], relabel.sum(axis=1).T, ext_xz, "x", "z", "voxels with another label, along y"),
    ]
    for ax, data, extent, h, v, title in shown:
        image = ax.imshow(np.where(data > 0, data, np.nan), origin="lower", extent=extent,
                          cmap="magma_r", interpolation="nearest")
        ax.contour(reach.any(axis=2 if v == "y" else 1).T, levels=[0.5], colors="grey",
                   extent=extent, linewidths=0.8)
        fig.colorbar(image, ax=ax, shrink=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(f"{h} (m, base frame)")
        ax.set_ylabel(f"{v} (m)")
        ax.set_aspect("equal")
    d_ok = reach & ~off
    axes[2].hist([diff[reach & off], diff[d_ok]], bins=np.arange(-41, 42, 2), stacked=True,
                 color=["tab:red", "tab:grey"], label=["|diff| > 4", "within 4"])
    axes[2].set_yscale("log")
    axes[2].set_xlabel("D analytic - D numerical")
    axes[2].set_ylabel("voxels (reachable by either)")
    axes[2].legend(fontsize=8)
    axes[2].set_title("difference per voxel", fontsize=9)
    fig.suptitle(f"{fast.robot}: closed-form vs numerical IK map, {res:g} m x {fast.directions}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--resolution", type=float, default=0.05)
    parser.add_argument("--directions", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--picture", type=Path, help="write where the two maps disagree (PNG)")
    parser.add_argument("--explain", type=int, default=300, metavar="VOXELS",
                        help="classify the disagreeing directions on this many sampled voxels")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--reference-rolls", type=int, default=0, metavar="R",
                        help="also compare with a thorough numerical map trying R rolls per "
                             "direction instead of 4 (R = 16 takes about 4 times as long)")
    parser.add_argument("--rolls", type=int, default=4, help=argparse.SUPPRESS)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--save", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return cold_child(args)

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SHOPFLOOR_CACHE"] = tmp
        runs = {}
        for solver in ("analytic", "numerical"):
            runs[solver] = run_cold(args, solver, Path(tmp) / f"{solver}.npz")
        fast = capability.CapabilityMap.load(Path(tmp) / "analytic.npz")
        slow = capability.CapabilityMap.load(Path(tmp) / "numerical.npz")
        reference = None
        if args.reference_rolls:
            ref_path = Path(tmp) / "reference.npz"
            runs[f"numerical, {args.reference_rolls} rolls"] = run_cold(
                args, "numerical", ref_path, args.reference_rolls)
            reference = agreement(fast, capability.CapabilityMap.load(ref_path))
        fast.save(capability.cache_path(capability.load_robot(args.robot),
                                        capability.MapParams(args.resolution, args.directions)))
        start = time.perf_counter()
        capability.load_or_compute(args.robot, resolution=args.resolution,
                                   directions=args.directions, progress=False)
        cached = time.perf_counter() - start
    figures = agreement(fast, slow)
    why = explain(fast, slow, args.robot, args.explain) if args.explain else {}
    if args.picture:
        picture(fast, slow, args.picture)
    load = os.getloadavg()
    if args.json:
        print(json.dumps({"runs": runs, "cached_s": cached, "agreement": figures,
                          "explained": why, "reference": reference, "load_avg": load}, indent=2))
        return 0
    header = f"{'solver':<22} {'cold s':>7} {'CPU s':>7} {'IK tries':>10} {'FK checks':>10} " \
             f"{'peak MiB':>8}"
    print(f"Panda map at {args.resolution:g} m x {args.directions} directions, "
          f"{args.workers} workers, {os.cpu_count()} cores, load average {load[0]:.1f}")
    print(header)
    print("-" * len(header))
    for solver, r in runs.items():
        print(f"{solver:<22} {r['cold_s']:>7.1f} {r['cpu_s']:>7.1f} {r['ik_tries']:>10} "
              f"{r['fk_checked']:>10} {r['peak_mib']:>8.0f}")
    print(f"{'cached (analytic)':<22} {cached:>7.3f}")
    ratio = runs["numerical"]["cold_s"] / runs["analytic"]["cold_s"]
    print(f"\nnumerical / analytic cold: {ratio:.1f}x; analytic worst FK error "
          f"{runs['analytic']['fk_worst']:.1e} (Pinocchio, every counted solution)")
    f = figures
    print(f"agreement over {f['voxels']} voxels ({f['voxels_reachable_either']} reachable by "
          f"either): D within +-{D_TOLERANCE:g} {100 * f['d_within']:.2f} % "
          f"(target {100 * TARGET_D_SHARE:.0f} %), labels {100 * f['labels_same']:.2f} % "
          f"(target {100 * TARGET_LABEL_SHARE:.0f} %)")
    print(f"  over reachable voxels only: D {100 * f['d_within_reachable']:.2f} %, labels "
          f"{100 * f['labels_same_reachable']:.2f} %; mean D difference {f['mean_diff']:+.2f}")
    print(f"  analytic higher by more than 4: {f['analytic_higher']} voxels, lower: "
          f"{f['analytic_lower']}")
    for kind, count in f["label_changes"].items():
        print(f"  label numerical -> analytic {kind}: {count}")
    if reference:
        print(f"against the numerical map with {args.reference_rolls} rolls: D within "
              f"+-{D_TOLERANCE:g} {100 * reference['d_within']:.2f} % (reachable "
              f"{100 * reference['d_within_reachable']:.2f} %), labels "
              f"{100 * reference['labels_same']:.2f} % (reachable "
              f"{100 * reference['labels_same_reachable']:.2f} %), mean D difference "
              f"{reference['mean_diff']:+.2f}")
    if why:
        print(f"directions reached by one solver only, on {why['voxels_sampled']} of the "
              f"{why['voxels_differing']} differing voxels (both solvers rerun there):")
        print(f"  closed form only: {why['analytic_only']}, of which "
              f"{why['analytic_only_numerically_valid']} pass the numerical solver's own "
              "acceptance test (it missed them)")
        print(f"  numerical only: {why['numerical_only']}: {why['numerical_only_inexact']} "
              f"inexact (within its 1 mm / 0.01 rad, not 1e-6), "
              f"{why['numerical_only_between_q7_samples']} between the q7 samples, "
              f"{why['numerical_only_unexplained']} unexplained")
    cold = runs["analytic"]["cold_s"]
    print(f"target: analytic cold {cold:.1f} s (< {TARGET_COLD_S:.0f} s): "
          f"{'met' if cold < TARGET_COLD_S else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
