"""Design of experiments: designs, effects, response-surface fits, ANOVA and optimisation.

The calibration stages call this package directly; the `demcal doe` command is a thin wrapper
around the same functions (see docs/doe.md).
"""

from demcal.doe.designs import (
    AliasStructure,
    alias_structure,
    box_behnken,
    central_composite,
    fractional_factorial,
    full_factorial,
    identify_generators,
    levels_series,
    make_design,
    parse_generators,
    plackett_burman,
)
from demcal.doe.effects import EffectsResult, effects, lenth
from demcal.doe.factors import Factor, parse_factors
from demcal.doe.models import FitResult, fit, parse_terms, reduce_model
from demcal.doe.optimize import (
    DesirabilityGoal,
    TargetResult,
    desirability_optimize,
    optimize_to_target,
    steepest_path,
)
from demcal.doe.table import read_table, validate_table

__all__ = [
    "AliasStructure",
    "DesirabilityGoal",
    "EffectsResult",
    "Factor",
    "FitResult",
    "TargetResult",
    "alias_structure",
    "box_behnken",
    "central_composite",
    "desirability_optimize",
    "effects",
    "fit",
    "fractional_factorial",
    "full_factorial",
    "identify_generators",
    "lenth",
    "levels_series",
    "make_design",
    "optimize_to_target",
    "parse_factors",
    "parse_generators",
    "parse_terms",
    "plackett_burman",
    "read_table",
    "reduce_model",
    "steepest_path",
    "validate_table",
]
