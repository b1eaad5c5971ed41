import numpy as np
import pytest

from planner_core.world import geometry as g


def test_wrap_angle_range_and_values():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi / 2, 2 * np.pi + 0.1])
    w = g.wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w, [0.0, np.pi, np.pi, np.pi, np.pi / 2, 0.1], atol=1e-12)


def test_world_local_round_trip_and_known_point():
    pose = (10.0, 5.0, np.pi / 2)
    # 2 m ahead of an ego facing +y is world (10, 7); 1 m to its left is world (9, 5).
    np.testing.assert_allclose(g.local_to_world(pose, np.array([[2.0, 0.0], [0.0, 1.0]])), [[10, 7], [9, 5]], atol=1e-12)
    pts = np.random.default_rng(0).normal(size=(50, 2)) * 20
    np.testing.assert_allclose(g.local_to_world(pose, g.world_to_local(pose, pts)), pts, atol=1e-9)


def test_se2_matrix_agrees_with_local_to_world():
    pose = (3.0, -2.0, 0.7)
    pts = np.array([[1.0, 2.0], [-4.0, 0.5]])
    np.testing.assert_allclose(g.transform_points(g.se2_matrix(*pose), pts), g.local_to_world(pose, pts), atol=1e-12)


def test_box_corners_order_and_position():
    c = g.box_corners(1.0, 2.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    c90 = g.box_corners(0.0, 0.0, np.pi / 2, 4.0, 2.0)
    np.testing.assert_allclose(c90, [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    # counter-clockwise: positive signed area
    x, y = c[:, 0], c[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(8.0)


def test_boxes_overlap_cases():
    a = g.box_corners(0, 0, 0, 4, 2)
    assert g.boxes_overlap(a, g.box_corners(3.9, 0, 0, 4, 2))
    assert not g.boxes_overlap(a, g.box_corners(4.1, 0, 0, 4, 2))
    assert g.boxes_overlap(a, g.box_corners(4.1, 0, 0, 4, 2), margin=0.2)
    # rotated 45 degrees: the bounding boxes overlap but the boxes do not
    assert not g.boxes_overlap(g.box_corners(0, 0, np.pi / 4, 2, 2), g.box_corners(1.6, 1.6, np.pi / 4, 2, 0.2))
    # broadcasting over batches
    many = g.box_corners(np.array([0.0, 10.0, 3.0]), 0.0, 0.0, 4.0, 2.0)
    np.testing.assert_array_equal(g.boxes_overlap(a[None], many), [True, False, True])


def test_polyline_projection_and_interpolation():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, d = g.project_to_polyline(np.array([[5.0, 1.0], [11.0, 5.0], [-2.0, -1.0]]), line)
    np.testing.assert_allclose(s, [5.0, 15.0, -2.0])
    np.testing.assert_allclose(d, [1.0, -1.0, -1.0])
    pts, heading = g.interpolate_polyline(line, np.array([5.0, 15.0, 30.0]))
    np.testing.assert_allclose(pts, [[5, 0], [10, 5], [10, 10]])
    np.testing.assert_allclose(heading, [0, np.pi / 2, np.pi / 2])
    np.testing.assert_allclose(g.polyline_arclength(line), [0, 10, 20])
    r = g.resample_polyline(line, 1.0)
    assert len(r) == 21 and np.allclose(r[0], line[0]) and np.allclose(r[-1], line[-1])


def test_points_past_the_last_vertex_project_onto_the_extended_last_segment():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    # 3 m past the end, 1 m to the right of the last segment (which heads +y); and one on its line
    s, d = g.project_to_polyline(np.array([[11.0, 13.0], [10.0, 25.0]]), line)
    np.testing.assert_allclose(s, [23.0, 35.0])
    np.testing.assert_allclose(d, [-1.0, 0.0], atol=1e-12)


def test_points_in_polygon_concave():
    u_shape = np.array([[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]], float)
    inside = g.points_in_polygon(np.array([[0.5, 2.0], [1.5, 2.0], [2.5, 0.5], [4.0, 1.0]]), u_shape)
    np.testing.assert_array_equal(inside, [True, False, True, False])


def test_offset_polyline_left_is_positive():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(g.offset_polyline(line, 2.0), [[0, 2], [10, 2]])


def test_grow_boxes_along_moves_each_side_out_by_the_reach_projected_on_its_axis():
    car = g.box_corners(10.0, 0.0, 0.0, 4.0, 2.0)  # FL, RL, RR, FR
    ahead = g.grow_boxes_along(car, 0.0, 2.4)  # along the car's length: 2.4 m onto each end
    np.testing.assert_allclose(ahead, g.box_corners(10.0, 0.0, 0.0, 8.8, 2.0), atol=1e-12)
    np.testing.assert_allclose(g.grow_boxes_along(car, np.pi, 2.4), ahead, atol=1e-12)  # a segment: no sign
    across = g.grow_boxes_along(car, np.pi / 2, 2.4)  # across it: onto each side
    np.testing.assert_allclose(across, g.box_corners(10.0, 0.0, 0.0, 4.0, 6.8), atol=1e-12)
    turned = g.box_corners(0.0, 5.0, np.pi / 2, 4.0, 2.0)  # a crossing car, seen along +x: grows across
    np.testing.assert_allclose(g.grow_boxes_along(turned, 0.0, 2.4), g.box_corners(0.0, 5.0, np.pi / 2, 4.0, 6.8),
                               atol=1e-12)
    diagonal = g.grow_boxes_along(car, np.pi / 4, 2.0)  # both axes by 2 cos 45
    np.testing.assert_allclose(diagonal, g.box_corners(10.0, 0.0, 0.0, 4.0 + 2 * np.sqrt(2), 2.0 + 2 * np.sqrt(2)),
                               atol=1e-12)
    assert g.grow_boxes_along(np.stack([car, turned]), 0.0, 1.0).shape == (2, 4, 2)
    np.testing.assert_allclose(g.grow_boxes_along(car, 0.3, 0.0), car, atol=1e-12)  # no reach: the box
