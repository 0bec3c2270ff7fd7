"""The command line: every registered command is reachable and documented."""

import subprocess
import sys

from unim2ae.cli import COMMANDS, build_parser, main


def test_help_lists_every_command_also_as_module():
    """``unim2ae --help`` and ``python -m unim2ae --help`` list every registered command."""
    proc = subprocess.run([sys.executable, "-m", "unim2ae", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert {"check-data", "make-demo-data"} <= set(COMMANDS)
    for text in (build_parser().format_help(), proc.stdout):
        for name in COMMANDS:
            assert f"    {name}" in text, name


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_unknown_override_is_refused_by_commands_that_take_none(capsys):
    import pytest

    with pytest.raises(SystemExit):
        main(["check-data", "/nonexistent", "--version", "v1.0-mini", "--x.y=1"])
