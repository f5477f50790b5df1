"""The README's Python snippets run, and every train.py / eval.py / montecarlo.py command in it composes."""

from __future__ import annotations

import math
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers import REPO, train_small

from kcbf import pipeline
from kcbf.config import load_config
from kcbf.systems.base import ControlAffineSystem

README = (REPO / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path, _ = train_small(tmp_path_factory.mktemp("readme"))
    return path


def test_python_snippets_run(ckpt):
    blocks = _blocks("python")
    assert len(blocks) >= 2
    env: dict = {}
    for code in blocks:
        exec(compile(code.replace("runs/demo/train/controller.pt", str(ckpt)), "README.md", "exec"), env)
    assert env["e"].shape == (1, env["ctrl"].K + 1)
    assert env["u"].shape == (2,)


# the README's "Bring your own robot" placeholders, filled with the worked example (examples/point_mass)
PLACEHOLDERS = {
    "mymod.MyRobot": "point_mass.PointMass",
    "mymod.MyBackup": "point_mass.Brake",
    "mymod.MyLegacy": "point_mass.GoToGoal",
    "data.omega_lo=[...]": "data.omega_lo=[-1.5,-1,-0.5,-0.5]",
    "data.omega_hi=[...]": "data.omega_hi=[1.5,1,0.5,0.5]",
    "[[x,y,r],...]": "[[0.0,0.03,0.15]]",
    "scenario.start=[...]": "scenario.start=[-1,0,0,0]",
    "[gx,gy]": "[1.0,0.0]",
    "scenario.duration=T": "scenario.duration=12",
    "checkpoint=D/controller.pt": "checkpoint=c.pt",
}


def cli_commands(placeholders: dict[str, str]) -> list[str]:
    """Every train.py / eval.py / montecarlo.py command of the README's bash blocks, in order, one line each
    (continuations joined, comments dropped), the placeholders filled."""
    cmds = []
    for block in _blocks("bash"):
        text = block.replace("\\\n", " ")
        for a, b in placeholders.items():
            text = text.replace(a, b)
        cmds += [
            ln.split("#")[0].strip()
            for ln in text.splitlines()
            if re.match(r"\s*python (train|eval|montecarlo)\.py", ln)
        ]
    assert len(cmds) >= 6 and not [c for c in cmds if "mymod" in c or "..." in c]
    return cmds


def test_cli_commands_compose(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "examples" / "point_mass"))
    cmds = cli_commands(PLACEHOLDERS)
    for cmd in cmds:
        args = [a for a in shlex.split(cmd)[2:] if a not in ("-m", "--multirun")]
        overrides = [a for a in args if not a.startswith("hydra.")]

        def swept(a: str) -> bool:  # a sweep (-m key=a,b,c) composes once per value of each swept key
            return "=" in a and "," in a and "[" not in a

        base = [a.split(",")[0] if swept(a) else a for a in overrides]
        variants = [base] + [
            base[:i] + [f"{a.split('=', 1)[0]}={v}"] + base[i + 1 :]
            for i, a in enumerate(overrides)
            if swept(a)
            for v in a.split("=", 1)[1].split(",")
        ]
        for ov in variants:
            cfg = load_config(ov)
            system, _ = pipeline.make_world(cfg)
            assert isinstance(system, ControlAffineSystem)
            if "eval.py" in cmd:
                pipeline.make_scenario(cfg).check(system)


def test_make_targets_named_in_readme_exist():
    makefile = (REPO / "Makefile").read_text()
    for target in re.findall(r"`make ([a-z-]+)", README):
        assert re.search(rf"^{target}:", makefile, flags=re.M), target
    ci = (REPO / ".ci" / "run").read_text().strip().splitlines()[-1].strip()
    assert ci in README


# ---- the commands run --------------------------------------------------------------------------------------
def _run_cli(cmd: str, cwd: Path, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """A README / Makefile command line `python <script>.py ...` run with this interpreter and the repo's
    script, in `cwd` (so its relative paths, runs/demo/..., land there), with `extra` arguments appended; the
    worked example's module is importable (PYTHONPATH, as the README says)."""
    prog, script, *args = shlex.split(cmd)
    assert prog == "python", cmd
    env = {**os.environ, "PYTHONPATH": str(REPO / "examples" / "point_mass")}
    argv = [sys.executable, str(REPO / script), *args, *extra]
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=1800)


def _outputs_of(script: str) -> str:
    return {"train.py": "controller.pt", "eval.py": "metrics.json", "montecarlo.py": "summary.json"}[script]


@pytest.mark.slow
def test_readme_cli_commands_run(tmp_path):
    """Every train.py / eval.py / montecarlo.py command of the README, verbatim and in order (placeholders
    filled with the worked example; `D/controller.pt` is the one its train command wrote), run in tmp_path
    with progress=false and, where the README gives none, a run folder there; each exits 0 and leaves its
    outputs. The sweep's folder is then aggregated as the README's comment says (python -m kcbf.sweep)."""
    placeholders = {k: v for k, v in PLACEHOLDERS.items() if not k.startswith("checkpoint=")}
    cmds = cli_commands(placeholders)
    assert any("checkpoint=runs/demo/train/controller.pt" in c for c in cmds)
    for i, cmd in enumerate(cmds):
        args = shlex.split(cmd)
        sweep = "-m" in args or "--multirun" in args
        given = next((a.split("=", 1)[1] for a in args if a.startswith("hydra.run.dir=")), None)
        run_dir = tmp_path / (given or f"run{i}")
        extra = ["progress=false"]
        if sweep:
            run_dir = tmp_path / f"sweep{i}"
            extra.append(f"hydra.sweep.dir={run_dir}")
        elif given is None:
            extra.append(f"hydra.run.dir={run_dir}")
        out = _run_cli(cmd, tmp_path, tuple(extra))
        assert out.returncode == 0, f"{cmd}\n{out.stderr[-3000:]}"
        if sweep:
            jobs = sorted(p for p in run_dir.iterdir() if (p / "train_metrics.json").is_file())
            n_jobs = math.prod(len(a.split("=", 1)[1].split(",")) for a in args if "=" in a and "," in a)
            assert len(jobs) == n_jobs, (cmd, jobs)
            table = subprocess.run([sys.executable, "-m", "kcbf.sweep", str(run_dir)], cwd=REPO,
                                   capture_output=True, text=True, timeout=300)
            assert table.returncode == 0 and (run_dir / "sweep_table.md").is_file(), table.stderr[-2000:]
        else:
            assert (run_dir / _outputs_of(args[1])).is_file(), cmd


@pytest.mark.slow
def test_make_demo_commands_run(tmp_path):
    """The `make demo` recipe's commands ($(BIN)/python -> python, $(RUN) -> its default runs/demo), in order,
    in tmp_path; each exits 0 and the plots the recipe announces exist."""
    makefile = (REPO / "Makefile").read_text().replace("\\\n", " ")
    recipe = re.search(r"^demo:.*\n((?:\t.*\n)+)", makefile, flags=re.M).group(1)
    run = re.search(r"^RUN \?= (\S+)", makefile, flags=re.M).group(1)
    lines = [ln.strip() for ln in recipe.splitlines()]
    cmds = [
        ln.replace("$(BIN)/python", "python").replace("$(RUN)", run) for ln in lines if "$(BIN)/python" in ln
    ]
    assert len(cmds) >= 2 and all(re.match(r"python (train|eval)\.py ", c) for c in cmds), cmds
    for cmd in cmds:
        out = _run_cli(cmd, tmp_path, ("progress=false",))
        assert out.returncode == 0, f"{cmd}\n{out.stderr[-3000:]}"
    announced = re.search(r'@echo "plots: (.*?);', recipe).group(1).replace("$(RUN)", run).split()
    assert announced and all((tmp_path / p).is_file() for p in announced), announced
