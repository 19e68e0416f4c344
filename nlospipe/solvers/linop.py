"""Linear operators with explicit N-d shapes and adjoints.

A :class:`Linop` maps arrays of shape ``ishape`` to arrays of shape ``oshape``.
Subclasses implement :meth:`_forward` and :meth:`_adjoint`; the adjoint operator
(``.H``), the normal operator ``A^H A`` (``.N``), sums, compositions and vertical
stacks are derived from those two methods, so an adjoint is never written twice.

The adjoint is defined by the real inner product ``<A x, y> = <x, A^H y>``; all
operators in nlospipe are real.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp


def _shape(shape) -> tuple[int, ...]:
    if np.isscalar(shape):
        return (int(shape),)
    return tuple(int(s) for s in shape)


class Linop:
    """A real linear operator ``A: R^ishape -> R^oshape``.

    Parameters
    ----------
    oshape, ishape
        Output and input array shapes.
    dtype
        Floating dtype the operator computes in (float32 by default).
    """

    def __init__(self, oshape, ishape, dtype=np.float32):
        self.oshape = _shape(oshape)
        self.ishape = _shape(ishape)
        self.dtype = np.dtype(dtype)

    # -- to be implemented by subclasses ---------------------------------
    def _forward(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _adjoint(self, y: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # -- public interface -------------------------------------------------
    @property
    def isize(self) -> int:
        return int(np.prod(self.ishape))

    @property
    def osize(self) -> int:
        return int(np.prod(self.oshape))

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Apply ``A`` to ``x`` (shape ``ishape``); returns shape ``oshape``."""
        x = np.asarray(x)
        if x.shape != self.ishape:
            raise ValueError(f"{type(self).__name__}: input shape {x.shape} != ishape {self.ishape}")
        y = self._forward(x)
        return y.reshape(self.oshape)

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        """Apply ``A^H`` to ``y`` (shape ``oshape``); returns shape ``ishape``."""
        y = np.asarray(y)
        if y.shape != self.oshape:
            raise ValueError(f"{type(self).__name__}: input shape {y.shape} != oshape {self.oshape}")
        x = self._adjoint(y)
        return x.reshape(self.ishape)

    __call__ = forward

    def residual_gradient(self, x: np.ndarray, b: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """``(A^H (A x - b), ||A x - b||^2)``: the gradient of ``1/2 ||A x - b||^2`` and twice its
        value (``b`` None: 0, so the first is ``A^H A x``). One forward and one adjoint here;
        operators that can do both in one pass (the stored transport) override it."""
        residual = self.forward(x)
        if b is not None:
            residual = residual - b
        return self.adjoint(residual), float(np.linalg.norm(np.asarray(residual, np.float64))) ** 2

    def on_active(self) -> "tuple[Linop, np.ndarray] | None":
        """``(A_S, S)``: the operator on its active input entries ``S`` (flat indices of ``ishape``:
        every entry whose column of ``A`` is not zero, and perhaps some whose column is, such as a
        column of stored zeros), ``A_S x_S = A x`` for any ``x`` that is ``x_S`` on ``S`` and 0
        elsewhere, with input shape ``(|S|,)``. A solver whose iterate stays 0 off ``S`` can then
        iterate on ``|S|`` entries instead of the whole volume. None (the default) when the
        operator has no such form."""
        return None

    @property
    def H(self) -> "Linop":
        """The adjoint operator ``A^H``."""
        return Adjoint(self)

    @property
    def N(self) -> "Linop":
        """The normal operator ``A^H A`` (maps ishape to ishape)."""
        return Compose([self.H, self])

    def __matmul__(self, other: "Linop") -> "Linop":
        return Compose([self, other])

    def __add__(self, other: "Linop") -> "Linop":
        return Sum([self, other])

    def __mul__(self, scale: float) -> "Linop":
        return Scaled(self, scale)

    __rmul__ = __mul__

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.oshape} <- {self.ishape} {self.dtype}>"


class Scaled(Linop):
    """``s A`` for a real scalar ``s``: ``s (A x)`` forward and ``s (A^H y)`` adjoint, so each
    direction rounds as the operator's own output times ``s`` (``A * s`` and ``s * A``)."""

    def __init__(self, op: Linop, scale: float):
        super().__init__(op.oshape, op.ishape, op.dtype)
        self.op, self.scale = op, np.asarray(scale, dtype=op.dtype)

    def _forward(self, x):
        return self.op.forward(x) * self.scale

    def _adjoint(self, y):
        return self.op.adjoint(y) * self.scale


class Adjoint(Linop):
    """The adjoint of an operator; its adjoint is the operator itself."""

    def __init__(self, op: Linop):
        self.op = op
        super().__init__(op.ishape, op.oshape, op.dtype)

    def _forward(self, x):
        return self.op.adjoint(x)

    def _adjoint(self, y):
        return self.op.forward(y)

    @property
    def H(self) -> Linop:
        return self.op


class Identity(Linop):
    """``I x = x``."""

    def __init__(self, shape, dtype=np.float32):
        super().__init__(shape, shape, dtype)

    def _forward(self, x):
        return x

    def _adjoint(self, y):
        return y


class Multiply(Linop):
    """Point-wise multiplication by a fixed real array or scalar ``w``: ``(W x)_i = w_i x_i``."""

    def __init__(self, shape, weights, dtype=np.float32):
        super().__init__(shape, shape, dtype)
        self.weights = np.asarray(weights, dtype=self.dtype)
        try:
            ok = np.broadcast_shapes(self.weights.shape, self.ishape) == self.ishape
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"Multiply: weights of shape {self.weights.shape} do not broadcast to {self.ishape}")

    def _forward(self, x):
        return x * self.weights

    def _adjoint(self, y):
        return y * self.weights


class Compose(Linop):
    """``A_0 A_1 ... A_{n-1}`` (the last operator applies first)."""

    def __init__(self, ops: Sequence[Linop]):
        ops = list(ops)
        for left, right in zip(ops[:-1], ops[1:]):
            if left.ishape != right.oshape:
                raise ValueError(f"cannot compose {left} with {right}: shapes differ")
        self.ops = ops
        self._folded_cache = None
        super().__init__(ops[0].oshape, ops[-1].ishape, ops[0].dtype)

    def _forward(self, x):
        for op in reversed(self.ops):
            x = op.forward(x)
        return x

    def _adjoint(self, y):
        for op in self.ops:
            y = op.adjoint(y)
        return y

    def _folded(self) -> tuple[list[Linop], Linop | None]:
        """The chain with nested compositions flattened and neighbouring :class:`Multiply` merged
        into one (so ``E (W P) D``, empty patches on noise weights, reads as ``(E W) P D``), and
        the chain without its last operator; formed once (the operators are fixed)."""
        if self._folded_cache is None:
            ops: list[Linop] = []
            for op in self.ops:
                for inner in (op._folded()[0] if isinstance(op, Compose) else [op]):
                    if (ops and isinstance(inner, Multiply) and isinstance(ops[-1], Multiply)
                            and inner.ishape == ops[-1].ishape):
                        ops[-1] = Multiply(inner.ishape, ops[-1].weights * inner.weights, ops[-1].dtype)
                    else:
                        ops.append(inner)
            head = None if len(ops) < 2 else ops[0] if len(ops) == 2 else Compose(ops[:-1])
            self._folded_cache = (ops, head)
        return self._folded_cache

    def residual_gradient(self, x, b=None):
        """As :meth:`Linop.residual_gradient`, passed down to an operator that does it in one pass
        (on the chain of :meth:`_folded`): a :class:`Multiply` applied first (``A D``) is folded
        into the input and the gradient, and a :class:`Multiply` applied last (``W A``) goes to
        the operator's ``weighted_residual_gradient`` when it has one."""
        ops, head = self._folded()
        if len(ops) == 1:
            return ops[0].residual_gradient(x, b)
        if isinstance(ops[-1], Multiply):
            scale = ops[-1].weights
            gradient, misfit = head.residual_gradient(np.asarray(x) * scale, b)
            return (gradient * scale).astype(self.dtype, copy=False), misfit
        if len(ops) == 2 and isinstance(ops[0], Multiply) and hasattr(ops[1], "weighted_residual_gradient"):
            return ops[1].weighted_residual_gradient(x, b, ops[0].weights)
        return super().residual_gradient(x, b)

    def on_active(self):
        """As :meth:`Linop.on_active`, for the forms :meth:`residual_gradient` folds: ``A D`` (the
        column scales ``D`` taken on the active entries) and ``W A``, with ``A`` an operator that
        has the form itself."""
        ops, head = self._folded()
        if len(ops) == 1:
            return ops[0].on_active()
        if isinstance(ops[-1], Multiply):
            restricted = head.on_active()
            if restricted is None:
                return None
            op, active = restricted
            scale = np.broadcast_to(ops[-1].weights, ops[-1].ishape).reshape(-1)[active]
            return Compose([op, Multiply(op.ishape, scale, ops[-1].dtype)]), active
        if len(ops) == 2 and isinstance(ops[0], Multiply):
            restricted = ops[1].on_active()
            if restricted is None:
                return None
            op, active = restricted
            return Compose([ops[0], op]), active
        return None


class Sum(Linop):
    """``A_0 + A_1 + ...`` (all operators share shapes)."""

    def __init__(self, ops: Sequence[Linop]):
        ops = list(ops)
        for op in ops[1:]:
            if op.ishape != ops[0].ishape or op.oshape != ops[0].oshape:
                raise ValueError("Sum: operator shapes differ")
        self.ops = ops
        super().__init__(ops[0].oshape, ops[0].ishape, ops[0].dtype)

    def _forward(self, x):
        return sum(op.forward(x) for op in self.ops)

    def _adjoint(self, y):
        return sum(op.adjoint(y) for op in self.ops)


class Vstack(Linop):
    """Stack ``[A_0; A_1; ...]`` acting on one input; output is the flat concatenation.

    ``oshape = (sum_i osize_i,)``; :meth:`split` cuts an output vector back into blocks.
    """

    def __init__(self, ops: Sequence[Linop]):
        ops = list(ops)
        for op in ops[1:]:
            if op.ishape != ops[0].ishape:
                raise ValueError("Vstack: input shapes differ")
        self.ops = ops
        self.offsets = np.cumsum([0] + [op.osize for op in ops])
        super().__init__((int(self.offsets[-1]),), ops[0].ishape, ops[0].dtype)

    def split(self, y: np.ndarray) -> list[np.ndarray]:
        """Blocks of a stacked output, each reshaped to its operator's oshape."""
        return [
            y[self.offsets[i] : self.offsets[i + 1]].reshape(op.oshape) for i, op in enumerate(self.ops)
        ]

    def _forward(self, x):
        return np.concatenate([op.forward(x).ravel() for op in self.ops])

    def _adjoint(self, y):
        blocks = self.split(y)
        return sum(op.adjoint(b) for op, b in zip(self.ops, blocks))


class MatrixLinop(Linop):
    """A dense or scipy-sparse matrix ``M`` (osize x isize) seen with N-d shapes."""

    def __init__(self, matrix, oshape=None, ishape=None, dtype=None, transpose: bool = True):
        """``transpose=False`` leaves ``_matrix_t`` to the subclass (which then must set it)."""
        self.matrix = matrix if sp.issparse(matrix) else np.asarray(matrix)
        dtype = dtype or self.matrix.dtype
        oshape = oshape if oshape is not None else matrix.shape[0]
        ishape = ishape if ishape is not None else matrix.shape[1]
        super().__init__(oshape, ishape, dtype)
        if (self.osize, self.isize) != tuple(matrix.shape):
            raise ValueError(f"matrix shape {matrix.shape} does not match {self.oshape} <- {self.ishape}")
        if transpose:
            self._matrix_t = self.matrix.T.tocsr() if sp.issparse(self.matrix) else self.matrix.T

    def _forward(self, x):
        return np.asarray(self.matrix @ x.ravel(), dtype=self.dtype)

    def _adjoint(self, y):
        return np.asarray(self._matrix_t @ y.ravel(), dtype=self.dtype)


def dot_test(op: Linop, rng: np.random.Generator | None = None, rtol: float | None = None) -> float:
    """Relative dot-test mismatch ``|<A x, y> - <x, A^H y>| / (||A x|| ||y|| + ||x|| ||A^H y||)``.

    With random ``x`` and ``y`` in the operator's dtype; raises ``AssertionError``
    when ``rtol`` is given and exceeded. Returns the mismatch.
    """
    rng = rng or np.random.default_rng(0)
    x = rng.standard_normal(op.ishape).astype(op.dtype)
    y = rng.standard_normal(op.oshape).astype(op.dtype)
    ax = op.forward(x)
    ahy = op.adjoint(y)
    lhs = float(np.vdot(ax.astype(np.float64), y.astype(np.float64)))
    rhs = float(np.vdot(x.astype(np.float64), ahy.astype(np.float64)))
    scale = float(np.linalg.norm(ax) * np.linalg.norm(y) + np.linalg.norm(x) * np.linalg.norm(ahy))
    mismatch = abs(lhs - rhs) / scale if scale > 0 else abs(lhs - rhs)
    if rtol is not None and mismatch > rtol:
        raise AssertionError(f"dot test failed for {op}: mismatch {mismatch:.3e} > {rtol:.1e}")
    return mismatch
