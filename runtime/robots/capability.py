"""Capability maps (Zacharias et al.): how well a robot reaches each voxel of its workspace.

For every voxel centre, N approach directions are spread evenly over a sphere; a direction
counts as reachable when IK finds a collision-free solution with the tool pointing at the
centre from that direction, at one of a few rotations about the approach axis. The index is
D = 100 * R / N. The map is computed once per robot model and parameters, cached as `.npz`,
and recomputed when the URDF or any parameter changes, so moving a robot base or a storage
changes the costs without hand-entered numbers.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
import os
import resource
import sys
import time
import zipfile
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from runtime.cell.model import Cell
from runtime.errors import ShopfloorError
from runtime.robots.kinematics import IkSettings, KinematicChain, load_robot

# Bump when the algorithm (including the IK constants in IkSettings) changes: old caches are
# then recomputed.
ALGORITHM_VERSION = 2
BEST, SUITABLE = 60.0, 20.0  # region thresholds on D (paper Section IV)
CHUNK_PROBLEMS = 8192  # IK rows per work unit: big enough for NumPy, small for progress


def region_of(d: float) -> str:
    """The paper's region for a reachability index: best, suitable, unsuitable or unreachable."""
    if d > BEST:
        return "best"
    if d > SUITABLE:
        return "suitable"
    return "unsuitable" if d > 0 else "unreachable"


@dataclass(frozen=True)
class MapParams:
    """Everything that changes a map's content; all of it goes into the cache key."""

    resolution: float = 0.05
    directions: int = 50
    rolls: int = 4  # rotations about each approach axis, one IK try each
    pos_tol: float = IkSettings.pos_tol
    rot_tol: float = IkSettings.rot_tol
    max_iter: int = IkSettings.max_iter

    def __post_init__(self) -> None:
        if not 0.005 <= self.resolution <= 1.0:
            raise ShopfloorError(f"resolution {self.resolution} m: use 0.005 to 1.0")
        if not 1 <= self.directions <= 1000:
            raise ShopfloorError(f"directions {self.directions}: use 1 to 1000")
        if self.rolls < 1:
            raise ShopfloorError(f"rolls {self.rolls}: use at least 1")


@dataclass
class CapabilityMap:
    """D per voxel on a regular grid in the robot base frame, with what produced it."""

    robot: str
    origin: np.ndarray  # (3,) centre of voxel (0, 0, 0), base frame, metres
    resolution: float
    index: np.ndarray  # (nx, ny, nz) float32, D in 0..100
    meta: dict = field(default_factory=dict)

    @property
    def directions(self) -> int:
        """Approach directions per voxel (N)."""
        return int(self.meta["params"]["directions"])

    def index_at(self, points_base: np.ndarray) -> np.ndarray:
        """D at (n,3) points in the base frame: the value of the voxel holding each point.

        Nearest voxel, not trilinear: blending would give points past the edge of reach a
        non-zero D, and D = 0 must keep meaning "no IK solution there". 0 outside the grid.
        """
        pts = np.atleast_2d(np.asarray(points_base, dtype=float))
        cell = np.rint((pts - self.origin) / self.resolution).astype(int)
        inside = np.all((cell >= 0) & (cell < np.array(self.index.shape)), axis=1)
        out = np.zeros(len(pts))
        c = cell[inside]
        out[inside] = self.index[c[:, 0], c[:, 1], c[:, 2]]
        return out

    def reachable_voxels(self) -> int:
        """Voxels with at least one reachable approach direction."""
        return int(np.count_nonzero(self.index > 0))

    def regions(self) -> dict[str, float]:
        """Shares of the reachable voxels in each region: best D>60, suitable 20-60, rest."""
        values = self.index[self.index > 0]
        if values.size == 0:
            return {"best": 0.0, "suitable": 0.0, "unsuitable": 0.0}
        best = float(np.mean(values > BEST))
        suitable = float(np.mean((values > SUITABLE) & (values <= BEST)))
        unsuitable = float(np.mean(values <= SUITABLE))
        return {"best": best, "suitable": suitable, "unsuitable": unsuitable}

    def save(self, path: Path) -> None:
        """Write the map as `.npz` atomically (a half-written cache must never be loaded)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
        np.savez_compressed(
            tmp,
            index=self.index,
            origin=self.origin,
            resolution=np.array(self.resolution),
            meta=np.array(json.dumps(self.meta)),
        )
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> CapabilityMap:
        """Read a map written by `save`."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            resolution = float(data["resolution"])
            return cls(meta["robot"], data["origin"], resolution, data["index"], meta)


def cache_dir() -> Path:
    """Where maps are cached: `$SHOPFLOOR_CACHE` or `~/.cache/shopfloor/capability`."""
    env = os.environ.get("SHOPFLOOR_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "shopfloor" / "capability"


def fibonacci_sphere(count: int) -> np.ndarray:
    """`count` unit vectors spread evenly over the sphere (deterministic, no clustering)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def approach_frames(directions: np.ndarray, rolls: int) -> np.ndarray:
    """Tool rotations (rolls, N, 3, 3): tool z-axis along -direction, turned about it.

    A direction is where the gripper comes from, so the tool points back at the voxel centre.
    """
    z = -directions
    ref = np.where(np.abs(z[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    x = ref - np.sum(ref * z, axis=1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    out = np.empty((rolls, len(z), 3, 3))
    for k in range(rolls):
        a = 2.0 * np.pi * k / rolls
        xr = np.cos(a) * x + np.sin(a) * y
        yr = np.cross(z, xr)
        out[k] = np.stack([xr, yr, z], axis=2)
    return out


class _Worker:
    """Per-process state: the robot model and the approach frames, built once."""

    def __init__(self, spec: str, params: MapParams, bound: float) -> None:
        self.robot = load_robot(spec)
        self.params = params
        self.bound = bound
        self.frames = approach_frames(fibonacci_sphere(params.directions), params.rolls)
        self.settings = IkSettings(
            pos_tol=params.pos_tol, rot_tol=params.rot_tol, max_iter=params.max_iter, restarts=0
        )
        # The last joint's origin seen from the tool frame: fixed, so it follows from the pose.
        self.wrist_in_tool = -self.robot.tip_rot.T @ self.robot.tip_trans

    def count(self, chunk: int, centres: np.ndarray) -> tuple[int, np.ndarray, int]:
        """Reachable directions per voxel centre; also the number of IK tries.

        Try 0 starts from the middle of the joint ranges; later tries turn the tool about the
        approach axis and start from the solution for the same direction at the neighbouring
        voxel (continuation: neighbours have near-identical solutions), else at random.
        """
        n = self.params.directions
        pos = np.repeat(centres, n, axis=0)
        direction = np.tile(np.arange(n), len(centres))
        reached = np.zeros(len(pos), dtype=bool)
        solutions = np.zeros((len(pos), self.robot.dof))
        rng = np.random.default_rng([ALGORITHM_VERSION, chunk])
        center = self.robot.reach_center()
        tries = 0
        for attempt in range(self.params.rolls):
            todo = np.flatnonzero(~reached)
            rot = self.frames[attempt][direction[todo]]
            wrist = pos[todo] + rot @ self.wrist_in_tool
            near = np.linalg.norm(wrist - center, axis=1) <= self.bound
            todo, rot = todo[near], rot[near]
            if todo.size == 0:
                continue
            if attempt == 0:
                seed = np.broadcast_to(self.robot.middle_q(), (todo.size, self.robot.dof))
            else:
                seed = self.robot.random_q(rng, todo.size)
                if attempt % 2 == 1:  # alternate continuation and random starts
                    voxel = todo // n
                    for shift in (-1, 1):
                        valid = (voxel + shift >= 0) & (voxel + shift < len(centres))
                        other = np.where(valid, todo + shift * n, 0)
                        use = valid & reached[other]
                        seed[use] = solutions[other[use]]
            result = self.robot.solve_ik(
                pos[todo], rot, settings=self.settings, rng=rng, seed_q=seed
            )
            reached[todo] = result.success
            solutions[todo] = result.q
            tries += todo.size
        return chunk, reached.reshape(len(centres), n).sum(axis=1), tries


_WORKER: _Worker | None = None


def _init_worker(spec: str, params: MapParams, bound: float) -> None:
    global _WORKER
    _WORKER = _Worker(spec, params, bound)


def _run_chunk(job: tuple[int, np.ndarray]) -> tuple[int, np.ndarray, int]:
    assert _WORKER is not None
    return _WORKER.count(*job)


class _Progress:
    """A plain-text progress bar on stderr, redrawn in place."""

    def __init__(self, label: str, total: int, enabled: bool) -> None:
        self.label, self.total, self.enabled = label, total, enabled
        self.start = time.monotonic()
        self.last = -1.0

    def update(self, done: int) -> None:
        now = time.monotonic()
        # At most two redraws a second: logs of non-interactive runs stay short.
        if not self.enabled or (now - self.last < 0.5 and done < self.total):
            return
        self.last = now
        share = done / max(self.total, 1)
        bar = "#" * int(30 * share)
        elapsed = now - self.start
        eta = elapsed / share - elapsed if share > 0 else 0.0
        sys.stderr.write(
            f"\r{self.label} [{bar:<30}] {100 * share:5.1f}% {done}/{self.total} voxels "
            f"{elapsed:6.1f}s elapsed, {eta:6.1f}s left"
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _cpu_seconds() -> float:
    """CPU time of this process and its reaped children (the map's workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _metadata(robot: KinematicChain, params: MapParams) -> dict:
    """What identifies a map: robot, URDF content, tool frame, parameters, algorithm."""
    return {
        "robot": robot.name,
        "urdf": str(robot.urdf),
        "urdf_sha256": robot.urdf_sha256,
        "tip": robot.tip,
        "link_radius": robot.link_radius,
        "params": asdict(params),
        "algorithm": ALGORITHM_VERSION,
    }


def cache_path(robot: KinematicChain, params: MapParams) -> Path:
    """Cache file of a map; the name hashes everything that changes its content."""
    identity = _metadata(robot, params)
    identity.pop("urdf")  # the same file content elsewhere is the same map
    digest = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir() / f"{robot.name}-{digest}.npz"


def _results(
    jobs: list, spec: str, params: MapParams, bound: float, workers: int
) -> Iterator[tuple[int, np.ndarray, int]]:
    """Chunk results as they finish, from a process pool (or in-process for one worker).

    spawn, not fork: the caller may hold threads (Zenoh, planners) that fork would copy. A
    pool whose workers die at start (a script calling this without an `if __name__ ==
    "__main__"` guard) raises BrokenProcessPool instead of hanging; the work then runs here.
    """
    finished: set[int] = set()
    if workers > 1:
        context = multiprocessing.get_context("spawn")
        try:
            with ProcessPoolExecutor(workers, context, _init_worker, (spec, params, bound)) as ex:
                futures = [ex.submit(_run_chunk, job) for job in jobs]
                for future in as_completed(futures):
                    result = future.result()
                    finished.add(result[0])
                    yield result
            return
        except BrokenProcessPool:
            print("capability: worker processes failed; computing the rest in this process",
                  file=sys.stderr)
    _init_worker(spec, params, bound)
    for job in jobs:
        if job[0] not in finished:
            yield _run_chunk(job)


def _grid(center: np.ndarray, reach: float, res: float) -> tuple[np.ndarray, tuple, np.ndarray]:
    """Voxel centres on multiples of `res` covering the reach sphere: origin, shape, (n,3)."""
    lo = np.floor((center - reach) / res) * res
    hi = np.ceil((center + reach) / res) * res
    shape = tuple(int(round(v)) + 1 for v in (hi - lo) / res)
    axes = [lo[i] + res * np.arange(shape[i]) for i in range(3)]
    return lo, shape, np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def compute(
    spec: str, params: MapParams, *, progress: bool = True, workers: int | None = None
) -> CapabilityMap:
    """Compute a map from scratch on `workers` processes (default: every core)."""
    robot = load_robot(spec)
    res = params.resolution
    center, reach, bound = robot.reach_center(), robot.max_reach(), robot.arm_reach()
    lo, shape, grid = _grid(center, reach, res)
    # Voxels beyond the tool's reach sphere are 0 without any IK.
    candidates = np.flatnonzero(np.linalg.norm(grid - center, axis=1) <= reach)
    per_chunk = max(1, CHUNK_PROBLEMS // params.directions)
    chunks = [candidates[i : i + per_chunk] for i in range(0, len(candidates), per_chunk)]
    jobs = [(k, grid[idx]) for k, idx in enumerate(chunks)]
    counts = np.zeros(len(grid))
    label = f"capability {robot.name} {res:g} m x {params.directions}"
    bar = _Progress(label, len(candidates), progress)
    workers = workers or os.cpu_count() or 1
    start, cpu_start = time.monotonic(), _cpu_seconds()
    done = tries = 0
    bar.update(0)
    try:
        for k, reached, chunk_tries in _results(jobs, spec, params, bound, workers):
            counts[chunks[k]] = reached
            tries += chunk_tries
            done += len(chunks[k])
            bar.update(done)
    finally:
        bar.close()
    meta = _metadata(robot, params)
    meta.update(
        seconds=round(time.monotonic() - start, 3),
        cpu_seconds=round(_cpu_seconds() - cpu_start, 3),
        ik_tries=int(tries),
        workers=workers,
        candidates=int(len(candidates)),
        reach_center=[float(v) for v in center],
    )
    index = (100.0 * counts / params.directions).reshape(shape).astype(np.float32)
    return CapabilityMap(robot.name, lo, res, index, meta)


def load_or_compute(
    robot: str,
    *,
    resolution: float = 0.05,
    directions: int = 50,
    progress: bool = True,
    workers: int | None = None,
) -> CapabilityMap:
    """The map of `robot` ("panda" or a URDF path): from the cache, else computed and cached."""
    params = MapParams(resolution=resolution, directions=directions)
    path = cache_path(load_robot(robot), params)
    if path.is_file():
        try:
            return CapabilityMap.load(path)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
            if progress:
                print(f"capability: cache {path} unreadable ({err}); recomputing", file=sys.stderr)
    cmap = compute(robot, params, progress=progress, workers=workers)
    cmap.save(path)
    return cmap


@functools.lru_cache(maxsize=16)
def _cached_map(robot: str, resolution: float, directions: int, progress: bool) -> CapabilityMap:
    """One load per process: the cost model asks for many points of the same robot."""
    return load_or_compute(robot, resolution=resolution, directions=directions, progress=progress)


def to_base_frame(
    base_position: Sequence[float], base_rpy: Sequence[float], points_world: np.ndarray
) -> np.ndarray:
    """Cell-frame points (n,3) in the frame of a base at `base_position` turned by `base_rpy`.

    rpy is roll-pitch-yaw about fixed x, y, z (URDF convention: R = Rz(y) Ry(p) Rx(r)).
    """
    rot = pin.rpy.rpyToMatrix(*np.asarray(base_rpy, dtype=float))
    pts = np.atleast_2d(np.asarray(points_world, dtype=float))
    return (pts - np.asarray(base_position, dtype=float)) @ rot


def reachability_for(
    robot: str,
    base_position: Sequence[float],
    base_rpy: Sequence[float],
    points_world: np.ndarray,
    *,
    resolution: float = 0.05,
    directions: int = 50,
    progress: bool = True,
) -> np.ndarray:
    """D (0..100) at cell-frame points for a robot whose base sits at the given pose."""
    cmap = _cached_map(robot, float(resolution), int(directions), progress)
    return cmap.index_at(to_base_frame(base_position, base_rpy, points_world))



def with_mapped_reachability(cell: Cell, *, progress: bool = True) -> Cell:
    """The cell with D from capability maps filled in for every robot whose reachability is
    `computed`: at each point of each location and path, 0 outside the robot's range. The
    cost model reads these values; it never loads kinematics itself."""
    agents = dict(cell.agents)
    for name, agent in cell.agents.items():
        if not agent.computed_reachability:
            continue
        places = [*cell.locations, *cell.paths]
        points = [cell.place_points(place) for place in places]
        flat = np.asarray([p for pts in points for p in pts], dtype=float)
        d = reachability_for(agent.robot_model, agent.base_position, agent.base_rpy, flat,
                             progress=progress)
        mapped, i = {}, 0
        for place, pts in zip(places, points):
            mapped[place] = tuple(float(v) if agent.in_reach(p) else 0.0
                                  for v, p in zip(d[i:i + len(pts)], pts))
            i += len(pts)
        agents[name] = replace(agent, mapped_reachability=mapped)
    return replace(cell, agents=agents)
