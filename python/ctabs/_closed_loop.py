"""The parts of the closed-loop Monte Carlo of :mod:`ctabs.simulate`.

- :class:`NetworkLayout`: which subsystem's states, internal inputs and internal outputs
  sit where in the network's stacked vectors, and the coupling ``w = M ζ2``.

Every part is deterministic; only the steppers draw random numbers, through the
chunk's generator, in the order :func:`ctabs.simulate.run_chunk` calls them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ctabs.exceptions import InvalidArgumentError

__all__ = ["GroupLayout", "NetworkLayout", "in_box", "mm"]


def mm(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``x @ A.T`` over the last axis; fast for the tiny matrices of subsystems."""
    if A.shape == (1, 1):
        return x * A[0, 0]
    lead = x.shape[:-1]
    return (x.reshape(-1, x.shape[-1]) @ A.T).reshape(*lead, A.shape[0])


def in_box(y: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """All coordinates of all subsystems in the box: (paths, N_g, q) -> (paths, N_g)."""
    return np.all((y >= box[0]) & (y <= box[1]), axis=-1)


@dataclass(frozen=True, eq=False)
class GroupLayout:
    """Where the members of one class of identical subsystems sit in the network.

    Attributes
    ----------
    members : ndarray of int64, (N_g,)
        Indices of the subsystems in the network.
    n, p, q2, r, m : int
        A member's state, internal input, internal output, noise and input dimensions.
    sidx, pidx, qidx : ndarray of int, (N_g, n), (N_g, p), (N_g, q2)
        Each member's coordinates in the stacked state ξ, internal input w and internal
        output ζ2.
    A_cl : ndarray, (n, n)
        ``A + BK``.
    resid : ndarray, (n, p)
        ``D − BH``, zero under ``Con_3``.
    C1P, C2P : ndarray
        ``C1 P`` and ``C2 P``: the outputs of the abstraction ``ξ̂`` through the interface.
    """

    members: np.ndarray
    n: int
    p: int
    q2: int
    r: int
    m: int
    sidx: np.ndarray
    pidx: np.ndarray
    qidx: np.ndarray
    A_cl: np.ndarray
    resid: np.ndarray
    C1P: np.ndarray
    C2P: np.ndarray


@dataclass(frozen=True, eq=False)
class NetworkLayout:
    """The network's stacked vectors and its coupling ``w = M ζ2``.

    Attributes
    ----------
    groups : list of GroupLayout
        One per class, in the order of the simulation's groups.
    owner : ndarray of int, (N,)
        The class of every subsystem.
    subsystems : list
        The subsystem (``A, B, C1, C2, D, G, b``) of every network index.
    s_off, p_off, q_off : ndarray of int, (N + 1,)
        Offsets of every subsystem's state, internal input and internal output.
    M : scipy.sparse.csr_matrix, (Σp_i, Σq2_i)
    has_coupling : bool
        ``M`` has a nonzero entry.
    coupled : bool
        Some class has ``D ≠ BH`` under a nonzero coupling: the closed loops of the
        subsystems do not separate (``Con_3`` residual).
    """

    groups: list[GroupLayout]
    owner: np.ndarray
    subsystems: list[Any]
    s_off: np.ndarray
    p_off: np.ndarray
    q_off: np.ndarray
    M: sp.csr_matrix
    has_coupling: bool
    coupled: bool

    @classmethod
    def build(cls, groups: Sequence[Any], M: Any, n_subsystems: int) -> NetworkLayout:
        """Lay out ``groups`` (``ctabs.simulate.GroupSpec``) over ``n_subsystems``.

        Raises
        ------
        InvalidArgumentError
            When the groups do not cover every subsystem, or ``M`` has the wrong shape.
        """
        N = n_subsystems
        owner = np.full(N, -1)
        for g, grp in enumerate(groups):
            owner[grp.members] = g
        if np.any(owner < 0):
            raise InvalidArgumentError("groups do not cover every subsystem", "groups")
        sub_of = [groups[owner[i]].subsystem for i in range(N)]
        n_i = np.array([s.A.shape[0] for s in sub_of])
        p_i = np.array([s.D.shape[1] for s in sub_of])
        q2_i = np.array([s.C2.shape[0] for s in sub_of])
        s_off = np.concatenate([[0], np.cumsum(n_i)])
        p_off = np.concatenate([[0], np.cumsum(p_i)])
        q_off = np.concatenate([[0], np.cumsum(q2_i)])
        M = sp.csr_matrix(M)
        if M.shape != (int(p_off[-1]), int(q_off[-1])):
            raise InvalidArgumentError(
                f"M has shape {M.shape}, expected {(int(p_off[-1]), int(q_off[-1]))}", "M"
            )
        has_coupling = M.nnz > 0
        layouts = []
        coupled = False
        for grp in groups:
            s, itf = grp.subsystem, grp.interface
            n, p, q2 = s.A.shape[0], s.D.shape[1], s.C2.shape[0]
            members = np.asarray(grp.members, dtype=np.int64)
            resid = s.D - s.B @ itf.H if p else np.zeros((n, 0))
            if p and has_coupling and np.abs(resid).max() > 1e-10 * max(1.0, np.abs(s.D).max()):
                coupled = True
            layouts.append(
                GroupLayout(
                    members=members,
                    n=n,
                    p=p,
                    q2=q2,
                    r=s.G.shape[1],
                    m=s.B.shape[1],
                    sidx=s_off[members][:, None] + np.arange(n),
                    pidx=p_off[members][:, None] + np.arange(p),
                    qidx=q_off[members][:, None] + np.arange(q2),
                    A_cl=s.A + s.B @ itf.K,
                    resid=resid,
                    C1P=s.C1 @ itf.P,
                    C2P=s.C2 @ itf.P,
                )
            )
        return cls(
            groups=layouts,
            owner=owner,
            subsystems=sub_of,
            s_off=s_off,
            p_off=p_off,
            q_off=q_off,
            M=M,
            has_coupling=has_coupling,
            coupled=coupled,
        )

    @property
    def n_subsystems(self) -> int:
        return len(self.subsystems)

    @property
    def n_states(self) -> int:
        """``Σ n_i``."""
        return int(self.s_off[-1])

    @property
    def n_noise(self) -> int:
        """``Σ r_i``."""
        return sum(s.G.shape[1] for s in self.subsystems)

    @property
    def n_coupling(self) -> int:
        """``Σ q2_i``."""
        return int(self.q_off[-1])

    @property
    def n_inputs(self) -> int:
        """``Σ m_i``."""
        return sum(s.B.shape[1] for s in self.subsystems)

    def coupling(self, zeta2: Sequence[np.ndarray], n_paths: int) -> list[np.ndarray]:
        """``w = M ζ2``: stack the groups' internal outputs, apply ``M``, split back.

        Parameters
        ----------
        zeta2 : sequence of ndarray, (paths, N_g, q2) per group
        n_paths : int

        Returns
        -------
        list of ndarray, (paths, N_g, p) per group
        """
        if not self.has_coupling:
            return [np.zeros((n_paths, len(d.members), d.p)) for d in self.groups]
        z = np.zeros((n_paths, self.n_coupling))
        for d, part in zip(self.groups, zeta2, strict=True):
            if d.q2:
                z[:, d.qidx] = part
        w = (self.M @ z.T).T
        return [w[:, d.pidx] for d in self.groups]

    def network_closed_loop(self) -> tuple[np.ndarray, np.ndarray]:
        """The network's closed loop ``A_cl = blkdiag(A + BK) + blkdiag(D − BH) M
        blkdiag(C2)`` and noise matrix ``blkdiag(G)``, dense."""
        N, ns = self.n_subsystems, self.n_states
        Acl = np.zeros((ns, ns))
        Gn = np.zeros((ns, self.n_noise))
        C2b = sp.block_diag([self.subsystems[i].C2 for i in range(N)], format="csr")
        Rb = sp.block_diag([self.groups[self.owner[i]].resid for i in range(N)], format="csr")
        r_off = 0
        for i in range(N):
            sl = slice(self.s_off[i], self.s_off[i + 1])
            Acl[sl, sl] = self.groups[self.owner[i]].A_cl
            r = self.subsystems[i].G.shape[1]
            Gn[sl, r_off : r_off + r] = self.subsystems[i].G
            r_off += r
        Acl += (Rb @ self.M @ C2b).toarray()
        return Acl, Gn
