"""What the litmus test measures: W (identification), kappa (Part 1), rho (Part 2), what learning realises.

:mod:`~gym_litmus.measure.identify` finds the reachset-conformant box W;
:mod:`~gym_litmus.measure.knowledge` the knowledge advantage kappa (paper Sec. III-A);
:mod:`~gym_litmus.measure.learnability` and :mod:`~gym_litmus.measure.rdc` the
learnability rho (Sec. III-B); :mod:`~gym_litmus.measure.realisable` kappa_learnable and
the plant check; :mod:`~gym_litmus.measure.sanity` and :mod:`~gym_litmus.measure.preflight`
the checks of the data and the model. This wing knows no report.
"""

from gym_litmus.measure.identify import BoxConcentration, Identification, identify_disturbance_set
from gym_litmus.measure.knowledge import KnowledgeAdvantage, knowledge_advantage
from gym_litmus.measure.learnability import Learnability, ResidualColumn, learnability
from gym_litmus.measure.preflight import ModelCheck, check_model
from gym_litmus.measure.rdc import rdc, rdc_permutation_null
from gym_litmus.measure.realisable import LearnableGain, PlantGain, learnable_gain, plant_gain
from gym_litmus.measure.sanity import Sanity, assess_sanity

__all__ = [
    "BoxConcentration",
    "Identification",
    "KnowledgeAdvantage",
    "LearnableGain",
    "Learnability",
    "ModelCheck",
    "PlantGain",
    "ResidualColumn",
    "Sanity",
    "assess_sanity",
    "check_model",
    "identify_disturbance_set",
    "knowledge_advantage",
    "learnability",
    "learnable_gain",
    "plant_gain",
    "rdc",
    "rdc_permutation_null",
]
