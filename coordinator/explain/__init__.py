"""Post-hoc counterfactual explanations: why did the tower fall (or stand)? (docs/explain.md)

The package is split by what each part is:

- :mod:`.request`: the request and its validation;
- :mod:`.abduction`: the exogenous draws by sample index and their posterior given the evidence;
- :mod:`.model`: the causal variables and their contrast worlds, pure functions over arrays;
- :mod:`.plan`: :class:`ExplainPlan`, the query plan that emits rollout jobs and aggregates PN/PS/PNS;
- :mod:`.text`: the sentence and the terminal table.
"""

from .model import Model, support_block, supports_of, variable_names
from .plan import ExplainPlan, WorldTag
from .request import PRIOR_BASE, ExplainRequest, parse_explain
from .text import format_explanation

__all__ = ["ExplainPlan", "ExplainRequest", "Model", "PRIOR_BASE", "WorldTag", "format_explanation", "parse_explain",
           "support_block", "supports_of", "variable_names"]
