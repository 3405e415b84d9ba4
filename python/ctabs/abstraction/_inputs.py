"""The abstract inputs' sets: the internal inputs ŵ the finite abstraction ranges over
and the largest abstract input ν̂ a synthesized policy applies (docs/method.md).

Both enter the closeness bound (``Thm_1a``) and the MDPs (``Eq:1``) through the
pipeline; they are pure functions of the MDP, the policy, the coupling and the grids.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from ctabs.exceptions import ConditionError, CtabsError

__all__ = ["W_HAT_LIMIT", "internal_input_values", "network_nu_hat", "reachable_input_sup"]


def network_nu_hat(per_subsystem: np.ndarray) -> float:
    """sup_k ||ν̂(k)||₂ of the stacked input ≤ sqrt(Σ_i (sup_k ||ν̂_i(k)||)²)."""
    return float(np.sqrt(np.sum(np.asarray(per_subsystem, dtype=float) ** 2)))


def reachable_input_sup(mdp: Any, policy: np.ndarray, inputs: np.ndarray, start: int) -> float:
    """Largest ||ν̂|| the time-varying policy applies along the states it can reach.

    Forward reachability from ``start`` over the kernel's support: at step k the policy
    applies ``inputs[policy[k, s]]`` in every reachable s, and every internal-input
    choice is followed (the adversary may pick any). Without a stored kernel (the
    structured engine's ``materialize=False``) every state counts as reachable, which
    can only enlarge the value.
    """
    T = policy.shape[0]
    norms = np.linalg.norm(inputs, axis=1)
    n_u = inputs.shape[0]
    try:
        P, groups = mdp.to_scipy()
    except CtabsError:
        return float(norms[np.unique(np.asarray(policy, dtype=np.int64))].max())
    P = P.tocsr()
    groups = np.asarray(groups, dtype=np.int64)
    n_states = P.shape[1]
    reach = np.zeros(n_states, dtype=bool)
    reach[start] = True
    sup = 0.0
    for k in range(T):
        states = np.nonzero(reach)[0]
        u = np.asarray(policy[k], dtype=np.int64)[states]
        sup = max(sup, float(norms[u].max()))
        cnt = groups[states + 1] - groups[states]
        n_w = np.maximum(1, cnt // n_u)
        full = cnt >= n_u
        # states with fewer choices than inputs (an absorbing sink): follow every row
        rows = [np.arange(groups[s], groups[s + 1]) for s in states[~full]]
        base = groups[states[full]] + u[full] * n_w[full]
        if base.size:
            nw = n_w[full]
            rows.append(
                np.repeat(base, nw) + (np.arange(nw.sum()) - np.repeat(np.cumsum(nw) - nw, nw))
            )
        rows_all = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        nxt = np.zeros(n_states, dtype=bool)
        if rows_all.size:
            sub = P[rows_all]
            nxt[sub.indices[sub.data > 0]] = True
        reach = nxt
    return sup


#: The largest number of distinct internal-input values ŵ one MDP ranges over.
W_HAT_LIMIT = 1000


def dedupe(points: np.ndarray, scale: float) -> np.ndarray:
    """Distinct rows up to a relative 1e-9 (sums of cell centres in different orders
    differ in the last bits; they are the same ŵ)."""
    if points.shape[0] <= 1:
        return points
    tol = 1e-9 * max(1.0, scale)
    keys = np.round(points / tol).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def minkowski(a: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
    return dedupe((a[:, None, :] + b[None, :, :]).reshape(-1, a.shape[1]), scale)


def internal_input_values(
    M: Any,
    p: np.ndarray,
    q2: np.ndarray,
    grids: list[Any],
    C2P: list[np.ndarray],
    i: int,
    *,
    limit: int = W_HAT_LIMIT,
) -> np.ndarray:
    """Every value the abstract internal input ``ŵ_i = M̂_i [Ĉ2_j ξ̂_j]_j`` can take.

    In the finite abstraction (``Eq:1``) each neighbour j sits on a cell centre of its
    grid, so ``ŵ_i`` ranges over the finite set ``Σ_j M_ij Ĉ2_j Π(X̂_j)`` with
    ``Ĉ2_j = C2_j P_j`` (``M̂ = M`` by ``Con_2a``). A grid's centres are a product of
    per-axis centres, so the set is the iterated Minkowski sum over neighbours j and
    their axes a of ``{c · (M_ij Ĉ2_j)[:, a] : c an axis-a centre}``, deduplicated after
    every sum (a lattice for uniform grids and integer couplings). The neighbours' sink
    is not a cell centre and is not covered: see ``ctabs.app.pipeline._internal_inputs`` for why
    that is sound for safety.

    Parameters
    ----------
    M : sparse matrix, (Σp, Σq2)
        The coupling.
    p, q2 : ndarray of int, (N,)
        Internal input and output dimensions per subsystem.
    grids, C2P : list, (N,)
        Grid and ``C2_j P_j`` of every subsystem.
    i : int
        The subsystem whose ŵ is enumerated.
    limit : int
        Raise when the set has more points than this.

    Returns
    -------
    ndarray, (n_w, p_i)

    Raises
    ------
    ConditionError
        ``condition="w_hat_enumeration"`` when the set exceeds ``limit``.
    """
    M = sp.csr_matrix(M)
    p_off = np.concatenate([[0], np.cumsum(p)]).astype(np.int64)
    q_off = np.concatenate([[0], np.cumsum(q2)]).astype(np.int64)
    rows = M[int(p_off[i]) : int(p_off[i + 1])]
    cols = np.unique(rows.indices[rows.data != 0])
    owners = np.unique(np.searchsorted(q_off, cols, side="right") - 1)
    factors: list[np.ndarray] = []
    for j in owners:
        L = rows[:, int(q_off[j]) : int(q_off[j + 1])].toarray() @ C2P[j]  # (p_i, n_j)
        for a in range(L.shape[1]):
            if not np.any(L[:, a]):
                continue
            c = np.asarray(grids[j].axis_centers(a), dtype=float)
            factors.append(c[:, None] * L[None, :, a])
    pi = int(p[i])
    if not factors:
        return np.zeros((1, pi))
    scale = float(sum(np.abs(f).max() for f in factors))
    # |A + B| >= max(|A|, |B|): once a partial sum exceeds the limit the result does
    out = dedupe(factors[0], scale)
    for f in factors[1:]:
        if out.shape[0] > limit:
            break
        f = dedupe(f, scale)
        out = f if f.shape[0] > limit else minkowski(out, f, scale)
    if out.shape[0] > limit:
        raise ConditionError(
            f"subsystem {i}: the abstract internal input ŵ_{i} = M̂_{i} [Ĉ2_j ξ̂_j]_j takes "
            f"more than {limit} distinct values over its neighbours' cell centres "
            f"({len(owners)} neighbours); the MDP's adversarial internal input must range "
            "over every one of them for the guarantee to hold, so ctabs refuses rather "
            "than use fewer. Use coarser neighbour grids, couplings and C2 P on a common "
            "lattice, or D_tilde = 0",
            condition="w_hat_enumeration",
        )
    return out
