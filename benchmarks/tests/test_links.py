"""The cluster links of benchmarks.links: exact where they claim to be, and bounded where not.

The benchmark's conclusion (fewer rays beat every link cut on bytes against
error) rests on these operators being the ones described, so each claim is
checked here on a small bake of the bundled box.
"""

import numpy as np
import pytest

import warprad
from benchmarks.links import cluster_tree, clustered_bake, clustered_links
from benchmarks.run import CORNELL


@pytest.fixture(scope="module")
def coarse_box():
    result = warprad.bake(CORNELL, patch_size_rel=1 / 10, rays_per_patch=128, refine_threshold=None)
    return result, cluster_tree(result.patches, result.scene)


def centroids(result):
    p = result.patches
    return p.vertices[p.corners].mean(axis=1)


def test_without_clusters_the_gather_is_the_fine_one(coarse_box):
    result, tree = coarse_box
    b = np.random.default_rng(0).random((result.patches.count, 3))
    links = clustered_links(result.form_factors, centroids(result), tree, 0.0, 1)
    assert links.to_cluster.nnz == 0
    np.testing.assert_allclose(links.gather(b), result.form_factors.to_scipy() @ b, rtol=1e-12)


def test_every_cluster_is_coplanar_and_holds_its_members_area(coarse_box):
    result, tree = coarse_box
    p = result.patches
    np.testing.assert_allclose(tree.mean @ np.ones(p.count), 1.0, rtol=1e-12)  # area weights sum to 1
    first = tree.member_patch[np.searchsorted(tree.member_cluster, np.arange(tree.count))][tree.member_cluster]
    member = tree.member_patch
    assert np.all(np.einsum("ij,ij->i", p.normal[member], p.normal[first]) > 0.999)
    c = centroids(result)
    offset = np.einsum("ij,ij->i", p.normal[first], c[member] - c[first])
    assert np.abs(offset).max() < 1e-3 * result.scene.diagonal()


def test_order_one_is_exact_for_radiosity_linear_over_each_cluster(coarse_box):
    """B = a . x on every patch (a plane's worth of linear field): the moment term recovers it exactly."""
    result, tree = coarse_box
    c = centroids(result)
    b = (c @ np.array([[0.3, -0.2, 0.5], [0.1, 0.4, -0.3], [0.2, 0.2, 0.2]]).T) + 1.0
    fine = result.form_factors.to_scipy() @ b
    first = clustered_links(result.form_factors, c, tree, 1.0, 1)
    zeroth = clustered_links(result.form_factors, c, tree, 1.0, 0)
    assert first.to_cluster.nnz > 0.3 * result.form_factors.nnz
    np.testing.assert_allclose(first.gather(b), fine, rtol=1e-9, atol=1e-12)
    assert np.abs(zeroth.gather(b) - fine).max() > 1e-3 * np.abs(fine).max()  # the mean alone is not exact


@pytest.mark.parametrize("order", [0, 1])
def test_the_reported_bound_holds_patch_by_patch(coarse_box, order):
    result, tree = coarse_box
    _, links, change = clustered_bake(result, 1.0, order, tree)
    assert change["max_change"] > 1e-4  # the clusters change the answer ...
    assert change["bound_holds"]  # ... by no more than the elementwise bound
    assert change["max_change"] <= change["elementwise_bound"] <= change["global_bound"] * (1 + 1e-9)
    # ... and not by much less: over seeds 0-4 the elementwise bound read 3.0-5.7x (order 0) and 4.4-7.8x (order 1)
    # the change, the global one 7.3-15x and 12-21x (tools/measure_spreads.py).
    assert change["elementwise_bound"] <= 10 * change["max_change"]
    assert change["global_bound"] <= 30 * change["max_change"]
