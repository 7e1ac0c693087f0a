from __future__ import annotations

import subprocess
import sys

from dqi.cli import main


def test_unknown_command_suggests_close_match(capsys):
    try:
        main(["lable"])
    except SystemExit as exit_:
        assert exit_.code == 2
    assert "did you mean label" in capsys.readouterr().err


def test_help_lists_every_command_without_importing_torch():
    code = "import sys; from dqi.cli import main; main(['--help']); assert 'torch' not in sys.modules"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "label" in result.stdout and "monitor" in result.stdout
