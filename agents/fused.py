"""One compiled call for an MLP actor's action on one observation: the normalization, every layer and the final
clip in a single numba function, which :meth:`agents.export.NumpyActor.one` calls where numba is installed.

At a student's sizes (2 x 256 units) numpy's own cost is about half of a step: each of a dozen small ufunc and
matrix-vector calls costs a microsecond or so of dispatch, and a twin network's two branches read the same weights
twice. Here the layers run as loops that the compiler vectorizes (``x @ W`` as a sum of ``W``'s rows scaled by
``x``'s entries), a twin's two branches share one pass over each weight matrix, and the tanh is a rational
approximation that vectorizes with them (Eigen's ``generic_fast_tanh_float``, within 3e-7 of numpy's float32
``tanh`` everywhere, tested). The result equals the numpy path to float32 rounding.

numba is optional (the ``fast`` extra); :func:`available` says whether this path runs, and the environment variable
``WMR_GYM_NUMBA=0`` turns it off, as it does the physics kernel (:func:`wmr_gym.kernel.enabled`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wmr_gym import kernel

try:  # optional dependency: the ``fast`` extra
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None

#: Activation codes of the compiled layers (a layer list's ``("act", name)`` after a linear layer).
ACTIVATION_CODES = {"none": 0, "tanh": 1, "relu": 2}


def available() -> bool:
    """Whether the compiled path runs: numba installed and ``WMR_GYM_NUMBA`` not "0"."""
    return kernel.enabled()


def pack(
    layers: list[tuple], mean: np.ndarray | None, inv_std: np.ndarray | None, clip_obs: float, twin: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The compiled function's ``params``, ``table`` and ``dropped`` for a layer list, or None where it cannot run
    it (an activation other than tanh and relu, two in a row, or one before the first linear layer).

    :param layers: ``("linear", W, b)`` (``x @ W + b``) and ``("act", name)`` entries, in order.
    :param mean: the normalization's mean, or None (no normalization).
    :param inv_std: ``1 / std`` of the normalization.
    :param clip_obs: the normalized observation's bound.
    :param twin: ``layers`` are a twin network's first layer and then one branch's (the second linear layer takes
        half the first one's outputs).
    :return: ``params`` (float32: ``mean``, ``1 / std``, ``clip_obs``, then each layer's ``W`` row-major and ``b``),
        ``table`` (int64, one row per linear layer: ``W``'s offset, ``n_in``, ``n_out``, ``b``'s offset, the activation
        code after it, and for a twin's shared first layer the offset of the second branch's bias less the first's,
        else -1) and ``dropped`` (a shared first layer's inputs the second branch does not see).

    A twin's first layer is shared when its second half is its first with some inputs' rows zero (an anchored
    student's: the second branch sees the observation on the reference, the pose error folded into its bias). Then
    only the first half is stored, and the second branch's pre-activation is the first's less those rows'
    contribution plus the bias difference: half the first layer's weights to read.
    """
    if not layers or layers[0][0] != "linear":
        return None
    n = int(layers[0][1].shape[0])
    if mean is None:  # no normalization, and so no clip (the numpy path clips only what it normalizes)
        mean, inv_std, clip_obs = np.zeros(n), np.ones(n), np.inf
    assert inv_std is not None
    parts = [np.asarray(mean, np.float32), np.asarray(inv_std, np.float32), np.array([clip_obs], np.float32)]
    offset = 2 * n + 1
    rows: list[list[int]] = []
    dropped = np.zeros(0, np.int64)
    after_linear = False
    for k, layer in enumerate(layers):
        if layer[0] == "act":
            if not after_linear or layer[1] not in ACTIVATION_CODES:
                return None
            rows[-1][4] = ACTIVATION_CODES[layer[1]]
            after_linear = False
            continue
        w, b = np.asarray(layer[1], np.float32), np.asarray(layer[2], np.float32)
        full_twin = twin and len(rows) == 1 and rows[0][5] < 0  # the first layer holds both halves
        if rows and w.shape[0] * (2 if full_twin else 1) != rows[-1][2]:
            return None
        extra = -1
        if twin and k == 0:
            half = w.shape[1] // 2
            top, bottom = w[:, :half], w[:, half:]
            differ = np.flatnonzero((top != bottom).any(axis=1))
            if not bottom[differ].any():
                dropped = differ.astype(np.int64)
                w, b, delta = np.ascontiguousarray(top), b[:half], b[half:] - b[:half]
                extra = offset + w.size + b.size
        rows.append([offset, w.shape[0], w.shape[1], offset + w.size, 0, extra])
        parts += [w.ravel(), b] + ([delta] if extra >= 0 else [])
        offset += w.size + b.size + (b.size if extra >= 0 else 0)
        after_linear = True
    return np.concatenate(parts), np.array(rows, dtype=np.int64), dropped


def work_buffer(table: np.ndarray) -> np.ndarray:
    """Scratch rows for the compiled function: the input, and two rows for each branch's layers.

    :param table: :func:`pack`'s table (its widths).
    """
    return np.empty((5, int(max(table[:, 1].max(), table[:, 2].max()))), np.float32)


def forward_one() -> Any:
    """The compiled ``forward(observation, params, table, dropped, twin, work) -> action`` on :func:`pack`'s arrays
    (compiled, or loaded from numba's cache, on the first call).

    ``twin``: the table's first layer is a twin network's first layer (its two branches side by side, or shared),
    the rows after it one branch's layers (:func:`agents.export.twin_branch`); the output is the first branch's
    less the second's, through the output layer once (it is linear: ``C h - C h' = C (h - h')``). An observation
    whose size is not the first layer's raises ``ValueError`` (the loops do not check their bounds).

    :raises RuntimeError: numba is not installed.
    """
    if numba is None:
        raise RuntimeError("agents.fused needs numba: pip install 'wmrtrack[fast]'")
    return _forward


if numba is not None:
    # Module-level functions, so numba's cache finds the compiled kernel again in a new process (a closure's key
    # changes with every process). error_model="numpy": a NaN observation gives NaN, as numpy's path does, where
    # fastmath's division would raise ZeroDivisionError.
    _JIT = {"fastmath": True, "error_model": "numpy"}

    @numba.njit(inline="always", **_JIT)
    def _tanh32(x):  # pragma: no cover - compiled
        # Eigen's generic_fast_tanh_float: a 13/6 rational fit; beyond |x| = 7.9053 it holds 0.99999976.
        c = np.float32(7.90531110763549805)
        x = min(max(x, -c), c)
        x2 = x * x
        p = x2 * np.float32(-2.76076847742355e-16) + np.float32(2.00018790482477e-13)
        p = p * x2 + np.float32(-8.60467152213735e-11)
        p = p * x2 + np.float32(5.12229709037114e-08)
        p = p * x2 + np.float32(1.48572235717979e-05)
        p = p * x2 + np.float32(6.37261928875436e-04)
        p = p * x2 + np.float32(4.89352455891786e-03)
        q = x2 * np.float32(1.19825839466702e-06) + np.float32(1.18534705686654e-04)
        q = q * x2 + np.float32(2.26843463243900e-03)
        q = q * x2 + np.float32(4.89352518554385e-03)
        return p * x / q

    @numba.njit(inline="always", **_JIT)
    def _activate(y, code):  # pragma: no cover - compiled
        if code == 1:
            for i in range(y.shape[0]):
                y[i] = _tanh32(y[i])
        elif code == 2:
            for i in range(y.shape[0]):
                y[i] = max(y[i], np.float32(0.0))

    @numba.njit(cache=True, **_JIT)
    def _forward(observation, params, table, dropped, twin, work):  # pragma: no cover - compiled
        n = observation.shape[0]
        if n != table[0, 1]:
            raise ValueError("the observation's size is not the actor's input size")
        x = work[0, :n]
        clip = params[2 * n]
        for j in range(n):
            v = (observation[j] - params[j]) * params[n + j]
            x[j] = min(max(v, -clip), clip)
        # Slices, not offset arithmetic, index the weights: indices known to be non-negative let the loops vectorize.
        a, b = x, x
        rows = (1, 2)
        for k in range(table.shape[0]):
            w_at, n_in, n_out, b_at, code = table[k, 0], table[k, 1], table[k, 2], table[k, 3], table[k, 4]
            w = params[w_at : w_at + n_in * n_out].reshape((n_in, n_out))
            bias = params[b_at : b_at + n_out]
            last = k == table.shape[0] - 1
            if twin and last:
                for j in range(n_in):
                    a[j] -= b[j]
            ya = work[rows[0], :n_out]
            ya[:] = bias
            if twin and k > 0 and not last:
                yb = work[rows[0] + 2, :n_out]
                yb[:] = bias
                for j in range(0, n_in - 1, 2):
                    a0, a1, b0, b1 = a[j], a[j + 1], b[j], b[j + 1]
                    for i in range(n_out):
                        w0, w1 = w[j, i], w[j + 1, i]
                        ya[i] += w0 * a0 + w1 * a1
                        yb[i] += w0 * b0 + w1 * b1
                if n_in % 2:
                    aj, bj = a[n_in - 1], b[n_in - 1]
                    for i in range(n_out):
                        ya[i] += w[n_in - 1, i] * aj
                        yb[i] += w[n_in - 1, i] * bj
                _activate(yb, code)
                b = yb
            else:
                # Four rows of W a pass: a quarter of the loads and stores of y.
                for j in range(0, n_in - 3, 4):
                    a0, a1, a2, a3 = a[j], a[j + 1], a[j + 2], a[j + 3]
                    for i in range(n_out):
                        ya[i] += w[j, i] * a0 + w[j + 1, i] * a1 + w[j + 2, i] * a2 + w[j + 3, i] * a3
                for j in range(n_in - n_in % 4, n_in):
                    aj = a[j]
                    for i in range(n_out):
                        ya[i] += w[j, i] * aj
            if twin and k == 0 and table[0, 5] >= 0:  # shared: the second branch's from the first's
                b = work[3, :n_out]
                delta = params[table[0, 5] : table[0, 5] + n_out]
                for i in range(n_out):
                    b[i] = ya[i] + delta[i]
                for d in dropped:
                    xd = x[d]
                    for i in range(n_out):
                        b[i] -= w[d, i] * xd
                _activate(b, code)
            _activate(ya, code)
            a = ya
            if twin and k == 0 and table[0, 5] < 0:
                half = n_out // 2
                b = work[3, :half]
                b[:] = ya[half:]
                a = ya[:half]
            rows = (rows[1], rows[0])
        out = np.empty(a.shape[0], np.float32)
        for i in range(a.shape[0]):
            out[i] = min(max(a[i], np.float32(-1.0)), np.float32(1.0))
        return out
