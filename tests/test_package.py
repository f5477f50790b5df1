"""An installable package: a wheel built from the checkout, installed into a fresh virtual environment, trains
and evaluates outside the checkout with its console scripts and the configs it carries.

The fresh environment borrows the test environment's installed dependencies (torch, cvxpy, hydra, ...)
through a .pth file, so the test needs no index; kcbf itself comes only from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
import zipfile

import pytest
from _helpers import REPO

from kcbf.reference_data import manifest


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    root = tmp_path_factory.mktemp("package")
    wheels = root / "dist"
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheels),
            str(REPO),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("kcbf-*.whl")
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    deps = [p for p in site.getsitepackages() if "site-packages" in p]
    with open(os.path.join(purelib, "_kcbf_test_deps.pth"), "w") as fh:
        fh.write("\n".join(deps) + "\n")
    inst = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", purelib, str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert inst.returncode == 0, inst.stderr[-3000:]
    bin_dir = env_dir / "bin"
    for script in ("kcbf-train", "kcbf-eval", "kcbf-montecarlo", "kcbf-sweep"):  # --target leaves them aside
        src = os.path.join(purelib, "bin", script)
        assert os.path.exists(src), f"the wheel installs no {script} console script"
        with open(src) as fh:
            text = fh.read().splitlines()
        (bin_dir / script).write_text("\n".join([f"#!{py}", *text[1:]]) + "\n")
        os.chmod(bin_dir / script, 0o755)
    return root, wheel, env_dir


def _run(cmd: list, cwd, env_dir) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{env_dir / 'bin'}:{env['PATH']}"
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_the_wheel_carries_the_configs_and_the_console_scripts(fresh):
    _, wheel, _ = fresh
    names = zipfile.ZipFile(wheel).namelist()
    for f in (
        "kcbf/conf/config.yaml",
        "kcbf/conf/experiment/dubins_obstacle.yaml",
        "kcbf/conf/system/dubins.yaml",
        "kcbf/conf/hydra/launcher/local.yaml",
        "kcbf/cli.py",
        "kcbf/pipeline/scenarios/obstacles.py",
        "kcbf/reference_data/koopman-cbf/LICENSE",  # the authors' MIT notice travels with their data
        "kcbf/reference_data/koopman-cbf/manifest.json",
        *(f"kcbf/reference_data/koopman-cbf/{f['name']}" for f in manifest()["files"]),
    ):
        assert f in names, f
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    for script in ("kcbf-train", "kcbf-eval", "kcbf-montecarlo", "kcbf-sweep"):
        assert script in text


def test_a_wheel_install_trains_and_evaluates_outside_the_checkout(fresh):
    root, _, env_dir = fresh
    work = root / "work"
    shutil.copytree(REPO / "examples" / "point_mass", work / "point_mass")
    where = _run([str(env_dir / "bin" / "python"), "-c", "import kcbf; print(kcbf.__file__)"], work, env_dir)
    assert where.returncode == 0 and str(env_dir) in where.stdout, (where.stdout, where.stderr)
    ref = _run(
        [
            str(env_dir / "bin" / "python"),
            "-c",
            "from kcbf.config import load_config; from kcbf.reference_data import verify; "
            "print(load_config(['experiment=dubins_reference']).data.path); assert verify() == [], verify()",
        ],
        work,
        env_dir,
    )
    assert ref.returncode == 0 and ref.stdout.startswith(str(env_dir)), (ref.stdout, ref.stderr[-3000:])
    small = ["progress=false", "logger=none", "data.n_trajectories=80"]
    t = _run(["kcbf-train", "experiment=dubins_obstacle", *small, "hydra.run.dir=runs/train"], work, env_dir)
    assert t.returncode == 0, t.stderr[-3000:]
    e = _run(
        [
            "kcbf-eval",
            "experiment=dubins_obstacle",
            "checkpoint=runs/train/controller.pt",
            "scenario.duration=3",
            "progress=false",
            "logger=none",
            "hydra.run.dir=runs/eval",
        ],
        work,
        env_dir,
    )
    assert e.returncode == 0, e.stderr[-3000:]
    m = json.loads((work / "runs" / "eval" / "metrics.json").read_text())
    assert m["collisions"] == 0 and (work / "runs" / "eval" / "path.png").exists()
    # a user's robot and config folder next to the installed package
    pm = work / "point_mass"
    t = _run(
        ["kcbf-train", "--config-dir", "conf", "experiment=point_mass", *small, "hydra.run.dir=runs/train"],
        pm,
        env_dir,
    )
    assert t.returncode == 0, t.stderr[-3000:]
    e = _run(
        [
            "kcbf-eval",
            "--config-dir",
            "conf",
            "experiment=point_mass",
            "checkpoint=runs/train/controller.pt",
            "progress=false",
            "logger=none",
            "hydra.run.dir=runs/eval",
        ],
        pm,
        env_dir,
    )
    assert e.returncode == 0, e.stderr[-3000:]
    m = json.loads((pm / "runs" / "eval" / "metrics.json").read_text())
    assert m["collisions"] == 0 and m["goal_reached"]
