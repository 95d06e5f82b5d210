"""Moving code changes no result: the golden reports, JSON for JSON (times and versions aside)."""

from __future__ import annotations

import json

import pytest
from _golden import CASES, GOLDEN, report_dict


@pytest.mark.parametrize("case", CASES)
def test_the_report_is_the_golden_one(case):
    want = json.loads((GOLDEN / f"{case}.json").read_text())
    got = json.loads(json.dumps(report_dict(case), sort_keys=True))  # the file's own round trip
    assert got == want
