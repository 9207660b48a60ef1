"""Capability maps (Zacharias et al.): how well a robot reaches each voxel of its workspace.

For every voxel centre, N approach directions are spread evenly over a sphere; a direction
counts as reachable when IK finds a collision-free solution with the tool pointing at the
centre from that direction, at one of a few rotations about the approach axis. The index is
D = 100 * R / N. A Panda-like arm is solved in closed form (`panda_ik`), every other serial
arm by damped least squares. The map is computed once per robot model and parameters, cached
as `.npz`, and recomputed when the URDF or any parameter changes, so moving a robot base or a
storage changes the costs without hand-entered numbers.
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
from threadpoolctl import threadpool_limits

from runtime.cell.model import Cell
from runtime.errors import ShopfloorError
from runtime.robots.kinematics import IkSettings, KinematicChain, load_robot
from runtime.robots.obstacles import ObstacleChecker, Solid, solids_for
from runtime.robots.panda_ik import PandaIk, panda_ik_for

# Bump when the algorithm (including the IK constants in IkSettings) changes: old caches are
# then recomputed.
ALGORITHM_VERSION = 4
SOLVERS = ("auto", "analytic", "numerical")
FK_TOL = 1e-6  # closed-form solutions must match Pinocchio's FK this closely (m and rad)
BEST, SUITABLE = 60.0, 20.0  # region thresholds on D (paper Section IV)
# IK rows per work unit: big enough for NumPy, small for progress. Closed-form chunks are
# larger: a pass over them is cheap, so per-call overhead would dominate small ones.
CHUNK_PROBLEMS = {"numerical": 8192, "analytic": 32768}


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
    # "analytic" (closed form, Panda-like arms), "numerical" (any arm) or "auto" (the first
    # that applies); `resolved` replaces "auto" before a map is keyed or computed.
    solver: str = "auto"
    q7_samples: int = 32  # analytic: values of the free joint tried per direction

    def __post_init__(self) -> None:
        if not 0.005 <= self.resolution <= 1.0:
            raise ShopfloorError(f"resolution {self.resolution} m: use 0.005 to 1.0")
        if not 1 <= self.directions <= 1000:
            raise ShopfloorError(f"directions {self.directions}: use 1 to 1000")
        if self.rolls < 1:
            raise ShopfloorError(f"rolls {self.rolls}: use at least 1")
        if self.solver not in SOLVERS:
            raise ShopfloorError(f"solver {self.solver!r}: use one of {', '.join(SOLVERS)}")
        if not 1 <= self.q7_samples <= 1024:
            raise ShopfloorError(f"q7 samples {self.q7_samples}: use 1 to 1024")

    def resolved(self, robot: KinematicChain) -> MapParams:
        """These parameters with the solver named: closed form whenever the arm allows it."""
        problem = PandaIk.mismatch(robot)
        if self.solver == "analytic" and problem:
            raise ShopfloorError(f"{robot.urdf}: no closed-form IK ({problem}); "
                                 "use the numerical solver")
        if self.solver != "auto":
            return self
        return replace(self, solver="numerical" if problem else "analytic")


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


def van_der_corput(count: int) -> np.ndarray:
    """The first `count` points of the base-2 van der Corput sequence in [0, 1): any prefix is
    spread evenly, so samples of an angle taken in this order cover the circle early."""
    out = np.zeros(count)
    for i in range(count):
        k, denom = i, 1.0
        while k:
            denom *= 2.0
            out[i] += (k % 2) / denom
            k //= 2
    return out


@dataclass
class Reach:
    """Per (voxel, direction) row: reached, the joint angles that reach it and at which roll
    about the approach axis (-1 where not reached; q is then the last try's)."""

    reached: np.ndarray  # (B,) bool
    q: np.ndarray  # (B, dof)
    roll: np.ndarray  # (B,) int

    @classmethod
    def empty(cls, count: int, dof: int) -> Reach:
        return cls(np.zeros(count, dtype=bool), np.zeros((count, dof)), np.full(count, -1))


class _Worker:
    """Per-process state: the robot model and the approach frames, built once."""

    def __init__(
        self, spec: str, params: MapParams, bound: float, solids: tuple[Solid, ...] = ()
    ) -> None:
        self.robot = load_robot(spec)
        self.obstacles = ObstacleChecker(self.robot, solids) if solids else None
        self.params = params
        self.bound = bound
        self.frames = approach_frames(fibonacci_sphere(params.directions), params.rolls)
        self.settings = IkSettings(
            pos_tol=params.pos_tol, rot_tol=params.rot_tol, max_iter=params.max_iter, restarts=0
        )
        # The last joint's origin seen from the tool frame: fixed, so it follows from the pose.
        self.wrist_in_tool = -self.robot.tip_rot.T @ self.robot.tip_trans
        self.ik = panda_ik_for(self.robot) if params.solver == "analytic" else None

    def count(self, chunk: int, centres: np.ndarray) -> tuple[int, np.ndarray, dict]:
        """Reachable directions per voxel centre, and counters: IK tries (poses handed to a
        solver) and, for closed-form IK, solutions checked by Pinocchio and their worst error."""
        found, stats = self.reach(chunk, centres)
        return chunk, found.reached.reshape(len(centres), -1).sum(axis=1), stats

    def reach(self, chunk: int, centres: np.ndarray) -> tuple[Reach, dict]:
        """Per voxel centre and direction (voxel-major), whether and how it is reached."""
        if self.ik is not None:
            return self._reach_analytic(centres)
        return self._reach_numerical(chunk, centres)

    def _wrist_turns(self) -> list[tuple[float, int, float]]:
        """(turn, roll, q7) triples, one per sample of the wrist's turn about the tool axis.

        Joints 1-6 of a closed-form solution depend on the roll about the approach axis and on
        q7 only through their difference, so the free parameter is sampled as that difference
        over a full turn, each sample taken with the first roll that puts q7 inside its limits
        (none when the rolls leave a gap, as one roll does for the Panda's 5.8 rad q7 range).
        """
        assert self.ik is not None
        tool_yaw = float(np.arctan2(self.robot.tip_rot[1, 0], self.robot.tip_rot[0, 0]))
        lo, hi = self.robot.lower[6], self.robot.upper[6]
        out = []
        for turn in 2.0 * np.pi * van_der_corput(self.params.q7_samples):
            for roll in range(self.params.rolls):
                q7 = 2.0 * np.pi * roll / self.params.rolls - tool_yaw - turn
                q7 -= 2.0 * np.pi * np.round((q7 - (lo + hi) / 2.0) / (2.0 * np.pi))
                if lo <= q7 <= hi:
                    out.append((float(turn), roll, float(q7)))
                    break
        return out

    def _reach_analytic(self, centres: np.ndarray) -> tuple[Reach, dict]:
        """Closed-form IK over every direction and sample of q7; a direction counts once one
        solution is collision-free and matches Pinocchio's FK within FK_TOL."""
        ik = self.ik
        assert ik is not None
        n = self.params.directions
        pos = np.repeat(centres, n, axis=0)
        direction = np.tile(np.arange(n), len(centres))
        found = Reach.empty(len(pos), self.robot.dof)
        turns = self._wrist_turns()
        # Poses whose shoulder-wrist distance no elbow angle gives, at any turn, are skipped.
        elbow = ik.elbow_possible(pos, self.frames[0][direction], np.array([t[0] for t in turns]))
        todo_any = np.flatnonzero(elbow.any(axis=1))
        elbow = elbow[todo_any]
        done = np.zeros(len(todo_any), dtype=bool)
        tries = checked = 0
        worst = 0.0
        for m, (_, roll, q7) in enumerate(turns):
            sel = np.flatnonzero(elbow[:, m] & ~done)
            if sel.size == 0:
                continue
            todo = todo_any[sel]
            rot = self.frames[roll][direction[todo]]
            sol = ik.solve(pos[todo], rot, q7)
            tries += todo.size
            tips = pos[todo[sol.rows]]
            ok = self.robot.capsules_apart(sol.origins, tips)
            if self.obstacles is not None and ok.any():
                line = self.obstacles.polyline(sol.origins[ok], tips[ok])
                ok[ok] = self.obstacles.first_free(sol.rows[ok], sol.q[ok], line)
            rows, q = sol.rows[ok], sol.q[ok]
            rows, first = np.unique(rows, return_index=True)  # one solution per pose suffices
            q = q[first]
            pos_err, rot_err = self.robot.pinocchio_errors(q, pos[todo[rows]], rot[rows])
            exact = (pos_err < FK_TOL) & (rot_err < FK_TOL)
            checked += len(q)
            if len(q):
                worst = max(worst, float(pos_err.max()), float(rot_err.max()))
            done[sel[rows[exact]]] = True
            hit = todo[rows[exact]]
            found.reached[hit], found.q[hit], found.roll[hit] = True, q[exact], roll
        stats = {"ik_tries": tries, "fk_checked": checked, "fk_worst": worst}
        return found, stats

    def _reach_numerical(self, chunk: int, centres: np.ndarray) -> tuple[Reach, dict]:
        """Reachable directions per voxel centre by damped least squares.

        Try 0 starts from the middle of the joint ranges; later tries turn the tool about the
        approach axis and start from the solution for the same direction at the neighbouring
        voxel (continuation: neighbours have near-identical solutions), else at random.
        """
        n = self.params.directions
        pos = np.repeat(centres, n, axis=0)
        direction = np.tile(np.arange(n), len(centres))
        reached = np.zeros(len(pos), dtype=bool)
        solutions = np.zeros((len(pos), self.robot.dof))
        rolls = np.full(len(pos), -1)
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
            if self.obstacles is not None and result.success.any():
                hit = np.flatnonzero(result.success)
                line = self.obstacles.polyline(*self.robot.origins_and_tip(result.q[hit]))
                result.success[hit] = self.obstacles.first_free(hit, result.q[hit], line)
            reached[todo] = result.success
            solutions[todo] = result.q
            rolls[todo[result.success]] = attempt
            tries += todo.size
        stats = {"ik_tries": tries, "fk_checked": 0, "fk_worst": 0.0}
        return Reach(reached, solutions, rolls), stats


_WORKER: _Worker | None = None


def _init_worker(spec: str, params: MapParams, bound: float, solids: tuple[Solid, ...]) -> None:
    # Workers are the parallelism: BLAS threads on top of them only fight for the cores (ten
    # times slower small matrix products on a busy 2-core machine).
    threadpool_limits(1)
    _set_worker(_Worker(spec, params, bound, solids))


def _set_worker(worker: _Worker) -> None:
    global _WORKER
    _WORKER = worker


def _run_chunk(job: tuple[int, np.ndarray]) -> tuple[int, np.ndarray, dict]:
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


def _metadata(robot: KinematicChain, params: MapParams, solids: tuple[Solid, ...]) -> dict:
    """What identifies a map: robot, URDF content, tool frame, parameters, algorithm and the
    obstacles around it (none for the robot alone)."""
    return {
        "obstacles": [s.identity() for s in solids],
        "robot": robot.name,
        "urdf": str(robot.urdf),
        "urdf_sha256": robot.urdf_sha256,
        "tip": robot.tip,
        "link_radius": robot.link_radius,
        "params": asdict(params),
        "algorithm": ALGORITHM_VERSION,
    }


def cache_path(robot: KinematicChain, params: MapParams, solids: tuple[Solid, ...] = ()) -> Path:
    """Cache file of a map; the name hashes everything that changes its content."""
    identity = _metadata(robot, params.resolved(robot), solids)
    identity.pop("urdf")  # the same file content elsewhere is the same map
    digest = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir() / f"{robot.name}-{digest}.npz"


def _results(
    jobs: list, spec: str, params: MapParams, bound: float, solids: tuple[Solid, ...],
    workers: int,
) -> Iterator[tuple[int, np.ndarray, dict]]:
    """Chunk results as they finish, from a process pool (or in-process for one worker).

    spawn, not fork: the caller may hold threads (Zenoh, planners) that fork would copy. A
    pool whose workers die at start (a script calling this without an `if __name__ ==
    "__main__"` guard) raises BrokenProcessPool instead of hanging; the work then runs here.
    """
    finished: set[int] = set()
    if workers > 1:
        context = multiprocessing.get_context("spawn")
        try:
            setup = (spec, params, bound, solids)
            with ProcessPoolExecutor(workers, context, _init_worker, setup) as ex:
                futures = [ex.submit(_run_chunk, job) for job in jobs]
                for future in as_completed(futures):
                    result = future.result()
                    finished.add(result[0])
                    yield result
            return
        except BrokenProcessPool:
            print("capability: worker processes failed; computing the rest in this process",
                  file=sys.stderr)
    with threadpool_limits(1):  # as in the workers, but only while this map is computed
        _set_worker(_Worker(spec, params, bound, solids))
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
    spec: str,
    params: MapParams,
    *,
    progress: bool = True,
    workers: int | None = None,
    solids: tuple[Solid, ...] = (),
) -> CapabilityMap:
    """Compute a map from scratch on `workers` processes (default: every core), among the
    obstacle `solids` (base frame) if any."""
    robot = load_robot(spec)
    params = params.resolved(robot)
    res = params.resolution
    center, reach, bound = robot.reach_center(), robot.max_reach(), robot.arm_reach()
    lo, shape, grid = _grid(center, reach, res)
    # Voxels beyond the tool's reach sphere are 0 without any IK.
    candidates = np.flatnonzero(np.linalg.norm(grid - center, axis=1) <= reach)
    per_chunk = max(1, CHUNK_PROBLEMS[params.solver] // params.directions)
    chunks = [candidates[i : i + per_chunk] for i in range(0, len(candidates), per_chunk)]
    jobs = [(k, grid[idx]) for k, idx in enumerate(chunks)]
    counts = np.zeros(len(grid))
    label = f"capability {robot.name} {res:g} m x {params.directions} ({params.solver})"
    bar = _Progress(label, len(candidates), progress)
    workers = workers or os.cpu_count() or 1
    start, cpu_start = time.monotonic(), _cpu_seconds()
    done = tries = checked = 0
    worst = 0.0
    bar.update(0)
    try:
        for k, reached, stats in _results(jobs, spec, params, bound, solids, workers):
            counts[chunks[k]] = reached
            tries += stats["ik_tries"]
            checked += stats["fk_checked"]
            worst = max(worst, stats["fk_worst"])
            done += len(chunks[k])
            bar.update(done)
    finally:
        bar.close()
    meta = _metadata(robot, params, solids)
    meta["obstacle_solids"] = [asdict(s) for s in solids]  # for plots: shapes and placements
    meta.update(
        seconds=round(time.monotonic() - start, 3),
        cpu_seconds=round(_cpu_seconds() - cpu_start, 3),
        ik_tries=int(tries),
        fk_checked=int(checked),
        fk_worst_error=worst,
        workers=workers,
        candidates=int(len(candidates)),
        reach_center=[float(v) for v in center],
    )
    index = (100.0 * counts / params.directions).reshape(shape).astype(np.float32)
    return CapabilityMap(robot.name, lo, res, index, meta)


def reach_directions(
    spec: str, params: MapParams, centres: np.ndarray, solids: tuple[Solid, ...] = ()
) -> Reach:
    """Whether and how the map's solver reaches each voxel centre (V,3) from each direction,
    computed in this process: rows are voxel-major, V * N of them."""
    robot = load_robot(spec)
    worker = _Worker(spec, params.resolved(robot), robot.arm_reach(), solids)
    with threadpool_limits(1):
        return worker.reach(0, np.atleast_2d(centres))[0]


def load_or_compute(
    robot: str,
    *,
    resolution: float = 0.05,
    directions: int = 50,
    progress: bool = True,
    workers: int | None = None,
    solver: str = "auto",
    solids: tuple[Solid, ...] = (),
) -> CapabilityMap:
    """The map of `robot` ("panda" or a URDF path): from the cache, else computed and cached.

    `solver` "auto" takes closed-form IK where the arm allows it (the Panda), else numerical.
    `solids` are obstacles in the robot's base frame (`obstacles.solids_for`).
    """
    params = MapParams(resolution=resolution, directions=directions, solver=solver)
    path = cache_path(load_robot(robot), params, solids)
    if path.is_file():
        try:
            return CapabilityMap.load(path)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
            if progress:
                print(f"capability: cache {path} unreadable ({err}); recomputing", file=sys.stderr)
    cmap = compute(robot, params, progress=progress, workers=workers, solids=solids)
    cmap.save(path)
    return cmap


@functools.lru_cache(maxsize=16)
def _cached_map(
    robot: str, resolution: float, directions: int, progress: bool, solids: tuple[Solid, ...]
) -> CapabilityMap:
    """One load per process: the cost model asks for many points of the same robot."""
    return load_or_compute(robot, resolution=resolution, directions=directions,
                           progress=progress, solids=solids)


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
    solids: tuple[Solid, ...] = (),
) -> np.ndarray:
    """D (0..100) at cell-frame points for a robot whose base sits at the given pose, among
    obstacle `solids` (in its base frame) if any."""
    cmap = _cached_map(robot, float(resolution), int(directions), progress, solids)
    return cmap.index_at(to_base_frame(base_position, base_rpy, points_world))


def blockers_at(
    spec: str, params: MapParams, solids: tuple[Solid, ...], points_base: np.ndarray
) -> list[set[str]]:
    """Per base-frame point: the owners of the solids that block approach directions the
    robot alone reaches at the point's voxel centre (where the unobstructed solution hits)."""
    centres = np.rint(np.atleast_2d(points_base) / params.resolution) * params.resolution
    n = params.directions
    alone = reach_directions(spec, params, centres)
    among = reach_directions(spec, params, centres, solids)
    checker = ObstacleChecker(load_robot(spec), solids)
    lost = alone.reached & ~among.reached
    out: list[set[str]] = [set() for _ in range(len(centres))]
    for row in np.flatnonzero(lost):
        out[row // n] |= checker.blockers(alone.q[row])
    return out


def with_mapped_reachability(cell: Cell, *, progress: bool = True) -> Cell:
    """The cell with D from capability maps filled in for every robot whose reachability is
    `computed`: at each point of each location and path, 0 outside the robot's range. The
    map of each robot is the one among the cell's obstacles and the other robots; where they
    take approach directions away, the places name them (`Agent.lowered_by`). The cost model
    reads these values; it never loads kinematics itself."""
    agents = dict(cell.agents)
    places = [*cell.locations, *cell.paths]
    points = [cell.place_points(place) for place in places]
    flat = np.asarray([p for pts in points for p in pts], dtype=float)
    for name, agent in cell.agents.items():
        if not agent.computed_reachability:
            continue
        solids = solids_for(cell, agent)
        pose = (agent.robot_model, agent.base_position, agent.base_rpy, flat)
        d = reachability_for(*pose, progress=progress, solids=solids)
        blockers: list[set[str]] = [set() for _ in flat]
        if solids:  # at the places' points only: no second map of the robot alone
            blockers = blockers_at(agent.robot_model, MapParams(), solids, to_base_frame(
                agent.base_position, agent.base_rpy, flat))
        mapped, lowered, i = {}, {}, 0
        for place, pts in zip(places, points):
            mapped[place] = tuple(float(v) if agent.in_reach(p) else 0.0
                                  for v, p in zip(d[i:i + len(pts)], pts))
            names = set().union(*blockers[i:i + len(pts)])
            if names:
                lowered[place] = tuple(sorted(names))
            i += len(pts)
        agents[name] = replace(agent, mapped_reachability=mapped, lowered_by=lowered)
    return replace(cell, agents=agents)
