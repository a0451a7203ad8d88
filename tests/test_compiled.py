"""engine/compiled.py: a process near the kernel's map limit releases its compiled executables, and
functions compiled again give the same numbers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.engine import compiled

pytestmark = pytest.mark.skipif(compiled.map_count() is None or compiled.map_limit() is None,
                                reason="needs Linux's /proc/self/maps and /proc/sys/vm/max_map_count")


def _kernels(k: int):
    """A jitted function of several kernels (a sort between elementwise fusions), distinct per k."""

    def f(x):
        for i in range(6):
            x = jnp.sort(x * (k + i + 1.5)) + jnp.cumsum(x)
        return x

    return jax.jit(f)


def test_map_count_reads_this_process_and_the_limit_is_the_kernels():
    with open("/proc/sys/vm/max_map_count") as f:
        assert compiled.map_limit() == int(f.read())
    assert 0 < compiled.map_count() < compiled.map_limit()


def test_below_the_threshold_nothing_is_released():
    f = _kernels(0)
    x = jnp.linspace(0.0, 1.0, 257)
    f(x).block_until_ready()
    assert f._cache_size() == 1
    assert compiled.release_if_near_map_limit(1.0) is False
    assert f._cache_size() == 1


def test_past_the_threshold_executables_are_released_and_give_the_same_numbers(monkeypatch, caplog):
    fs = [_kernels(k) for k in range(40)]
    x = jnp.linspace(0.0, 1.0, 257)
    before = [np.asarray(f(x)) for f in fs]
    held = compiled.map_count()
    assert all(f._cache_size() == 1 for f in fs)
    # a limit this process is already past: the release must happen and unmap the executables' code
    monkeypatch.setattr(compiled, "map_limit", lambda: held)
    with caplog.at_level("INFO", logger=compiled.__name__):
        assert compiled.release_if_near_map_limit(0.5) is True
    assert all(f._cache_size() == 0 for f in fs)
    assert compiled.map_count() < held - len(fs)  # at least one map per executable unmapped
    assert "vm.max_map_count" in caplog.text
    after = [np.asarray(f(x)) for f in fs]
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("fraction", [0.0, -0.5, 1.5])
def test_a_fraction_outside_0_1_is_refused(fraction):
    with pytest.raises(ValueError, match=r"fraction must be in \(0, 1\]"):
        compiled.release_if_near_map_limit(fraction)


def test_unreadable_counts_release_nothing(monkeypatch):
    monkeypatch.setattr(compiled, "_MAPS", compiled.pathlib.Path("/nonexistent/maps"))
    assert compiled.map_count() is None
    assert compiled.release_if_near_map_limit(0.01) is False


class _Checked(Exception):
    """Raised by the stand-in check, so the run stops before it compiles anything."""


@pytest.mark.parametrize("entry", ["run", "run_phase1"])
def test_every_run_checks_the_map_limit_before_it_compiles(monkeypatch, entry):
    import acslwl_jax as ax
    from acslwl_jax import api

    def check(fraction=compiled.DEFAULT_FRACTION):
        raise _Checked(fraction)

    monkeypatch.setattr(compiled, "release_if_near_map_limit", check)
    with pytest.raises(_Checked) as err:
        getattr(api, entry)(overrides=["+sweep=tiny", "experiment.n_seeds=8"])
    assert err.value.args == (compiled.DEFAULT_FRACTION,)
    assert ax.run is api.run
