"""The fast paths of the readers and writers give the bytes and numbers of the plain row loops they
replace: the Kinect CSV parsed by numpy's C reader against data_rows + parse_block, on clean files and
on every kind of field that sends the reader back to the loop."""
import gzip

import numpy as np
import pytest

from fusekin.io import kinect_csv as kc
from fusekin.io.common import data_rows, parse_block, read_text


def _loop(lines, path):
    exp = kc.header_columns()
    rows, line_no = data_rows(lines, path, len(exp), kc._split, start=1, skip=kc._not_data, empty="x",
                              keep_complete=True)
    return parse_block(rows, line_no, path, exp), line_no


def _table(rng, n=40):
    data = rng.normal(0, 2, (n, 101))
    data[:, 0] = np.cumsum(rng.uniform(0.02, 0.04, n))
    data[:, 4::4] = rng.integers(0, 3, (n, 25))
    return data


@pytest.mark.parametrize("spell", ["%.6f", "repr", "%.3e", " %.4f "])
def test_clean_rows_parse_to_the_loops_bits(spell):
    rng = np.random.default_rng(7)
    data = _table(rng)
    fmt = repr if spell == "repr" else (lambda v: spell % v)
    lines = [",".join(kc.header_columns())] + [",".join(fmt(v) for v in row.tolist()) for row in data]
    lines[3] = lines[3].replace(lines[3].split(",")[5], "NaN")
    lines.insert(6, "# a comment between rows")
    lines.insert(9, "")
    fast, ln = kc._parse_rows(lines, "x.csv", kc.header_columns(), 1)
    slow, ln_loop = _loop(lines, "x.csv")
    assert ln == ln_loop and ln[5] == 8                       # file lines, the comment and blank skipped
    assert np.array_equal(fast.view(np.int64), slow.view(np.int64))


@pytest.mark.parametrize("field", ["", "1_0", "0x10", "abc", "1,2"])
def test_an_odd_field_is_read_or_refused_as_by_the_loop(field, tmp_path):
    rng = np.random.default_rng(8)
    data = _table(rng, 6)
    rows = [",".join(f"{v:.6f}" for v in row.tolist()) for row in data]
    f = rows[3].split(",")
    f[7] = field
    rows[3] = ",".join(f)
    path = tmp_path / "k.csv.gz"
    with gzip.open(path, "wt") as fh:
        fh.write("\n".join([",".join(kc.header_columns()), *rows]) + "\n")
    lines = read_text(path).splitlines()
    try:
        slow = _loop(lines, path)
    except Exception as exc:                                  # the loop refuses: so must the reader
        with pytest.raises(type(exc)) as got:
            kc._parse_rows(lines, path, kc.header_columns(), 1)
        assert str(got.value) == str(exc) and ":5: " in str(exc)
        return
    fast = kc._parse_rows(lines, path, kc.header_columns(), 1)
    assert field == "" and np.isnan(fast[0][3, 7])
    assert np.array_equal(fast[0], slow[0], equal_nan=True) and fast[1] == slow[1]


# ------------------------------------------------------------------- the fixed-point writer

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from fusekin.io.decimal_text import format_rows  # noqa: E402
from fusekin.io.outputs import CHUNK_ROWS, read_output, write_fused_csv  # noqa: E402


def _percent(data, d):
    """The writer the vectorised one replaced, verbatim."""
    fmt = ",".join([f"%.{d}f"] * data.shape[1]) + "\n"
    return "".join((fmt % tuple(row)).replace("nan", "") for row in data)


@pytest.mark.parametrize("decimals", [0, 1, 4, 6, 9])
def test_fixed_point_text_is_percent_formatting_byte_for_byte(decimals):
    rng = np.random.default_rng(decimals)
    blocks = [rng.normal(0, 1, (400, 13)), rng.normal(0, 3e3, (200, 5)),
              rng.uniform(-1, 1, (300, 7)) * 10.0 ** rng.integers(-14, 16, (300, 7)),
              (rng.integers(-10**7, 10**7, (300, 4)) + 0.5) / 10.0 ** rng.integers(0, 8, (300, 4)),   # ties
              np.array([[np.inf, -np.inf, np.nan, -np.nan, 0.0, -0.0, 1e300, -1e-300, 5e-7, -5e-7, 1.7e9]])]
    for x in blocks:
        x[rng.random(x.shape) < 0.1] = np.nan
        assert format_rows(x, decimals) == _percent(x, decimals)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(float, hnp.array_shapes(min_dims=2, max_dims=2, max_side=6),
                  elements=st.floats(allow_nan=True, allow_infinity=True, width=64)),
       st.integers(0, 8))
def test_fixed_point_text_property(x, decimals):
    assert format_rows(x, decimals) == _percent(x, decimals)


def test_fused_csv_written_in_chunks_reads_back(tmp_path):
    rng = np.random.default_rng(2)
    k = 2 * CHUNK_ROWS + 17                                   # three chunks, the last a short one
    t = np.arange(k) / 30.0
    joints = rng.normal(0, 1, (k, 25, 3))
    joints[5, 3] = np.nan
    sd = rng.uniform(0, 0.05, (k, 25))
    path = write_fused_csv(tmp_path / "f.csv", t, joints, sd)
    back = read_output(path)
    assert back["t"].size == k
    v = back["values"].reshape(k, 25, 4)
    assert np.allclose(v[..., :3], joints, atol=5e-7, equal_nan=True) and np.isnan(v[5, 3, :3]).all()
    assert np.allclose(v[..., 3], sd, atol=5e-7)
    text = path.read_text().splitlines()
    assert len(text) == 1 + k and text[-1] == _percent(np.concatenate([t[-1:, None], np.concatenate(
        [joints[-1], sd[-1, :, None]], 1).reshape(1, -1)], 1), 6).rstrip("\n")
