"""Moving code changes no result: the golden reports, JSON for JSON (times and versions aside)."""

from __future__ import annotations

import json

import pytest
from _golden import CASES, GOLDEN, report_dict, versions


@pytest.mark.parametrize("case", CASES)
def test_the_report_is_the_golden_one(case):
    recorded = json.loads((GOLDEN / "VERSIONS.json").read_text())
    if versions() != recorded:  # a new CasADi or NumPy may round differently: that is not a move of our code
        pytest.skip(f"written with {recorded}, installed {versions()}: regenerate with python tests/_golden.py")
    want = json.loads((GOLDEN / f"{case}.json").read_text())
    got = json.loads(json.dumps(report_dict(case), sort_keys=True))  # the file's own round trip
    assert got == want
