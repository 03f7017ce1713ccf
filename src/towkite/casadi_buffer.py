"""Evaluate a CasADi function on preallocated numpy buffers, without per-call conversions.

A plain call ``f(x, u)`` with numpy arguments converts every argument to a ``DM`` and every result back,
which costs 10–40 µs per call, several times what the SX virtual machine needs for the plant's 1,536
instructions (~4 µs). ``ca.Function.buffer()`` binds caller-owned contiguous arrays to the inputs and
outputs once; an evaluation then runs the same SX virtual machine on them, so the numbers are the ones a
plain call returns, bit for bit (``tests/test_casadi_buffer.py``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class BufferedFunction:
    """A ``ca.Function`` bound to numpy arrays: write :attr:`args`, call, read :attr:`res`.

    Parameters
    ----------
    function : casadi.Function
        The function; its inputs and outputs are bound by their nonzeros (column-major, CasADi's order).

    Attributes
    ----------
    function : casadi.Function
        The wrapped function.
    args : list of numpy.ndarray
        One float64 array per input, of length ``function.nnz_in(i)``; write the input values here.
    res : list of numpy.ndarray
        One float64 array per output, of length ``function.nnz_out(i)``; overwritten by every call.

    Notes
    -----
    The arrays must stay alive and keep their size (they are the buffers CasADi reads and writes); write
    into them in place (``args[0][:] = x``), never rebind them. One instance is not thread-safe.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self._buffer, self._evaluate = function.buffer()
        self.args = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.res = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        for i, arr in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self.res):
            self._buffer.set_res(i, memoryview(arr))

    def __call__(self) -> None:
        """Evaluate on the bound inputs into the bound outputs.

        Raises
        ------
        RuntimeError
            If the evaluation reports a non-zero return code.
        """
        self._evaluate()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"evaluation of CasADi function {self.function.name()!r} failed "
                               f"(return code {self._buffer.ret()})")


def dense_scatter(sparsity: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the nonzeros of ``sparsity``, in CasADi's nonzero order.

    ``dense[rows, cols] = nonzeros`` on a zero matrix gives what ``numpy.asarray(DM)`` returns for the same
    output (structural zeros as +0.0).

    Parameters
    ----------
    sparsity : casadi.Sparsity
        Sparsity of a function output.

    Returns
    -------
    rows, cols : numpy.ndarray of int
        Indices into the dense matrix of shape ``sparsity.shape``.
    """
    rows, cols = sparsity.get_triplet()
    return np.asarray(rows, dtype=np.intp), np.asarray(cols, dtype=np.intp)
