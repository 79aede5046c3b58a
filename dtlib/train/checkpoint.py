"""Resumable checkpoints: stored configs and the refusal of a checkpoint trained with another recipe.

A trainer stores its config as JSON-compatible dicts (`as_stored`) beside the weights, so a resumed run
can compare the recipe it is about to use with the one that produced the checkpoint. `changed_fields`
names every field that differs; the trainer refuses to resume when any does, instead of silently mixing
two recipes in one run. Writes go through `dtlib.core.io.save_atomic`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable


def as_stored(d: dict) -> dict:
    """A config dict as a checkpoint holds it after a JSON round trip (tuples become lists)."""
    return json.loads(json.dumps(d))


def changed_fields(saved: dict, now: dict, ignore: Iterable[str] = ()) -> str:
    """"field: old → new" for every key whose value differs between two stored recipes ('' when none)."""
    skip = set(ignore)
    diff = sorted(k for k in set(saved) | set(now) if k not in skip and saved.get(k) != now.get(k))
    return ", ".join(f"{k}: {saved.get(k)!r} → {now.get(k)!r}" for k in diff)
