"""agent.initial_ddn=file: a CPT file is validated (shapes, probabilities, column sums) with one
error naming agent.cpt_file, and a valid file gives the same DDN as the paper prior it holds."""

import numpy as np
import pytest

from acslwl_jax import params
from acslwl_jax.config import ConfigError
from acslwl_jax.model import ddn


def _write(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


@pytest.fixture(scope="module")
def prior_arrays():
    prior = ddn.paper_prior()
    return {f"cpt_{n}": np.asarray(t[..., 0]) for n, t in zip(("D", "HA", "BT", "TVF"), prior.cpts, strict=True)}


def test_valid_file_round_trips(tmp_path, prior_arrays):
    model = params.load_prior_file(_write(tmp_path / "prior.npz", **prior_arrays))
    for a, b in zip(model.cpts, ddn.paper_prior().cpts, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-7)
    assert ddn.check_ddn(model) is None


@pytest.mark.parametrize("problem", ["missing_file", "not_npz", "missing_array", "shape", "column_sum", "negative",
                                     "object_array", "string_array", "bad_crc", "truncated", "directory"])
def test_bad_file_names_the_key(tmp_path, prior_arrays, problem):
    arrays = dict(prior_arrays)
    if problem == "missing_file":
        path = str(tmp_path / "nope.npz")
    elif problem == "not_npz":
        path = tmp_path / "bad.npz"
        path.write_text("not a zip")
        path = str(path)
    elif problem == "directory":
        path = str(tmp_path)
    elif problem in ("bad_crc", "truncated"):
        good = tmp_path / "good.npz"
        _write(good, **arrays)
        data = bytearray(good.read_bytes())
        if problem == "bad_crc":
            data[200] ^= 0xFF  # inside cpt_D's stored bytes: the zip CRC no longer matches
        else:
            data = data[:500]
        path = tmp_path / "p.npz"
        path.write_bytes(bytes(data))
        path = str(path)
    else:
        if problem == "object_array":
            arrays["cpt_D"] = np.array([{"a": 1}], dtype=object)
        elif problem == "string_array":
            arrays["cpt_D"] = np.array(["0.5", "0.5"])
        if problem == "missing_array":
            arrays.pop("cpt_HA")
        elif problem == "shape":
            arrays["cpt_D"] = arrays["cpt_D"][:4]
        elif problem == "column_sum":
            arrays["cpt_BT"] = arrays["cpt_BT"].copy()
            arrays["cpt_BT"][0, 1, 2, 3] += 0.2
        elif problem == "negative":
            arrays["cpt_TVF"] = arrays["cpt_TVF"].copy()
            arrays["cpt_TVF"][0, 0, 0, 0] = -0.1
        path = _write(tmp_path / "p.npz", **arrays)
    with pytest.raises(ConfigError) as err:
        params.load_prior_file(path)
    assert err.value.key == "agent.cpt_file"
    assert "\n" not in str(err.value)
