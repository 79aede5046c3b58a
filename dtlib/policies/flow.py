"""The π0-style flow-matching head behind the policy contract: the "π0-style (flow head, no VLM)" row (§4.2; issue 16).

The model is `dtlib.models.flow`; what it shares with the study's own variants, and how it samples, is
`dtlib.policies.baseline`.
"""

from __future__ import annotations

from typing import ClassVar

from dtlib.models.flow import FlowModel
from dtlib.policies.baseline import GenerativeHeadPolicy


class FlowPolicy(GenerativeHeadPolicy):
    """π0-style (flow head, no VLM): conditional flow matching on the shared tokens (TPV + wrist, language)."""

    name: ClassVar[str] = "flow"

    def build_model(self, world_model):
        return FlowModel(self.model_cfg, self.baseline_cfg, world_model)
