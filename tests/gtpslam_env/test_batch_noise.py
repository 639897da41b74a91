"""The batched env's noise draws: the draw on raw PCG64 states (:mod:`gtpslam_env.normals`, compiled and as plain
Python) against NumPy's ``standard_normal`` (the same numbers, each state left where NumPy's generator would be), and
the env with and without it making the same transitions; each world draws only the steps its episode has left."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import agents.feedback
import gtpslam_env  # noqa: F401  (registers the ids)
from gtpslam_env import batch, jit, normals
from gtpslam_env.batch import WorldBatch
from gtpslam_env.config import horizon, validate_config
from gtpslam_env.opponents import batch_opponent

compiled = pytest.mark.skipif(not jit.enabled(), reason="numba (the fast extra) is not installed or GTPSLAM_JIT=0")


@pytest.fixture
def plain(monkeypatch):
    """The draw's helpers as plain Python (what the compiled pass is held to)."""
    monkeypatch.setattr(normals, "_mulhi", normals.mulhi)
    monkeypatch.setattr(normals, "_pcg_next_one", normals.pcg_next)
    monkeypatch.setattr(normals, "_fast_normals_one", normals.fast_normals)
    monkeypatch.setattr(normals, "_slow_normal_one", normals.slow_normal)


def _kept(size, rng):
    """A ``keep`` map of ``size`` draws (``-1``: dropped) and the kept columns."""
    keep = np.full(size, -1, dtype=np.int64)
    cols = np.sort(rng.choice(size, int(rng.integers(0, size + 1)), replace=False))
    keep[cols] = np.arange(cols.size)
    return keep, cols


def _draw(form, states, worlds, rows, keep, scale, out):
    if form == "numpy":
        normals.kept_normals(None, states, worlds, rows, keep, scale, out)
    else:
        kernel = normals.kept_normals_loop if form == "plain" else normals.KEPT_NORMALS_BATCH_KERNEL
        with np.errstate(over="ignore"):
            normals.kept_normals(kernel, states, worlds, rows, keep, scale, out)


@pytest.mark.parametrize("form", ["plain", "compiled", "numpy"])
def test_the_kept_draws_are_numpys_draws_and_leave_each_state_where_numpy_does(request, form):
    """Several worlds' streams at once, some skipped, each with its own row count: every world's kept columns are
    its generator's ``standard_normal((rows, size))`` times the columns' scales, nothing else is written, and its
    state ends where NumPy's."""
    if form != "numpy" and normals.KEPT_NORMALS_BATCH_KERNEL is None:
        pytest.skip("numba (the fast extra) is not installed or GTPSLAM_JIT=0")
    if form == "plain":
        request.getfixturevalue("plain")
    rng = np.random.default_rng(11)
    for trial in range(6):
        size, n_worlds = int(rng.integers(1, 200)), 5
        keep, cols = _kept(size, rng)
        gens = [np.random.default_rng(100 * trial + w) for w in range(n_worlds)]
        states = normals.raw_states([g.bit_generator.state for g in gens])
        worlds = np.array([0, 2, 3, 4])  # world 1 is not drawn
        rows = rng.integers(1, 40 if form == "plain" else 70, worlds.size)
        scale = rng.uniform(0.001, 2.0, size)
        out = np.full((n_worlds, 70, max(cols.size, 1)), np.nan)
        _draw(form, states, worlds, rows, keep, scale, out)
        for i, w in enumerate(worlds.tolist()):
            want = gens[w].standard_normal((rows[i], size))[:, cols] * scale[cols]
            np.testing.assert_array_equal(out[w, : rows[i], : cols.size], want)
            assert normals.state_dict(states[w]) == gens[w].bit_generator.state
            assert np.isnan(out[w, rows[i] :]).all() and np.isnan(out[w, :, cols.size :]).all()
        assert np.isnan(out[1]).all()
        assert normals.state_dict(states[1]) == gens[1].bit_generator.state  # not drawn: not moved


@compiled
def test_the_compiled_draws_take_numpys_rare_branches_too():
    """Over two million draws (the ziggurat's wedges and its tail, a few thousand times each) the compiled draw
    gives NumPy's numbers, and the state ends where NumPy's does."""
    numpys = np.random.default_rng(2026)
    states = normals.raw_states([numpys.bit_generator.state])
    out = np.empty((1, 2048, 1024))
    _draw("compiled", states, np.array([0]), np.array([2048]), np.arange(1024, dtype=np.int64), np.ones(1024), out)
    want = numpys.standard_normal((2048, 1024))
    np.testing.assert_array_equal(out[0], want)
    assert normals.state_dict(states[0]) == numpys.bit_generator.state
    assert np.abs(want).max() > 3.6541528853610088  # past the ziggurat's last layer: the tail branch ran


def test_raw_states_round_trip_numpys_state_and_reject_other_bit_generators():
    gens = [np.random.default_rng(s) for s in (0, 7, 2**40)]
    states = normals.raw_states([g.bit_generator.state for g in gens])
    assert states.dtype == np.uint64 and states.shape == (3, 4)
    for g, row in zip(gens, states, strict=True):
        assert normals.state_dict(row) == g.bit_generator.state
    with pytest.raises(ValueError, match="'MT19937' bit generator: expected 'PCG64'"):
        normals.raw_states([np.random.MT19937(0).state])


def _run(config, num_envs, steps):
    venv = gym.make_vec(
        "gtpslam_env/Highway-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", config=config
    )
    rng = np.random.default_rng(5)
    observations, _ = venv.reset(seed=70)
    out = [observations]
    for _ in range(steps):
        actions = rng.uniform(-0.3, 0.3, (num_envs, 1)).astype(np.float32)
        observations, reward, terminated, truncated, _ = venv.step(actions)
        out.append((observations, reward, terminated, truncated))
    venv.close()
    return out


@compiled
@pytest.mark.parametrize(
    "config", [{"horizon": 70, "opponent": "lane-keeping"}, {"observation": "flat", "horizon": 40, "noise_std": 0.5}]
)
def test_the_env_makes_the_same_transitions_with_either_draw(monkeypatch, config):
    """With the compiled draws and with NumPy's: the same observations, rewards and flags, exactly, over episodes
    that end and autoreset (episodes longer than a chunk of draws, and shorter)."""
    agents.feedback.clear_cache()
    got = _run(config, 4, 150)
    monkeypatch.setattr(normals, "KEPT_NORMALS_BATCH_KERNEL", None)
    want = _run(config, 4, 150)
    agents.feedback.clear_cache()
    assert any(np.any(step[2] | step[3]) for step in got[1:])
    for t, (a, b) in enumerate(zip(got, want, strict=True)):
        for x, y in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,), strict=True):
            if isinstance(x, dict):
                for key in x:
                    np.testing.assert_array_equal(x[key], y[key], err_msg=f"step {t} {key}")
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"step {t}")


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_a_world_draws_only_the_steps_its_episode_has(monkeypatch, kernel):
    """Through a whole episode a world draws ``K + 1`` states' sensor noise and ``K`` steps' process noise
    (not whole chunks past the horizon): its generators end where ``K + 1`` and ``K`` draws leave NumPy's."""
    if kernel == "numpy":
        monkeypatch.setattr(normals, "KEPT_NORMALS_BATCH_KERNEL", None)
    elif normals.KEPT_NORMALS_BATCH_KERNEL is None:
        pytest.skip("numba (the fast extra) is not installed or GTPSLAM_JIT=0")
    config = validate_config({"horizon": 70, "opponent": "lane-keeping", "terminate_on_collision": False})
    world = WorldBatch(config, 2, batch_opponent(config["opponent"], config, 2))
    world.reset(np.arange(2), [3, 4])
    k = horizon(config)
    while not world.done.all():
        world.step(np.zeros(2), ~world.done)
    assert (world.k == k).all()  # both ran to the horizon
    n, n_lm = world.n_vehicles, world.n_landmarks
    for w, seed in enumerate([3, 4]):
        sensors_ = batch.world_stream(seed, "sensors")
        sensors_.standard_normal((k + 1, n * n_lm * 2 + n * (n - 1) * 2))
        assert world.stream_state(w, "sensors") == sensors_.bit_generator.state
        process = batch.world_stream(seed, "process")
        process.standard_normal((k, n, 3))
        assert world.stream_state(w, "process") == process.bit_generator.state


@compiled
def test_a_compiled_draw_that_is_not_numpys_is_not_used(monkeypatch):
    """A numba whose normals differ from this NumPy's (its ziggurat is a port) leaves the env on NumPy's draws."""
    kernel = normals.KEPT_NORMALS_BATCH_KERNEL

    def shifted(states, worlds, rows, keep, scale, out, *tables):
        kernel(states, worlds, rows, keep, scale, out, *tables)
        out += 1e-12

    monkeypatch.setattr(normals, "KEPT_NORMALS_BATCH_KERNEL", shifted)
    config = validate_config({"opponent": "lane-keeping"})
    assert WorldBatch(config, 1, batch_opponent(config["opponent"], config, 1))._normals_kernel is None
    monkeypatch.setattr(normals, "KEPT_NORMALS_BATCH_KERNEL", kernel)
    assert WorldBatch(config, 1, batch_opponent(config["opponent"], config, 1))._normals_kernel is kernel


def test_stream_state_names_the_streams():
    config = validate_config({"opponent": "lane-keeping"})
    world = WorldBatch(config, 1, batch_opponent(config["opponent"], config, 1))
    with pytest.raises(ValueError, match="stream 'layout' is not a noise stream of the batch"):
        world.stream_state(0, "layout")


def test_mulhi_and_the_lcg_step_are_exact(monkeypatch):
    """``mulhi`` is the high word of the exact 128-bit product; the compiled LCG step (its 128-bit multiply an
    LLVM intrinsic) gives the plain step's words and draw, on edge and random words."""
    rng = np.random.default_rng(4)
    edges = [0, 1, 2, 2**32 - 1, 2**32, 2**63, 2**64 - 1]
    words = [np.uint64(w) for w in edges] + list(rng.integers(0, 2**64 - 1, 60, dtype=np.uint64, endpoint=True))
    quads = list(zip(words, words[1:], words[2:], words[3:], strict=False))
    kernel = normals._pcg_next_kernel
    compiled = [[int(x) for x in kernel(*q)] for q in quads] if kernel is not None else None
    monkeypatch.setattr(normals, "_mulhi", normals.mulhi)  # the plain step (the compiled one is already built)
    with np.errstate(over="ignore"):
        for a, b in zip(words, words[::-1], strict=True):
            assert int(normals.mulhi(a, b)) == (int(a) * int(b)) >> 64
        plain = [[int(x) for x in normals.pcg_next(*q)] for q in quads]
    for sh, sl, ih, il in quads[:5]:  # the step itself: (s · M + inc) mod 2¹²⁸
        state = (((int(sh) << 64) | int(sl)) * normals._PCG_MULT + ((int(ih) << 64) | int(il))) % 2**128
        assert plain[quads.index((sh, sl, ih, il))][:2] == [state >> 64, state & (2**64 - 1)]
    if compiled is not None:
        assert compiled == plain


def test_stream_raw_states_are_numpys():
    """The array-arithmetic seeding gives each seed's stream state exactly (NumPy's path beyond 32-bit seeds)."""
    from gtpslam_env.scenario import STREAMS, stream

    rng = np.random.default_rng(3)
    seeds = [0, 1, 2**31 - 1, 2**32 - 1, 2**32, 2**64 + 5, *rng.integers(0, 2**32, 60).tolist()]
    for name in STREAMS:
        for chunk in (seeds, seeds[:2], []):
            raw = normals.stream_raw_states(chunk, name)
            assert raw.shape == (len(chunk), 4) and raw.dtype == np.uint64
            for seed, row in zip(chunk, raw, strict=True):
                assert normals.state_dict(row) == stream(seed, name).bit_generator.state, (name, seed)


@pytest.mark.parametrize("form", ["compiled", "numpy"])
def test_raw_streams_draw_what_generators_draw(form, monkeypatch):
    """Interleaved uniform, integer and normal draws of many streams: each row is what that stream's ``Generator``
    draws in the same order, and the states and 32-bit buffers are left where its would be (an odd count of
    integers leaves the high half of a draw buffered for the next call)."""
    if form == "compiled" and not normals.raw_kernels_match_numpy():
        pytest.skip("no compiled raw-state passes (numba missing or GTPSLAM_JIT=0)")
    if form == "numpy":
        monkeypatch.setattr(normals, "_RAW_CHECK", [False])
    gens = [np.random.default_rng(seed) for seed in range(40)]
    streams = normals.RawStreams.of(normals.raw_states([g.bit_generator.state for g in gens]))

    def draws(rng):
        return (
            rng.uniform(-1.0, 1.0, 20),
            rng.integers(0, 3, 21),
            rng.uniform(3.0, 9.5, 7),
            rng.integers(5, 1_000_005, 5),
            rng.standard_normal((4, 3)),
            rng.integers(0, 2, 3),
            rng.integers(4, 5, 3),  # one value: NumPy draws nothing
            rng.standard_normal(5),
        )

    got = draws(streams)
    for i, g in enumerate(gens):
        for ours, theirs in zip(got, draws(g), strict=True):
            assert ours[i].dtype == theirs.dtype
            np.testing.assert_array_equal(ours[i], theirs)
        state = g.bit_generator.state
        assert normals.state_dict(streams.states[i])["state"] == state["state"]
        assert streams.buffered[i] == (state["uinteger"] if state["has_uint32"] else -1)
    with pytest.raises(ValueError, match="expected low < high"):
        streams.integers(3, 3, 2)


def test_the_raw_state_uniforms_and_integers_as_plain_python_are_numpys(plain):
    """The passes the compiled ones are held to, run as plain Python on two streams."""
    gens = [np.random.default_rng(11), np.random.default_rng(12)]
    states = normals.raw_states([g.bit_generator.state for g in gens])
    buffered = np.full(2, -1, dtype=np.int64)
    uniforms, ints = np.empty((2, 9)), np.empty((2, 7), dtype=np.int64)
    with np.errstate(over="ignore"):
        normals.uniforms_loop(states, -1.0, 2.0, uniforms)
        normals.bounded_loop(states, buffered, 2, ints)
    for i, g in enumerate(gens):
        np.testing.assert_array_equal(uniforms[i], g.uniform(-1.0, 1.0, 9))
        np.testing.assert_array_equal(ints[i], g.integers(0, 3, 7))
        assert buffered[i] == g.bit_generator.state["uinteger"]
