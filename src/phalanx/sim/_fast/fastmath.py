"""sin and cos in float64 and float32 from arithmetic only, so that XLA:CPU vectorises them.

XLA:CPU evaluates ``sin``/``cos`` by calling the C library element by element,
and the simulator needs both for every robot at every Runge-Kutta stage. These versions
are plain polynomials that XLA fuses and vectorises with their neighbours (the cost of
each is in ``bench/README.md``).

Method (the classic one of fdlibm and Cephes):

1. ``k = round(x / (pi/2))`` and ``r = x - k pi/2`` with pi/2 split into four parts
   (Cody and Waite): the first three carry 26 significant bits each, so ``k * part`` is
   exact for ``|k| < 2**27`` (``|x| < 2.1e8``), and ``|r| <= pi/4``;
2. ``sin r = r + r^3 S(r^2)`` and ``cos r = 1 - r^2/2 + r^4 C(r^2)`` with fdlibm's
   degree-6 minimax coefficients for ``[-pi/4, pi/4]`` (relative error below 2^-58);
3. the quadrant ``k mod 4`` picks +-sin r or +-cos r.

Accuracy (``tests/test_lanes.py``): within 1 ulp of the correctly rounded value on
[-2000, 2000] (absolute error below 2e-16 everywhere tested, up to |x| = 1e8); a heading
of 1e8 rad would be a robot spinning at 10 rad/s for four months. Non-finite input gives
NaN, as libm does. Beyond ``|x| = 2.1e8`` the reduction loses exactness gradually (the
values stay in [-1, 1]).

float32 (the learning environments' default) follows Cephes' ``sinf``/``cosf``: pi/2 in
three float32 parts (8, 11 and 24 significant bits: the first two products are exact
for ``|x| < 12868``) and degree-3 polynomials; within 2 ulp of the exact value there, and
below 1.2e-7 absolutely everywhere tested (up to |x| = 1e5, where float32 x itself is only
known to 4e-3).

Used by the simulator and the environments on CPU (:mod:`phalanx.sim._fast.rewrite`;
``SimConfig.fast_trig=False`` switches back to libm); other backends keep XLA's own
functions.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

# pi/2 = _P1 + _P2 + _P3 + _P4 (+ 2.3e-41); _P1.._P3 have 26 significant bits each
_P1 = float.fromhex("0x1.921fb58000000p+0")
_P2 = float.fromhex("-0x1.dde9740000000p-27")
_P3 = float.fromhex("0x1.1a62630000000p-54")
_P4 = float.fromhex("0x1.8a2e03707344ap-81")
_TWO_OVER_PI = 0.63661977236758134308

# fdlibm __kernel_sin / __kernel_cos minimax coefficients on [-pi/4, pi/4]
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


# float32: pi/2 = _Q1 + _Q2 + _Q3 (+ 1.8e-15), _Q1 with 8 and _Q2 with 11 significant bits
# (Cephes' sinf split, doubled), and Cephes' sinf / cosf minimax coefficients on
# [-pi/4, pi/4]
_Q1, _Q2, _Q3 = 1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8
_S32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_C32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _horner(z: Array, coeffs) -> Array:
    acc = jnp.full_like(z, coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = acc * z + c
    return acc


def _reduce(x: Array) -> tuple[Array, Array]:
    """(r, q): x = r + k pi/2 with |r| <= pi/4, q = k mod 4 as a float in {0, 1, 2, 3}."""
    k = jnp.round(x * _TWO_OVER_PI)
    if x.dtype == jnp.float32:
        r = ((x - k * _Q1) - k * _Q2) - k * _Q3
    else:
        r = x - k * _P1
        r = r - k * _P2
        r = r - k * _P3
        r = r - k * _P4
    q = k - 4.0 * jnp.floor(k * 0.25)
    return r, q


def _kernels(r: Array) -> tuple[Array, Array]:
    z = r * r
    single = r.dtype == jnp.float32
    s = r + (r * z) * _horner(z, _S32 if single else _S)
    c = (1.0 - 0.5 * z) + (z * z) * _horner(z, _C32 if single else _C)
    return s, c


def parts(x: Array) -> tuple[Array, Array, Array]:
    """(sin r, cos r, q) of the reduction of x, shared by :func:`sin` and :func:`cos` of
    the same x (:func:`sin_of`, :func:`cos_of`)."""
    r, q = _reduce(x)
    s, c = _kernels(r)
    return s, c, q


def sin_of(s: Array, c: Array, q: Array) -> Array:
    """sin x from :func:`parts` of x: q = 0, 1, 2, 3 give s, c, -s, -c (selects)."""
    even = jnp.where(q < 2.0, s, -s)
    odd = jnp.where(q < 2.0, c, -c)
    return jnp.where((q == 1.0) | (q == 3.0), odd, even)


def cos_of(s: Array, c: Array, q: Array) -> Array:
    """cos x from :func:`parts` of x: q = 0, 1, 2, 3 give c, -s, -c, s (selects)."""
    even = jnp.where((q == 0.0) | (q == 3.0), c, -c)
    odd = jnp.where((q == 0.0) | (q == 1.0), -s, s)
    return jnp.where((q == 1.0) | (q == 3.0), odd, even)


# The same choices by exact arithmetic (products with 0 and 1, and a sign), for arrays
# that XLA:CPU vectorises (batches): there a chain of selects ran about 4x slower, while
# in the scalar code of a single run these take more instructions than the selects
# (bench/README.md). The values are the selects' (a zero's sign aside).

def sin_of_arith(s: Array, c: Array, q: Array) -> Array:
    """:func:`sin_of` without selects."""
    half = jnp.floor(q * 0.5)
    w = q - 2.0 * half  # 1 for odd quadrants
    return (s * (1.0 - w) + c * w) * (1.0 - 2.0 * half)


def cos_of_arith(s: Array, c: Array, q: Array) -> Array:
    """:func:`cos_of` without selects."""
    half = jnp.floor(q * 0.5)
    w = q - 2.0 * half
    q1 = q + 1.0
    neg = jnp.floor((q1 - 4.0 * jnp.floor(q1 * 0.25)) * 0.5)  # 1 for q = 1, 2
    return (c * (1.0 - w) + s * w) * (1.0 - 2.0 * neg)


def sin(x: Array) -> Array:
    """sin(x) for float64 or float32 x, see the module docstring."""
    return sin_of(*parts(x))


def cos(x: Array) -> Array:
    """cos(x) for float64 or float32 x, see the module docstring."""
    return cos_of(*parts(x))
