"""Model-file text shared by the tests: the paper's room subsystem, TOML matrices, the
random-network subsystem block, and parsing a text with replacements."""

from __future__ import annotations

import tomllib

import numpy as np
from ctabs.app.modelfile import Model, parse_model

# The paper's room (Sec. 6): one temperature, heater input, ring neighbour coupling.
ROOM = """[subsystems.room]
A = [[-0.105]]
B = [[0.5]]
C1 = [[1.0]]
C2 = [[1.0]]
D = [[0.05]]
G = [[0.5]]
b = [-0.005]
X = { lower = [20.0], upper = [21.0] }
X_hat = { lower = [20.0], upper = [21.0] }
x0 = [20.5]
"""


def toml_matrix(M) -> str:
    """A 2-D array as a TOML array of arrays (6 significant digits)."""
    return "[" + ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in M) + "]"


def random_network_block(n: int, N: int, kind: str, A, D, G, C, b=None) -> str:
    """``[subsystems.s]`` to the abstraction's inputs for N copies of one n-dimensional
    subsystem (B = I, C1 = C2 = C, X = [-30, 30]^n, X_hat = [-0.2, 0.2]^n, x0 = 0)."""
    b_line = "" if b is None else f"b = {[float(v) for v in b]}\n"
    return f"""[subsystems.s]
A = {toml_matrix(A)}
B = {toml_matrix(np.eye(n))}
C1 = {toml_matrix(C)}
C2 = {toml_matrix(C)}
D = {toml_matrix(D)}
G = {toml_matrix(G)}
{b_line}X = {{ lower = {[-30.0] * n}, upper = {[30.0] * n} }}
X_hat = {{ lower = {[-0.2] * n}, upper = {[0.2] * n} }}
x0 = {[0.0] * n}
[network]
members = [{{ template = "s", count = {N} }}]
coupling = {{ kind = "{kind}" }}
[abstraction]
counts = {[9] * n}
inputs = {{ max = {[0.05] * n} }}
"""


def parse_text(text: str, path: str, **replace: str) -> Model:
    """Parses model-file text after replacing each key of ``replace`` by its value."""
    for k, v in replace.items():
        text = text.replace(k, v)
    return parse_model(tomllib.loads(text), path)


# A three-room ring with a stochastic abstraction, small enough for CLI round trips.
SMALL = (
    """
[model]
name = "small"
[options]
tau = 0.1
"""
    + ROOM
    + """[network]
members = [{ template = "room", count = 3 }]
coupling = { kind = "ring" }
[abstraction]
counts = [21]
inputs = { max = [0.1] }
noise_std = [0.02]
[certificate]
kappa_tilde = 191.8
kappa_bar = 0.499
[spec]
safe = { lower = [20.0], upper = [21.0] }
horizon = 5
eps = 0.3
[simulation]
paths = 300
seed = 9
substeps = 2
plot_paths = 5
"""
)
