"""Rigidity of formation graphs (phalanx.model.rigidity): known frameworks, the greedy choice
of missing edges, the tolerance's margin, an independent check (Laman's condition by a
pebble game written here on networkx graphs, and PyRigi where it is installed), and the
scenario checks that refuse a graph that cannot hold its shape."""

import re
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from conftest import cli

from phalanx.model import rigidity as rg
from phalanx.model.formations import knn_graph, regular_polygon, weight_edges

RNG = np.random.default_rng(16)
ROOT = Path(__file__).resolve().parents[1]


def complete(n):
    return np.stack(np.triu_indices(n, k=1), axis=1)


# --- known frameworks ---------------------------------------------------------------------

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
CYCLE4 = [(0, 1), (1, 2), (2, 3), (3, 0)]


@pytest.mark.parametrize("kind", ["distance", "bearing"])
def test_known_frameworks(kind):
    tri = SQUARE[:3]
    assert rg.is_rigid(kind, tri, [(0, 1), (1, 2), (0, 2)])
    assert not rg.is_rigid(kind, tri, [(0, 1), (1, 2)])
    r = rg.rigidity(kind, SQUARE, CYCLE4)
    assert (r.rank, r.needed, r.missing) == (4, 5, 1)
    assert sorted(map(tuple, r.suggested.tolist())) in ([(0, 2)], [(1, 3)])
    assert rg.is_rigid(kind, SQUARE, [*CYCLE4, (0, 2)])
    # two triangles sharing a vertex hinge about it
    bowtie = np.array([[0, 0], [1, 0.2], [0.6, 1], [-1, 0.1], [-0.5, -1.0]])
    r = rg.rigidity(kind, bowtie, [(0, 1), (1, 2), (0, 2), (0, 3), (3, 4), (0, 4)])
    assert (r.rank, r.missing) == (6, 1)
    # K_{3,3}: 9 = 2N - 3 edges, rigid at generic points; infinitesimally flexible when the
    # six points lie on a conic (Bolker and Roth 1980), here a circle
    k33 = [(i, j) for i in (0, 2, 4) for j in (1, 3, 5)]
    assert rg.is_rigid(kind, RNG.normal(size=(6, 2)), k33)
    assert rg.rank(kind, regular_polygon(6), k33) == 8
    # collinear points: even the triangle is infinitesimally flexible
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.5, 0.0]])
    assert not rg.is_rigid(kind, line, [(0, 1), (1, 2), (0, 2)])
    assert rg.is_rigid(kind, line[:2], [(0, 1)])


def test_the_example_k33_gets_the_edge_it_lacks():
    """examples/tasks/edges_distance.toml: the hexagon's ring and long diagonals are K_{3,3}
    on a circle; the edge suggested is the shortest that makes it rigid."""
    ring = [(i, (i + 1) % 6) for i in range(6)]
    r = rg.rigidity("distance", regular_polygon(6), ring + [(0, 3), (1, 4), (2, 5)])
    assert (r.rank, r.missing, r.suggested.tolist()) == (8, 1, [[0, 2]])


def test_displacement_needs_a_connected_graph():
    p = RNG.normal(size=(6, 2))
    assert rg.is_rigid("displacement", p, [(i, i + 1) for i in range(5)])  # a path
    r = rg.rigidity("displacement", p, [(0, 1), (1, 2), (3, 4)])
    assert (r.rank, r.needed, r.missing) == (6, 10, 2)
    fixed = np.concatenate([[(0, 1), (1, 2), (3, 4)], r.suggested])
    assert nx.is_connected(nx.Graph([tuple(e) for e in fixed]))
    assert rg.rank("displacement", p, fixed) == 10
    assert np.linalg.matrix_rank(rg.displacement_matrix(p, fixed)) == 10


def test_the_matrices_of_the_definitions_have_the_computed_ranks():
    """rank() works on one row per edge; the full matrices (unit-length rows of R, the 2E x 2N
    R_B of Zhao and Zelazo, the incidence matrix times I_2) have the same ranks, and in the
    plane bearing and distance ranks agree."""
    for _ in range(20):
        n = int(RNG.integers(3, 9))
        p = RNG.normal(size=(n, 2))
        e = complete(n)[RNG.random(n * (n - 1) // 2) < 0.5]
        if not len(e):
            continue
        for kind in rg.KINDS:
            assert rg.rank(kind, p, e) == np.linalg.matrix_rank(rg.rigidity_matrix(kind, p, e))
        assert rg.rank("bearing", p, e) == rg.rank("distance", p, e)
    # the classical rows p_j - p_i: the same rank as the unit rows
    e = complete(5)
    p = RNG.normal(size=(5, 2))
    classical = rg.distance_rigidity_matrix(p, e) * np.linalg.norm(
        p[e[:, 1]] - p[e[:, 0]], axis=1)[:, None]
    assert np.linalg.matrix_rank(classical) == 7
    # the kernel of R_B holds the translations and the scaling
    rb = rg.bearing_rigidity_matrix(p, e)
    for motion in (np.tile([1.0, 0.0], 5), np.tile([0.0, 1.0], 5), p.ravel()):
        assert np.abs(rb @ motion).max() < 1e-12


def test_missing_edges_complete_a_graph_with_the_fewest_edges():
    for _ in range(25):
        n = int(RNG.integers(4, 12))
        p = RNG.normal(size=(n, 2))
        e = complete(n)[RNG.random(n * (n - 1) // 2) < 0.3]
        for kind in rg.KINDS:
            r = rg.rigidity(kind, p, e)
            assert len(r.suggested) == r.missing
            assert r.missing == (r.needed - r.rank) // (2 if kind == "displacement" else 1)
            assert rg.is_rigid(kind, p, np.concatenate([e.reshape(-1, 2), r.suggested]))
            assert not set(map(tuple, r.suggested.tolist())) & set(map(tuple, e.tolist()))


def test_knn_rigidity_is_monotone_and_the_smallest_k_is_found():
    p = RNG.normal(size=(10, 2))
    edges = [weight_edges(knn_graph(p, k)) for k in range(1, 10)]
    rigid = [rg.is_rigid("distance", p, e) for e in edges]
    assert rigid == sorted(rigid)  # False ... False True ... True
    k = rg.smallest_rigid_knn("distance", p, lambda q, k: weight_edges(knn_graph(q, k)))
    assert k == rigid.index(True) + 1


# --- the tolerance -----------------------------------------------------------------------


def test_the_tolerance_sits_far_from_both_kinds_of_singular_values():
    """Over random frameworks of 4 to 200 points: the singular values that are zero in exact
    arithmetic (2N - 3 - generic rank of them) come out below 1e-13 sigma_max, the nonzero
    ones above 1e-6 sigma_max; the threshold sqrt(eps) sigma_max = 1.5e-8 is between."""
    zero, nonzero = 0.0, 1.0
    for n in (4, 6, 10, 30, 60, 200):
        for _ in range(4 if n < 100 else 1):
            p = RNG.uniform(-1, 1, size=(n, 2))
            k = int(RNG.integers(1, 5))
            e = weight_edges(knn_graph(p, min(k, n - 1)))
            s = np.linalg.svd(rg._rows("distance", p, e), compute_uv=False)
            s = np.concatenate([s, np.zeros(max(2 * n - len(s), 0))]) / s.max()
            r = pebble_rank(n, e)  # the generic rank: points drawn at random are generic
            s = np.sort(s)[::-1]
            nonzero = min(nonzero, s[r - 1])
            zero = max(zero, s[r] if r < len(s) else 0.0)
    assert zero < 1e-13 and nonzero > 1e-6, (zero, nonzero)
    assert zero < rg.RELATIVE_TOLERANCE < nonzero


# --- an independent check: Laman's condition by the (2, 3) pebble game -------------------


def pebble_rank(n: int, edges) -> int:
    """The number of independent edges of the generic rigidity matroid in the plane, by the
    (2, 3) pebble game of Jacobs and Hendrickson (1997) on a networkx DiGraph: each vertex
    has 2 pebbles, an edge is independent when 4 pebbles can be gathered on its ends."""
    d = nx.DiGraph()
    d.add_nodes_from(range(n))
    pebbles = [2] * n

    def gather(u, keep):
        """Move a free pebble to u along a directed path avoiding ``keep``; reverse it."""
        seen = {u, keep}
        stack = [(u, iter(d.successors(u)))]
        parent = {}
        while stack:
            x, it = stack[-1]
            y = next(it, None)
            if y is None:
                stack.pop()
                continue
            if y in seen:
                continue
            seen.add(y)
            parent[y] = x
            if pebbles[y] > 0:
                pebbles[y] -= 1
                pebbles[u] += 1
                while y != u:  # reverse the path u -> ... -> y
                    x = parent[y]
                    d.remove_edge(x, y)
                    d.add_edge(y, x)
                    y = x
                return True
            stack.append((y, iter(list(d.successors(y)))))
        return False

    independent = 0
    for u, v in edges:
        u, v = int(u), int(v)
        while pebbles[u] < 2 and gather(u, v):
            pass
        while pebbles[v] < 2 and gather(v, u):
            pass
        if pebbles[u] + pebbles[v] == 4:
            d.add_edge(u, v)
            pebbles[u] -= 1
            independent += 1
    return independent


def test_pebble_game_on_known_graphs():
    assert pebble_rank(3, [(0, 1), (1, 2), (0, 2)]) == 3
    assert pebble_rank(4, [*CYCLE4, (0, 2), (1, 3)]) == 5  # K4: one edge too many
    k33 = [(i, j) for i in (0, 2, 4) for j in (1, 3, 5)]
    assert pebble_rank(6, k33) == 9
    # two K4s joined by one edge: 11 edges, independent 5 + 5 + 1 = 11 < 13
    k4 = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    two = k4 + [(a + 4, b + 4) for a, b in k4] + [(3, 4)]
    assert pebble_rank(8, two) == 11


def test_rigidity_matches_laman_on_random_graphs():
    """At random (generic) points, the numerical rank is the generic rank that the pebble
    game counts, on 150 random graphs of 3 to 14 vertices (networkx G(n, m))."""
    agree = 0
    for trial in range(150):
        n = int(RNG.integers(3, 15))
        m = int(RNG.integers(n - 1, min(n * (n - 1) // 2, 3 * n) + 1))
        g = nx.gnm_random_graph(n, m, seed=trial)
        e = np.array(list(g.edges()), dtype=int).reshape(-1, 2)
        p = RNG.normal(size=(n, 2))
        r = pebble_rank(n, e)
        assert rg.rank("distance", p, e) == r, (n, e.tolist())
        assert rg.is_rigid("distance", p, e) == (r == 2 * n - 3)
        assert rg.rigidity("bearing", p, e).missing == 2 * n - 3 - r
        agree += 1
    assert agree == 150


def test_rigidity_matches_pyrigi():
    pyrigi = pytest.importorskip("pyrigi")
    for trial in range(30):
        n = int(RNG.integers(3, 10))
        m = int(RNG.integers(n - 1, min(n * (n - 1) // 2, 2 * n) + 1))
        g = nx.gnm_random_graph(n, m, seed=100 + trial)
        e = np.array(list(g.edges()), dtype=int).reshape(-1, 2)
        p = RNG.normal(size=(n, 2))
        G = pyrigi.Graph([tuple(map(int, x)) for x in e])
        G.add_vertices(range(n))
        assert rg.is_rigid("distance", p, e) == G.is_rigid()
        # PyRigi's own infinitesimal test at the same points, and at points on a circle for
        # K_{3,3} (not generic: flexible)
        F = pyrigi.Framework(G, {i: [float(x), float(y)] for i, (x, y) in enumerate(p)})
        assert rg.is_rigid("distance", p, e) == F.is_inf_rigid(numerical=True)
    k33 = [(i, j) for i in (0, 2, 4) for j in (1, 3, 5)]
    circle = regular_polygon(6)
    F = pyrigi.Framework(pyrigi.Graph(k33), {i: list(map(float, circle[i])) for i in range(6)})
    assert rg.is_rigid("distance", circle, k33) == F.is_inf_rigid(numerical=True) is False


# --- scenario files: a graph that cannot hold the shape, and other bad input ------------


def scenario(tmp_path, formation: str, count: int = 4, name: str = "bad.toml") -> Path:
    f = tmp_path / name
    f.write_text(
        f"[robots]\ncount = {count}\n[robots.random]\nseed = 1\n\n[formation]\n{formation}\n"
        "[simulation]\nduration = 1.0\n"
    )
    return f


def refused(capsys, tmp_path, formation, says, count=4):
    f = scenario(tmp_path, formation, count)
    out = tmp_path / "out"
    code, stdout, err = cli(capsys, "run", f, "--out", out, "--quiet")
    lines = err.strip().splitlines()
    assert code == 2, (code, stdout, err)
    assert len(lines) == 1 and lines[0].startswith(f"error: {f}: "), err
    assert "Traceback" not in stdout + err
    for s in (says,) if isinstance(says, str) else says:
        assert s in lines[0], (s, lines[0])
    assert not out.exists()
    return lines[0]


SQUARE_TOML = 'shape = "points"\npoints = [[0, 0], [1, 0], [1, 1], [0, 1]]\n'
BAD = {
    "not rigid": (SQUARE_TOML + 'graph = "edges"\nedges = [[1, 2], [2, 3], [3, 4], [4, 1]]',
                  ("formation.edges", "rank 4, 2N - 3 = 5", "add 1 more edge",
                   "e.g. [1, 3]")),
    "not bearing rigid": (SQUARE_TOML + 'kind = "bearing"\ngraph = "edges"\n'
                          'edges = [[1, 2], [2, 3], [3, 4], [4, 1]]',
                          ("bearing rigidity matrix has rank 4", "add 1 more edge")),
    "not connected": ('shape = "polygon"\nkind = "displacement"\ngraph = "edges"\n'
                      'edges = [[1, 2], [3, 4]]',
                      ("falls apart into 2 pieces", "add 1 more edge", "e.g. [")),
    "knn too sparse": ('shape = "polygon"\ngraph = "knn"\nneighbors = 2',
                       ("formation.graph = 'knn' with neighbors = 2", "lacks 1 more edge",
                        "use neighbors = 3")),
    "sparse line": ('shape = "line"\ngraph = "edges"\nedges = [[1, 2], [2, 3], [3, 4], '
                    '[1, 3], [2, 4]]', ("collinear", "graph = 'complete'")),
    "bearing line": ('shape = "line"\nkind = "bearing"', ("collinear", "kind = 'displacement'")),
    "edge out of range": ('shape = "polygon"\ngraph = "edges"\nedges = [[1, 2], [2, 5]]',
                          ("formation.edges[1] = [2, 5]", "use robot numbers 1 ... 4")),
    "edge from 0": ('shape = "polygon"\ngraph = "edges"\nedges = [[0, 1]]',
                    ("formation.edges[0] = [0, 1]", "numbered from 1")),
    "self-loop": ('shape = "polygon"\ngraph = "edges"\nedges = [[1, 2], [3, 3]]',
                  ("formation.edges[1] = [3, 3] joins robot 3 to itself", "remove it")),
    "duplicate": ('shape = "polygon"\ngraph = "edges"\nedges = [[1, 2], [2, 3], [2, 1]]',
                  ("formation.edges[2] = [2, 1] repeats formation.edges[0] = [1, 2]",
                   "give each edge once")),
    "three numbers": ('shape = "polygon"\ngraph = "edges"\nedges = [[1, 2, 3]]',
                      ("formation.edges[0] = [1, 2, 3]", "give two")),
    "not a whole number": ('shape = "polygon"\ngraph = "edges"\nedges = [[1, 2.5]]',
                           ("formation.edges[0][1] = 2.5", "whole number")),
    "edges without graph": ('shape = "polygon"\nedges = [[1, 2]]',
                            ("formation.edges is given but formation.graph = 'complete'",
                             'set graph = "edges"')),
    "graph without edges": ('shape = "polygon"\ngraph = "edges"',
                            ("formation.graph = 'edges' needs formation.edges",)),
    "empty edges": ('shape = "polygon"\ngraph = "edges"\nedges = []',
                    ("formation.edges = []", "at least one edge")),
    "scale edge not an edge": ('shape = "polygon"\nkind = "bearing"\ngraph = "edges"\n'
                               'edges = [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]]\n'
                               'scale_edge = [2, 4]',
                               ("formation.scale_edge = [2, 4] is not an edge of "
                                "formation.edges", "e.g. [1, 2]")),
    "scale edge out of range": ('shape = "polygon"\nkind = "bearing"\nscale_edge = [1, 7]',
                                ("formation.scale_edge = [1, 7]", "1 ... 4")),
    "scale edge to itself": ('shape = "polygon"\nkind = "bearing"\nscale_edge = [2, 2]',
                             ("formation.scale_edge = [2, 2]", "two different robots")),
    "no scale reference": ('shape = "polygon"\nkind = "bearing"\nscale_edge = []',
                           ("formation.scale_edge = []", "needs a scale reference")),
    "default scale edge missing": ('shape = "polygon"\nkind = "bearing"\ngraph = "edges"\n'
                                   'edges = [[1, 3], [2, 3], [3, 4], [4, 1], [2, 4]]',
                                   ("has no scale reference",
                                    "the default formation.scale_edge = [1, 2]",
                                    "e.g. [1, 3]")),
    "scale edge for distances": ('shape = "polygon"\nscale_edge = [1, 2]',
                                 ("formation.scale_edge sets the scale of a bearing formation",
                                  "kind = 'bearing'")),
    "bearing from a table": ('shape = "distances"\nkind = "bearing"\ndistances = '
                             '[[0, 1, 1, 1], [1, 0, 1, 1], [1, 1, 0, 1], [1, 1, 1, 0]]',
                             ("formation.kind = 'bearing' needs target points",)),
    "kind unknown": ('shape = "polygon"\nkind = "angle"',
                     ('formation.kind = "angle"', "'distance', 'displacement' or 'bearing'")),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_refused_in_one_line(capsys, tmp_path, case):
    formation, says = BAD[case]
    refused(capsys, tmp_path, formation, says)


def test_validate_refuses_what_run_refuses(capsys, tmp_path):
    f = scenario(tmp_path, BAD["not rigid"][0])
    code, _, err = cli(capsys, "validate", f)
    assert code == 2 and re.match(r"error: .*formation\.edges: these 4 edges", err)
    ok = scenario(tmp_path, SQUARE_TOML + 'graph = "edges"\nedges = [[1, 2], [2, 3], [3, 4], '
                  '[4, 1], [1, 3]]', name="ok.toml")
    code, out, err = cli(capsys, "validate", ok)
    assert code == 0 and err == "", err


def test_accepted_graphs():
    """What passes: the complete graph on a line (distance), knn graphs that are rigid, and
    every connected graph of displacement targets."""
    from phalanx.config.scenario import scenario_from_dict

    base = {"robots": {"count": 5, "random": {"seed": 2}}, "simulation": {"duration": 1.0}}
    for form in (
        {"shape": "line"},
        {"shape": "polygon", "graph": "knn", "neighbors": 3},
        {"shape": "line", "kind": "displacement", "graph": "edges",
         "edges": [[1, 2], [2, 3], [3, 4], [4, 5]]},
        {"shape": "polygon", "kind": "bearing", "graph": "knn", "neighbors": 3},
    ):
        scenario_from_dict({**base, "formation": form})
