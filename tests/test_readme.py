"""The README's Python snippets run, and every train.py / eval.py / montecarlo.py command in it composes."""

from __future__ import annotations

import re
import shlex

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


def test_cli_commands_compose(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "examples" / "point_mass"))
    cmds = []
    for block in _blocks("bash"):
        text = block.replace("\\\n", " ")
        for a, b in PLACEHOLDERS.items():
            text = text.replace(a, b)
        cmds += [
            ln.split("#")[0].strip()
            for ln in text.splitlines()
            if re.match(r"\s*python (train|eval|montecarlo)\.py", ln)
        ]
    assert len(cmds) >= 6 and not [c for c in cmds if "mymod" in c or "..." in c]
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
