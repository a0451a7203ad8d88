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


def npz_bomb(path, arrays, declared=2**33, shape=(2**28,), data_bytes=1024):
    """An .npz whose cpt_D member is a few KiB but declares a huge array, as a zip bomb does: its zip
    directory (a zip64 extra) says ``declared`` bytes uncompressed (None: the true size) and its .npy
    header the ``shape`` in float64 (default 2 GiB); the other arrays are valid."""
    import io
    import zipfile

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        info = zipfile.ZipInfo("cpt_D.npy")
        info.compress_type = zipfile.ZIP_DEFLATED
        with zf.open(info, "w", force_zip64=True) as fh:
            fh.write(header.getvalue() + bytes(data_bytes))
        if declared is not None:
            info.file_size = declared  # what the central directory will declare
        for name in ("cpt_HA", "cpt_BT", "cpt_TVF"):
            with zf.open(f"{name}.npy", "w") as fh:
                np.lib.format.write_array(fh, arrays[name])
    return str(path)


@pytest.mark.parametrize(("case", "needle"), [
    ("zip64_bomb", "cpt_D declares 8589934592 bytes"),
    ("huge_header", "cpt_D must have shape (5, 5, 5, 11) (x_next, x_prev, sf, sa), got (268435456,)"),
    ("short_data", "cpt_D's header says 11000 bytes of data, the archive holds 1024"),
    ("not_zip", "is not an .npz file (not a zip archive: it starts with b'0123')"),
])
def test_headers_are_checked_before_any_array_is_read(tmp_path, prior_arrays, monkeypatch, case, needle):
    """Issue 22, item 6: a small file declaring a huge array is refused from its zip directory or its
    .npy header, reading a few bytes, never the array; a non-zip file says so."""
    import zipfile

    if case == "not_zip":
        path = tmp_path / "p.npz"
        path.write_bytes(b"0123456789abcdef")  # 16 bytes, no zip header
        path = str(path)
    else:
        kw = {"zip64_bomb": {}, "huge_header": {"declared": None},
              "short_data": {"declared": None, "shape": (5, 5, 5, 11)}}[case]
        path = npz_bomb(tmp_path / "bomb.npz", prior_arrays, **kw)
    read = []
    real_read = zipfile.ZipExtFile.read

    def counting_read(self, n=-1):
        data = real_read(self, n)
        read.append(len(data))
        return data

    monkeypatch.setattr(zipfile.ZipExtFile, "read", counting_read)
    with pytest.raises(ConfigError) as err:
        params.load_prior_file(path)
    assert err.value.key == "agent.cpt_file" and needle in str(err.value) and "\n" not in str(err.value)
    assert sum(read) < 4096  # the headers only
