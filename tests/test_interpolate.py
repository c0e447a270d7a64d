"""Face values and the Cohen-Greenberg vertex rule."""

import numpy as np

from warprad.interpolate import face_values, vertex_radiosity


def quad_grid(n):
    xs = np.arange(n + 1, dtype=float)
    vertices = np.array([(x, y, 0.0) for y in xs for x in xs])
    vid = lambda i, j: j * (n + 1) + i  # noqa: E731
    corners = np.array(
        [(vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)) for j in range(n) for i in range(n)]
    )
    return vertices, corners, vid


def test_cohen_greenberg_on_a_3x3_grid():
    vertices, corners, vid = quad_grid(3)
    b = 10.0 + 0.3 * np.arange(9.0)[:, None] ** 1.5  # patch (i, j) is index j * 3 + i; stays positive
    patch = lambda i, j: b[j * 3 + i, 0]  # noqa: E731
    v = vertex_radiosity(corners, vertices, b)[:, 0]
    # interior vertex (1, 1): mean of the four patches around it
    assert np.isclose(v[vid(1, 1)], np.mean([patch(0, 0), patch(1, 0), patch(0, 1), patch(1, 1)]))
    # edge vertex (1, 0): B_b = B_1 + B_2 - B_e with e = interior vertex (1, 1)
    assert np.isclose(v[vid(1, 0)], patch(0, 0) + patch(1, 0) - v[vid(1, 1)])
    # corner vertex (0, 0): 2 B_1 - B_e with e the interior vertex (1, 1)
    assert np.isclose(v[vid(0, 0)], 2 * patch(0, 0) - v[vid(1, 1)])


def test_linear_field_is_reproduced_on_a_grid():
    vertices, corners, _ = quad_grid(4)
    centroids = vertices[corners].mean(axis=1)
    field = lambda p: 1.0 + 0.3 * p[:, 0] + 0.2 * p[:, 1]  # noqa: E731
    v = vertex_radiosity(corners, vertices, field(centroids)[:, None])[:, 0]
    np.testing.assert_allclose(v, field(vertices), rtol=1e-12)


def test_extrapolation_never_goes_negative():
    vertices, corners, _ = quad_grid(3)
    b = np.zeros((9, 1))
    b[4] = 10.0  # a bright centre patch drives the extrapolated corners below zero
    assert vertex_radiosity(corners, vertices, b).min() >= 0.0


def test_face_value_is_the_area_weighted_mean():
    values = face_values(np.array([0, 0, 1]), np.array([1.0, 3.0, 2.0]), np.array([[1.0], [2.0], [5.0]]), 3)
    np.testing.assert_allclose(values[:, 0], [(1 + 6) / 4, 5.0, 0.0])
