"""Moving code changes no result: the golden reports, JSON for JSON (times and versions aside).

Numbers are compared to a relative 1e-9: NumPy's OpenBLAS picks its kernels by the CPU it
runs on (``DYNAMIC_ARCH``), and two CPUs' kernels round a fit's sums differently in the last
digit (a cross-validated R² 2e-16 apart). A move of our code shifts a figure far more than
that; every string, count and key must match exactly.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from _golden import CASES, GOLDEN, report_dict, versions

#: How far two runs' floats may differ and still be the same result (see the module docstring).
REL_TOL, ABS_TOL = 1e-9, 1e-12


def differences(got: Any, want: Any, path: str = "") -> list[str]:
    """Where ``got`` and ``want`` differ, each as ``path: got != want``; floats to :data:`REL_TOL`."""
    if isinstance(got, dict) and isinstance(want, dict):
        if set(got) != set(want):
            return [f"{path or '(top)'}: keys {sorted(set(got) ^ set(want))} in only one"]
        return [d for k in sorted(got) for d in differences(got[k], want[k], f"{path}/{k}")]
    if isinstance(got, list) and isinstance(want, list):
        if len(got) != len(want):
            return [f"{path}: {len(got)} items != {len(want)}"]
        return [d for i, (g, w) in enumerate(zip(got, want, strict=True)) for d in differences(g, w, f"{path}[{i}]")]
    both_float = isinstance(got, float) and isinstance(want, float)
    if both_float and math.isclose(got, want, rel_tol=REL_TOL, abs_tol=ABS_TOL):
        return []
    return [] if got == want and type(got) is type(want) else [f"{path}: {got!r} != {want!r}"]


def test_differences_finds_a_moved_figure_and_forgives_the_last_digit():
    want = {"kappa": 0.25, "n": 3, "verdict": "model-based-sufficient", "xs": [1.0, 2.0]}
    assert differences({**want, "kappa": 0.25 * (1 + 1e-15)}, want) == []
    assert differences({**want, "kappa": 0.2500001}, want) == ["/kappa: 0.2500001 != 0.25"]
    assert differences({**want, "n": 4}, want) == ["/n: 4 != 3"]
    assert differences({**want, "xs": [1.0]}, want) == ["/xs: 1 items != 2"]
    assert differences({**want, "extra": None}, want) == ["(top): keys ['extra'] in only one"]


@pytest.mark.parametrize("case", CASES)
def test_the_report_is_the_golden_one(case):
    recorded = json.loads((GOLDEN / "VERSIONS.json").read_text())
    if versions() != recorded:  # a new CasADi or NumPy may round differently: that is not a move of our code
        pytest.skip(f"written with {recorded}, installed {versions()}: regenerate with python tests/_golden.py")
    want = json.loads((GOLDEN / f"{case}.json").read_text())
    got = json.loads(json.dumps(report_dict(case), sort_keys=True))  # the file's own round trip
    assert differences(got, want) == []
