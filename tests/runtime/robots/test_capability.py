"""Capability map of the Panda: where D is high, low and zero follows from its link lengths.

The test points come from the URDF's geometry (shoulder height, link offsets, total reach),
never from the map's own output. A coarse map (0.1 m, 20 directions) keeps this fast.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from runtime.cli import main as cli_main
from runtime.robots import capability
from runtime.robots.kinematics import find_panda_urdf, load_robot

RES, DIRS = 0.1, 20
SHOULDER_Z = 0.333  # panda_joint1 origin above the base
UPPER_ARM = np.hypot(0.316, 0.0825)
FOREARM = np.hypot(0.384, 0.0825)
HAND = 0.088 + 0.107 + 0.1034  # flange offset, flange to hand, hand to TCP
FULL_REACH = UPPER_ARM + FOREARM + HAND  # arm stretched, tool pointing outward


def ring(radius: float, z: float, count: int = 12, span: float = 2.5) -> np.ndarray:
    """Points at `radius` from the base's z-axis, height z, azimuths within +-span rad."""
    azimuth = np.linspace(-span, span, count)
    return np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), np.full(count, z)], 1)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    # One cache directory per test session, so the coarse map is computed once for all modules.
    path = tmp_path_factory.getbasetemp() / "capability-cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SHOPFLOOR_CACHE", str(path))
        yield path


@pytest.fixture(scope="module")
def panda_map(cache):
    return capability.load_or_compute("panda", resolution=RES, directions=DIRS, progress=False)


@pytest.mark.slow
def test_zero_beyond_reach_and_inside_the_base_column(panda_map):
    beyond = np.concatenate([ring(1.2, SHOULDER_Z), ring(0.9, SHOULDER_Z + 0.9), [[0, 0, 1.5]]])
    assert np.all(np.linalg.norm(beyond - [0, 0, SHOULDER_Z], axis=1) > FULL_REACH)
    assert np.all(panda_map.index_at(beyond) == 0)
    column = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2], [0.0, 0.0, 0.3]])
    assert np.all(panda_map.index_at(column) == 0)


@pytest.mark.slow
def test_high_band_at_mid_reach_around_shoulder_height(panda_map):
    mid = (UPPER_ARM + FOREARM) * 0.7  # elbow well bent, wrist free to turn
    for z in (SHOULDER_Z - 0.1, SHOULDER_Z, SHOULDER_Z + 0.1):
        d = panda_map.index_at(ring(mid, z))
        assert d.min() > 40, (z, d)
        assert d.mean() > 60, (z, d)


@pytest.mark.slow
def test_low_at_the_edge_of_reach(panda_map):
    # One voxel inside full reach: only directions pointing back at the base still work.
    edge = panda_map.index_at(ring(FULL_REACH - RES, SHOULDER_Z))
    assert np.all(edge > 0), edge
    assert np.all(edge <= 30), edge
    mid = panda_map.index_at(ring((UPPER_ARM + FOREARM) * 0.7, SHOULDER_Z))
    assert edge.mean() < mid.mean() / 3


@pytest.mark.slow
def test_regions_and_metadata(panda_map):
    regions = panda_map.regions()
    assert sum(regions.values()) == pytest.approx(1.0)
    assert all(share > 0.05 for share in regions.values())
    meta = panda_map.meta
    assert meta["robot"] == "panda"
    assert meta["params"]["resolution"] == RES and meta["params"]["directions"] == DIRS
    assert len(meta["urdf_sha256"]) == 64
    assert meta["params"]["pos_tol"] > 0 and meta["params"]["rot_tol"] > 0
    values = np.unique(panda_map.index)
    assert np.allclose(values * DIRS / 100, np.round(values * DIRS / 100))  # D = 100 R / N


@pytest.mark.slow
def test_second_load_comes_from_the_cache(panda_map, cache):
    path = capability.cache_path(load_robot("panda"), capability.MapParams(RES, DIRS))
    assert path.parent == cache and path.is_file()
    start = time.perf_counter()
    again = capability.load_or_compute("panda", resolution=RES, directions=DIRS, progress=False)
    assert time.perf_counter() - start < 1.0
    assert np.array_equal(again.index, panda_map.index)
    assert again.meta["seconds"] == panda_map.meta["seconds"]  # not recomputed


@pytest.mark.slow
def test_changed_urdf_or_parameters_recompute(cache, tmp_path):
    text = find_panda_urdf().read_text()
    # Limit the elbow to a near-straight arm: the robot model changes, so must its map.
    stiff = text.replace('lower="-3.0718" upper="-0.0698"', 'lower="-0.6" upper="-0.0698"')
    assert stiff != text
    urdf = tmp_path / "panda_stiff.urdf"
    urdf.write_text(stiff)
    coarse = dict(resolution=0.2, directions=6, progress=False)
    stock = capability.load_or_compute("panda", **coarse)
    changed = capability.load_or_compute(str(urdf), **coarse)
    assert changed.meta["urdf_sha256"] != stock.meta["urdf_sha256"]
    assert changed.reachable_voxels() < stock.reachable_voxels()
    assert len(list(cache.glob("*.npz"))) >= 2


@pytest.mark.slow
def test_reachability_for_moves_points_into_the_base_frame(panda_map):
    base, rpy = (1.0, 0.5, 0.2), (0.0, 0.0, np.pi / 2)  # turned a quarter about z
    # Base x is world y: a point 0.5 m ahead of the base lies at world (1.0, 1.0, z).
    local = np.array([[0.5, 0.0, SHOULDER_Z], [0.0, -0.5, SHOULDER_Z], [1.2, 0.0, SHOULDER_Z]])
    world = np.array([[1.0, 1.0, 0.2 + SHOULDER_Z], [1.5, 0.5, 0.2 + SHOULDER_Z],
                      [1.0, 1.7, 0.2 + SHOULDER_Z]])
    d = capability.reachability_for("panda", base, rpy, world, resolution=RES, directions=DIRS,
                                    progress=False)
    assert np.array_equal(d, panda_map.index_at(local))
    assert d[0] > 60 and d[2] == 0


def test_index_outside_the_grid_is_zero():
    cmap = capability.CapabilityMap("x", np.zeros(3), 0.1, np.full((3, 3, 3), 50, np.float32),
                                    {"params": {"directions": 2}})
    d = cmap.index_at(np.array([[0.1, 0.1, 0.1], [-0.2, 0, 0], [0, 0, 0.31], [0.24, 0, 0]]))
    assert d.tolist() == [50, 0, 0, 50]


def test_approach_frames_point_the_tool_at_the_centre():
    dirs = capability.fibonacci_sphere(30)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1)
    assert abs(dirs.mean(axis=0)).max() < 0.05  # evenly spread
    frames = capability.approach_frames(dirs, 3)
    for rot in frames.reshape(-1, 3, 3):
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
    assert np.allclose(frames[:, :, :, 2], -dirs[None])


@pytest.mark.slow
def test_cli_json_plot_and_errors(panda_map, tmp_path, capsys):
    png = tmp_path / "map.png"
    code = cli_main(["capability", "panda", "--resolution", str(RES), "--directions", str(DIRS),
                     "--at", "0.5,0,0.333", "--json", "--plot", str(png), "--quiet"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["robot"] == "panda" and out["voxels"] == panda_map.reachable_voxels()
    assert out["regions"] == pytest.approx(panda_map.regions())
    assert out["at"]["D"] == panda_map.index_at(np.array([[0.5, 0, 0.333]]))[0]
    assert png.stat().st_size > 10_000
    assert cli_main(["capability", str(tmp_path / "nothing-here")]) != 0
    assert "error" in capsys.readouterr().err


@pytest.mark.slow
def test_unreadable_cache_is_recomputed(cache):
    coarse = dict(resolution=0.25, directions=6, progress=False)
    path = capability.cache_path(load_robot("panda"), capability.MapParams(0.25, 6))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not a zip file")
    cmap = capability.load_or_compute("panda", **coarse)
    assert cmap.reachable_voxels() > 0
    assert capability.CapabilityMap.load(path).reachable_voxels() == cmap.reachable_voxels()
