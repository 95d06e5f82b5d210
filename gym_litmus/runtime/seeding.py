"""Where every random draw comes from: named children of one root seed.

Each phase of a check (collection, kappa, rho, the fit, ...) draws from its own child of
``SeedSequence(seed)``, and each scenario or episode from its own child of its phase's
seed, so a result does not depend on the order, the process or the batch that ran it,
and a phase added later changes no earlier draw.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SEED_PHASES", "phase_seed", "scenario_seed"]


def scenario_seed(root: np.random.SeedSequence, index: int) -> np.random.SeedSequence:
    """The seed of scenario ``index``: what ``root.spawn`` would give as its ``index``-th child."""
    return np.random.SeedSequence(root.entropy, spawn_key=(*root.spawn_key, index), pool_size=root.pool_size)


#: The root seed's children, one per phase, in spawn order: the first four are the paper's
#: phases, and later phases were appended so that no earlier draw changed.
SEED_PHASES = (
    "collect",
    "check_model",
    "kappa",
    "rho",
    "fit",
    "irreducible",
    "learnable",
    "plant",
    "figures",
    "calibrate",
    "identify",
    "compare",
)


def phase_seed(seed: int, phase: str) -> np.random.SeedSequence:
    """The seed of ``phase``: child ``SEED_PHASES.index(phase)`` of ``SeedSequence(seed)``."""
    return scenario_seed(np.random.SeedSequence(seed), SEED_PHASES.index(phase))
