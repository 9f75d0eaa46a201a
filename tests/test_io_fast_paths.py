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
