"""Command line: `python -m dtlib <command> ...`.

Each command lives in the module that does the work; that module exposes `add_cli(subparsers)`
which registers its sub-command(s) and sets `func` on the parser. Add new modules to
`COMMAND_MODULES`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = [
    "dtlib.notebooks",
    "dtlib.data.generate",
    "dtlib.data.lerobot_export",
    "dtlib.viewer",
    "dtlib.train.world_model",
    "dtlib.models.token_cache",
    "dtlib.data.hybrid",
    "dtlib.train.policy",
    "dtlib.train.rgb_pretrain",
    "dtlib.eval.perception_probe",
    "dtlib.eval.expert_study",
    "dtlib.eval.evaluate",
    "dtlib.eval.ablations",
    "dtlib.eval.steps",
    "dtlib.eval.trace",
    "dtlib.eval.readme",
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dtlib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_cli(sub)
    args = parser.parse_args(argv)
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
