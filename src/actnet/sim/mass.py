"""MuJoCo's sparse mass matrix, the same to the caller in MuJoCo 3 and 4.

MuJoCo keeps the joint-space inertia ``M (nv, nv)`` as the lower triangle of each row's
nonzeros: a row holds the DOF's ancestors in the kinematic tree and the DOF itself. MuJoCo 4
stores it as ``MjData.M`` in compressed sparse rows (``M_rowadr``, ``M_rownnz``,
``M_colind``; the diagonal last in each row); MuJoCo 3 as ``MjData.qM``, each row from its
diagonal at ``dof_Madr`` up the chain of parents (``dof_parentid``); late 3.3 releases keep
both and factor ``M``. :func:`storage` says which array ``mj_factorM`` factors,
:func:`sparse_layout` gives its layout as compressed rows, for the compiled kernels that read
or write the matrix directly; :func:`mass_matrix_function` the dense matrix;
:class:`ShiftedMass` solves with the matrix plus a diagonal.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import mujoco
import numpy as np


@functools.cache
def storage() -> str:
    """The ``MjData`` array that holds the sparse mass matrix ``mj_factorM`` factors: ``"M"``
    (compressed rows: MuJoCo 4, and late 3.3 releases, which also keep ``qM``) or ``"qM"``
    (MuJoCo 3's own layout). Found by factoring a one-DOF model's matrix, not by the version."""
    if not hasattr(mujoco.MjData, "M"):
        return "qM"
    if not hasattr(mujoco.MjData, "qM"):
        return "M"
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint type="slide"/><geom size="0.1" mass="1"/></body></worldbody></mujoco>')
    data = mujoco.MjData(model)
    data.qM[:], data.M[:] = 2.0, 4.0
    mujoco.mj_factorM(model, data)
    x = np.zeros((1, 1))
    mujoco.mj_solveM(model, data, x, np.ones((1, 1)))
    return "M" if abs(x[0, 0] - 0.25) < 1e-12 else "qM"


class SparseLayout(NamedTuple):
    """Where the entries of ``M``'s first ``n`` rows lie in :func:`mass_of`'s ``(nM,)`` array.

    rowadr, rownnz ``(n,)``: each row's first entry and its count; colind ``(nM,)``: each
    entry's column; diagonal ``(n,)``: each row's diagonal entry. All int64.
    """

    rowadr: np.ndarray
    rownnz: np.ndarray
    colind: np.ndarray
    diagonal: np.ndarray


def mass_of(data: mujoco.MjData) -> np.ndarray:
    """``data``'s sparse mass matrix ``(nM,)`` (a view; computed by ``mj_step1``/``mj_forward``):
    the array ``mj_factorM`` factors (:func:`storage`)."""
    return getattr(data, storage())


def sparse_layout(model: mujoco.MjModel, n: int | None = None) -> SparseLayout:
    """The layout of the mass matrix's first ``n`` rows (default: all ``nv``)."""
    n = model.nv if n is None else n
    as_int = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
    if storage() == "M":
        rowadr, rownnz = as_int(model.M_rowadr[:n]), as_int(model.M_rownnz[:n])
        return SparseLayout(rowadr, rownnz, as_int(model.M_colind), rowadr + rownnz - 1)
    rowadr = as_int(model.dof_Madr[:n])
    rownnz = np.zeros(n, dtype=np.int64)
    colind = np.zeros(model.nM, dtype=np.int64)
    for i in range(n):  # the row from the diagonal up the chain of parents
        j = i
        while j >= 0:
            colind[rowadr[i] + rownnz[i]] = j
            rownnz[i] += 1
            j = model.dof_parentid[j]
    return SparseLayout(rowadr, rownnz, colind, rowadr.copy())


def mass_matrix_function():
    """``f(model, data, out)`` writing the dense ``(nv, nv)`` mass matrix of ``data``'s state
    into ``out`` (``mj_fullM`` takes the data in MuJoCo 4, the sparse matrix in MuJoCo 3)."""
    if not hasattr(mujoco.MjData, "qM"):
        return mujoco.mj_fullM
    return lambda model, data, out: mujoco.mj_fullM(model, out, data.qM)


class ShiftedMass:
    """Solves ``(M + S) x = y``, a state's mass matrix ``M`` plus a diagonal ``S`` on its first
    ``n`` DOFs, with MuJoCo's own sparse ``L^T D L`` factorisation (``mj_factorM``,
    ``mj_solveM``) of a private ``MjData``, so the state's own factor, which the constraint
    solver uses next, is left as it is.

    The caller writes ``M + S`` into :attr:`mass` (MuJoCo's sparse storage, ``(nM,)``; each
    DOF's diagonal entry at :attr:`diagonal`, ``(n,)`` int64), then calls :meth:`solve`.
    """

    def __init__(self, model: mujoco.MjModel, n: int) -> None:
        self.model = model
        self.factor = mujoco.MjData(model)
        self.mass = mass_of(self.factor)
        self.diagonal = sparse_layout(model, n).diagonal

    def solve(self, x: np.ndarray, y: np.ndarray) -> None:
        """``x (1, nv) = (M + S)^-1 y (1, nv)`` for the matrix in :attr:`mass`."""
        mujoco.mj_factorM(self.model, self.factor)
        mujoco.mj_solveM(self.model, self.factor, x, y)
