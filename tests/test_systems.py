"""Models: shape validation, topologies, identical-subsystem detection."""

from __future__ import annotations

import re

import ctabs
import numpy as np
import pytest
import scipy.sparse as sp
from ctabs.exceptions import InvalidArgumentError


def names(ei, arg):
    """The error names the argument, as an attribute and in its message."""
    assert ei.value.argument == arg, (ei.value.argument, arg)
    assert re.search(rf"(?<!\w){re.escape(arg)}(?!\w)", str(ei.value)), (arg, str(ei.value))


def room(b=-0.005):
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, b)


def test_scalar_and_one_d_inputs():
    r = room()
    assert r.A.shape == (1, 1) and r.G.shape == (1, 1) and r.b.shape == (1,)
    s = ctabs.AffineSubsystem(
        np.eye(3),
        np.eye(3)[:, :2],
        [1, 0, 0],
        [0, 1, 0],
        np.zeros((3, 0)),
        [0.1, 0.2, 0.3],
        [1, 2, 3],
    )
    assert s.G.shape == (3, 1)  # G ∈ R^n as the paper writes it
    assert s.C1.shape == (1, 3) and s.C2.shape == (1, 3)
    assert (s.n, s.m, s.p, s.q1, s.q2, s.r) == (3, 2, 0, 1, 1, 1)


@pytest.mark.parametrize(
    "kw,arg",
    [
        (dict(A=np.ones((2, 3))), "A"),
        (dict(C1=np.ones((1, 3))), "C1"),
        (dict(C2=np.ones((1, 3))), "C2"),
        (dict(D=np.ones((3, 1))), "D"),
        (dict(G=np.ones((3, 1))), "G"),
        (dict(b=[1.0, np.inf]), "b"),
        (dict(B=[[np.nan], [0.0]]), "B"),
    ],
)
def test_shape_and_value_errors(kw, arg):
    base = dict(
        A=np.eye(2),
        B=np.ones((2, 1)),
        C1=np.eye(2),
        C2=np.eye(2),
        D=np.ones((2, 1)),
        G=np.eye(2),
        b=[0.0, 0.0],
    )
    base.update(kw)
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.AffineSubsystem(**base)
    names(ei, arg)


def test_ring_matches_case_study_coupling():
    n = 7
    net = ctabs.Network.ring(room(), n)
    M = net.coupling.toarray()
    expected = np.zeros((n, n))
    for i in range(n):
        expected[i, (i + 1) % n] = expected[i, (i - 1) % n] = 1
    np.testing.assert_array_equal(M, expected)
    assert len(net.groups) == 1 and net.n_subsystems == n


def test_line_and_edges_agree():
    n = 5
    line = ctabs.Network.line(room(), n, weight=0.5)
    edges = [(i, i + 1) for i in range(n - 1)] + [(i + 1, i) for i in range(n - 1)]
    other = ctabs.Network.from_edges([room()] * n, edges, [0.5] * len(edges))
    assert (line.coupling != other.coupling).nnz == 0
    assert line.coupling.sum() == pytest.approx(0.5 * 2 * (n - 1))


def test_from_edges_matrix_weights_and_offsets():
    a = ctabs.AffineSubsystem(
        np.eye(2) * -1, np.eye(2), np.eye(2), np.eye(2)[:1], np.ones((2, 2)), np.eye(2), [0, 0]
    )  # p = 2, q2 = 1
    c = room()  # p = 1, q2 = 1
    net = ctabs.Network.from_edges([a, c], [(0, 1), (1, 0)], [np.array([[2.0], [3.0]]), 4.0])
    M = net.coupling.toarray()
    np.testing.assert_array_equal(M, [[0, 2], [0, 3], [4, 0]])
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.from_edges([a, c], [(0, 1)], [1.0])  # p_0 = 2 != q2_1 = 1
    names(ei, "weights")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.from_edges([a, c], [(0, 5)])
    names(ei, "edges")


def test_identical_subsystems_detected_by_content():
    r1, r2, r3 = room(), room(), room(b=-0.01)
    net = ctabs.Network([r1, r2, r3, r1], sp.csr_matrix((4, 4)))
    assert net.group_of.tolist() == [0, 0, 1, 0]
    assert [g.tolist() for g in net.groups] == [[0, 1, 3], [2]]
    assert r1 == r2 and r1 != r3 and hash(r1) == hash(r2)


def test_coupling_validation():
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network([room(), room()], np.ones((3, 2)))
    names(ei, "coupling")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network([room(), room()], np.array([[0, np.nan], [1, 0]]))
    names(ei, "coupling")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.ring(room(), 2)
    names(ei, "n")
    # arbitrary real entries are fine
    net = ctabs.Network([room(), room()], [[0, -2.5], [1e3, 0]])
    assert net.coupling.nnz == 2


def test_large_ring_is_cheap():
    net = ctabs.Network.ring(room(), 100_000)
    assert net.coupling.nnz == 200_000 and len(net.groups) == 1
    assert isinstance(net.to_dict()["coupling"]["row"], list)
