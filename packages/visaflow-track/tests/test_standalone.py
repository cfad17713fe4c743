"""The standalone check (run by CI in a fresh venv with only core + track wheels) passes here too."""

import subprocess
import sys
from pathlib import Path


def test_standalone_check_passes():
    script = Path(__file__).with_name("standalone_check.py")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "delta_avg" in out.stdout and out.stdout.strip().endswith("OK")
