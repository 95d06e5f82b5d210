"""Sphinx configuration of the gym_litmus documentation.

Build it with ``sphinx-build -W --keep-going -b html docs docs/_build/html`` after
``pip install -c constraints.txt -e ".[docs]"``. The pages are Markdown (MyST); the API
pages, one per wing, pull the docstrings (Google style, read by napoleon) from the
package in this checkout.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # the package itself, also when it is not installed

import gym_litmus  # noqa: E402  (after the path is set)

project = "gym_litmus"
author = "the gym_litmus authors"
copyright = "the gym_litmus authors, MIT licence"  # noqa: A001  (Sphinx's name)
release = gym_litmus.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "run_code_blocks.py"]

# MyST: ```{directive} blocks, $math$, ::: fences, and heading anchors for links such
# as [the plant check](verdicts.md#the-plant-check).
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

# autodoc: each API page documents a wing module by module (``automodule``, the members
# of each module's __all__), in source order; type hints go in the description rather
# than the signature (the option groups are dataclasses with long signatures). Bases are
# shown: the errors derive from the builtins a caller catches, LitmusReport from Findings.
# (Sphinx read the former ``"show-inheritance": False`` as given, and showed them anyway.)
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"
autodoc_default_options = {"members": True, "show-inheritance": True}
# Optional packages that the sb3 door imports: mocked only where they are not installed,
# so a docs-only environment (".[docs]") builds the page without torch.
autodoc_mock_imports = [name for name in ("stable_baselines3",) if importlib.util.find_spec(name) is None]

# napoleon: Google-style docstrings; "Attributes:" as a field list, so that a dataclass
# documented with :members: does not describe each field twice.
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True

html_theme = "alabaster"
html_title = f"gym_litmus {release}"
html_static_path: list[str] = []


def _escape_bars(app, what, name, obj, options, lines):
    """Escape ``|`` outside inline literals: the docstrings write absolute values as ``|t|``,
    which reStructuredText would read as a substitution reference."""
    for i, line in enumerate(lines):
        parts = line.split("``")
        parts[::2] = [part.replace("|", r"\|") for part in parts[::2]]  # even parts: outside ``...``
        lines[i] = "``".join(parts)


def _top_level_name(app, env, node, contnode):
    """Resolve a reference to a top-level name (``gym_litmus.check``) to the object's own page.

    The API pages document each object where it is defined
    (``gym_litmus.pipeline.check.check``); docstrings and pages also write the name a
    user imports, ``gym_litmus.X`` for each ``X`` of ``gym_litmus.__all__``.
    """
    if node.get("refdomain") != "py":
        return None
    head, _, rest = node.get("reftarget", "").partition(".")
    name, _, attribute = rest.partition(".")
    if head != "gym_litmus" or name not in gym_litmus.__all__:
        return None
    obj = getattr(gym_litmus, name)
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not module or not qualname or module == "gym_litmus":
        return None
    target = f"{module}.{qualname}" + (f".{attribute}" if attribute else "")
    return env.get_domain("py").resolve_xref(env, node["refdoc"], app.builder, node["reftype"], target, node, contnode)


def setup(app):
    app.connect("autodoc-process-docstring", _escape_bars)
    app.connect("missing-reference", _top_level_name)
    return {"parallel_read_safe": True}
