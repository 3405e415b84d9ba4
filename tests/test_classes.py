"""systems.Classes, the one grouping of identical subsystems (Network.classes) and of
shared certificates (composition), against a plain dictionary grouping."""

from __future__ import annotations

import ctabs
import numpy as np
from ctabs.systems import Classes
from hypothesis import given
from hypothesis import strategies as st


def _naive(items: list, key) -> tuple[list, list[int]]:
    """Classes in order of first appearance, by key (or identity)."""
    first: dict = {}
    reps, of = [], []
    for it in items:
        k = id(it) if key is None else key(it)
        if k not in first:
            first[k] = len(reps)
            reps.append(it)
        of.append(first[k])
    return reps, of


@given(st.lists(st.integers(0, 5), max_size=40), st.booleans())
def test_partition_matches_a_dictionary_grouping(labels: list[int], by_key: bool) -> None:
    # objects with repeated identities (several references to one object) and distinct
    # objects that are equal by key
    pool = [[v] for v in range(6)] + [[v] for v in range(6)]
    items = [pool[v + 6 * (i % 2)] for i, v in enumerate(labels)]
    key = (lambda o: o[0]) if by_key else None
    cl = Classes.of_items(items, key=key)
    reps, of = _naive(items, key)
    assert len(cl) == len(reps)
    assert all(a is b for a, b in zip(cl.representatives, reps, strict=True))
    np.testing.assert_array_equal(cl.of, np.asarray(of, dtype=np.int64))
    for k, m in enumerate(cl.members):
        np.testing.assert_array_equal(m, np.flatnonzero(np.asarray(of) == k))
    assert not cl.of.flags.writeable


def test_network_classes_group_equal_rooms() -> None:
    room = ctabs.AffineSubsystem(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)
    twin = ctabs.AffineSubsystem(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)
    other = ctabs.AffineSubsystem(A=-0.2, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)
    M = ctabs.Network.ring(room, 4).coupling
    net = ctabs.Network([room, twin, other, room], M)
    assert len(net.classes) == 2
    np.testing.assert_array_equal(net.classes.of, [0, 0, 1, 0])
    np.testing.assert_array_equal(net.group_of, net.classes.of)
    assert [m.tolist() for m in net.groups] == [[0, 1, 3], [2]]
    assert net.representatives[0] is room and net.representatives[1] is other
