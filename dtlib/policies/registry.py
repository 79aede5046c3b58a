"""The policy registry: `make_policy(name, preset, **overrides)` and `load_policy(folder)` (§4.2).

Names map to the module and class that implement them; a module is imported only when its policy is
asked for. A checkpoint folder holds ``policy.json`` (the registry name and the config), the weights and the
normalisation processor (`dtlib.policies.processor`); `load_policy` reads all of them in one call.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

from dtlib.core.config import PRESET_NAMES
from dtlib.policies.base import Policy

# name → (module, class): the policies of the study
POLICIES: dict[str, tuple[str, str]] = {
    "expert": ("dtlib.policies.expert", "ExpertPolicy"),
    "act": ("dtlib.policies.tda", "ActPolicy"),
    "act_tactile": ("dtlib.policies.tda", "ActTactilePolicy"),
    "hsa_only": ("dtlib.policies.tda", "HsaOnlyPolicy"),
    "dream_only": ("dtlib.policies.tda", "DreamOnlyPolicy"),
    "full": ("dtlib.policies.tda", "FullPolicy"),
    "diffusion": ("dtlib.policies.diffusion", "DiffusionPolicy"),
    "flow": ("dtlib.policies.flow", "FlowPolicy"),
    "oracle": ("dtlib.policies.oracle", "OraclePolicy"),
}
CONFIG = "policy.json"


def available_policies() -> tuple[str, ...]:
    """The registered policy names."""
    return tuple(POLICIES)


def policy_class(name: str) -> type[Policy]:
    """The class registered as `name`; ValueError listing the valid names otherwise."""
    if name not in POLICIES:
        raise ValueError(f"policy must be one of {available_policies()}, got {name!r}")
    module, cls = POLICIES[name]
    return getattr(importlib.import_module(module), cls)


def make_policy(name: str, preset: str = "cpu", **overrides: Any) -> Policy:
    """A fresh policy `name` built for `preset` with config fields `overrides` (validated by its config)."""
    if preset not in PRESET_NAMES:
        raise ValueError(f"preset must be one of {PRESET_NAMES}, got {preset!r}")
    return policy_class(name).build(preset, **overrides)


def write_policy_json(folder: Path, name: str, config: dict[str, Any], extra: dict[str, Any] | None = None) -> None:
    """Write ``policy.json`` (registry name, config and any `extra` provenance) into a checkpoint folder."""
    from dtlib.core.io import write_json_atomic

    write_json_atomic(Path(folder) / CONFIG, {"policy": name, "config": config, **(extra or {})})


def read_policy_json(folder: str | Path) -> dict[str, Any]:
    """The ``policy.json`` of a checkpoint folder; ValueError naming the folder when it is missing or bad."""
    path = Path(folder) / CONFIG
    if not path.is_file():
        raise ValueError(f"{folder} is not a policy checkpoint folder: it has no {CONFIG}")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} cannot be read: {err}") from err
    if not isinstance(data, dict) or "policy" not in data or "config" not in data:
        raise ValueError(f"{path} must hold 'policy' and 'config'")
    return data


def load_policy(folder: str | Path, name: str | None = None, preset: str | None = None, **overrides: Any) -> Policy:
    """The policy saved in `folder` by `Policy.save`: config, weights and processor together.

    `name` / `preset`, when given, are what the caller expects: a folder holding another policy or one built for
    another preset is refused with a ValueError naming both. `overrides` go to the policy class's `load` (e.g. the
    learned policies' deployment fields, `inference="chunk"`)."""
    data = read_policy_json(folder)
    if name is not None and data["policy"] != name:
        raise ValueError(f"{folder} holds policy {data['policy']!r}, not {name!r}")
    saved = data.get("preset", (data.get("config") or {}).get("preset"))
    if preset is not None and saved != preset:
        raise ValueError(f"{folder} holds a policy for preset {saved!r}, not {preset!r}")
    cls = policy_class(data["policy"])
    return cls.load(folder, **overrides) if overrides else cls.load(folder)
