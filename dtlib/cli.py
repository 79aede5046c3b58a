"""Command line: `python -m dtlib <command> ...`.

Each command lives in the module that does the work; that module exposes `add_cli(subparsers)`
which registers its sub-command(s) and sets `func` on the parser. Add new modules to `COMMANDS`,
one entry per sub-command they register (a test checks the two agree).

A known command imports only its own module: `python -m dtlib generate ...` does not pay for torch,
MuJoCo's expert study or scikit-learn. Anything else (no command, `--help`, a typo) imports every
module, so that argparse lists all commands and names the valid ones.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {  # sub-command: the module whose add_cli registers it
    "sync-notebooks": "dtlib.notebooks",
    "reproduce": "dtlib.notebooks",
    "generate": "dtlib.data.generate",
    "merge-shards": "dtlib.data.generate",
    "export-lerobot": "dtlib.data.lerobot_export",
    "view": "dtlib.viewer",
    "pretrain-world-model": "dtlib.train.world_model",
    "token-cache": "dtlib.models.token_cache",
    "hybrid": "dtlib.data.hybrid",
    "train": "dtlib.train.policy",
    "pretrain-rgb": "dtlib.train.rgb_pretrain",
    "perception-probe": "dtlib.eval.perception_probe",
    "expert-study": "dtlib.eval.expert_study",
    "evaluate": "dtlib.eval.evaluate",
    "ablations": "dtlib.eval.ablations",
    "success-vs-steps": "dtlib.eval.steps",
    "approach": "dtlib.eval.trace",
    "contact-probe": "dtlib.eval.contact_probe",
    "readme": "dtlib.eval.readme",
}
COMMAND_MODULES = list(dict.fromkeys(COMMANDS.values()))  # each module once, in the help's order


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser for `argv`: only the named command's module when `argv` starts with a known command, every
    module otherwise."""
    parser = argparse.ArgumentParser(prog="python -m dtlib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    modules = [COMMANDS[argv[0]]] if argv and argv[0] in COMMANDS else COMMAND_MODULES
    for name in modules:
        importlib.import_module(name).add_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
