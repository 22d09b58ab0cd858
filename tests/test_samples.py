"""The bundled samples run as the README says."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO


def test_contact_demo_runs_and_checks_itself():
    r = subprocess.run([sys.executable, str(REPO / "samples" / "contact_demo.py")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "contacts" in r.stdout and "normal [0. 0. 1.]" in r.stdout
