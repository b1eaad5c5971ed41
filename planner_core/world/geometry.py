"""SE(2) transforms, oriented boxes, polylines and polygons as vectorised numpy.

Conventions: metres and radians; a pose is (x, y, yaw); yaw is wrapped to (-pi, pi].
Points are arrays shaped (..., 2). Box corners are ordered counter-clockwise starting at the
front-left corner: front-left, rear-left, rear-right, front-right.
"""

from __future__ import annotations

import math

import numpy as np

FloatArray = np.ndarray


def wrap_angle(angle: FloatArray | float) -> FloatArray:
    """Wrap angles to (-pi, pi]."""
    wrapped = np.mod(np.asarray(angle, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def rotation_matrix(yaw: FloatArray | float) -> FloatArray:
    """(..., 2, 2) rotation matrices for yaw angles (...)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def se2_matrix(x: FloatArray | float, y: FloatArray | float, yaw: FloatArray | float) -> FloatArray:
    """(..., 3, 3) homogeneous matrices mapping a pose's local frame into its parent frame."""
    x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw)))
    m = np.zeros(x.shape + (3, 3))
    m[..., :2, :2] = rotation_matrix(yaw)
    m[..., 0, 2] = x
    m[..., 1, 2] = y
    m[..., 2, 2] = 1.0
    return m


def transform_points(matrix: FloatArray, points: FloatArray) -> FloatArray:
    """Apply a (3, 3) homogeneous transform to points (..., 2)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ matrix[:2, :2].T + matrix[:2, 2]


def world_to_local(pose: tuple[float, float, float], points: FloatArray) -> FloatArray:
    """Express world points (..., 2) in the frame of `pose` (x forward, y left)."""
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - np.array([x, y])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def local_to_world(pose: tuple[float, float, float], points: FloatArray) -> FloatArray:
    """Inverse of `world_to_local`."""
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    p = np.asarray(points, dtype=np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + x, s * p[..., 0] + c * p[..., 1] + y], -1)


def box_corners(
    x: FloatArray | float,
    y: FloatArray | float,
    yaw: FloatArray | float,
    length: FloatArray | float,
    width: FloatArray | float,
) -> FloatArray:
    """Corners (..., 4, 2) of oriented boxes centred at (x, y): FL, RL, RR, FR."""
    x, y, yaw, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, length, width))
    )
    half_l, half_w = length / 2.0, width / 2.0
    local = np.stack(
        [
            np.stack([half_l, half_w], -1),
            np.stack([-half_l, half_w], -1),
            np.stack([-half_l, -half_w], -1),
            np.stack([half_l, -half_w], -1),
        ],
        -2,
    )  # (..., 4, 2)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    wx = c * local[..., 0] - s * local[..., 1] + x[..., None]
    wy = s * local[..., 0] + c * local[..., 1] + y[..., None]
    return np.stack([wx, wy], -1)


def grow_boxes_along(corners: FloatArray, yaw: float, reach: float) -> FloatArray:
    """Boxes (..., 4, 2) (box_corners order) grown to cover every point within `reach` of them
    along the direction `yaw`: each side moves out by reach times the cosine between its axis and
    that direction. This is the box, in its own axes, around the Minkowski sum of the box and the
    segment of half-length `reach`; it is exactly that sum when the direction lies along an axis."""
    corners = np.asarray(corners, np.float64)
    centre = corners.mean(-2)
    length_axis = corners[..., 0, :] - corners[..., 1, :]  # rear-left to front-left
    width_axis = corners[..., 1, :] - corners[..., 2, :]  # rear-right to rear-left
    half_l = np.linalg.norm(length_axis, axis=-1, keepdims=True) / 2.0
    half_w = np.linalg.norm(width_axis, axis=-1, keepdims=True) / 2.0
    length_axis = length_axis / np.maximum(2.0 * half_l, 1e-12)
    width_axis = width_axis / np.maximum(2.0 * half_w, 1e-12)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    along = (half_l + reach * np.abs(length_axis @ direction)[..., None]) * length_axis
    across = (half_w + reach * np.abs(width_axis @ direction)[..., None]) * width_axis
    return np.stack([centre + along + across, centre - along + across, centre - along - across,
                     centre + along - across], -2)


def box_distance_sq(points: FloatArray, corners: FloatArray) -> FloatArray:
    """(K, P) squared distance from points (K, P, 2) to box k's corners (K, 4, 2) (the
    box_corners order FL, RL, RR, FR, in any one frame): 0 inside and on the box."""
    origin = corners[:, 1]  # rear-left; edges to front-left (length) and to rear-right (width)
    rel = points - origin[:, None]  # (K, P, 2)
    d2 = np.zeros(points.shape[:2])
    for edge in (corners[:, 0] - origin, corners[:, 2] - origin):  # (K, 2)
        size = np.sqrt((edge**2).sum(-1))[:, None]  # (K, 1)
        along = np.einsum("kpi,ki->kp", rel, edge) / np.maximum(size, 1e-12)  # (K, P) position along it
        d2 += np.maximum(np.maximum(-along, along - size), 0.0) ** 2
    return d2


def _project_onto_axes(corners: FloatArray, axes: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Min and max of each box's corners along each axis: corners (..., 4, 2), axes (..., K, 2)."""
    proj = np.einsum("...ci,...ki->...kc", corners, axes)  # (..., K, 4)
    return proj.min(-1), proj.max(-1)


def _edge_normals(corners: FloatArray) -> FloatArray:
    """The two distinct edge normals (..., 2, 2) of rectangles given by corners (..., 4, 2)."""
    e0 = corners[..., 1, :] - corners[..., 0, :]
    e1 = corners[..., 2, :] - corners[..., 1, :]
    normals = np.stack([np.stack([-e0[..., 1], e0[..., 0]], -1), np.stack([-e1[..., 1], e1[..., 0]], -1)], -2)
    norm = np.linalg.norm(normals, axis=-1, keepdims=True)
    return normals / np.maximum(norm, 1e-12)


def boxes_overlap(corners_a: FloatArray, corners_b: FloatArray, margin: float = 0.0) -> np.ndarray:
    """Whether rectangles overlap (separating-axis test); broadcasts over leading dims.

    corners_a, corners_b: (..., 4, 2). `margin` > 0 inflates the test by that distance (metres),
    so boxes closer than `margin` also count as overlapping. Touching edges count as overlap.
    """
    corners_a, corners_b = np.broadcast_arrays(np.asarray(corners_a, float), np.asarray(corners_b, float))
    axes = np.concatenate([_edge_normals(corners_a), _edge_normals(corners_b)], -2)  # (..., 4, 2)
    min_a, max_a = _project_onto_axes(corners_a, axes)
    min_b, max_b = _project_onto_axes(corners_b, axes)
    separated = (max_a + margin < min_b) | (max_b + margin < min_a)
    return ~separated.any(-1)


def polyline_arclength(polyline: FloatArray) -> FloatArray:
    """Cumulative arc length (P,) of a polyline (P, 2), starting at 0."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(polyline: FloatArray, spacing_m: float) -> FloatArray:
    """Points every `spacing_m` along a polyline (P, 2), keeping both ends."""
    s = polyline_arclength(polyline)
    n = max(int(np.ceil(s[-1] / spacing_m)), 1) + 1
    targets = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(targets, s, polyline[:, 0]), np.interp(targets, s, polyline[:, 1])], -1)


def polyline_headings(polyline: FloatArray) -> FloatArray:
    """Heading (P,) of a polyline at each vertex (segment direction; last repeats)."""
    d = np.diff(polyline, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def project_to_polyline(points: FloatArray, polyline: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Arc length along and signed lateral offset (left positive) of points (N, 2) to a polyline.

    Returns (s, d), each (N,). Points beyond the ends are projected onto the extended end segments.
    """
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    a, b = polyline[:-1], polyline[1:]
    ab = b - a  # (S, 2)
    seg_len2 = np.maximum((ab**2).sum(-1), 1e-12)
    ap = points[:, None, :] - a[None]  # (N, S, 2)
    t_raw = (ap * ab[None]).sum(-1) / seg_len2
    n_seg = len(ab)
    lo = np.where(np.arange(n_seg) == 0, -np.inf, 0.0)
    hi = np.where(np.arange(n_seg) == n_seg - 1, np.inf, 1.0)
    t = np.clip(t_raw, lo, hi)
    closest = a[None] + t[..., None] * ab[None]
    dist2 = ((points[:, None, :] - closest) ** 2).sum(-1)
    k = dist2.argmin(-1)
    rows = np.arange(len(points))
    cum = polyline_arclength(polyline)
    seg_len = np.sqrt(seg_len2)
    s = cum[k] + t[rows, k] * seg_len[k]
    cross = ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]
    d = cross / seg_len[k]
    return s, d


def interpolate_polyline(polyline: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Points (N, 2) and headings (N,) at arc lengths s (N,) along a polyline, clamped to its ends."""
    cum = polyline_arclength(polyline)
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(polyline) - 2)
    seg = polyline[k + 1] - polyline[k]
    seg_len = np.maximum(cum[k + 1] - cum[k], 1e-12)
    t = (s - cum[k]) / seg_len
    pts = polyline[k] + t[..., None] * seg
    return pts, np.arctan2(seg[..., 1], seg[..., 0])


def points_in_polygon(points: FloatArray, polygon: FloatArray) -> np.ndarray:
    """Even-odd test of points (N, 2) against a simple polygon (V, 2); returns (N,) bool."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    px, py = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (px < x_at)).sum(-1) % 2 == 1


def offset_polyline(polyline: FloatArray, offset_m: float | FloatArray) -> FloatArray:
    """Shift a polyline (P, 2) sideways by `offset_m` (left positive), using vertex normals."""
    d = np.gradient(polyline, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    normal = np.stack([-d[:, 1], d[:, 0]], -1)
    return polyline + np.asarray(offset_m, dtype=np.float64)[..., None] * normal


def distance_outside_polygons(points: np.ndarray, polygons: tuple[np.ndarray, ...]) -> np.ndarray:
    """How far points (M, 2) lie outside the union of polygons (0 inside any of them). (M,)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(len(points), bool)
    dist = np.full(len(points), np.inf)
    for poly in polygons:
        inside |= points_in_polygon(points, poly)
    outside = np.flatnonzero(~inside)
    for poly in polygons if len(outside) else ():
        a, b = poly, np.roll(poly, -1, axis=0)
        ab = b - a  # (V, 2)
        ap = points[outside, None, :] - a[None]  # (M', V, 2)
        u = np.clip((ap * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(ap - u[..., None] * ab, axis=-1).min(-1)
        dist[outside] = np.minimum(dist[outside], d)
    return np.where(inside, 0.0, dist)


def segments_cross(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Whether segments p0-p1 (K, 2) cross the segment q0-q1 (2,), touching included. (K,)."""

    def orient(a, b, c):
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])

    d1, d2 = orient(q0, q1, p0), orient(q0, q1, p1)
    d3, d4 = orient(p0, p1, q0), orient(p0, p1, q1)
    return (d1 * d2 <= 0) & (d3 * d4 <= 0) & ~((d1 == 0) & (d2 == 0))


def heading_near(polyline: np.ndarray, point: np.ndarray) -> tuple[int, float]:
    """(j, heading): the segment j of `polyline` (V, 2) that starts at (or, at the end, just
    before) its vertex nearest `point`, and that segment's heading (rad)."""
    i = int(np.argmin(np.linalg.norm(polyline - point, axis=-1)))
    j = min(i, len(polyline) - 2)
    d = polyline[j + 1] - polyline[j]
    return j, float(math.atan2(d[1], d[0]))
