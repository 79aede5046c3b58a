"""`python -m dtlib`: the command table names what each module registers, and a known command imports only its
own module."""

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from dtlib.cli import COMMAND_MODULES, COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("module", COMMAND_MODULES)
def test_the_table_names_every_command_a_module_registers(module):
    sub = argparse.ArgumentParser().add_subparsers()
    importlib.import_module(module).add_cli(sub)
    assert sorted(sub.choices) == sorted(c for c, m in COMMANDS.items() if m == module)


def test_a_known_command_imports_only_its_module():
    code = ("import sys; from dtlib.cli import build_parser; p = build_parser(['generate', '--help']); "
            "print(sorted(p._subparsers._group_actions[0].choices), 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["['generate',", "'merge-shards']", "False"]


def test_help_and_a_typo_list_every_command(capsys):
    parser = build_parser(["genrate"])
    assert sorted(parser._subparsers._group_actions[0].choices) == sorted(COMMANDS)
    with pytest.raises(SystemExit):
        parser.parse_args(["genrate"])
    err = capsys.readouterr().err
    assert "invalid choice: 'genrate'" in err and "generate" in err and "pretrain-world-model" in err
