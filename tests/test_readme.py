"""The README's Python snippets run, and every train.py / eval.py / montecarlo.py command in it composes."""

from __future__ import annotations

import re
import shlex

import pytest
from _helpers import REPO, train_small

from kcbf.config import load_config
from kcbf.pipeline.plugins import target_of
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


def test_cli_commands_compose():
    cmds = []
    for block in _blocks("bash"):
        text = block.replace("\\\n", " ")
        cmds += [ln.split("#")[0].strip() for ln in text.splitlines() if re.match(r"\s*python (train|eval|montecarlo)\.py", ln)]
    assert len(cmds) >= 4
    for cmd in cmds:
        args = [a for a in shlex.split(cmd)[2:] if a not in ("-m", "--multirun")]
        overrides = [a for a in args if not a.startswith("hydra.")]
        # a sweep (-m key=a,b,c) composes once per value of each swept key
        def swept(a: str) -> bool:
            return "=" in a and "," in a and "[" not in a

        base = [a.split(",")[0] if swept(a) else a for a in overrides]
        variants = [base] + [base[:i] + [f"{a.split('=', 1)[0]}={v}"] + base[i + 1:]
                             for i, a in enumerate(overrides) if swept(a)
                             for v in a.split("=", 1)[1].split(",")]
        for ov in variants:
            cfg = load_config(ov)
            assert isinstance(target_of(cfg.system, "system"), type)
            assert issubclass(target_of(cfg.system, "system"), ControlAffineSystem)


def test_make_targets_named_in_readme_exist():
    makefile = (REPO / "Makefile").read_text()
    for target in re.findall(r"`make ([a-z-]+)", README):
        assert re.search(rf"^{target}:", makefile, flags=re.M), target
    ci = (REPO / ".ci" / "run").read_text().strip().splitlines()[-1].strip()
    assert ci in README
