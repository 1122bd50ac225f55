import json

import pytest

from frontend.stats import summary


def test_summary_values():
    s = summary([4.0, 1.0, 3.0, 2.0, 100.0])
    assert s["n"] == 5
    assert s["median"] == 3.0
    assert s["mean"] == pytest.approx(22.0)
    assert s["max"] == 100.0
    assert 4.0 < s["p95"] < 100.0          # numpy's linear interpolation: 80.8


def test_summary_empty_is_valid_json():
    s = summary([])
    assert s == {"n": 0, "median": None, "p95": None, "mean": None, "max": None}
    json.loads(json.dumps(s, allow_nan=False))
