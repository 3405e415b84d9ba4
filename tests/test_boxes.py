"""ctabs.boxes.Box, the one box type, and the coercions that build it from user input."""

from __future__ import annotations

import itertools
import pickle
import re

import ctabs.app.modelfile
import numpy as np
import pytest
from ctabs import _validation as v
from ctabs.abstraction.grid import Grid
from ctabs.boxes import Box
from ctabs.control.automaton import Proposition
from ctabs.exceptions import InvalidArgumentError


def test_one_type_everywhere():
    m = ctabs.app.modelfile
    assert m.Box is Box
    g = Grid([0.0, 1.0], [2.0, 3.0], counts=[2, 2])
    assert g.box == Box([0.0, 1.0], [2.0, 3.0])
    assert Proposition("a", [0.0], [1.0]).box == Box([0.0], [1.0])


def test_contains_is_the_closed_box_coordinate_by_coordinate():
    rng = np.random.default_rng(3)
    b = Box([-1.0, 0.0, 2.0], [1.0, 0.5, 2.0])  # a degenerate last axis
    pts = rng.uniform(-1.5, 2.5, size=(400, 3))
    pts[:50, 2] = 2.0
    pts[50:60] = b.lower
    pts[60:70] = b.upper
    want = [
        all(lo <= x <= hi for x, lo, hi in zip(p, (-1.0, 0.0, 2.0), (1.0, 0.5, 2.0), strict=True))
        for p in pts
    ]
    assert b.contains(pts).tolist() == want
    # leading axes are kept
    assert b.contains(pts.reshape(20, 20, 3)).shape == (20, 20)


def test_shrink_and_grow():
    b = Box([0.0, 0.0], [1.0, 4.0])
    s = b.shrink(0.25)
    assert s.lower.tolist() == [0.25, 0.25] and s.upper.tolist() == [0.75, 3.75]
    assert not s.empty
    assert b.shrink(0.5).contains(np.array([0.5, 1.0]))  # a point on axis 0, not empty
    assert b.shrink(0.6).empty and not b.shrink(0.6).contains(np.array([0.5, 1.0]))
    assert b.grow(0.5) == Box([-0.5, -0.5], [1.5, 4.5])
    assert b.shrink(-0.5) == b.grow(0.5)


def test_frozen_equal_hashable_picklable():
    b = Box([0, 1], [2, 3])
    assert b.lower.dtype == np.float64 and b.dim == 2
    with pytest.raises(AttributeError):
        b.lower = np.zeros(2)  # type: ignore[misc]
    with pytest.raises(ValueError):
        b.lower[0] = 5.0
    assert b == Box(np.array([0.0, 1.0]), (2.0, 3.0)) and b != Box([0, 1], [2, 4])
    assert len({b, Box([0, 1], [2, 3])}) == 1
    assert pickle.loads(pickle.dumps(b)) == b
    assert b.to_dict() == {"lower": [0.0, 1.0], "upper": [2.0, 3.0]}


@pytest.mark.parametrize(
    ("lower", "upper", "arg"),
    [([0.0, np.nan], [1.0, 1.0], "lower"), ([0.0], [1.0, 2.0], "upper"), ("ab", [1.0], "lower")],
)
def test_box_constructor_names_the_end(lower, upper, arg):
    with pytest.raises(InvalidArgumentError) as ei:
        Box(lower, upper)
    assert ei.value.argument == arg and str(ei.value).startswith(arg + ":")


@pytest.mark.parametrize(
    ("value", "why"),
    [
        (None, "need a box"),
        (3.0, "need a box"),
        ((0.0, 1.0, 2.0), "need a box"),
        (([0.0, 0.0, 0.0], [1.0, 1.0]), "lower end has length 3"),
        (([0.0, -np.inf], [1.0, 1.0]), "not finite"),
        (([0.0, 2.0], [1.0, 1.0]), "lower[1] = 2.0 > upper[1] = 1.0"),
        ((["a", 0.0], [1.0, 1.0]), ""),
    ],
)
def test_as_box_errors_name_the_argument(value, why):
    with pytest.raises(InvalidArgumentError) as ei:
        v.as_box(value, "X_hat", 2)
    assert ei.value.argument == "X_hat"
    assert re.match(r"X_hat\b", str(ei.value)) and why in str(ei.value)


def test_as_box_accepts_pairs_boxes_and_broadcasts():
    want = Box([1.0, 1.0], [2.0, 2.0])
    for lo, hi in itertools.product((1, [1.0], np.array([1.0, 1.0])), (2.0, [2, 2])):
        assert v.as_box((lo, hi), "X", 2) == want
    assert v.as_box(np.array([[1.0, 1.0], [2.0, 2.0]]), "X", 2) == want
    assert v.as_box(want, "X", 2) == want
    assert v.as_box(([3.0], [3.0]), "X", 1) == Box([3.0], [3.0])  # a point is a box


def test_box_strict_and_degenerate():
    with pytest.raises(InvalidArgumentError) as ei:
        v.box([0.0, 1.0], [1.0, 1.0], "grid")
    assert ei.value.argument == "grid.upper" and "empty on axis 1" in str(ei.value)
    assert v.box([0.0, 1.0], [1.0, 1.0], "grid", degenerate=True) == Box([0, 1], [1, 1])
    with pytest.raises(InvalidArgumentError) as ei:
        v.box([0.0, 2.0], [1.0, 1.0], "", degenerate=True)
    assert ei.value.argument == "upper"
