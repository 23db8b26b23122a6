"""The simulated robot: an exploring route through the world, a unicycle following it, odometry and SLAM.

The route visits the rooms in depth-first order over the doorway graph; in every room it enters for
the first time it drives to a spot in front of each piece of furniture and turns to look at it (an
inspection tour: the views a semantic-mapping run needs), then moves on through the doorways. Paths between
goals come from Dijkstra on a 10 cm grid of the free space, kept away from walls and furniture by a
clearance cost, and shortened by line of sight. A differential-drive robot with speed, turn-rate and
acceleration limits follows them with a carrot-chasing controller, integrated at 100 Hz.

Wheel odometry integrates the commanded motion with a scale error, a turn-rate bias and noise, so it
drifts; the SLAM estimate is the truth plus a small, slowly varying error. ``map -> odom`` is what
corrects one into the other, as a laser SLAM stack publishes it.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from toolkit.sim.world import WALL_THICK, World

__all__ = ["MotionLimits", "Trajectory", "drive_route", "free_space"]


@dataclass(frozen=True)
class MotionLimits:
    """Speed and turning of a small indoor robot (TurtleBot / Pioneer class)."""

    v_max: float = 0.4
    w_max: float = 0.6
    a_max: float = 0.5
    alpha_max: float = 1.5
    radius: float = 0.22
    clearance: float = 0.08


@dataclass(frozen=True)
class Trajectory:
    """Poses sampled at ``rate_hz`` from ``t = 0``.

    Attributes:
        t: seconds; x, y, yaw: true pose of ``base_link`` in the map; v, w: commanded speeds;
        odom: ``(N, 3)`` drifting wheel-odometry pose in ``odom``; slam: ``(N, 3)`` SLAM estimate in the map.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    w: np.ndarray
    odom: np.ndarray
    slam: np.ndarray

    def _interp(self, t_s: float, arr: np.ndarray, angle: bool = False) -> float:
        t_s = min(max(t_s, 0.0), float(self.t[-1]))
        i = min(int(t_s * (len(self.t) - 1) / max(self.t[-1], 1e-9)), len(self.t) - 2)
        f = (t_s - self.t[i]) / (self.t[i + 1] - self.t[i])
        a, b = float(arr[i]), float(arr[i + 1])
        if angle:
            d = math.atan2(math.sin(b - a), math.cos(b - a))
            return a + f * d
        return a + f * (b - a)

    def pose(self, t_s: float) -> tuple[float, float, float]:
        """True ``(x, y, yaw)`` at ``t_s``."""
        return self._interp(t_s, self.x), self._interp(t_s, self.y), self._interp(t_s, self.yaw, True)

    def odom_pose(self, t_s: float) -> tuple[float, float, float]:
        return tuple(self._interp(t_s, self.odom[:, k], k == 2) for k in range(3))  # type: ignore[return-value]

    def slam_pose(self, t_s: float) -> tuple[float, float, float]:
        return tuple(self._interp(t_s, self.slam[:, k], k == 2) for k in range(3))  # type: ignore[return-value]

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def path_length(self) -> float:
        return float(np.hypot(np.diff(self.x), np.diff(self.y)).sum())


def free_space(world: World, resolution: float = 0.1) -> tuple[np.ndarray, tuple[float, float]]:
    """Clearance (metres to the nearest wall or floor-standing object) on a grid, and the grid origin."""
    x0, y0, x1, y1 = world.bounds
    ox, oy = x0 - 0.5, y0 - 0.5
    w = math.ceil((x1 - x0 + 1.0) / resolution)
    h = math.ceil((y1 - y0 + 1.0) / resolution)
    occ = np.zeros((h, w), np.uint8)

    def to_px(pts: np.ndarray) -> np.ndarray:
        return np.rint((pts - np.array([ox, oy])) / resolution).astype(np.int32)

    for wall in world.walls:
        cx, cy, cz = wall.centre
        if cz > 2.0 or cz < 0:  # lintels, floor, ceiling
            continue
        sx, sy = wall.size[0] / 2, wall.size[1] / 2
        cv2.fillPoly(occ, [to_px(np.array([[cx - sx, cy - sy], [cx + sx, cy - sy], [cx + sx, cy + sy], [cx - sx, cy + sy]]))], 1)
    for obj in world.objects:
        if obj.z0 == 0:
            cv2.fillPoly(occ, [to_px(obj.footprint())], 1)
    inside = np.zeros_like(occ)
    for r in world.rooms:
        m = WALL_THICK / 2
        cv2.fillPoly(
            inside, [to_px(np.array([[r.x0 + m, r.y0 + m], [r.x1 - m, r.y0 + m], [r.x1 - m, r.y1 - m], [r.x0 + m, r.y1 - m]]))], 1
        )
    free = ((occ == 0) & (inside == 1)).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5) * resolution
    return dist.astype(np.float32), (ox, oy)


def _dijkstra(clear: np.ndarray, ok: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    h, w = ok.shape
    cost = 1.0 + 4.0 * np.clip(0.8 - clear, 0, None)
    dist = np.full((h, w), np.inf)
    prev = np.full((h, w, 2), -1, np.int32)
    dist[start] = 0.0
    heap = [(0.0, start)]
    steps = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0), (-1, -1, 1.414), (-1, 1, 1.414), (1, -1, 1.414), (1, 1, 1.414)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) == goal:
            break
        if d > dist[r, c]:
            continue
        for dr, dc, step in steps:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and ok[rr, cc]:
                nd = d + step * cost[rr, cc]
                if nd < dist[rr, cc]:
                    dist[rr, cc] = nd
                    prev[rr, cc] = (r, c)
                    heapq.heappush(heap, (nd, (rr, cc)))
    if not np.isfinite(dist[goal]):
        return []
    path = [goal]
    while path[-1] != start:
        r, c = prev[path[-1]]
        path.append((int(r), int(c)))
    return path[::-1]


def _line_free(ok: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    n = int(max(abs(a[0] - b[0]), abs(a[1] - b[1]))) * 2 + 1
    rr = np.rint(np.linspace(a[0], b[0], n)).astype(int)
    cc = np.rint(np.linspace(a[1], b[1], n)).astype(int)
    return bool(ok[rr, cc].all())


def _shorten(ok: np.ndarray, path: list[tuple[int, int]]) -> list[tuple[int, int]]:
    if len(path) < 3:
        return path
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not _line_free(ok, path[i], path[j]):
            j -= 1
        out.append(path[j])
        i = j
    return out


def _room_order(world: World) -> list[int]:
    """Depth-first tour of the rooms over the doorway graph, with backtracking, from room 0."""
    adj: dict[int, list[int]] = {i: [] for i in range(len(world.rooms))}
    for d in world.doorways:
        a, b = d.rooms
        adj[a].append(b)
        adj[b].append(a)
    order: list[int] = []
    seen: set[int] = set()

    def visit(i: int) -> None:
        seen.add(i)
        order.append(i)
        for j in sorted(adj[i]):
            if j not in seen:
                visit(j)
                order.append(i)

    visit(0)
    return order


def _viewpoints(
    world: World,
    rng: np.random.Generator,
    ok: np.ndarray,
    cell: Callable[[float, float], tuple[int, int]],
    xy: Callable[[tuple[int, int]], tuple[float, float]],
) -> list[tuple[tuple[float, float], float | None]]:
    """Goals of the tour: in each room visited for the first time, a spot 1.2-2.2 m in front of each
    floor-standing labelled object, facing it; on a revisit, the room centre (passing through)."""
    goals: list[tuple[tuple[float, float], float | None]] = []
    seen: set[int] = set()
    for room in _room_order(world):
        if room in seen:
            goals.append((xy(cell(*world.rooms[room].centre)), None))
            continue
        seen.add(room)
        cx, cy = world.rooms[room].centre
        objs = [o for o in world.objects if o.room == room and o.label is not None and o.z0 == 0]
        objs.sort(key=lambda o: math.atan2(o.xy[1] - cy, o.xy[0] - cx))
        if not objs:
            goals.append((xy(cell(cx, cy)), None))
        for o in objs:
            d = o.size[1] / 2 + float(rng.uniform(1.2, 2.2))
            side = float(rng.uniform(-0.5, 0.5))
            ang = o.yaw + math.pi / 2 + side
            vx, vy = o.xy[0] + d * math.cos(ang), o.xy[1] + d * math.sin(ang)
            r = world.rooms[room]
            vx, vy = min(max(vx, r.x0 + 0.4), r.x1 - 0.4), min(max(vy, r.y0 + 0.4), r.y1 - 0.4)
            g = xy(cell(vx, vy))
            goals.append((g, math.atan2(o.xy[1] - g[1], o.xy[0] - g[0])))
    return goals


def drive_route(
    world: World, duration_s: float, seed: int, limits: MotionLimits | None = None, rate_hz: float = 100.0
) -> Trajectory:
    """Drive the exploring route for ``duration_s`` seconds (the tour repeats if it ends sooner)."""
    lim = limits or MotionLimits()
    rng = np.random.default_rng([seed, 4242])
    res = 0.1
    clear, (ox, oy) = free_space(world, res)
    ok = clear >= lim.radius + lim.clearance

    def cell(x: float, y: float) -> tuple[int, int]:
        r, c = round((y - oy) / res), round((x - ox) / res)
        if ok[r, c]:
            return r, c
        rr, cc = np.nonzero(ok)
        k = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
        return int(rr[k]), int(cc[k])

    def xy(rc: tuple[int, int]) -> tuple[float, float]:
        return ox + rc[1] * res, oy + rc[0] * res

    goals = _viewpoints(world, rng, ok, cell, xy)
    dt = 1.0 / rate_hz
    x, y, yaw = world.start
    x, y = xy(cell(x, y))
    v = w = 0.0
    n = int(duration_s * rate_hz) + 2
    out = np.zeros((n, 5))
    k = 0
    gi = 0
    path: list[tuple[float, float]] = []
    face: float | None = None
    pause = 0.0

    def plan(goal: tuple[float, float]) -> list[tuple[float, float]]:
        p = _dijkstra(clear, ok, cell(x, y), cell(*goal))
        return [xy(rc) for rc in _shorten(ok, p)][1:] or [goal]

    while k < n:
        if not path and face is None and pause <= 0:
            if gi >= len(goals):  # the tour is over: drive it again in reverse
                goals = goals[::-1]
                gi = 1 if len(goals) > 1 else 0
            goal, face = goals[gi]
            gi += 1
            path = plan(goal)
        if path:
            tx, ty = path[0]
            dist = math.hypot(tx - x, ty - y)
            if dist < 0.15 and len(path) > 1:
                path.pop(0)
                continue
            err = math.atan2(ty - y, tx - x) - yaw
            err = math.atan2(math.sin(err), math.cos(err))
            if abs(err) > 0.7:
                v_t, w_t = 0.0, math.copysign(lim.w_max, err)
            else:
                slow = min(1.0, dist / 0.6) if len(path) == 1 else 1.0
                v_t = lim.v_max * math.cos(err) ** 2 * max(slow, 0.25)
                w_t = max(-lim.w_max, min(lim.w_max, 2.2 * err))
            if len(path) == 1 and dist < 0.08:
                path.pop(0)
                v_t = w_t = 0.0
        elif face is not None:  # turn on the spot to look at the object
            err = math.atan2(math.sin(face - yaw), math.cos(face - yaw))
            v_t, w_t = 0.0, max(-lim.w_max, min(lim.w_max, 2.0 * err))
            if abs(err) < 0.03 and abs(w) < 0.05:
                face = None
                pause = float(rng.uniform(0.3, 1.0))
        else:
            v_t = w_t = 0.0
            pause -= dt
        v += max(-lim.a_max * dt, min(lim.a_max * dt, v_t - v))
        w += max(-lim.alpha_max * dt, min(lim.alpha_max * dt, w_t - w))
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        yaw = math.atan2(math.sin(yaw + w * dt), math.cos(yaw + w * dt))
        out[k] = (x, y, yaw, v, w)
        k += 1
    t = np.arange(n) * dt
    # Wheel odometry: integrate the measured motion (scale error, bias, noise) from the start pose.
    scale_v = 1 + rng.normal(0, 0.015)
    scale_w = 1 + rng.normal(0, 0.02)
    bias_w = rng.normal(0, 0.004)
    odom = np.zeros((n, 3))
    ox_, oy_, oyaw = 0.0, 0.0, 0.0
    vn = out[:, 3] * scale_v + rng.normal(0, 0.004, n)
    wn = out[:, 4] * scale_w + bias_w + rng.normal(0, 0.006, n)
    for i in range(n):
        odom[i] = (ox_, oy_, oyaw)
        ox_ += vn[i] * math.cos(oyaw) * dt
        oy_ += vn[i] * math.sin(oyaw) * dt
        oyaw += wn[i] * dt
    # SLAM: truth plus a smooth error of a couple of centimetres and a fraction of a degree.
    slam = out[:, :3].copy()
    for col, amp in ((0, 0.015), (1, 0.015), (2, 0.006)):
        for _ in range(3):
            f = rng.uniform(0.02, 0.15)
            slam[:, col] += amp / 3 * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
    # Odometry starts at the robot's start pose expressed in odom = map at t = 0 (odom origin = start).
    return Trajectory(t, out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4], odom, slam)
