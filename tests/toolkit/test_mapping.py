"""The map-building stage: cell maths through the grid (origins with a yaw), object segmentation and
footprints, instances that need several viewpoints, and a state that resumes to the identical map."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from toolkit.config import MappingConfig, PipelineConfig
from toolkit.errors import ConfigError, UsageError
from toolkit.fusion import move_layers, sector_cells, seen_in_depth, visible_cells
from toolkit.geometry import transform_from_tq
from toolkit.localise import footprint_cells, segment_object
from toolkit.map_rules import without_confusions, without_fragments, without_unsupported
from toolkit.mapping import (
    MapBuilder,
    _off_face,
    _unmeasured_strip,
    class_view_heights,
    known_window,
    min_tops,
    object_depths,
    stands_on,
)
from toolkit.records import Detections, Frame, OccupancyGrid
from toolkit.semantic_map import MapObject, ObjectSupport, SemanticMap

CLASSES = ("sofa", "chair")
# REP-103 optical frame in a body frame looking along +x (x forward, z up).
OPTICAL = np.array([-0.5, 0.5, -0.5, 0.5])
K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
W, H = 160, 120


def _grid(yaw: float = 0.0, origin: tuple[float, float] = (0.0, 0.0), size: int = 120, res: float = 0.05) -> OccupancyGrid:
    return OccupancyGrid(np.zeros((size, size), np.int8), res, (*origin, yaw), "map", 0)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def _camera(x: float, y: float, yaw: float, z: float = 0.45) -> np.ndarray:
    """``T_map_cam`` of a level camera at (x, y, z) looking along map heading ``yaw``."""
    from toolkit.geometry import quat_multiply

    return transform_from_tq([x, y, z], quat_multiply(_yaw_quat(yaw), OPTICAL))


def _wall_depth(T_map_cam: np.ndarray, plane_x: float, box: tuple[int, int, int, int], far: float = 6.0) -> np.ndarray:
    """Depth image of a camera looking at a vertical face at map ``x = plane_x`` inside ``box`` (pixels)
    and a far background elsewhere (floor rows below the horizon left out)."""
    depth = np.full((H, W), far, np.float32)
    R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_map = rays_cam @ R.T
    s = (plane_x - t[0]) / rays_map[..., 0]  # ray parameter = camera depth z (rays have z_cam = 1)
    x0, y0, x1, y1 = box
    depth[y0:y1, x0:x1] = s[y0:y1, x0:x1].astype(np.float32)
    return depth


def test_visibility_and_sectors_honour_a_yawed_origin() -> None:
    """The same room described by two grids, one with its origin turned by 30 degrees: the cells a
    camera sees are the same places in the world."""
    cam_xy, heading = (2.0, 1.0), 0.3
    results = []
    for yaw, origin in ((0.0, (0.0, -2.0)), (math.radians(30), (0.5, -2.5))):
        g = _grid(yaw, origin, size=160)
        rows, cols = visible_cells(g, cam_xy, heading, math.radians(60), 2.0)
        world = g.cell_to_world(np.stack([cols, rows], 1))
        # Every seen cell's centre lies inside the view cone (a cell of slack, a wide angle up close).
        d = world - np.array(cam_xy)
        dist = np.hypot(d[:, 0], d[:, 1])
        ang = np.abs(np.remainder(np.arctan2(d[:, 1], d[:, 0]) - heading + math.pi, 2 * math.pi) - math.pi)
        assert np.all(dist <= 2.0 + g.resolution_m)
        assert np.all(ang[dist > 0.5] <= math.radians(30) + 0.1)
        lin = sector_cells((rows, cols), g, cam_xy, (heading - 0.05, heading + 0.05), 1.5)
        sec = g.cell_to_world(np.stack([lin % g.width, lin // g.width], 1))
        results.append((len(world), sec))
    (n0, s0), (n1, s1) = results
    assert abs(n0 - n1) / n0 < 0.1  # same area of the world, in either grid
    # The narrow sector lies along the heading in both grids (cells up close subtend wide angles).
    for sec in (s0, s1):
        d = sec - np.array(cam_xy)
        off = np.arctan2(d[:, 1], d[:, 0]) - heading
        far = np.hypot(d[:, 0], d[:, 1]) > 0.5
        assert far.sum() > 10 and np.all(np.abs(off[far]) < 0.12)


def test_seen_in_depth_uses_the_grid_rotation() -> None:
    """Cells in front of a face 2 m ahead are seen, cells behind it are not, with a yawed grid."""
    g = _grid(math.radians(-40), (0.0, 0.0), size=200)
    T = _camera(3.0, 3.0, 0.0)
    depth = _wall_depth(T, 5.0, (0, 0, W, H))  # a face filling the image, 2 m ahead
    rows, cols = visible_cells(g, (3.0, 3.0), 0.0, 2 * math.atan(W / (2 * K[0, 0])), 4.0)
    sr, sc = seen_in_depth((rows, cols), g, T, K, depth)
    seen_x = g.cell_to_world(np.stack([sc, sr], 1))[:, 0]
    assert len(seen_x) > 50
    assert seen_x.max() <= 5.0 + 0.15 + g.resolution_m  # nothing behind the face (tolerance 0.15 m)
    assert seen_x.min() < 4.0


def test_move_layers_round_trips_through_a_yawed_grid() -> None:
    old = _grid(0.3, (1.0, -1.0), size=40)
    layer = np.zeros((1, 40, 40), np.float32)
    layer[0, 12, 25] = 5.0
    where = old.cell_to_world(np.array([[25, 12]]))[0]
    new = _grid(0.3, (0.0, -2.0), size=80)  # the same yaw, grown: a whole-cell shift
    moved = move_layers(layer, old, new, 0.0)
    c, r = new.world_to_cell(where[None])[0]
    assert moved[0, r, c] == 5.0 and moved.sum() == 5.0
    other = _grid(-0.2, (0.0, -2.0), size=80)  # another yaw: resampled, the value stays at its place
    resampled = move_layers(layer, old, other, 0.0)
    c2, r2 = other.world_to_cell(where[None])[0]
    near = resampled[0, r2 - 1 : r2 + 2, c2 - 1 : c2 + 2]
    assert near.max() == 5.0


def _cluttered(rng: np.random.Generator, yaw: float, size: int = 120) -> OccupancyGrid:
    """A grid of free, unknown and occupied cells (walls and blobs), seen through a cropped view."""
    data = rng.choice(np.array([0, -1, 100], np.int8), size=(size, size), p=[0.8, 0.1, 0.1])
    data[:, size // 2] = 100
    data[size // 3, :] = 100
    data[rng.integers(0, size, 40), rng.integers(0, size, 40)] = 0  # gaps in the walls
    full = OccupancyGrid(data, 0.05, (-1.3, 0.7, yaw))
    return full.crop(5, 9, size - 3, size - 11)  # a view: non-contiguous cells, moved origin


@pytest.mark.parametrize("yaw", [0.0, 0.4, -2.1])
def test_the_kernels_cast_and_march_the_same_cells_as_the_numpy_reference(yaw: float) -> None:
    rng = np.random.default_rng(7)
    g = _cluttered(rng, yaw)
    seen = marched = 0
    for _ in range(25):
        cam = tuple(g.cell_to_world(np.array([[rng.integers(-20, g.width + 20), rng.integers(-20, g.height + 20)]]))[0])
        heading, hfov, reach = rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 2.0), rng.uniform(0.5, 6.0)
        a = visible_cells(g, cam, heading, hfov, reach)
        b = visible_cells(g, cam, heading, hfov, reach, backend="numpy")
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        seen += len(a[0])
        centre = g.cell_to_world(np.array([[rng.integers(0, g.width), rng.integers(0, g.height)]]))[0]
        along = rng.uniform(-0.6, 0.6, 200)
        ang = rng.uniform(0, math.pi)
        pts = np.stack([centre[0] + along * math.cos(ang), centre[1] + along * math.sin(ang), np.full(200, 0.4)], 1) + rng.normal(
            0, 0.01, (200, 3)
        )
        depth = float(rng.uniform(0.1, 2.5))
        surf_a, behind_a = footprint_cells(pts, cam, depth, g)
        surf_b, behind_b = footprint_cells(pts, cam, depth, g, backend="numpy")
        assert np.array_equal(surf_a, surf_b) and np.array_equal(behind_a, behind_b)
        marched += len(behind_a)
    assert seen > 500 and marched > 500  # the comparisons above are not between empty sets
    with pytest.raises(ValueError, match="backend"):
        visible_cells(g, (0.5, 1.0), 0.0, 1.2, 4.0, backend="cuda")


def test_segment_object_drops_floor_and_the_wall_behind() -> None:
    T = _camera(0.0, 0.0, 0.0)
    rng = np.random.default_rng(0)
    chair = np.stack([rng.uniform(-0.2, 0.2, 300), rng.uniform(-0.3, 0.3, 300), rng.uniform(2.0, 2.4, 300)], 1)
    wall = np.stack([rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.5, 0.3, 400), rng.uniform(3.4, 3.45, 400)], 1)
    floor = np.stack([rng.uniform(-0.5, 0.5, 200), np.full(200, 0.44), rng.uniform(1.5, 3.0, 200)], 1)  # y down: z_map 0.01
    pts = np.concatenate([chair, wall, floor])
    central = np.zeros(len(pts), bool)
    central[:300] = True  # the box's centre lies on the chair, with some wall between its legs
    central[300:380] = True
    keep = segment_object(pts, T, central, depth_m=0.6)
    assert keep[:300].mean() > 0.95
    assert not keep[300:].any()


def test_a_class_seen_through_takes_the_nearest_mode_though_a_stronger_one_lies_behind() -> None:
    """A chair's back and legs (few points) in front of the desk it stands at (many): the default keeps
    the desk's stronger mode (an occluder must not win), a see-through class the chair's."""
    T = _camera(0.0, 0.0, 0.0)
    rng = np.random.default_rng(1)
    chair = np.stack([rng.uniform(-0.2, 0.2, 80), rng.uniform(-0.3, 0.3, 80), rng.uniform(1.9, 2.0, 80)], 1)
    desk = np.stack([rng.uniform(-0.5, 0.5, 320), rng.uniform(-0.3, 0.1, 320), rng.uniform(2.6, 2.7, 320)], 1)
    pts = np.concatenate([chair, desk])  # the chair holds 20 % of the central points, the desk 80 %
    default = segment_object(pts, T, None, depth_m=0.55)
    through = segment_object(pts, T, None, depth_m=0.55, relative=0.0)
    assert not default[:80].any() and default[80:].mean() > 0.95
    assert through[:80].all() and not through[80:].any()  # the desk lies 0.6 m behind, past the gap


def test_see_through_classes_reach_the_map_builder() -> None:
    cfg = PipelineConfig(mapping=MappingConfig(see_through_classes=["chair", "piano"]))  # a class the session lacks is left out
    assert MapBuilder(CLASSES, cfg)._see_through == {CLASSES.index("chair")}
    assert MapBuilder(CLASSES, PipelineConfig())._see_through == {CLASSES.index("chair")}  # the default
    assert MapBuilder(CLASSES, PipelineConfig(mapping=MappingConfig(see_through_classes=[])))._see_through == set()


def test_footprint_grows_away_from_the_camera_and_stops_at_a_wall() -> None:
    g = _grid(0.0, (0.0, 0.0), size=100)
    face = np.stack([np.full(50, 2.0), np.linspace(1.0, 2.0, 50), np.full(50, 0.4)], 1)  # a face at x = 2, y 1..2
    surface, behind = footprint_cells(face, (0.5, 1.5), 0.8, g)
    xy = g.cell_to_world(np.stack([behind % g.width, behind // g.width], 1))
    assert len(surface) >= 20
    assert xy[:, 0].min() >= 2.0 and xy[:, 0].max() <= 2.8 + g.resolution_m
    assert xy[:, 1].min() >= 1.0 - g.resolution_m and xy[:, 1].max() <= 2.0 + g.resolution_m
    walled = OccupancyGrid(g.data.copy(), g.resolution_m, g.origin_xy_yaw)
    walled.data[:, 50] = 100  # a wall at x = 2.5 .. 2.55
    _, behind_w = footprint_cells(face, (0.5, 1.5), 0.8, walled)
    xw = walled.cell_to_world(np.stack([behind_w % g.width, behind_w // g.width], 1))[:, 0]
    assert xw.max() < 2.5


def test_object_depths_parse_and_reject_bad_entries() -> None:
    d = object_depths(["sofa=0.9", "tv=0.2"], ("sofa", "chair"), 0.6)
    assert d.tolist() == [0.9, 0.6]
    with pytest.raises(ConfigError, match=r"mapping.object_depth_m: 'sofa:0.9'"):
        object_depths(["sofa:0.9"], ("sofa",), 0.6)


def _frame(
    index: int,
    cam: tuple[float, float, float],
    grid: OccupancyGrid,
    face_x: float = 3.0,
    box: tuple[int, int, int, int] = (50, 20, 110, 100),
) -> tuple[Frame, Detections]:
    T = _camera(*cam)
    depth = _wall_depth(T, face_x, box)
    frame = Frame(1000 + index, np.zeros((H, W, 3), np.uint8), depth, K, T, grid, index)
    dets = Detections(np.array([box], np.float32), np.array([0]), np.array([0.9], np.float32), np.zeros(1, bool), CLASSES)
    return frame, dets


def _cfg(**mapping: object) -> PipelineConfig:
    cfg = PipelineConfig()
    return dataclasses.replace(cfg, mapping=dataclasses.replace(MappingConfig(), **mapping), repair=cfg.repair)


@pytest.mark.parametrize("yaw", [0.0, 0.6])
def test_a_sofa_seen_from_several_places_is_mapped_where_it_stands(yaw: float) -> None:
    grid = _grid(yaw, (-1.0, -1.0) if yaw == 0 else (-0.5, -2.5), size=160)
    b = MapBuilder(CLASSES, _cfg())
    for i in range(12):
        frame, dets = _frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid)
        obs = b.observe(frame, dets)
        assert obs.observations[0].skipped is None and obs.observations[0].footprint_cells > 10
    smap = b.finish()
    assert [o.label for o in smap.objects] == ["sofa"]
    o = smap.objects[0]
    # The face is at x = 3; the sofa's typical depth (0.9 m) is behind it, away from the camera.
    assert 3.3 <= o.centre_m[0] <= 3.6
    if yaw == 0.0:  # with a turned grid the world rectangle bounds the turned cell rectangle
        x0, _, x1, _ = o.world_rect
        assert 2.85 <= x0 <= 3.1 and 3.6 <= x1 <= 4.05
    assert o.support is not None and o.support.frames == 12 and o.support.viewpoint_spread_m > 0.15


def _walled(yaw: float) -> OccupancyGrid:
    """A grid with a laser-seen face: occupied cells along x = 3.0 .. 3.05, y 0 .. 4."""
    grid = _grid(yaw, (-1.0, -1.0) if yaw == 0 else (-0.5, -2.5), size=160)
    cr = grid.world_to_cell(np.array([[3.02, y] for y in np.arange(0.0, 4.0, 0.01)]))
    grid.data[cr[:, 1], cr[:, 0]] = 100
    return grid


@pytest.mark.parametrize("yaw", [0.0, 0.6])
def test_a_box_without_measured_depth_is_placed_by_its_bearing_when_its_class_is_named(yaw: float) -> None:
    """The sofa of the test above, seen where the depth camera does not reach (its depth all 0): by
    default it is not localised; with ``mapping.bearing_classes`` its face is where the rays through
    the box meet the occupied cells, and the map holds it where depth would have put it."""
    grid = _walled(yaw)
    maps = {}
    for named in ([], ["sofa"]):
        b = MapBuilder(CLASSES, _cfg(bearing_classes=named))
        for i in range(12):
            frame, dets = _frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid)
            frame = dataclasses.replace(frame, depth_m=np.zeros_like(frame.depth_m))
            ob = b.observe(frame, dets).observations[0]
            assert (ob.skipped is None) == bool(named)
        maps[bool(named)] = b.finish()
    assert maps[False].objects == ()
    assert [o.label for o in maps[True].objects] == ["sofa"]
    o = maps[True].objects[0]
    assert 3.3 <= o.centre_m[0] <= 3.6  # the face at x = 3, the sofa's 0.9 m behind it
    assert abs(o.centre_m[1] - 1.28) < 0.25  # the box's bearings around the cameras' y (1.0 .. 1.55)


def test_the_part_of_a_box_beside_the_depth_view_gets_its_face_by_bearing() -> None:
    """Depth only on the box's right half (the depth camera's view ends at column 80): with the class
    named, the map object covers the left half's bearings too, unless the grid's face there lies
    farther than ``mapping.bearing_agree_m`` from the measured one (rays passing under a desk)."""
    widths = {}
    cases = (("off", {}, 3.02), ("whole boxes only", {"bearing_classes": ["sofa"]}, 3.02))
    cases += (("on", {"bearing_strip_classes": ["sofa"]}, 3.02), ("far", {"bearing_strip_classes": ["sofa"]}, 3.52))
    for case, named, wall_x in cases:
        grid = _grid(0.0, (-1.0, -1.0), size=160)
        cr = grid.world_to_cell(np.array([[wall_x, y] for y in np.arange(0.0, 4.0, 0.01)]))
        grid.data[cr[:, 1], cr[:, 0]] = 100
        b = MapBuilder(CLASSES, _cfg(**named))
        for i in range(12):
            frame, dets = _frame(i, (1.0, 1.25, 0.0), grid)  # from one place: the box's bearings alone give the width
            depth = frame.depth_m.copy()
            depth[:, :80] = 0.0
            b.observe(dataclasses.replace(frame, depth_m=depth), dets)
        (o,) = b.finish().objects
        widths[case] = o.world_rect[3] - o.world_rect[1]
    # The box spans 60 columns at 2 m: 0.6 m of wall; the measured half alone about 0.3 m.
    assert widths["off"] < 0.45 and 0.55 < widths["on"] < 0.8
    assert widths["far"] == widths["off"] == widths["whole boxes only"]


def test_a_strip_continues_a_slanted_face_along_its_line_not_at_its_range() -> None:
    """A long face seen at a slant (a cabinet along y = x + 1, seen from the origin): points further
    along its line are on it though farther from the camera; points 0.5 m behind it are not."""
    t = np.linspace(0.0, 1.0, 20)
    face = np.stack([1.0 + t, 2.0 + t], 1)
    along = np.stack([2.5 + t, 3.5 + t], 1)  # the same line, 1.4-2.8 m farther away
    behind = along + np.array([1.0, -1.0]) * 0.5 / math.sqrt(2)  # 0.5 m off the line
    assert np.all(_off_face(face, along, (0.0, 0.0)) < 1e-9)
    assert np.allclose(_off_face(face, behind, (0.0, 0.0)), 0.5)
    # A face too short to have a direction: the range from the camera decides.
    point = np.array([[2.0, 0.0]])
    assert _off_face(point, np.array([[0.0, 3.0], [0.0, 2.4]]), (0.0, 0.0)) == pytest.approx([1.0, 0.4])


def test_the_unmeasured_strip_of_a_box_is_its_widest_run_of_bare_columns() -> None:
    depth = np.ones((H, W), np.float32)
    depth[:, :60] = 0.0
    depth[:, 100:104] = 0.0  # a thin gap inside the view is no strip
    assert _unmeasured_strip(depth, np.array([40.0, 20.0, 120.0, 100.0]), 0.1).tolist() == [40.0, 20.0, 60.0, 100.0]
    assert _unmeasured_strip(depth, np.array([50.0, 20.0, 120.0, 100.0]), 0.1) is None  # 10 of 70 columns
    assert _unmeasured_strip(depth, np.array([70.0, 20.0, 150.0, 100.0]), 0.1) is None
    sparse = depth.copy()
    sparse[::20, :60] = 1.0  # one row in 20 measured: under the 10 % share, still bare
    assert _unmeasured_strip(sparse, np.array([40.0, 20.0, 120.0, 100.0]), 0.1) is not None
    assert _unmeasured_strip(sparse, np.array([40.0, 20.0, 120.0, 100.0]), 0.02) is None


def test_one_viewpoint_is_not_enough_when_a_spread_is_asked_for() -> None:
    grid = _grid(0.0, (-1.0, -1.0), size=160)
    b = MapBuilder(CLASSES, _cfg(min_viewpoint_spread_m=0.15))
    for i in range(12):
        b.observe(*_frame(i, (1.0, 1.0, 0.0), grid))  # the robot stands still
    assert b.finish().objects == ()
    lax = MapBuilder(CLASSES, _cfg())  # the default asks for no spread (it dropped true objects seen from one stop)
    for i in range(12):
        lax.observe(*_frame(i, (1.0, 1.0, 0.0), grid))
    assert len(lax.finish().objects) == 1


def test_a_box_only_propagated_or_seen_in_few_frames_is_not_an_object() -> None:
    grid = _grid(0.0, (-1.0, -1.0), size=160)
    few = MapBuilder(CLASSES, _cfg())
    for i in range(4):  # fewer frames than mapping.min_frames (6)
        few.observe(*_frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid))
    assert few.finish().objects == ()
    carried = MapBuilder(CLASSES, _cfg())
    for i in range(12):
        frame, dets = _frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid)
        if i >= 2:  # two fresh detections, then only MGP's copies: below mapping.min_detected (3)
            dets = Detections(dets.boxes_xyxy, dets.labels, dets.scores, np.ones(1, bool), CLASSES)
        carried.observe(frame, dets)
    assert carried.finish().objects == ()
    assert carried.support(0, carried.fusion.labelled()[0]).detected == 2


def test_an_object_of_weakly_scored_detections_is_not_emitted_under_a_mean_score_rule() -> None:
    grid = _grid(0.0, (-1.0, -1.0), size=160)

    def build(cfg: PipelineConfig, score: float) -> MapBuilder:
        b = MapBuilder(CLASSES, cfg)
        for i in range(12):
            frame, dets = _frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid)
            b.observe(frame, dataclasses.replace(dets, scores=np.array([score - 0.01 * (i % 3)], np.float32)))
        return b

    weak = build(_cfg(min_mean_score=0.6), 0.6)  # scores 0.60, 0.59, 0.58: mean 0.59
    assert weak.finish().objects == ()
    assert weak.support(0, weak.fusion.labelled()[0]).mean_score == pytest.approx(0.59, abs=1e-6)
    assert len(build(_cfg(min_mean_score=0.6), 0.62).finish().objects) == 1  # mean 0.61
    assert len(build(_cfg(), 0.6).finish().objects) == 1  # the rule is off by default
    o = build(_cfg(), 0.6).finish().objects[0]
    assert o.support is not None and o.support.mean_score == pytest.approx(0.59, abs=1e-6)


def _seen_then_missed(cfg: PipelineConfig, missed: int, *, detector_ran: bool = True, complete: bool = True) -> MapBuilder:
    """A sofa detected in 12 frames, then ``missed`` frames with it in view and no box."""
    grid = _grid(0.0, (-1.0, -1.0), size=160)
    b = MapBuilder(CLASSES, cfg)
    for i in range(12):
        b.observe(*_frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid))
    for i in range(12, 12 + missed):
        frame, _ = _frame(i, (1.0, 1.6, 0.0), grid)
        b.observe(frame, Detections.empty(CLASSES), detector_ran=detector_ran, complete=complete)
    return b


def test_an_object_the_detector_rarely_finds_when_it_looks_is_not_emitted() -> None:
    # Few misses: the Bayes update keeps the cells, and the detection rate is 12 / 15.
    kept = _seen_then_missed(_cfg(min_detection_rate=0.5), 3).finish()
    assert [o.label for o in kept.objects] == ["sofa"]
    support = kept.objects[0].support
    assert support is not None and support.looked == 15 and support.detected == 12
    # Many looks without a detection: 12 / 60 is under a rate of 0.25 ...
    rare = _seen_then_missed(_cfg(min_detection_rate=0.25, min_frames=1), 48, complete=False)
    assert rare.finish().objects == ()
    # ... while the same frames with the rule off keep it (no misses reached its cells: incomplete frames)
    lax = _seen_then_missed(_cfg(min_detection_rate=0.0, min_frames=1), 48, complete=False)
    assert [o.label for o in lax.finish().objects] == ["sofa"]
    assert lax.finish().objects[0].support.looked == 60  # type: ignore[union-attr]
    # Frames the detector did not run on are not looks.
    skipped = _seen_then_missed(_cfg(min_detection_rate=0.25), 48, detector_ran=False, complete=False)
    assert [o.label for o in skipped.finish().objects] == ["sofa"]
    assert skipped.finish().objects[0].support.looked == 12  # type: ignore[union-attr]


def test_frames_without_a_whole_detection_set_give_no_misses() -> None:
    looked = _seen_then_missed(_cfg(), 40)
    idle = _seen_then_missed(_cfg(), 40, detector_ran=False, complete=False)
    lo_looked, lo_idle = looked.fusion.logodds[0], idle.fusion.logodds[0]
    assert lo_idle.max() > 0 and (lo_looked < lo_idle - 1e-6).any()  # misses lowered the looked-at cells
    assert np.array_equal(lo_idle, _seen_then_missed(_cfg(), 0).fusion.logodds[0])  # and nothing else did


def _fusion_cfg(**fusion: object) -> PipelineConfig:
    cfg = _cfg()
    return dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, **fusion))


def test_class_view_heights_parse_and_reject_bad_entries() -> None:
    got = class_view_heights(["chair=0.9", "tv=1.0", "chair=1.2", "bed=0.4"], ("sofa", "chair", "bed"))
    assert got == {1: (0.9, 1.2), 2: (0.4,)}  # tv is not a class of this session: left out
    for bad in ("chair", "chair=high", "chair=-0.1", "chair=nan"):
        with pytest.raises(ConfigError, match=rf"fusion.class_view_heights_m: '{bad}' is not class=height"):
            class_view_heights([bad], ("chair",))


def test_a_class_with_its_own_view_heights_takes_its_misses_there() -> None:
    default = _seen_then_missed(_cfg(), 40)
    # The default heights named as the sofa's own: the same cells, the same map, bit for bit.
    same = _seen_then_missed(_fusion_cfg(class_view_heights_m=["sofa=0.3", "sofa=0.7"]), 40)
    assert np.array_equal(same.fusion.logodds, default.fusion.logodds)
    # At 5 m no cell centre is ever in the image: the sofa gets no miss at all, in the 40 frames
    # without a box or beside its boxes, while the chair keeps the default heights' misses.
    high = _seen_then_missed(_fusion_cfg(class_view_heights_m=["sofa=5.0"]), 40)
    never = _seen_then_missed(_fusion_cfg(class_view_heights_m=["sofa=5.0"]), 0)
    assert np.array_equal(high.fusion.logodds[0], never.fusion.logodds[0])
    assert (high.fusion.logodds[0] > default.fusion.logodds[0] + 1e-6).any()
    assert np.array_equal(high.fusion.logodds[1], default.fusion.logodds[1])
    assert (default.fusion.logodds[1] < 0).any()  # the chair's layer did get misses
    assert [o.label for o in high.finish().objects] == ["sofa"]


def _two_faces(index: int, grid: OccupancyGrid, both: bool = True) -> tuple[Frame, Detections]:
    """A camera 4 m from a face at x = 5 that two sofa boxes share side by side (2.4 m of face, the
    boxes 2 px apart, so their footprints make one region); ``both=False``: the right box only."""
    T = _camera(1.0, 1.0 + 0.03 * index, 0.0)
    depth = _wall_depth(T, 5.0, (20, 20, 140, 100))
    frame = Frame(1000 + index, np.zeros((H, W, 3), np.uint8), depth, K, T, grid, index)
    boxes = [(20, 20, 79, 100), (81, 20, 140, 100)] if both else [(81, 20, 140, 100)]
    n = len(boxes)
    dets = Detections(np.array(boxes, np.float32), np.zeros(n, np.int64), np.full(n, 0.9, np.float32), np.zeros(n, bool), CLASSES)
    return frame, dets


@pytest.mark.parametrize("yaw", [0.0, 0.5])
def test_a_region_two_boxes_share_in_many_frames_is_split_when_longer_than_one_object(yaw: float) -> None:
    grid = _grid(yaw, (-1.0, -2.0) if yaw == 0 else (0.0, -3.0), size=160)

    def mapped(frames: int = 12, partner: int = 12, **mapping: object) -> SemanticMap:
        b = MapBuilder(CLASSES, _cfg(**mapping))
        for i in range(frames):
            b.observe(*_two_faces(i, grid, both=i < partner))
        return b.finish()

    one = mapped(split_min_frames=0)
    assert [o.label for o in one.objects] == ["sofa"]  # the two footprints touch: one region
    # 2.4 m of face is one sofa by default (a sofa can be 2.6 m long) ...
    assert mapped() == one
    # ... and two objects of a class no longer than 1.8 m, one on each box's side.
    two = mapped(split_longer_than_m=["sofa=1.8"])
    assert [o.label for o in two.objects] == ["sofa", "sofa"]
    ys = sorted(o.centre_m[1] for o in two.objects)
    lo, hi = sorted((1.0 + 0.165 - 0.6, 1.0 + 0.165 + 0.6))  # the boxes' centres, 0.6 m either side of the camera's mean y
    assert abs(ys[0] - lo) < 0.3 and abs(ys[1] - hi) < 0.3 and ys[1] - ys[0] > 0.8
    assert sum(o.cells for o in two.objects) <= sum(o.cells for o in one.objects)
    with pytest.raises(ConfigError, match=r"mapping.split_longer_than_m: 'sofa' is not class=length"):
        MapBuilder(CLASSES, _cfg(split_longer_than_m=["sofa"]))
    # A split loses no object: with the right box in 5 frames its half is no object of its own
    # (mapping.min_frames 6), so the region stays whole.
    whole = mapped(partner=5, split_min_frames=0)
    kept = mapped(partner=5, split_longer_than_m=["sofa=1.8"])
    assert len(kept.objects) == 1 and kept.objects[0].cells == whole.objects[0].cells
    # Two boxes in fewer than split_min_frames frames say nothing.
    assert len(mapped(partner=4, split_longer_than_m=["sofa=1.8"]).objects) == 1
    # Resuming keeps the boxes the split needs.
    first = MapBuilder(CLASSES, _cfg(split_longer_than_m=["sofa=1.8"]))
    for i in range(9):  # the 3 frames after the resume alone would not split it
        first.observe(*_two_faces(i, grid))
    again = MapBuilder(CLASSES, _cfg(split_longer_than_m=["sofa=1.8"]))
    again.restore({k: np.array(v) for k, v in first.state().items()})
    for i in range(9, 12):
        again.observe(*_two_faces(i, grid))
    assert again.finish() == two


def test_two_regions_of_one_object_that_boxes_never_saw_apart_are_joined() -> None:
    """One box a frame on a face whose depth has a 20 px hole in the middle (4 cells at 2 m): the
    face's two halves make two regions of one instance, and they are one object."""
    grid = _grid(0.3, (-1.0, -2.0), size=160)

    def mapped(**mapping: object) -> SemanticMap:
        b = MapBuilder(CLASSES, _cfg(**mapping))
        for i in range(12):
            frame, dets = _frame(i, (1.0, 1.0, 0.0), grid, box=(20, 20, 140, 100))
            holed = frame.depth_m.copy()
            holed[:, 70:90] = 0.0
            frame = dataclasses.replace(frame, depth_m=holed)
            b.observe(frame, dets)
        return b.finish()

    apart = mapped(join_one_object=False)
    assert [o.label for o in apart.objects] == ["sofa", "sofa"]
    assert {o.support.instances for o in apart.objects if o.support is not None} == {(0,)}
    one = mapped()
    assert [o.label for o in one.objects] == ["sofa"]
    o = one.objects[0]
    assert o.cells == sum(p.cells for p in apart.objects)
    assert all(o.x <= p.x and p.x + p.w <= o.x + o.w and o.y <= p.y and p.y + p.h <= o.y + o.h for p in apart.objects)
    # Not when the two would be longer than one object of the class can be.
    assert len(mapped(split_longer_than_m=["sofa=0.8"]).objects) == 2


def test_a_join_that_would_shrink_the_object_to_a_hot_spot_is_refused() -> None:
    """The face's right part (30 px of 120) is also boxed alone in 40 more frames: joined, the core
    (cells observed at least 30 % as often as the most observed one) would be that part alone,
    smaller than the left part's core, so the two stay apart."""
    grid = _grid(0.0, (-1.0, -2.0), size=160)

    def mapped(extra: int) -> SemanticMap:
        b = MapBuilder(CLASSES, _cfg())
        for i in range(12 + extra):
            box = (20, 20, 140, 100) if i < 12 else (112, 20, 140, 100)
            frame, dets = _frame(i, (1.0, 1.0, 0.0), grid, box=(20, 20, 140, 100))
            holed = frame.depth_m.copy()
            holed[:, 90:110] = 0.0
            frame = dataclasses.replace(frame, depth_m=holed)
            b.observe(frame, dataclasses.replace(dets, boxes_xyxy=np.array([box], np.float32)))
        return b.finish()

    assert len(mapped(0).objects) == 1  # evenly observed: joined
    apart = mapped(40)
    assert [o.label for o in apart.objects] == ["sofa", "sofa"]
    assert {o.support.instances for o in apart.objects if o.support is not None} == {(0,)}


def test_state_restores_to_the_identical_map() -> None:
    grid = _grid(0.4, (-0.5, -2.5), size=160)
    full = MapBuilder(CLASSES, _cfg())
    for i in range(10):
        full.observe(*_frame(i, (1.0, 1.0 + 0.06 * i, 0.0), grid))
    first = MapBuilder(CLASSES, _cfg())
    for i in range(5):
        first.observe(*_frame(i, (1.0, 1.0 + 0.06 * i, 0.0), grid))
    saved = {k: np.array(v) for k, v in first.state().items()}
    again = MapBuilder(CLASSES, _cfg())
    again.restore(saved)
    for i in range(5, 10):
        again.observe(*_frame(i, (1.0, 1.0 + 0.06 * i, 0.0), grid))
    assert np.array_equal(full.fusion.logodds, again.fusion.logodds)
    assert full.finish() == again.finish()


def _padded(grid: OccupancyGrid, pad: int) -> OccupancyGrid:
    """``grid`` in the middle of a canvas of unknown cells ``pad`` cells wider on every side, as a
    SLAM node publishing a fixed 4000 x 4000 canvas does: the same world cells, another origin."""
    data = np.pad(grid.data, pad, constant_values=-1)
    x, y = grid.cell_to_world(np.array([[-pad - 0.5, -pad - 0.5]]))[0]
    return OccupancyGrid(data, grid.resolution_m, (float(x), float(y), grid.origin_xy_yaw[2]), grid.frame_id, grid.stamp_ns)


def test_crop_keeps_every_cell_where_it_is_in_the_world() -> None:
    g = _grid(0.6, (-0.5, -2.5), size=100)
    sub = g.crop(20, 30, 60, 90)
    assert (sub.height, sub.width) == (40, 60)
    cells = np.array([[0, 0], [59, 39], [7, 11]])
    assert np.allclose(sub.cell_to_world(cells), g.cell_to_world(cells + np.array([30, 20])))
    assert np.array_equal(g.world_to_cell(sub.cell_to_world(cells)), cells + np.array([30, 20]))
    with pytest.raises(ValueError, match="crop rows"):
        g.crop(0, 0, 101, 10)


def test_the_known_window_grows_by_the_margin_in_whole_metres_and_never_shrinks() -> None:
    canvas = _padded(_grid(0.0, (0.0, 0.0), size=60), 400)  # 860 cells, 60 of them known
    win = known_window(canvas, 2.0)
    # 60 known cells from 400 on; 2 m = 40 cells on each side, then whole metres (20 cells): 360..500.
    assert (win.height, win.width) == (140, 140)
    assert np.allclose(win.cell_to_world(np.array([[40, 40]])), canvas.cell_to_world(np.array([[400, 400]])))
    assert (win.data[40:100, 40:100] == 0).all() and (win.data[:40] == -1).all()
    # A later map that knows less (a SLAM reset) keeps the window the map was built on so far.
    smaller = OccupancyGrid(np.full_like(canvas.data, -1), canvas.resolution_m, canvas.origin_xy_yaw)
    smaller.data[430:440, 430:440] = 0
    assert known_window(smaller, 2.0, win).data.shape == (140, 140)
    assert known_window(smaller, 2.0).data.shape == (100, 100)  # without it: 10 cells + 2 x 40, to whole metres (380..480)
    assert known_window(canvas, -1.0) is canvas  # negative margin: the whole grid
    assert known_window(OccupancyGrid(np.full((50, 50), -1, np.int8), 0.05), 2.0).data.shape == (50, 50)  # nothing known


@pytest.mark.parametrize("yaw", [0.0, 0.6])
def test_a_big_canvas_of_unknown_cells_gives_the_same_map_on_small_layers(yaw: float) -> None:
    small = _grid(yaw, (-1.0, -1.0) if yaw == 0 else (-0.5, -2.5), size=160)
    maps = []
    for grid in (small, _padded(small, 1000)):
        b = MapBuilder(CLASSES, _cfg())
        for i in range(12):
            b.observe(*_frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid))
        assert b.grid is not None and b.grid.height <= 160 + 2 * 40 + 20 and b.fusion.logodds.shape[1] == b.grid.height
        maps.append(b.finish())
    a, c = maps
    assert [o.label for o in a.objects] == [o.label for o in c.objects] == ["sofa"]
    assert np.allclose(a.objects[0].world_rect, c.objects[0].world_rect, atol=1e-6)
    assert a.objects[0].cells == c.objects[0].cells


def test_a_frame_without_pose_is_refused() -> None:
    frame, dets = _frame(0, (1.0, 1.0, 0.0), _grid())
    with pytest.raises(UsageError, match=r"frame 0 .*needs a pose and an occupancy grid"):
        MapBuilder(CLASSES).observe(dataclasses.replace(frame, T_map_cam=None), dets)


def _map_object(
    i: int, label: str, rect: tuple[int, int, int, int], support: ObjectSupport, cells: int | None = None
) -> MapObject:
    """A map object for the map rules: its cell rectangle ``(x, y, w, h)``, its support, and as many
    cells as the rectangle holds unless told."""
    x, y, w, h = rect
    return MapObject(i, label, x, y, w, h, (0.0, 0.0, 0.1, 0.1), 0.9, w * h if cells is None else cells, 1, 0, None, support)


def test_regions_holding_one_instance_become_one_object() -> None:
    def obj(i: int, label: str, cells: int, instances: tuple[int, ...]) -> MapObject:
        return _map_object(i, label, (0, 0, 1, 1), ObjectSupport(9, 3, 0.0, instances), cells)

    smap = SemanticMap(
        (
            obj(1, "sofa", 40, (0,)),
            obj(2, "sofa", 800, (0, 2)),
            obj(3, "chair", 30, (0,)),
            obj(4, "sofa", 50, (5,)),
            obj(5, "sofa", 700, (2,)),
        ),
        0.05,
        (0.0, 0.0, 0.0),
        10,
        10,
    )
    out = without_fragments(smap, 0.3)
    # The small sofa piece of instance 0 goes; the chair (another class), the sofa of another
    # instance and the sofa of similar size sharing instance 2 (two sofas side by side) stay.
    assert [(o.id, o.label, o.cells) for o in out.objects] == [
        (1, "sofa", 800),
        (2, "chair", 30),
        (3, "sofa", 50),
        (4, "sofa", 700),
    ]


def test_an_object_inside_a_much_better_seen_object_of_another_class_is_a_confusion() -> None:
    def obj(i: int, label: str, rect: tuple[int, int, int, int], frames: int) -> MapObject:
        return _map_object(i, label, rect, ObjectSupport(frames, 3, 0.0, ()))

    chair = obj(1, "chair", (20, 8, 19, 29), 241)
    smap = SemanticMap(
        (
            chair,
            obj(2, "cabinet", (20, 14, 10, 17), 11),  # inside the chair, 11 frames against 241: goes
            obj(3, "cabinet", (35, 30, 10, 10), 11),  # only 16 % inside: stays
            obj(4, "desk", (22, 10, 8, 8), 200),  # inside, but seen nearly as often: stays
            obj(5, "tv", (24, 12, 6, 4), 10),  # a tv stands on things: never compared
            obj(6, "chair", (35, 9, 3, 3), 5),  # the same class (fragments are another rule): stays
        ),
        0.05,
        (0.0, 0.0, 0.0),
        100,
        100,
    )
    out = without_confusions(smap, 0.3, 0.5, ("tv",))
    assert [(o.id, o.label, o.x) for o in out.objects] == [
        (1, "chair", 20),
        (2, "cabinet", 35),
        (3, "desk", 22),
        (4, "tv", 24),
        (5, "chair", 35),
    ]
    assert without_confusions(smap, 0.0, 0.5, ("tv",)) == smap  # 0 keeps all
    # Without the stacking exemption the tv, inside the chair and seen in 10 frames, goes too.
    assert "tv" not in [o.label for o in without_confusions(smap, 0.3, 0.5, ()).objects]
    # The weaker object goes whichever way round the two are listed.
    rev = dataclasses.replace(smap, objects=smap.objects[::-1])
    assert sorted(o.label for o in without_confusions(rev, 0.3, 0.5, ("tv",)).objects) == sorted(o.label for o in out.objects)


def test_a_tv_on_no_desk_or_cabinet_needs_a_high_mean_score() -> None:
    def obj(i: int, label: str, rect: tuple[int, int, int, int], mean_score: float) -> MapObject:
        return _map_object(i, label, rect, ObjectSupport(50, 40, 0.0, (), 100, mean_score * 40))

    smap = SemanticMap(
        (
            obj(1, "desk", (10, 10, 20, 10), 0.9),
            obj(2, "tv", (14, 12, 8, 3), 0.6),  # on the desk: stays, however weak
            obj(3, "chair", (50, 50, 10, 10), 0.9),
            obj(4, "tv", (52, 52, 6, 3), 0.7),  # on a chair's back, weakly: goes
            obj(5, "tv", (80, 5, 8, 2), 0.93),  # on a wall, found surely: stays
            obj(6, "tv", (27, 18, 10, 4), 0.7),  # 3 of its 10 columns x 2 of 4 rows on the desk: 15 %, goes
        ),
        0.05,
        (0.0, 0.0, 0.0),
        100,
        100,
    )
    out = without_unsupported(smap, stands_on(["tv=desk,cabinet"]), 0.3, 0.85)
    assert [(o.id, o.label, o.x) for o in out.objects] == [(1, "desk", 10), (2, "tv", 14), (3, "chair", 50), (4, "tv", 80)]
    assert without_unsupported(smap, stands_on(["tv=desk,cabinet"]), 0.3, 0.0) == smap  # 0 keeps all
    assert without_unsupported(smap, {}, 0.3, 0.85) == smap
    # A chair is a support when the config says so.
    assert len(without_unsupported(smap, stands_on(["tv=desk,chair"]), 0.3, 0.85).objects) == 5
    # A lower overlap lets the tv hanging off the desk's corner stay.
    assert len(without_unsupported(smap, stands_on(["tv=desk"]), 0.1, 0.85).objects) == 5


def test_a_tv_on_a_desk_must_rise_above_it() -> None:
    """A screen on a desk reaches well above the desk's top; a chair's back in front of the desk,
    called a tv, barely does."""

    def obj(i: int, label: str, rect: tuple[int, int, int, int], top: float | None, score: float = 0.95) -> MapObject:
        tops = (0.0, 0) if top is None else (top * 20, 20)
        return _map_object(i, label, rect, ObjectSupport(50, 40, 0.0, (), 100, score * 40, *tops))

    objects = (
        obj(1, "desk", (10, 10, 20, 10), 0.72),
        obj(2, "tv", (14, 12, 8, 3), 1.15),  # a monitor: 0.43 m above the desk's top, stays
        obj(3, "tv", (22, 16, 6, 4), 0.90),  # a chair's back: 0.18 m above it, goes, however sure
        obj(4, "cabinet", (40, 10, 12, 6), 0.45),
        obj(5, "tv", (42, 11, 8, 3), 0.70),  # 0.25 m above the low cabinet: goes
        obj(6, "tv", (44, 12, 4, 2), None),  # no height known: stays
        obj(7, "cabinet", (60, 10, 10, 6), None),
        obj(8, "tv", (62, 11, 6, 3), 0.80),  # on a cabinet of unknown height: stays
        obj(9, "tv", (80, 5, 8, 2), 1.40, 0.93),  # on a wall, found surely: stays (no support to compare with)
    )
    smap = SemanticMap(objects, 0.05, (0.0, 0.0, 0.0), 100, 100)
    out = without_unsupported(smap, stands_on(["tv=desk,cabinet"]), 0.3, 0.85, 0.3)
    assert [o.x for o in out.objects] == [10, 14, 40, 44, 60, 62, 80]
    assert [o.id for o in out.objects] == list(range(1, 8))
    assert without_unsupported(smap, stands_on(["tv=desk,cabinet"]), 0.3, 0.85, 0.0) == smap  # 0 is off
    assert len(without_unsupported(smap, stands_on(["tv=desk,cabinet"]), 0.3, 0.0, 0.2).objects) == 8  # only 0.18 goes
    # Lying on two supports, the tv is compared with the one it lies most inside.
    two = SemanticMap(
        (obj(1, "desk", (10, 10, 20, 10), 0.72), obj(2, "cabinet", (25, 10, 10, 10), 0.40), obj(3, "tv", (20, 12, 8, 3), 0.95)),
        0.05,
        (0.0, 0.0, 0.0),
        100,
        100,
    )  # 5 of its 8 columns on the desk (0.23 above), 3 on the cabinet (0.55 above)
    assert [o.label for o in without_unsupported(two, stands_on(["tv=desk,cabinet"]), 0.3, 0.85, 0.3).objects] == [
        "desk",
        "cabinet",
    ]


def test_the_map_builder_drops_a_weak_tv_standing_on_nothing_unless_told_not_to() -> None:
    classes = ("chair", "tv")
    grid = _grid(0.0, (-1.0, -1.0), size=160)
    kept = {}
    for min_score in (0.85, 0.0):
        b = MapBuilder(classes, _cfg(unsupported_min_score=min_score))
        for i in range(12):
            frame, _ = _frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid)
            tv = Detections(
                np.array([(50, 20, 110, 100)], np.float32), np.array([1]), np.array([0.6], np.float32), np.zeros(1, bool), classes
            )
            b.observe(frame, tv)
        kept[min_score] = [o.label for o in b.finish().objects]
    assert kept == {0.85: [], 0.0: ["tv"]}


def test_an_object_whose_points_stay_lower_than_its_class_reaches_is_not_emitted() -> None:
    """A face 2 m ahead of a camera at 0.45 m: rows 20-100 span 0.05-0.85 m of height, rows 60-100
    only 0.05-0.45 m (a bed's side, say). ``mapping.min_top_m`` asks a sofa to reach 0.5 m."""
    grid = _grid(0.0, (-1.0, -1.0), size=160)

    def build(cfg: PipelineConfig, box: tuple[int, int, int, int]) -> MapBuilder:
        b = MapBuilder(CLASSES, cfg)
        for i in range(12):
            b.observe(*_frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid, box=box))
        return b

    tall, low = (50, 20, 110, 100), (50, 60, 110, 100)
    high = build(_cfg(min_top_m=["sofa=0.5"], low_min_score=0.95), tall)
    s = high.support(0, high.fusion.labelled()[0])
    assert s.top_count == 12 and s.top_m is not None and 0.7 < s.top_m < 0.85  # the 90th percentile of 0.05-0.85 m
    assert [o.label for o in high.finish().objects] == ["sofa"]
    lower = build(_cfg(min_top_m=["sofa=0.5"], low_min_score=0.95), low)  # the boxes score 0.9
    s = lower.support(0, lower.fusion.labelled()[0])
    assert s.top_m is not None and 0.35 < s.top_m < 0.45
    assert lower.finish().objects == ()
    # Found surely (0.9, over mapping.low_min_score's 0.85), it stays: its top may have been hidden.
    assert len(build(_cfg(min_top_m=["sofa=0.5"]), low).finish().objects) == 1
    # A class the rule does not name (chair here), or the rule off: emitted, with its height on record.
    assert len(build(_cfg(min_top_m=["chair=0.5"], low_min_score=0.95), low).finish().objects) == 1
    kept = build(_cfg(min_top_m=[]), low).finish()
    o = kept.objects[0]
    assert o.support is not None and o.support.top_m == pytest.approx(s.top_m)
    # semantic_map.json gives it as top_m (mm), and reading the file back keeps it.
    doc = json.loads(kept.as_json())
    assert doc["objects"][0]["top_m"] == round(s.top_m, 3)
    back = SemanticMap.from_json(doc).objects[0].support
    assert back is not None and back.top_m == pytest.approx(s.top_m, abs=5e-4)
    # The paper's one point per box segments no points, so it records no height (and gets no verdict).
    paper = build(_cfg(extent=False, min_top_m=["sofa=0.5"]), low)
    s = paper.support(0, paper.fusion.labelled()[0])
    assert s.frames > 0 and s.top_count == 0 and s.top_m is None


@pytest.mark.parametrize("n", [1, 2, 7, 400])
def test_the_box_height_quantile_is_numpys(n: int) -> None:
    from toolkit.localise import quantile

    values = np.random.default_rng(n).normal(0.7, 0.2, n)
    for q in (0.0, 0.05, 0.5, 0.9, 1.0):
        assert quantile(values, q) == pytest.approx(float(np.quantile(values, q)), abs=1e-12)


def test_the_raw_depth_share_counts_what_numpy_counts() -> None:
    """Counted on the bits of a float32 image: -0.0 is no depth, NaN and negatives are (as np.count_nonzero has it)."""
    from toolkit.mapping import _raw_fraction

    depth = np.random.default_rng(3).uniform(0.5, 4.0, (60, 80)).astype(np.float32)
    depth[::3, ::2] = 0.0
    depth[1::7, 1::5] = -0.0
    depth[2, 2:9] = np.nan
    depth[4, 4] = -1.0
    depth[5, 5] = np.float32(1e-45)  # the smallest subnormal is not zero
    for box in ((0, 0, 80, 60), (3.2, 1.5, 41.7, 33.9), (70, 50, 200, 200), (10, 10, 10, 20)):
        x0, y0, x1, y1 = box
        c0, r0, c1, r1 = max(0, int(x0)), max(0, int(y0)), min(80, math.ceil(x1)), min(60, math.ceil(y1))
        want = np.count_nonzero(depth[r0:r1, c0:c1]) / max(1, (r1 - r0) * (c1 - c0)) if c1 > c0 and r1 > r0 else 0.0
        assert _raw_fraction(depth, np.array(box, np.float32)) == want
        assert _raw_fraction(depth.astype(np.float64), np.array(box, np.float32)) == want


def test_min_tops_parse_and_reject_bad_entries() -> None:
    assert min_tops(["desk=0.6", "tv=1.0"], ("sofa", "desk")).tolist() == [0.0, 0.6]
    for bad in ("desk", "desk=", "desk=-0.1", "desk=high", "desk=nan"):
        with pytest.raises(ConfigError, match=r"mapping.min_top_m: .* is not class=height"):
            min_tops([bad], ("desk",))


def test_stands_on_entries_parse_and_reject_bad_ones() -> None:
    assert stands_on(["tv=desk, cabinet", "lamp=desk"]) == {"tv": {"desk", "cabinet"}, "lamp": {"desk"}}
    for bad in ("tv", "tv=", "=desk", "tv=desk,"):
        with pytest.raises(ConfigError, match=r"mapping.stands_on: "):
            stands_on([bad])


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0])
def test_map_picture_turns_the_grid_by_its_origin_yaw(yaw_deg: float, tmp_path: object) -> None:
    import cv2

    from replay.outputs import draw_map
    from toolkit.fusion import SemanticFusion
    from toolkit.semantic_map import extract_objects

    data = np.zeros((60, 100), np.int8)
    data[:, 10] = 100  # one wall along a grid column
    grid = OccupancyGrid(data, 0.05, (1.0, 2.0, math.radians(yaw_deg)))
    fusion = SemanticFusion(CLASSES)
    fusion.set_grid(grid)
    rr, cc = np.mgrid[20:30, 40:70]
    for _ in range(10):
        fusion.update_cells([(0, (rr * 100 + cc).ravel(), False, 1.0)], None)
    cfg = PipelineConfig().postprocess
    smap = extract_objects(fusion.labelled(), fusion.probabilities(), grid, CLASSES, cfg, fusion.hits, fusion.hits_propagated)
    assert len(smap.objects) == 1
    out = tmp_path / "pics"  # type: ignore[operator]
    out.mkdir()
    draw_map(out, smap, fusion, grid, CLASSES)
    for name in ("semantic_map_raw.png", "semantic_map.png"):
        img = cv2.imread(str(out / name))
        blue = ((img[..., 0] > 150) & (img[..., 2] < 90) & (img[..., 1] < 200)).astype(np.uint8)  # tab10 blue (BGR)
        _, _, stats, _ = cv2.connectedComponentsWithStats(blue)
        _, _, w, h, _ = stats[1 + int(np.argmax(stats[1:, 4]))]  # the largest blue blob: the sofa, not the legend
        ratio = w / h
        # 30 x 10 cells along the grid's x axis: wide unturned, tall when the grid is turned 90 degrees.
        assert (ratio > 2.0) if yaw_deg == 0.0 else (ratio < 0.5), (name, ratio)


def test_a_class_whose_depth_mode_comes_from_the_top_of_its_box_is_placed_behind_what_hides_its_lower_half() -> None:
    """A monitor's box (a face at x = 3 m) whose lower half a chair's back hides (a face at x = 2.4 m,
    rows 60-100 of the box's 20-100): from the box's central half the nearer back is the object's
    depth; from the upper half of that centre (``mapping.mode_from_top_classes``) the monitor is."""
    grid = _grid(0.0, (-1.0, -1.0), size=160)
    box = (50, 20, 110, 100)

    def placed_x(cfg: PipelineConfig) -> float:
        b = MapBuilder(CLASSES, cfg)
        frame, dets = _frame(0, (1.0, 1.0, 0.0), grid, box=box)
        back = _wall_depth(frame.T_map_cam, 2.4, (50, 60, 110, 100))
        depth = frame.depth_m.copy()
        depth[60:100, 50:110] = back[60:100, 50:110]
        frame = dataclasses.replace(frame, depth_m=depth)
        obs = b.observe(frame, dets).observations[0]
        assert obs.skipped is None and obs.point_map is not None
        return float(obs.point_map[0])

    assert 2.35 < placed_x(_cfg(mode_from_top_classes=[])) < 2.5  # the chair's back
    assert 2.95 < placed_x(_cfg(mode_from_top_classes=["sofa"])) < 3.05  # the monitor
    assert 2.35 < placed_x(_cfg(mode_from_top_classes=["chair"])) < 2.5  # another class: unchanged


def test_a_box_on_a_bare_wall_is_not_emitted_under_the_standing_out_rule() -> None:
    """The same sofa box seen twelve times: in front of a far background it stands out on every
    side; framing a patch of a wall that runs on around the box it never does."""
    grid = _grid(0.0, (-1.0, -1.0), size=160)

    def build(cfg: PipelineConfig, bare: bool) -> MapBuilder:
        b = MapBuilder(CLASSES, cfg)
        for i in range(12):
            frame, dets = _frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid)
            if bare:
                assert frame.T_map_cam is not None
                frame = dataclasses.replace(frame, depth_m=_wall_depth(frame.T_map_cam, 3.0, (0, 0, W, H)))
            b.observe(frame, dets)
        return b

    rule = _cfg(min_standing_out_share=0.5)
    obj = build(rule, bare=False)
    (o,) = obj.finish().objects
    assert o.support is not None and (o.support.judged, o.support.stood_out) == (12, 12)
    wall = build(rule, bare=True)
    assert wall.finish().objects == ()
    s = wall.support(0, wall.fusion.labelled()[0])
    assert (s.judged, s.stood_out, s.standing_out_share) == (12, 0, 0.0)
    # On by default (a tenth), off at 0 (nothing judged), and only for the classes named.
    assert build(_cfg(), bare=True).finish().objects == ()
    (off,) = build(_cfg(min_standing_out_share=0.0), bare=True).finish().objects
    assert off.support is not None and off.support.judged == 0 and off.support.standing_out_share is None
    assert len(build(_cfg(min_standing_out_share=0.5, standing_out_classes=["chair"]), bare=True).finish().objects) == 1
    # Fewer judged detections than mapping.standing_out_min_judged give no verdict.
    assert len(build(_cfg(standing_out_min_judged=13), bare=True).finish().objects) == 1
    # The counts travel with the map's JSON.
    smap = obj.finish()
    back = SemanticMap.from_json(json.loads(smap.as_json()))
    assert back.objects[0].support is not None and back.objects[0].support.standing_out_share == 1.0


def test_boxes_of_a_class_named_that_reach_the_bottom_edge_are_not_placed() -> None:
    grid = _grid(0.0, (-1.0, -1.0), size=160)
    cut = (50, 20, 110, H)  # down to the image's last row

    def build(cfg: PipelineConfig, box: tuple[int, int, int, int]) -> tuple[MapBuilder, list[str | None]]:
        b, why = MapBuilder(CLASSES, cfg), []
        for i in range(12):
            obs = b.observe(*_frame(i, (1.0, 1.0 + 0.05 * i, 0.0), grid, box=box))
            why.append(obs.observations[0].skipped)
        return b, why

    named, why = build(_cfg(bottom_cut_classes=["sofa"]), cut)
    assert named.finish().objects == () and all(w is not None and "bottom edge" in w for w in why)
    assert len(build(_cfg(), cut)[0].finish().objects) == 1  # off by default
    assert len(build(_cfg(bottom_cut_classes=["chair"]), cut)[0].finish().objects) == 1  # another class
    short = (50, 20, 110, H - 3)  # three rows short of the edge
    assert len(build(_cfg(bottom_cut_classes=["sofa"]), short)[0].finish().objects) == 1
