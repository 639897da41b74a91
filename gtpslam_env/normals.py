"""NumPy's standard normals of many PCG64 generators at once, drawn on their raw states.

The batched env (:class:`gtpslam_env.batch.WorldBatch`) keeps each world's noise streams as the 128-bit PCG64
states NumPy's ``Generator`` would hold (``(S, 4)`` uint64 rows: state high and low words, increment high and low
words; :func:`raw_states`, :func:`state_dict`) and refills every world that needs noise in one call of
:func:`kept_normals` instead of one ``Generator`` call per world. The numbers, and each stream's state after, are
exactly ``default_rng(...).standard_normal((rows, size))``'s: the compiled pass (:data:`KEPT_NORMALS_BATCH_KERNEL`)
runs NumPy's PCG64 step (``pcg64.h``: the 128-bit LCG step, then the XSL-RR output) and NumPy's ziggurat
(``random_standard_normal`` in ``distributions.c``, with numba's copy of its tables), one number at a time, keeping
the columns asked for. Without numba (or ``GTPSLAM_JIT=0``) NumPy's own ``Generator`` draws them, world by world,
from the same states (:func:`numpy_kept_normals`). :func:`kernel_matches_numpy` checks the compiled pass against
NumPy once per process; a NumPy release whose ziggurat differed would leave the env on NumPy's draws.

Why raw states: a compiled call taking a ``Generator`` pays about 10 µs to type it (once per world and refill),
and numba's own ``Generator`` support reaches the bit generator through a function pointer per number; here the
LCG step is inlined, twice as fast (``docs/speed.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env import jit
from gtpslam_env.scenario import _MASK32 as _SEED_MAX
from gtpslam_env.scenario import _PCG_MULT, STREAMS, _seed_sequence_words, stream_states

_MASK64 = (1 << 64) - 1
_M_HI, _M_LO = np.uint64(_PCG_MULT >> 64), np.uint64(_PCG_MULT & _MASK64)  # PCG64's 128-bit LCG multiplier
_MASK32, _S32, _ONE, _ZERO = np.uint64(0xFFFFFFFF), np.uint64(32), np.uint64(1), np.uint64(0)
_S8, _S11, _S58, _S63, _S64 = np.uint64(8), np.uint64(11), np.uint64(58), np.uint64(63), np.uint64(64)
_M52, _FF = np.uint64(0x000FFFFFFFFFFFFF), np.uint64(0xFF)
_INV53 = 1.0 / 9007199254740992.0  # next_double: the top 53 bits of a draw times 2⁻⁵³

try:  # NumPy's ziggurat tables (ziggurat_constants.h) as numba ships them for its Generator support
    from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r

    ZIGGURAT: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (ki_double.astype(np.uint64), wi_double, fi_double)
    _NOR_R, _NOR_INV_R = float(ziggurat_nor_r), float(ziggurat_nor_inv_r)
except ImportError:  # pragma: no cover - the venv without the fast extra
    ZIGGURAT = None
    _NOR_R = _NOR_INV_R = 0.0


def raw_states(states: Sequence[dict[str, Any]]) -> np.ndarray:
    """``(S, 4)`` uint64 rows (state high, state low, increment high, increment low) of PCG64 states given as
    NumPy's ``bit_generator.state`` dicts (what :func:`gtpslam_env.scenario.stream_states` returns)."""
    out = np.empty((len(states), 4), dtype=np.uint64)
    for i, st in enumerate(states):
        if st.get("bit_generator") != "PCG64":
            raise ValueError(f"state {i} is of a {st.get('bit_generator')!r} bit generator: expected 'PCG64'")
        s, inc = st["state"]["state"], st["state"]["inc"]
        out[i] = (s >> 64, s & _MASK64, inc >> 64, inc & _MASK64)
    return out


def stream_raw_states(seeds: Sequence[int], name: str) -> np.ndarray:
    """``raw_states(stream_states(seeds, name))`` ``(S, 4)``: each integer seed's stream ``name`` of
    :func:`gtpslam_env.scenario.random_streams` as a raw PCG64 state. For seeds in ``[0, 2³²)`` NumPy's
    ``SeedSequence`` hash (:func:`gtpslam_env.scenario._seed_sequence_words`) and PCG64's seeding run in uint64 array
    arithmetic, with no Python integer per seed; other seeds take :func:`~gtpslam_env.scenario.stream_states`."""
    seeds = [int(s) for s in seeds]
    out = np.empty((len(seeds), 4), dtype=np.uint64)
    fast = np.array([0 <= s <= _SEED_MAX for s in seeds], dtype=bool)
    if not fast.all():
        out[~fast] = raw_states(stream_states([s for s, f in zip(seeds, fast, strict=True) if not f], name))
    if fast.any():
        given = np.array([s for s, f in zip(seeds, fast, strict=True) if f], dtype=np.uint64)
        w = _seed_sequence_words(given, STREAMS.index(name))
        init_hi, init_lo = (w[:, 1] << _S32) | w[:, 0], (w[:, 3] << _S32) | w[:, 2]  # PCG64's initstate
        seq_hi, seq_lo = (w[:, 5] << _S32) | w[:, 4], (w[:, 7] << _S32) | w[:, 6]  # and initseq
        inc_hi, inc_lo = (seq_hi << _ONE) | (seq_lo >> _S63), (seq_lo << _ONE) | _ONE  # inc = 2 initseq + 1
        a_lo = inc_lo + init_lo  # state = (inc + initstate) · M + inc, mod 2¹²⁸ (pcg64.h's srandom)
        a_hi = inc_hi + init_hi + (a_lo < inc_lo).astype(np.uint64)
        p_hi, p_lo = mulhi(a_lo, _M_LO) + a_hi * _M_LO + a_lo * _M_HI, a_lo * _M_LO
        s_lo = p_lo + inc_lo
        s_hi = p_hi + inc_hi + (s_lo < inc_lo).astype(np.uint64)
        out[fast] = np.stack([s_hi, s_lo, inc_hi, inc_lo], axis=1)
    return out


def state_dict(raw: np.ndarray) -> dict[str, Any]:
    """NumPy's ``bit_generator.state`` dict of one raw row ``(4,)`` (the inverse of :func:`raw_states`)."""
    sh, sl, ih, il = (int(x) for x in raw)
    return {
        "bit_generator": "PCG64",
        "state": {"state": (sh << 64) | sl, "inc": (ih << 64) | il},
        "has_uint32": 0,
        "uinteger": 0,
    }


def mulhi(a, b):
    """The high 64 bits of the 128-bit product of two uint64 words (from four 32-bit products)."""
    a0, a1 = a & _MASK32, a >> _S32
    b0, b1 = b & _MASK32, b >> _S32
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p00 >> _S32) + (p01 & _MASK32) + (p10 & _MASK32)
    return p11 + (p01 >> _S32) + (p10 >> _S32) + (mid >> _S32)


def _mulhi_intrinsic():
    """:func:`mulhi` for compiled code: one 128-bit LLVM multiply (a single ``mul`` on x86-64; the four 32-bit
    products made the LCG step a third slower)."""
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def mulhi64(typingctx, a, b):
        def codegen(context, builder, signature, args):
            wide = ir.IntType(128)
            product = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
            return builder.trunc(builder.lshr(product, ir.Constant(wide, 64)), ir.IntType(64))

        return types.uint64(types.uint64, types.uint64), codegen

    return mulhi64


# what pcg_next calls: the intrinsic in compiled code, mulhi as plain Python (the tests' plain form sets it so)
_mulhi = _mulhi_intrinsic() if jit.enabled() else mulhi


def pcg_next(sh, sl, ih, il):
    """One PCG64 draw (NumPy's ``pcg64_next64``): the state ``(sh, sl)`` stepped by the 128-bit LCG with increment
    ``(ih, il)``, then the XSL-RR output of the new state. Returns the new state's words and the uint64 draw."""
    hi = _mulhi(sl, _M_LO) + sh * _M_LO + sl * _M_HI  # the product's high word
    lo = sl * _M_LO + il
    hi = hi + ih + (_ONE if lo < il else _ZERO)  # the carry of the low word's sum
    x = hi ^ lo
    rot = hi >> _S58
    return hi, lo, (x >> rot) | (x << ((_S64 - rot) & _S63))


_pcg_next_kernel = jit.kernel(pcg_next, inline=True)
_pcg_next_one = _pcg_next_kernel if _pcg_next_kernel is not None else pcg_next


def fast_normals(sh, sl, ih, il, r, c, rows, keep, scale, out, ki, wi):
    """From row ``r``, column ``c`` on, NumPy's standard normals while each is the ziggurat's first draw (99 % of
    them), times ``scale[c]``, written to ``out[r, keep[c]]`` (``keep[c] < 0``: dropped); stops at the first draw
    that is not.
    Returns the state, the position reached, that draw and whether it stopped at one (``False``: ``rows`` done).
    Apart from :func:`slow_normal` so that the compiled inner loop stays this short (with the rare branches
    inlined it ran at half the speed)."""
    size = keep.size
    while r < rows:
        while c < size:
            sh, sl, u = _pcg_next_one(sh, sl, ih, il)
            idx = np.intp(u & _FF)
            v = u >> _S8
            rabs = (v >> _ONE) & _M52
            if rabs >= ki[idx]:
                return sh, sl, r, c, u, True
            j = keep[c]
            if j >= 0:
                # the sign as a factor (±1 times x is −x or x, exactly): a branch on a random bit mispredicts half
                # the time (a chunk of sensor noise 21 % faster)
                out[r, j] = (rabs * wi[idx]) * (1.0 - 2.0 * np.float64(v & _ONE)) * scale[c]
            c += 1
        c = 0
        r += 1
    return sh, sl, r, c, _ZERO, False


def slow_normal(sh, sl, ih, il, u, ki, wi, fi):
    """The standard normal whose first ziggurat draw ``u`` failed the fast test: NumPy's wedge and tail branches
    (its further draws from the state). Returns the state and the number."""
    while True:
        idx = np.intp(u & _FF)
        v = u >> _S8
        rabs = (v >> _ONE) & _M52
        x = rabs * wi[idx]
        if v & _ONE:
            x = -x
        if rabs < ki[idx]:
            return sh, sl, x
        if idx == 0:  # the tail beyond the last layer
            while True:
                sh, sl, d = _pcg_next_one(sh, sl, ih, il)
                xx = -_NOR_INV_R * np.log1p(-((d >> _S11) * _INV53))
                sh, sl, d = _pcg_next_one(sh, sl, ih, il)
                yy = -np.log1p(-((d >> _S11) * _INV53))
                if yy + yy > xx * xx:
                    break
            return sh, sl, (-(_NOR_R + xx) if (rabs >> _S8) & _ONE else _NOR_R + xx)
        sh, sl, d = _pcg_next_one(sh, sl, ih, il)
        if (fi[idx - 1] - fi[idx]) * ((d >> _S11) * _INV53) + fi[idx] < np.exp(-0.5 * x * x):
            return sh, sl, x
        sh, sl, u = _pcg_next_one(sh, sl, ih, il)


_fast_normals_kernel = jit.kernel(fast_normals) if ZIGGURAT is not None else None
_fast_normals_one = _fast_normals_kernel if _fast_normals_kernel is not None else fast_normals
_slow_normal_kernel = jit.kernel(slow_normal) if ZIGGURAT is not None else None
_slow_normal_one = _slow_normal_kernel if _slow_normal_kernel is not None else slow_normal


def kept_normals_loop(states, worlds, rows, keep, scale, out, ki, wi, fi):
    """For each ``i``: ``rows[i]`` rows of ``keep.size`` standard normals from the raw PCG64 state
    ``states[worlds[i]]`` (the numbers of NumPy's ``standard_normal((rows[i], keep.size))`` on that state), column
    ``c`` of row ``r`` times ``scale[c]`` written to ``out[worlds[i], r, keep[c]]`` (``keep[c] < 0``: drawn and
    dropped; the product is the one the caller would take of the drawn number, so the noise comes out scaled by its
    standard deviations in the same pass); each state is left where NumPy's would be. ``ki, wi, fi``:
    :data:`ZIGGURAT`. numba compiles it (:data:`KEPT_NORMALS_BATCH_KERNEL`)."""
    size = keep.size
    for i in range(worlds.size):
        w = worlds[i]
        sh, sl, ih, il = states[w, 0], states[w, 1], states[w, 2], states[w, 3]
        out_w = out[w]
        r, c, n_rows = 0, 0, rows[i]
        while True:
            sh, sl, r, c, u, stopped = _fast_normals_one(sh, sl, ih, il, r, c, n_rows, keep, scale, out_w, ki, wi)
            if not stopped:
                break
            sh, sl, x = _slow_normal_one(sh, sl, ih, il, u, ki, wi, fi)
            j = keep[c]
            if j >= 0:
                out_w[r, j] = x * scale[c]
            c += 1
            if c == size:
                c, r = 0, r + 1
        states[w, 0], states[w, 1] = sh, sl


KEPT_NORMALS_BATCH_KERNEL = jit.kernel(kept_normals_loop) if ZIGGURAT is not None else None

_SCRATCH: list[np.random.Generator] = []  # one Generator whose state numpy_kept_normals sets, draws from, reads


def numpy_kept_normals(
    states: np.ndarray, worlds: np.ndarray, rows: np.ndarray, keep: np.ndarray, scale: np.ndarray, out: np.ndarray
) -> None:
    """:func:`kept_normals_loop` by NumPy's ``Generator`` (the reference, and the path without numba): one
    ``standard_normal`` call per world, from and back to its raw state."""
    if not _SCRATCH:
        _SCRATCH.append(np.random.Generator(np.random.PCG64(0)))
    rng = _SCRATCH[0]
    cols = np.flatnonzero(keep >= 0)
    for w, n in zip(np.asarray(worlds).tolist(), np.asarray(rows).tolist(), strict=True):
        rng.bit_generator.state = state_dict(states[w])
        raw = rng.standard_normal((n, keep.size))
        out[w][:n, keep[cols]] = raw[:, cols] * scale[cols]
        states[w] = raw_states([rng.bit_generator.state])[0]


def kept_normals(
    kernel: Any, states: np.ndarray, worlds: np.ndarray, rows: np.ndarray, keep: np.ndarray, scale: np.ndarray, out: Any
) -> None:
    """Refill ``out[worlds[i], :rows[i]]`` from the raw states, scaled by ``scale`` (see :func:`kept_normals_loop`),
    with ``kernel`` (:data:`KEPT_NORMALS_BATCH_KERNEL` or the plain loop, called with :data:`ZIGGURAT`), or NumPy's
    draws (``kernel`` ``None``)."""
    if kernel is None:
        numpy_kept_normals(states, worlds, rows, keep, scale, out)
    else:
        kernel(states, worlds, rows, keep, scale, out, *ZIGGURAT)


def uniforms_loop(states, low, width, out):
    """For each row ``s``: ``out[s, j] = low + width · next_double`` for ``j < out.shape[1]`` from the raw PCG64 state
    ``states[s]`` (left after the draws): NumPy's ``Generator.uniform(low, low + width, size)`` (``random_uniform``
    in ``distributions.c``; ``next_double`` the draw's top 53 bits times 2⁻⁵³). numba compiles it
    (:data:`UNIFORMS_KERNEL`)."""
    for s in range(states.shape[0]):
        sh, sl, ih, il = states[s, 0], states[s, 1], states[s, 2], states[s, 3]
        for j in range(out.shape[1]):
            sh, sl, u = _pcg_next_one(sh, sl, ih, il)
            out[s, j] = low + width * ((u >> _S11) * _INV53)
        states[s, 0], states[s, 1] = sh, sl


def bounded_loop(states, buffered, bound, out):
    """For each row ``s``: ``out.shape[1]`` integers in ``[0, bound]`` (``bound`` < 2³² − 1) from the raw PCG64 state
    ``states[s]`` and its buffered 32-bit half ``buffered[s]`` (−1: none; NumPy's ``has_uint32``/``uinteger``), both
    left after the draws: NumPy's ``Generator.integers(0, bound + 1, size)`` (``random_bounded_uint64_fill``:
    Lemire's rejection on 32-bit draws, ``next_uint32`` taking the low half of a 64-bit draw and buffering the high
    one). numba compiles it (:data:`BOUNDED_KERNEL`)."""
    excl = np.uint64(bound) + _ONE
    threshold = (_MASK32 - np.uint64(bound)) % excl
    for s in range(states.shape[0]):
        sh, sl, ih, il = states[s, 0], states[s, 1], states[s, 2], states[s, 3]
        buf = buffered[s]
        for j in range(out.shape[1]):
            while True:
                if buf >= 0:
                    x = np.uint64(buf)
                    buf = -1
                else:
                    sh, sl, u = _pcg_next_one(sh, sl, ih, il)
                    x = u & _MASK32
                    buf = np.int64(u >> _S32)
                m = x * excl
                # leftover ≥ excl passes at once; below it, NumPy redraws while leftover < threshold (≤ excl)
                if (m & _MASK32) >= threshold:
                    break
            out[s, j] = np.int64(m >> _S32)
        states[s, 0], states[s, 1] = sh, sl
        buffered[s] = buf


UNIFORMS_KERNEL = jit.kernel(uniforms_loop)
BOUNDED_KERNEL = jit.kernel(bounded_loop)


@dataclass(frozen=True)
class RawStreams:
    """``S`` PCG64 streams on raw states ``(S, 4)`` (:func:`raw_states`; advanced in place) that draw, in one call for
    all, what ``S`` NumPy ``Generator`` s on those states would: ``standard_normal``, ``uniform`` and ``integers``
    return ``(S, *size)``, row ``s`` the numbers of stream ``s`` (each stream's successive calls continue it, as a
    ``Generator``'s). The compiled passes (:data:`KEPT_NORMALS_BATCH_KERNEL`, :data:`UNIFORMS_KERNEL`,
    :data:`BOUNDED_KERNEL`) where they match NumPy (:func:`raw_kernels_match_numpy`), else NumPy's ``Generator``
    stream by stream. ``buffered`` ``(S,)``: each stream's buffered 32-bit half (−1: none)."""

    states: np.ndarray
    buffered: np.ndarray

    @classmethod
    def of(cls, states: np.ndarray) -> RawStreams:
        """Streams on raw states ``(S, 4)`` (copied) with empty 32-bit buffers (a fresh ``Generator``'s)."""
        states = np.array(states, dtype=np.uint64)
        return cls(states, np.full(states.shape[0], -1, dtype=np.int64))

    def standard_normal(self, size: int | tuple[int, ...]) -> np.ndarray:
        """``Generator.standard_normal(size)`` of every stream: ``(S, *size)``."""
        shape = (size,) if isinstance(size, int) else tuple(size)
        count, streams = int(np.prod(shape)), self.states.shape[0]
        out = np.empty((streams, 1, count))
        kernel = KEPT_NORMALS_BATCH_KERNEL if raw_kernels_match_numpy() else None
        every, keep = np.arange(streams), np.arange(count, dtype=np.int64)
        kept_normals(kernel, self.states, every, np.ones(streams, dtype=np.int64), keep, np.ones(count), out)
        return out.reshape((streams, *shape))

    def uniform(self, low: float, high: float, size: int) -> np.ndarray:
        """``Generator.uniform(low, high, size)`` of every stream: ``(S, size)``."""
        out = np.empty((self.states.shape[0], int(size)))
        low, width = float(low), float(high) - float(low)  # NumPy's range: high − low in doubles
        if raw_kernels_match_numpy():
            UNIFORMS_KERNEL(self.states, low, width, out)
        else:
            self._numpy(lambda rng: rng.uniform(low, high, size), out)
        return out

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        """``Generator.integers(low, high, size)`` (int64, ``high`` excluded) of every stream: ``(S, size)``."""
        out = np.empty((self.states.shape[0], int(size)), dtype=np.int64)
        bound = int(high) - 1 - int(low)
        if bound < 0:
            raise ValueError(f"integers({low}, {high}): expected low < high")
        if raw_kernels_match_numpy() and 0 < bound < 0xFFFFFFFF:
            BOUNDED_KERNEL(self.states, self.buffered, bound, out)
            out += int(low)
        else:
            self._numpy(lambda rng: rng.integers(low, high, size), out)
        return out

    def _numpy(self, draw: Any, out: np.ndarray) -> None:
        """``out[s] = draw(Generator on stream s)``, each stream's state and buffer read and written back."""
        if not _SCRATCH:
            _SCRATCH.append(np.random.Generator(np.random.PCG64(0)))
        rng = _SCRATCH[0]
        for s in range(self.states.shape[0]):
            state = state_dict(self.states[s])
            if self.buffered[s] >= 0:
                state.update(has_uint32=1, uinteger=int(self.buffered[s]))
            rng.bit_generator.state = state
            out[s] = draw(rng)
            after = rng.bit_generator.state
            self.states[s] = raw_states([after])[0]
            self.buffered[s] = after["uinteger"] if after["has_uint32"] else -1


_RAW_CHECK: list[bool | None] = [None]


def raw_kernels_match_numpy() -> bool:
    """Whether the compiled passes give NumPy's ``standard_normal``, ``uniform`` and ``integers`` numbers and leave the
    states (and 32-bit buffers) where NumPy does; checked once per process on a few thousand draws of three streams."""
    if _RAW_CHECK[0] is None:
        ok = (
            KEPT_NORMALS_BATCH_KERNEL is not None
            and UNIFORMS_KERNEL is not None
            and kernel_matches_numpy(KEPT_NORMALS_BATCH_KERNEL)
        )
        if ok:
            gens = [np.random.default_rng(seed) for seed in (20261218, 7, 2**40 + 3)]
            states = raw_states([g.bit_generator.state for g in gens])
            buffered = np.full(len(gens), -1, dtype=np.int64)
            uniforms, ints = np.empty((len(gens), 999)), np.empty((len(gens), 333), dtype=np.int64)
            with np.errstate(over="ignore"):
                UNIFORMS_KERNEL(states, -1.0, 2.0, uniforms)
                BOUNDED_KERNEL(states, buffered, 2, ints)
                more = np.empty((len(gens), 77), dtype=np.int64)
                BOUNDED_KERNEL(states, buffered, 1_000_000, more)
            for i, g in enumerate(gens):
                after = (g.uniform(-1.0, 1.0, 999), g.integers(0, 3, 333), g.integers(0, 1_000_001, 77))
                st = g.bit_generator.state
                ok = ok and all(
                    np.array_equal(a, b) for a, b in zip(after, (uniforms[i], ints[i], more[i]), strict=True)
                )
                ok = ok and np.array_equal(states[i], raw_states([st])[0])
                ok = ok and int(buffered[i]) == (st["uinteger"] if st["has_uint32"] else -1)
        _RAW_CHECK[0] = bool(ok)
    return bool(_RAW_CHECK[0])


_KERNEL_CHECK: list[Any] = [None, False]  # the last kernel checked (held, so its id cannot be reused) and the result


def kernel_matches_numpy(kernel: Any) -> bool:
    """Whether ``kernel`` gives NumPy's ``standard_normal`` numbers and leaves the states where NumPy does (checked
    once per process and kernel on 2 × 4,096 draws of two streams, one column in four dropped)."""
    if kernel is None or ZIGGURAT is None:
        return False
    if _KERNEL_CHECK[0] is not kernel:
        gens = [np.random.default_rng(20261218), np.random.default_rng(20261219)]
        states = raw_states([g.bit_generator.state for g in gens])
        keep = np.arange(64, dtype=np.int64)
        keep[::4] = -1
        keep[keep >= 0] = np.arange(48)
        out = np.zeros((2, 64, 48))
        with np.errstate(over="ignore"):  # the plain-Python form's uint64 products wrap, as intended
            kernel(states, np.arange(2), np.array([64, 64]), keep, np.ones(64), out, *ZIGGURAT)
        same = all(
            np.array_equal(out[i], g.standard_normal((64, 64))[:, keep >= 0])
            and np.array_equal(states[i], raw_states([g.bit_generator.state])[0])
            for i, g in enumerate(gens)
        )
        _KERNEL_CHECK[:] = [kernel, bool(same)]
    return _KERNEL_CHECK[1]
