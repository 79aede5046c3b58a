"""Policies behind one contract (§3.2, §4.2): `Policy`, the registry and the normalisation processor.

- `base`       the contract: `reset`, `select_action`, `compute_loss`, `save` / `load`; `PolicyConfig`
- `registry`   `make_policy(name, preset, **overrides)`, `load_policy(folder)`, `available_policies()`
- `processor`  `Normalizer`: dataset statistics saved inside the checkpoint folder
- `expert`     the privileged expert as a policy (the upper-bound row)
"""

from dtlib.policies.base import ACTION_DIM, Policy, PolicyConfig
from dtlib.policies.processor import Normalizer
from dtlib.policies.registry import available_policies, load_policy, make_policy

__all__ = ["ACTION_DIM", "Normalizer", "Policy", "PolicyConfig", "available_policies", "load_policy", "make_policy"]
