"""Bayes fusion and the semantic map: evidence raises and misses lower the right cells, the geometry
channel weighs in, the layers follow a growing map, and regions become rectangles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from toolkit.config import FusionConfig, PostprocessConfig
from toolkit.fusion import GEO_FREE, GEO_NEAR, GEO_OBSTACLE, GEO_UNKNOWN, Hit, SemanticFusion, geometric_classes, visible_cells
from toolkit.records import OccupancyGrid
from toolkit.semantic_map import extract_objects

CLASSES = ("sofa", "chair")


def _room(h: int = 60, w: int = 80, origin: tuple[float, float] = (-1.0, -1.5)) -> OccupancyGrid:
    d = np.zeros((h, w), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    d[20:30, 50:60] = 100  # a block inside
    d[:, 70:] = -1  # unexplored strip
    return OccupancyGrid(d, 0.05, (*origin, 0.0), "map", 0)


def test_geometric_classes() -> None:
    g = _room()
    geo = geometric_classes(g, near_m=0.2)
    assert geo[0, 10] == GEO_OBSTACLE and geo[25, 55] == GEO_OBSTACLE
    assert geo[30, 75] == GEO_UNKNOWN
    assert geo[25, 48] == GEO_NEAR  # 2 cells (0.1 m) from the block
    assert geo[25, 40] == GEO_FREE  # 10 cells away


def test_one_detection_is_the_papers_bayes_update() -> None:
    cfg = FusionConfig()
    f = SemanticFusion(CLASSES, cfg)
    g = _room()
    f.set_grid(g)
    f.update([Hit(0, 25, 40)], None)  # a free cell far from obstacles
    p = f.probabilities()[0, 25, 40]
    pl = cfg.prior
    po_l, po_n = cfg.p_detect_given_object, cfg.p_detect_given_empty
    pm_l, pm_n = cfg.geometric_given_object.free, cfg.geometric_given_empty.free
    expected = po_l * pm_l * pl / (po_l * pm_l * pl + po_n * pm_n * (1 - pl))  # eq. 12, normalised
    assert p == pytest.approx(min(expected, cfg.clamp_max), abs=1e-5)
    assert f.probabilities()[1, 25, 40] == pytest.approx(pl)  # other classes untouched
    assert f.hits[0, 25, 40] == 1


def test_repeated_evidence_saturates_misses_lower_and_clamps_allow_recovery() -> None:
    cfg = FusionConfig()
    f = SemanticFusion(CLASSES, cfg)
    f.set_grid(_room())
    for _ in range(30):
        f.update([Hit(0, 25, 48)], None)
    assert f.probabilities()[0, 25, 48] == pytest.approx(cfg.clamp_max, abs=1e-5)
    vis = (np.array([25, 10]), np.array([48, 10]))
    for _ in range(30):
        f.update([], vis)
    assert f.probabilities()[0, 25, 48] == pytest.approx(cfg.clamp_min, abs=1e-5)
    assert f.probabilities()[1, 10, 10] == pytest.approx(cfg.clamp_min, abs=1e-5)
    for _ in range(30):
        f.update([Hit(0, 25, 48)], None)
    assert f.labelled()[0, 25, 48]


def test_a_cell_changes_once_per_frame_and_a_hit_is_not_also_a_miss() -> None:
    f = SemanticFusion(CLASSES)
    f.set_grid(_room())
    vis = (np.array([25, 25]), np.array([40, 41]))
    f.update([Hit(0, 25, 40), Hit(0, 25, 40), Hit(0, 25, 40, propagated=True)], vis)
    once = SemanticFusion(CLASSES)
    once.set_grid(_room())
    once.update([Hit(0, 25, 40)], None)
    assert f.logodds[0, 25, 40] == pytest.approx(once.logodds[0, 25, 40])
    assert f.logodds[0, 25, 41] < f.l0  # a miss for the sofa next to it
    assert f.logodds[1, 25, 40] < f.l0  # and a miss for the chair on the hit cell


def test_geometry_channel_favours_obstacle_cells() -> None:
    f = SemanticFusion(CLASSES)
    f.set_grid(_room())
    f.update([Hit(0, 25, 55), Hit(0, 25, 40)], None)  # inside the block vs open floor
    p = f.probabilities()[0]
    assert p[25, 55] > p[25, 40]


def test_layers_follow_a_grown_map() -> None:
    f = SemanticFusion(CLASSES)
    small = _room()
    f.set_grid(small)
    f.update([Hit(1, 25, 40)], None)
    before = f.probabilities()[1, 25, 40]
    wx, wy = small.cell_to_world(np.array([[40, 25]]))[0]
    big = OccupancyGrid(np.zeros((100, 140), np.int8), 0.05, (-2.0, -2.5, 0.0), "map", 1)  # 1 m more on each side
    f.set_grid(big)
    c, r = big.world_to_cell(np.array([[wx, wy]]))[0]
    assert f.probabilities()[1, r, c] == pytest.approx(before)
    assert f.logodds.shape == (2, 100, 140)
    assert f.hits[1].sum() == 1 and f.hits[1, r, c] == 1
    coarse = OccupancyGrid(np.zeros((50, 70), np.int8), 0.1, (-2.0, -2.5, 0.0), "map", 2)
    f.set_grid(coarse)
    c2, r2 = coarse.world_to_cell(np.array([[wx, wy]]))[0]
    assert f.probabilities()[1, r2, c2] == pytest.approx(before)  # the coarser cell keeps the evidence
    assert f.hits[1].sum() == 1


def test_visible_cells_stop_at_obstacles() -> None:
    g = _room()
    # Camera at cell (25, 20) looking along +x, 60 degrees wide: it sees the block's face, not behind it.
    xy = tuple(g.cell_to_world(np.array([[20, 25]]))[0])
    rows, cols = visible_cells(g, xy, 0.0, math.radians(60), 4.0)
    seen = set(zip(rows.tolist(), cols.tolist(), strict=True))
    assert (25, 45) in seen and (25, 50) in seen  # free floor and the block's near face
    assert (25, 55) not in seen and (25, 65) not in seen  # inside and behind the block
    assert (25, 10) not in seen  # behind the camera
    assert all(0 <= r < g.height and 0 <= c < g.width for r, c in seen)


def test_extract_objects_rectangles_and_description() -> None:
    g = _room()
    labelled = np.zeros((2, g.height, g.width), bool)
    labelled[0, 10:14, 10:20] = True
    labelled[0, 15, 10:20] = True  # one row gap: closing joins it
    labelled[0, 40, 40] = True  # a single cell: dropped as too small
    labelled[1, 30:33, 60:62] = True
    probs = np.where(labelled, 0.9, 0.1).astype(np.float32)
    m = extract_objects(labelled, probs, g, CLASSES, PostprocessConfig(closing_kernel_cells=3, min_area_cells=4))
    assert [(o.label, o.x, o.y, o.w, o.h) for o in m.objects] == [("sofa", 10, 10, 10, 6), ("chair", 60, 30, 2, 3)]
    sofa = m.objects[0]
    assert sofa.world_rect == pytest.approx((-1.0 + 0.5, -1.5 + 0.5, -1.0 + 1.0, -1.5 + 0.8))
    assert sofa.probability == pytest.approx(0.9)
    text = m.description()
    assert "resolution 0.05" in text and "1 sofa 10 10 10 6" in text and "2 chair 60 30 2 3" in text
    assert [o.id for o in m.query("chair")] == [2]


def test_bench_fusion_writes_json(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from click.testing import CliRunner

    from toolkit.cli.main import cli

    out = tmp_path / "f.json"
    r = CliRunner().invoke(cli, ["bench", "fusion", "--size", "300", "--classes", "3", "--frames", "5", "--out", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["visible_cells_per_frame"] > 100
    assert data["updates_per_s"] > 0


def test_cells_in_a_boxs_sector_get_no_miss_of_its_class() -> None:
    f = SemanticFusion(CLASSES)
    g = _room()
    f.set_grid(g)
    vis = (np.array([25, 25, 25]), np.array([40, 41, 42]))
    f.update([], vis, shielded=[(0, np.array([25 * g.width + 41]))])
    assert f.logodds[0, 25, 41] == pytest.approx(f.l0)  # shielded for the sofa
    assert f.logodds[0, 25, 42] < f.l0 and f.logodds[1, 25, 41] < f.l0  # but not elsewhere or for the chair


@pytest.mark.parametrize("on_miss", [True, False])
def test_the_geometric_channel_on_misses_is_a_switch(on_miss: bool) -> None:
    f = SemanticFusion(CLASSES, FusionConfig(geometry_on_miss=on_miss))
    f.set_grid(_room())
    f.update([], (np.array([25, 25]), np.array([40, 55])))  # a free cell and an obstacle cell
    free, obstacle = f.logodds[0, 25, 40] - f.l0, f.logodds[0, 25, 55] - f.l0
    assert free < 0 and obstacle < 0
    assert (abs(free - obstacle) > 0.1) == on_miss


def test_sector_cells_keep_the_view_between_the_bearings_and_within_reach() -> None:
    from toolkit.fusion import sector_cells

    d = np.zeros((100, 100), np.int8)
    g = OccupancyGrid(d, 0.05, (-2.5, -2.5, 0.0), "map", 0)
    vis = visible_cells(g, (0.0, 0.0), 0.0, math.radians(60), 2.0)
    lin = sector_cells(vis, g, (0.0, 0.0), (-0.1, 0.1), 1.5)
    rows, cols = lin // g.width, lin % g.width
    x, y = -2.5 + (cols + 0.5) * 0.05, -2.5 + (rows + 0.5) * 0.05
    assert len(lin) > 20
    assert np.all(np.hypot(x, y) <= 1.5) and np.all(np.abs(np.arctan2(y, x)) <= 0.1 + math.atan2(0.036, 0.05))
    ahead = (int((0 + 2.5) / 0.05), int((1.0 + 2.5) / 0.05))  # (row, col) 1 m straight ahead
    assert ahead[0] * g.width + ahead[1] in set(lin.tolist())
    other = sector_cells(vis, g, (0.0, 0.0), (0.4, 0.5), 1.5)
    far = set(lin[np.hypot(x, y) > 0.5].tolist())  # near the camera a cell spans a wide angle
    assert len(other) > 0 and len(far) > 10 and not far & set(other.tolist())


def test_seen_in_depth_compiled_equals_the_numpy_reference() -> None:
    """The numba loop keeps the same cells as numpy on random yawed grids, camera poses (some looking
    away, some tilted), image sizes and depth with holes and near and far surfaces."""
    from toolkit.fusion import seen_in_depth
    from toolkit.geometry import quat_from_yaw, transform_from_tq

    rng = np.random.default_rng(11)
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical axes of a camera looking along map +x
    kept = dropped = 0
    for trial in range(12):
        g = OccupancyGrid(np.zeros((70, 90), np.int8), 0.05, (-1.0, -2.0, float(rng.uniform(-0.8, 0.8))), "map", 0)
        tilt = np.array([[1, 0, 0], [0, math.cos(a := rng.uniform(-0.3, 0.3)), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        T = transform_from_tq([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0.0], quat_from_yaw(rng.uniform(-3.2, 3.2)))
        T[:3, :3] = T[:3, :3] @ base @ tilt
        T[2, 3] = rng.uniform(0.3, 1.2)
        h, w = (240, 320) if trial % 2 else (270, 480)
        K = np.array([[rng.uniform(200, 400), 0, w / 2 + 0.3], [0, rng.uniform(200, 400), h / 2 - 0.7], [0, 0, 1]])
        depth = rng.uniform(0.3, 4.0, (h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.25] = 0
        rows, cols = np.mgrid[0:70, 0:90]
        vis = (rows.ravel().astype(np.int64), cols.ravel().astype(np.int64))
        a = seen_in_depth(vis, g, T, K, depth, (0.3, 0.7), 0.15, backend="numba")
        b = seen_in_depth(vis, g, T, K, depth, (0.3, 0.7), 0.15, backend="numpy")
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        kept += len(a[0])
        dropped += len(vis[0]) - len(a[0])
    assert kept > 1000 and dropped > 1000
    with pytest.raises(ValueError, match="backend"):
        seen_in_depth(vis, g, T, K, depth, backend="cuda")


def test_seen_in_depth_drops_cells_behind_a_wall_below_the_image_or_in_holes() -> None:
    from toolkit.fusion import seen_in_depth

    g = OccupancyGrid(np.zeros((60, 100), np.int8), 0.05, (-0.5, -1.5, 0.0), "map", 0)
    # A camera 0.5 m above the floor at the map origin looking along +x (optical z = map x, x = -y, y = -z).
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T[2, 3] = 0.5
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    depth = np.full((240, 320), 2.0, np.float32)  # a wall 2 m ahead
    depth[:, 200:] = 0.0  # a hole on the right part of the image (map -y side)
    rows, cols = np.mgrid[0:60, 0:100]
    sr, sc = seen_in_depth((rows.ravel(), cols.ravel()), g, T, K, depth)
    x, y = -0.5 + (sc + 0.5) * 0.05, -1.5 + (sr + 0.5) * 0.05
    assert len(sr) > 50
    assert np.all(x <= 2.0 + 0.15 + 0.05)  # nothing behind the wall
    assert np.all(x > 0.3)  # the floor right in front of the camera is below the image
    assert np.all(y > -0.2 * x)  # the hole on the right hides its cells (column 200 is 40 px right of centre)
    near = np.any((np.abs(x - 1.0) < 0.03) & (np.abs(y) < 0.03))
    assert near  # 1 m straight ahead is seen
