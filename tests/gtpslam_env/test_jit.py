"""The optional compiled-kernel switch (gtpslam_env.jit)."""

import sys

import numpy as np
import pytest

from gtpslam_env import jit


def _sum_of_squares(a):
    total = 0.0
    for x in a:
        total += x * x
    return total


def test_disabled_by_the_environment_variable(monkeypatch):
    monkeypatch.setenv(jit.ENV_VAR, "0")
    assert not jit.enabled()
    assert jit.kernel(_sum_of_squares) is None


def test_kernel_compiles_and_agrees_with_plain_python(monkeypatch):
    pytest.importorskip("numba")
    monkeypatch.delenv(jit.ENV_VAR, raising=False)
    assert jit.enabled()
    compiled = jit.kernel(_sum_of_squares)
    a = np.linspace(-2.0, 3.0, 17)
    assert compiled is not None and compiled is not _sum_of_squares
    assert compiled(a) == pytest.approx(_sum_of_squares(a), rel=1e-15)


def test_without_numba_there_is_no_kernel(monkeypatch):
    monkeypatch.setattr(jit, "numba", None)
    assert not jit.enabled()
    assert jit.kernel(_sum_of_squares) is None


_helper = None  # set by the test below: the inlined helper a kernel calls


def _twice_the_helper(a):
    return _helper(a) + _helper(a)


def test_an_inlined_helper_gives_the_same_numbers_in_a_kernel_and_alone(monkeypatch):
    pytest.importorskip("numba")
    monkeypatch.delenv(jit.ENV_VAR, raising=False)
    helper = jit.kernel(_sum_of_squares, inline=True)
    monkeypatch.setattr(sys.modules[__name__], "_helper", helper)  # numba reads it at compilation
    caller = jit.kernel(_twice_the_helper)
    a = np.linspace(-2.0, 3.0, 17)
    assert caller(a) == 2.0 * _sum_of_squares(a)
    assert helper(a) == pytest.approx(_sum_of_squares(a), rel=1e-15)  # still callable from Python
