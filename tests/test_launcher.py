"""hydra/launcher=slurm needs the optional kcbf[slurm] extra: without its Hydra plugin the entry points stop
before Hydra runs, saying what to install (Hydra alone only reports a missing config group option)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest
from _helpers import REPO

from kcbf.cli import check_launcher

PLUGIN = "hydra_plugins.hydra_submitit_launcher"


def _plugin(monkeypatch, present: bool):
    real = importlib.util.find_spec

    def find_spec(name, *args, **kwargs):
        if name == PLUGIN:
            return object() if present else None
        return real(name, *args, **kwargs)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)


@pytest.mark.parametrize("arg", ["hydra/launcher=slurm", "+hydra/launcher=slurm"])
def test_slurm_without_the_plugin_names_the_extra(monkeypatch, arg):
    _plugin(monkeypatch, present=False)
    message = r"hydra/launcher=slurm: .*not installed.*pip install 'kcbf\[slurm\]'"
    with pytest.raises(SystemExit, match=message):
        check_launcher(["-m", arg, "seed=0,1"])


def test_other_launchers_and_an_installed_plugin_pass(monkeypatch):
    _plugin(monkeypatch, present=False)
    check_launcher(["-m", "hydra/launcher=local", "hydra.launcher.partition=cpu", "seed=0,1"])
    check_launcher([])
    _plugin(monkeypatch, present=True)
    check_launcher(["-m", "hydra/launcher=slurm"])


def test_train_py_stops_before_hydra_when_the_plugin_is_missing(tmp_path):
    hide = (
        "import runpy, sys; "
        f"sys.path.insert(0, {str(REPO)!r}); "  # as `python train.py` does: the checkout's kcbf
        f"sys.modules[{PLUGIN!r}] = None; "  # find_spec answers None, as without hydra-submitit-launcher
        f"sys.argv = [{str(REPO / 'train.py')!r}, '-m', 'hydra/launcher=slurm', 'seed=0,1']; "
        f"runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    p = subprocess.run([sys.executable, "-c", hide], cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert p.returncode == 1 and "pip install 'kcbf[slurm]'" in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "multirun").exists()
