"""``python -m gym_litmus``: the ``gym-litmus`` command (:mod:`gym_litmus.cli`)."""

from __future__ import annotations

from gym_litmus.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
