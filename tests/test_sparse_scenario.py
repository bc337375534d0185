"""``formation.sparse = true``: a scenario's knn or edges formation as neighbour lists
(:class:`phalanx.model.formations.SparseFormation`), the same potential as the dense
weighted form, O(N k) memory, for swarms a scenario file could not hold densely."""

import numpy as np
import pytest

import phalanx
from phalanx.config.scenario import estimate
from phalanx.errors import ScenarioError
from phalanx.model.formations import lattice_points


def _lattice(n, sparse, **over):
    rng = np.random.default_rng(3)
    pts = lattice_points(n) + rng.uniform(-0.05, 0.05, (n, 2))  # no ties among neighbours
    poses = np.concatenate([pts + rng.uniform(-0.1, 0.1, (n, 2)),
                            rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    d = {"name": "lattice",
         "robots": {"count": n, "m": 0.2, "J": 1.0, "L": 0.1, "poses": poses.tolist()},
         "formation": {"shape": "points", "points": pts.tolist(), "graph": "knn",
                       "neighbors": 6, "sparse": sparse},
         "simulation": {"dt": 0.01, "duration": 2.0, "record_every": 10},
         "outputs": {"plots": False, "report": False}}
    d.update(over)
    return phalanx.scenario_from_dict(d)


def test_sparse_and_dense_forms_run_the_same_swarm():
    """The same robots and knn graph (40 robots, a jittered lattice: no ties among the 6
    nearest): the
    runs agree to round-off, and the sparse form's metrics are the dense form's."""
    dense = phalanx.run(_lattice(40, False))
    sparse = phalanx.run(_lattice(40, True))
    np.testing.assert_allclose(sparse.dataset["x"].values, dense.dataset["x"].values,
                               rtol=0, atol=1e-9)
    for k in ("final_potential", "shape_error", "control_effort", "min_distance"):
        assert sparse.metrics[k] == pytest.approx(dense.metrics[k], rel=1e-7, abs=1e-12), k
    assert dense.metrics["final_potential"] < 0.1 * float(dense.dataset["potential"][0])


def test_a_large_sparse_swarm_is_estimated_by_its_neighbour_lists():
    """Dense, 20 000 robots need terabytes (refused); sparse, the estimate is N k."""
    with pytest.raises(ScenarioError, match="formation.sparse = true"):
        _lattice(20_000, False)
    s = _lattice(20_000, True)
    assert estimate(s)["simulation_bytes"] < 1e9


@pytest.mark.parametrize("over,word", [
    ({"graph": "complete"}, "graph = 'complete'"),
    ({"kind": "displacement"}, "kind = 'displacement'"),
])
def test_sparse_refuses_what_has_no_sparse_form(over, word):
    f = {"shape": "polygon", "radius": 1.0, "graph": "knn", "neighbors": 4, "sparse": True}
    f.update(over)
    with pytest.raises(ScenarioError, match="formation.sparse = true") as e:
        phalanx.scenario_from_dict({"robots": {"count": 8, "random": {"seed": 0}},
                                    "formation": f})
    assert word in str(e.value) and "\n" not in str(e.value)


def test_distances_figure_without_the_target_table():
    """A large swarm's dataset has no (N, N) target_distance: the distances figure takes the
    targets of its pairs from the target points, the same lines as with the table."""
    import matplotlib

    matplotlib.use("Agg")
    from phalanx.io.plotting import plot_distances

    ds = phalanx.run(_lattice(40, True)).dataset

    def target_lines(d):
        fig = plot_distances(d)
        ys = sorted({round(float(line.get_ydata()[0]), 6) for ax in fig.axes
                     for line in ax.get_lines() if len(set(line.get_ydata())) == 1})
        matplotlib.pyplot.close(fig)
        return ys

    with_table = target_lines(ds)
    assert len(with_table) > 3
    assert target_lines(ds.drop_vars("target_distance")) == with_table
