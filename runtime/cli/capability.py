"""`shopfloor capability ROBOT_OR_CELL`: compute or load capability maps and query them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from runtime.cli._common import positive_float, positive_int
from runtime.errors import ShopfloorError

HELP = """\
Compute (or load from the cache) the capability map of a robot: for every voxel of its
workspace, the share D of approach directions with a valid, collision-free IK solution
(Zacharias et al.; D = 100 R / N). Regions follow the paper: best D > 60, suitable 20 < D <= 60,
unsuitable 0 < D <= 20; D = 0 is out of reach.

IK is closed-form for the Panda (and any URDF with its structure): a cold default map takes
seconds. Other arms use damped-least-squares IK, about ten times slower (--solver).

ROBOT_OR_CELL is "panda", a URDF file (optionally FILE#FRAME to name the tool frame), or a
cell directory (with cell.yaml). For a cell, every
robot whose reachability is "computed" is mapped and D is shown at each of the cell's places
(locations and path waypoints). A cell's robot is mapped among the cell's obstacles
(`obstacles:` in cell.yaml) and the other robots, parked at their bases; the report names how
many voxels they cost, and --plot draws them. Maps are cached under $SHOPFLOOR_CACHE
(default ~/.cache/shopfloor/capability) and recomputed when the URDF or a parameter changes.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "capability",
        help="capability map (reachability index D) of a robot or of a cell's robots",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("target", metavar="ROBOT_OR_CELL", help='"panda", a URDF path[#FRAME] or a cell dir')
    p.add_argument("--resolution", type=positive_float, default=0.05, help="voxel edge, m (default 0.05)")
    p.add_argument("--directions", type=int, default=50,
                   help="approach directions per voxel, N (default 50)")
    p.add_argument("--at", type=_point, metavar="X,Y,Z",
                   help="print D at this point, metres (robot: base frame; cell: cell frame)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    p.add_argument("--plot", type=Path, metavar="FILE.png",
                   help="draw slices through the base, coloured by region (cell places marked)")
    p.add_argument("--solver", choices=("auto", "analytic", "numerical"), default="auto",
                   help="IK: closed form where the arm allows it (auto, the default), or force "
                        "one; analytic fails on arms without the Panda's structure")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="processes for a cold computation (default: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    p.set_defaults(handler=run)


def _point(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}")
    return values  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    """Summarize one robot's map, or every computed robot of a cell."""
    from runtime.robots import capability

    opts = dict(resolution=args.resolution, directions=args.directions, solver=args.solver)
    target = Path(args.target)
    if target.is_dir():
        return _run_cell(args, target, opts)
    cmap = capability.load_or_compute(
        args.target, progress=not args.quiet, workers=args.workers, **opts
    )
    report = _summary(cmap)
    report["at"] = None
    if args.at is not None:
        d = float(cmap.index_at(np.array([args.at]))[0])
        report["at"] = {"point": list(args.at), "D": d, "region": capability.region_of(d)}
    if args.plot:
        _plot([(cmap.robot, cmap, {}, None, ())], args.plot)
        report["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print_summary(report)
        if report["at"] is not None:
            at = report["at"]
            print(f"  D at {_fmt(at['point'])} (base frame): {at['D']:.1f} ({at['region']})")
    return 0


def _run_cell(args: argparse.Namespace, directory: Path, opts: dict) -> int:
    """Map each robot of a cell whose reachability is computed; show D at the cell's places."""
    from runtime.cell.loader import load_cell
    from runtime.robots import capability
    from runtime.robots.obstacles import solids_for

    if not (directory / "cell.yaml").is_file():
        raise ShopfloorError(f"{directory}: no cell.yaml")
    cell = load_cell(directory)
    robots = [a for a in cell.agents.values() if a.is_robot and a.computed_reachability]
    if not robots:
        raise ShopfloorError(f"{directory}: no robot has 'reachability: computed'")
    reports, panels = [], []
    for agent in robots:
        solids = solids_for(cell, agent)
        cmap = capability.load_or_compute(
            agent.robot_model, progress=not args.quiet, workers=args.workers, solids=solids,
            **opts
        )
        alone = cmap
        if solids:
            alone = capability.load_or_compute(
                agent.robot_model, progress=not args.quiet, workers=args.workers, **opts)
        lost = (cmap.index < alone.index)
        report = _summary(cmap)
        report.update(agent=agent.name,
                      base={"position": list(agent.base_position), "rpy": list(agent.base_rpy)},
                      obstacles=sorted({s.owner for s in solids}),
                      voxels_lowered=int(lost.sum()),
                      voxels_lost=int(np.count_nonzero((cmap.index == 0) & (alone.index > 0))))
        places, marks = {}, {}
        for place in [*cell.locations, *cell.paths]:
            points = np.asarray(cell.place_points(place), dtype=float)
            base_pts = capability.to_base_frame(agent.base_position, agent.base_rpy, points)
            d = cmap.index_at(base_pts)
            places[place] = {"D": [float(v) for v in d],
                             "region": capability.region_of(float(d.min()))}
            if place in cell.locations:
                marks[place] = base_pts[0]
        report["places"] = places
        if args.at is not None:
            base_pt = capability.to_base_frame(agent.base_position, agent.base_rpy, [args.at])
            d = float(cmap.index_at(base_pt)[0])
            report["at"] = {"point": list(args.at), "D": d, "region": capability.region_of(d)}
        reports.append(report)
        panels.append((agent.name, cmap, marks, lost, solids))
    if args.plot:
        _plot(panels, args.plot)
    if args.json:
        out = {"cell": cell.name, "robots": reports}
        if args.plot:
            out["plot"] = str(args.plot)
        print(json.dumps(out, indent=2))
        return 0
    for report in reports:
        print(f"{report['agent']} ({report['robot']}) at base {_fmt(report['base']['position'])}")
        _print_summary(report)
        if report["obstacles"]:
            print(f"  among {', '.join(report['obstacles'])}: D lower in "
                  f"{report['voxels_lowered']} voxels, {report['voxels_lost']} out of reach")
        for place, info in report["places"].items():
            values = ", ".join(f"{v:.1f}" for v in info["D"])
            print(f"  {place:<14} D {values:<24} {info['region']}")
        if "at" in report:
            at = report["at"]
            print(f"  D at {_fmt(at['point'])} (cell frame): {at['D']:.1f} ({at['region']})")
    return 0


def _summary(cmap) -> dict:
    return {
        "robot": cmap.robot,
        "resolution": cmap.resolution,
        "directions": cmap.directions,
        "voxels": cmap.reachable_voxels(),
        "regions": cmap.regions(),
        "computed_in_s": cmap.meta.get("seconds"),
        "solver": cmap.meta["params"].get("solver", "numerical"),
    }


def _print_summary(report: dict) -> None:
    regions = report["regions"]
    print(f"capability map of {report['robot']}: {report['resolution']:g} m voxels, "
          f"{report['directions']} directions, {report['solver']} IK")
    print(f"  reachable voxels: {report['voxels']}")
    print(f"  best (D > 60):         {100 * regions['best']:5.1f} %")
    print(f"  suitable (20 < D <= 60): {100 * regions['suitable']:5.1f} %")
    print(f"  unsuitable (D <= 20):  {100 * regions['unsuitable']:5.1f} %")


def _fmt(point) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in point) + ")"


def _plot(panels: list, path: Path) -> None:
    """Three slices through each robot's base: y=0, x=0 and a top view (Fig. 4 colours), with
    the obstacles cut by each slice in grey and the voxels whose D they lower hatched."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    colours = ListedColormap(["white", "tab:red", "tab:orange", "tab:blue"])
    fig, axes = plt.subplots(len(panels), 3, figsize=(13, 4.2 * len(panels)), squeeze=False)
    for row, (title, cmap, marks, lost, solids) in zip(axes, panels, strict=True):
        category = np.digitize(cmap.index, [0.0, 20.0, 60.0], right=True)
        coords = [cmap.origin[i] + cmap.resolution * np.arange(n)
                  for i, n in enumerate(cmap.index.shape)]
        # Top view at the height of the cell's places (else the shoulder), as the paper's Fig. 4.
        height = (float(np.median([p[2] for p in marks.values()])) if marks
                  else float(cmap.meta.get("reach_center", [0, 0, 0])[2]))
        top = _nearest(coords[2], height)
        cuts = [(slice(None), _nearest(coords[1], 0.0), slice(None)),
                (_nearest(coords[0], 0.0), slice(None), slice(None)),
                (slice(None), slice(None), top)]
        slices = [
            ("x", "z", 1, 0.0, cuts[0], (0, 2)),
            ("y", "z", 0, 0.0, cuts[1], (1, 2)),
            ("x", "y", 2, float(coords[2][top]), cuts[2], (0, 1)),
        ]
        for ax, (h, v, cut_axis, cut, index, (i, j)) in zip(row, slices, strict=True):
            extent = (coords[i][0] - cmap.resolution / 2, coords[i][-1] + cmap.resolution / 2,
                      coords[j][0] - cmap.resolution / 2, coords[j][-1] + cmap.resolution / 2)
            ax.imshow(category[index].T, origin="lower", extent=extent, cmap=colours, vmin=0,
                      vmax=3, interpolation="nearest")
            if lost is not None and lost[index].any():
                ax.contourf(coords[i], coords[j], lost[index].T.astype(float), levels=[0.5, 1.5],
                            hatches=["////"], colors="none")
            _draw_solids(ax, solids, cut_axis, cut, (i, j))
            for name, point in marks.items():
                if cut_axis != 2 and abs(point[cut_axis] - cut) > 0.15:
                    continue  # far from this vertical slice
                ax.plot(point[i], point[j], "k^", markersize=6)
                ax.annotate(name, (point[i], point[j]), textcoords="offset points",
                            xytext=(4, 4), fontsize=8)
            ax.set_xlabel(f"{h} (m, base frame)")
            ax.set_ylabel(f"{v} (m)")
            ax.set_title(f"{title}: {'xyz'[cut_axis]} = {cut:.2f} m")
            ax.set_aspect("equal")
    handles = [Patch(color="tab:blue", label="best (D > 60)"),
               Patch(color="tab:orange", label="suitable (20 < D <= 60)"),
               Patch(color="tab:red", label="unsuitable (D <= 20)")]
    if any(p[4] for p in panels):
        handles += [Patch(color="0.4", alpha=0.6, label="obstacle (cut by the slice)"),
                    Patch(facecolor="none", hatch="////", label="D lowered by obstacles")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles))
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _draw_solids(ax, solids, cut_axis: int, cut: float, plane: tuple[int, int]) -> None:
    """Each solid's bounding box where the slice cuts it, as a grey polygon."""
    from matplotlib.patches import Polygon
    from scipy.spatial import ConvexHull

    from runtime.robots.obstacles import bounding_box

    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    for solid in solids:
        centre, axes, half = bounding_box(solid)
        corners = centre + (signs * half) @ axes.T
        if not corners[:, cut_axis].min() <= cut <= corners[:, cut_axis].max():
            continue
        flat = corners[:, list(plane)]
        try:
            hull = ConvexHull(flat)
        except Exception:  # a box seen edge-on: nothing to fill
            continue
        ax.add_patch(Polygon(flat[hull.vertices], closed=True, color="0.4", alpha=0.6))


def _nearest(axis: np.ndarray, value: float) -> int:
    return int(np.argmin(np.abs(axis - value)))
