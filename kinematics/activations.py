"""Hidden-layer activations of the pose network in numpy, in a form that folds into the weights.

Each activation is written act(p) = gain * kernel(scale * p) + offset, so `scale` folds into
the layer's own weights and `gain`, `offset` into the next layer's: sigmoid becomes a bare
tanh (sigmoid(p) = 0.5 + 0.5 tanh(p / 2)), and the one-sample path pays one numpy call per
layer for it. Kernels work in place.

gelu is the exact erf form; numpy has no erf, so erfc comes from a Chebyshev interpolant
computed at import from `math.erfc` (absolute error below 2e-15 on the real line).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev

ERFC_DEGREE = 19
ERFC_SPAN = 6.0  # beyond it erfc < 2.2e-17: the interpolant's variable is clamped there
ERFC_CLAMP = 40.0  # exp(-40^2) is 0 in float64; clamping keeps z * z from overflowing
_X_LO = (2.0 - ERFC_SPAN) / (2.0 + ERFC_SPAN)


def _erfc_log_part(u: np.ndarray) -> np.ndarray:
    """log(erfc(z) (2 + z) / 2) + z^2 at the Chebyshev variable u in [-1, 1] (z in [0, ERFC_SPAN])."""
    x = _X_LO + (u + 1.0) * (0.5 * (1.0 - _X_LO))
    z = 2.0 * (1.0 - x) / (1.0 + x)
    return np.array([math.log(math.erfc(v) * (2.0 + v) / 2.0) + v * v for v in z.tolist()])


# Annotated: numpy's stub expects `func` to return a scalar, though it is called on the array of nodes.
_ERFC_CHEBYSHEV: np.ndarray = chebyshev.chebinterpolate(_erfc_log_part, ERFC_DEGREE)
# Monomial coefficients in u, highest first, for Horner's rule in place: well conditioned here
# (their absolute sum is about 1.05, F is about 1).
_ERFC_COEFFICIENTS = chebyshev.cheb2poly(_ERFC_CHEBYSHEV)[::-1].tolist()
CHUNK = 8192  # elements per block of the batch kernels: the temporaries stay in cache


def erfc_nonnegative(z: np.ndarray) -> np.ndarray:
    """erfc(z) for 1-D z >= 0: t exp(-z^2 + F(u)) with t = 2 / (2 + z), u an affine map of
    (2 - z) / (2 + z) and F the interpolant (the form of Numerical Recipes' erfccheb)."""
    z = np.minimum(z, ERFC_CLAMP)
    t = 2.0 / (2.0 + z)
    u = np.maximum(t * (4.0 / (1.0 - _X_LO)) - (1.0 + 2.0 * (1.0 + _X_LO) / (1.0 - _X_LO)), -1.0)
    f = np.full(u.shape, _ERFC_COEFFICIENTS[0])
    for c in _ERFC_COEFFICIENTS[1:]:
        f *= u
        f += c
    f -= z * z
    np.exp(f, out=f)
    f *= t
    return f


def erf(x: np.ndarray) -> np.ndarray:
    """The error function, vectorised, absolute error below 2e-15."""
    x = np.asarray(x, dtype=float)
    flat = x.reshape(-1)
    out = np.empty(flat.shape)
    for start in range(0, flat.size, CHUNK):
        part = flat[start : start + CHUNK]
        out[start : start + CHUNK] = np.copysign(1.0 - erfc_nonnegative(np.abs(part)), part)
    return out.reshape(x.shape)


def _tanh(a: np.ndarray) -> None:
    np.tanh(a, out=a)


def _silu_kernel(a: np.ndarray) -> None:
    """r (1 + tanh r) = silu(2 r)."""
    t = np.tanh(a)
    t += 1.0
    a *= t


def _gelu_kernel(a: np.ndarray) -> None:
    """r (1 + erf r) = sqrt(2) gelu(sqrt(2) r); 1 + erf r is erfc(-r), accurate in the lower tail.
    `a` must be contiguous (the network's buffers are), so its flat view is itself."""
    flat = a.reshape(-1)
    for start in range(0, flat.size, CHUNK):
        part = flat[start : start + CHUNK]
        e = erfc_nonnegative(np.abs(part))
        part *= np.where(part >= 0.0, 2.0 - e, e)


@dataclass(frozen=True)
class Activation:
    """act(p) = gain * kernel(scale * p) + offset, the kernel applied in place."""

    name: str
    scale: float
    gain: float
    offset: float
    kernel: Callable[[np.ndarray], None]

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """The activation itself (unfolded), for reference and tests."""
        r = self.scale * np.asarray(p, dtype=float)
        self.kernel(r)
        return self.gain * r + self.offset


ACTIVATIONS = {
    "sigmoid": Activation("sigmoid", 0.5, 0.5, 0.5, _tanh),
    "tanh": Activation("tanh", 1.0, 1.0, 0.0, _tanh),
    "silu": Activation("silu", 0.5, 1.0, 0.0, _silu_kernel),
    "gelu": Activation("gelu", 1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0), 0.0, _gelu_kernel),
}
