"""Standard normal draws as a function of a key and a counter: the sensing noise of both
backends.

A simulator with sensing noise needs 12 draws per agent and step. Drawn from numpy's
generator they cost three times the whole noise-free step (numpy's ziggurat behind a
call into its bit generator), and the compiled kernel cannot reach that generator from
its threads. Here each draw is a pure function of a 64-bit key (one per step, drawn from
the simulator's generator, so runs stay seeded and reproducible) and the draw's index,
so the compiled kernel computes each environment's draws inside its own loop, on any
thread, and the numpy path computes the very same values with array operations.

* Bits: SplitMix64's output function of ``key + (counter + 1) · φ`` (φ = 2⁶⁴ / golden
  ratio), 64 bits per counter, two 32-bit halves for draws ``2c`` and ``2c + 1``.
* Sampler: Marsaglia and Tsang's ziggurat with 256 layers (8 bits pick the layer, one the
  sign, 23 the position), exact up to the 23-bit position of the fast path, which
  returns 98.5% of the draws; the wedges and the tail (Marsaglia's exponential method)
  draw their uniforms from a second key, at counters ``element · 2³² + round · 3 + k``.

:func:`pair_bits`, :func:`normal_of_bits` and :func:`fill_normals` are the scalar formulas
the compiled kernel inlines; :func:`standard_normals` evaluates the same formulas on arrays.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LAYERS", "TAIL_START", "derived_key", "pair_bits", "normal_of_bits", "fill_normals", "standard_normals"]

LAYERS = 256
# The ziggurat's right edge r and the area v of each layer for 256 layers (each layer
# covers v of the half-density's area exp(-x²/2), the base layer with the tail beyond r).
TAIL_START = 3.6541528853610088
LAYER_AREA = 0.00492867323399
POSITION_BITS = 23


def _edges() -> np.ndarray:
    """The layers' widths x_0 > x_1 = r > ... > x_255 > x_256 = 0: layer i is the box
    [0, x_i] × [f(x_i), f(x_{i+1})] of area v (layer 0: [0, v / f(r)] × [0, f(r)])."""
    density = lambda x: math.exp(-0.5 * x * x)  # noqa: E731
    edges = [LAYER_AREA / density(TAIL_START), TAIL_START]
    for _ in range(2, LAYERS):
        edges.append(math.sqrt(-2.0 * math.log(LAYER_AREA / edges[-1] + density(edges[-1]))))
    edges.append(0.0)
    return np.array(edges)


_EDGE = _edges()
# Fast path of layer i: a position p (23 bits) with p < INNER_LIMIT[i] lies under the
# curve, at x = p · STEP[i]. DENSITY_AT[i] = f(x_i), with f(x_256) = f(0) = 1.
INNER_LIMIT = np.array([int(_EDGE[i + 1] / _EDGE[i] * 2**POSITION_BITS) for i in range(LAYERS)], dtype=np.uint32)
STEP = _EDGE[:LAYERS] / 2.0**POSITION_BITS
DENSITY_AT = np.exp(-0.5 * _EDGE * _EDGE)

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX_1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX_2 = np.uint64(0x94D049BB133111EB)
_SECOND_KEY = np.uint64(0xD1B54A32D192ED03)
_ONE, _TWO, _THREE = np.uint64(1), np.uint64(2), np.uint64(3)
_S11, _S27, _S30, _S31, _S32 = (np.uint64(shift) for shift in (11, 27, 30, 31, 32))
_LOW_32 = np.uint64(0xFFFFFFFF)
_LAYER_MASK, _SIGN_SHIFT, _POSITION_SHIFT = np.uint32(LAYERS - 1), np.uint32(8), np.uint32(9)
_UNIT_53 = 1.0 / 2.0**53


def _mix(z):
    """SplitMix64's output function (a bijection of 64-bit words); scalars or arrays."""
    z = (z ^ (z >> _S30)) * _MIX_1
    z = (z ^ (z >> _S27)) * _MIX_2
    return z ^ (z >> _S31)


def derived_key(key: int) -> np.uint64:
    """The key of the slow path's uniforms, from the step's key."""
    with np.errstate(over="ignore"):
        return _mix(np.uint64(key) ^ _SECOND_KEY)


def pair_bits(key, pair):
    """64 random bits for draws ``2 · pair`` (low half) and ``2 · pair + 1`` (high half)."""
    return _mix(key + (pair + _ONE) * _GOLDEN)


def _uniform(key2, counter):
    """A uniform in [0, 1) with 53 random bits."""
    return (_mix(key2 + counter * _GOLDEN) >> _S11) * _UNIT_53


def _wedge_or_tail(bits, key2, element):
    """The draw of ``element`` whose first 32 ``bits`` missed the fast path: rounds of three
    counters, each one wedge test (or one tail try) and, after a rejected wedge, new bits."""
    base = element << _S32
    counter = base
    while True:
        layer = bits & _LAYER_MASK
        negative = (bits >> _SIGN_SHIFT) & np.uint32(1)
        position = bits >> _POSITION_SHIFT
        x = position * STEP[layer]
        if position < INNER_LIMIT[layer]:
            return -x if negative else x
        if layer == 0:
            # The tail beyond r: exponential proposals, retried until one is accepted.
            while True:
                excess = -math.log1p(-_uniform(key2, counter + _ONE)) / TAIL_START
                height = -math.log1p(-_uniform(key2, counter + _TWO))
                counter += _THREE
                if height + height > excess * excess:
                    return -(TAIL_START + excess) if negative else TAIL_START + excess
        lower = DENSITY_AT[layer]
        if lower + _uniform(key2, counter + _ONE) * (DENSITY_AT[layer + 1] - lower) < math.exp(-0.5 * x * x):
            return -x if negative else x
        bits = np.uint32(_mix(key2 + (counter + _THREE) * _GOLDEN) >> _S32)
        counter += _THREE


def normal_of_bits(bits, key2, element):
    """The standard normal draw ``element`` from its 32 ``bits`` (a half of :func:`pair_bits`)."""
    layer = bits & _LAYER_MASK
    position = bits >> _POSITION_SHIFT
    if position < INNER_LIMIT[layer]:
        x = position * STEP[layer]
        return -x if (bits >> _SIGN_SHIFT) & np.uint32(1) else x
    return _wedge_or_tail(bits, key2, element)


def fill_normals(out, key, key2, first):
    """Draws ``first .. first + len(out) - 1`` (``first`` and the length even) into ``out``,
    one :func:`pair_bits` word per two draws."""
    for pair in range(out.shape[0] // 2):
        element = first + np.uint64(2 * pair)
        bits = pair_bits(key, element >> _ONE)
        out[2 * pair] = normal_of_bits(np.uint32(bits & _LOW_32), key2, element)
        out[2 * pair + 1] = normal_of_bits(np.uint32(bits >> _S32), key2, element + _ONE)


def standard_normals(key: int, count: int, start: int = 0) -> np.ndarray:
    """Draws ``start .. start + count - 1`` of ``key`` (float64, ``count`` even, ``start``
    even): the values :func:`normal_of_bits` gives one at a time, by array operations."""
    if count % 2 or start % 2:
        raise ValueError(f"standard_normals: count and start must be even, got count={count}, start={start}")
    key2 = derived_key(key)
    key = np.uint64(key)
    pairs = np.arange(start // 2, (start + count) // 2, dtype=np.uint64)
    with np.errstate(over="ignore"):
        words = pair_bits(key, pairs)
        bits = np.empty(count, dtype=np.uint32)
        bits[0::2] = (words & _LOW_32).astype(np.uint32)
        bits[1::2] = (words >> _S32).astype(np.uint32)
        layer = (bits & _LAYER_MASK).astype(np.intp)
        position = bits >> _POSITION_SHIFT
        values = position * STEP[layer]
        negative = ((bits >> _SIGN_SHIFT) & np.uint32(1)).astype(bool)
        values[negative] = -values[negative]
        slow = np.flatnonzero(position >= INNER_LIMIT[layer])
        if slow.size:
            elements = np.arange(start, start + count, dtype=np.uint64)[slow]
            values[slow] = _slow_rounds(bits[slow], key2, elements)
    return values


def _slow_rounds(bits: np.ndarray, key2: np.uint64, elements: np.ndarray) -> np.ndarray:
    """:func:`_wedge_or_tail` for arrays: all pending draws advance one round together."""
    out = np.empty(bits.shape, dtype=np.float64)
    pending = np.arange(bits.size)
    counter = elements << _S32
    first = True
    while pending.size:
        b = bits[pending]
        layer = (b & _LAYER_MASK).astype(np.intp)
        negative = ((b >> _SIGN_SHIFT) & np.uint32(1)).astype(bool)
        position = b >> _POSITION_SHIFT
        x = position * STEP[layer]
        sign = np.where(negative, -1.0, 1.0)
        done = np.zeros(pending.size, dtype=bool)
        if not first:
            done = position < INNER_LIMIT[layer]
            out[pending[done]] = sign[done] * x[done]
        first = False
        c = counter[pending]
        tail = ~done & (layer == 0)
        excess = -np.log1p(-_uniform(key2, c + _ONE)) / TAIL_START
        height = -np.log1p(-_uniform(key2, c + _TWO))
        accepted_tail = tail & (height + height > excess * excess)
        out[pending[accepted_tail]] = sign[accepted_tail] * (TAIL_START + excess[accepted_tail])
        wedge = ~done & ~tail
        lower = DENSITY_AT[layer]
        test = lower + _uniform(key2, c + _ONE) * (DENSITY_AT[layer + 1] - lower)
        accepted_wedge = wedge & (test < np.exp(-0.5 * x * x))
        out[pending[accepted_wedge]] = sign[accepted_wedge] * x[accepted_wedge]
        # A rejected wedge takes new bits; a rejected tail try keeps its bits (it stays in the tail).
        renew = wedge & ~accepted_wedge
        bits[pending[renew]] = (_mix(key2 + (c[renew] + _THREE) * _GOLDEN) >> _S32).astype(np.uint32)
        counter[pending] = c + _THREE
        pending = pending[~(done | accepted_tail | accepted_wedge)]
    return out
