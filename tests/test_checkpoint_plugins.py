"""Checkpoints of components from outside kcbf: what they record and the rules by which they load.

A user's point-mass robot and braking backup live in a module written into a temporary folder at test time
(as a researcher's own package would, outside kcbf). Its controller is trained through the Python API and
loaded in fresh interpreters: refused without ``allow_imports``, imported with it, or rebuilt around the
objects passed (checked against the record). Shipped checkpoints, version-1 files and the gated dictionary's
nested base are covered too.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from _helpers import REPO

from kcbf import CheckpointError, load_controller
from kcbf._imports import class_path, import_class
from kcbf.dictionaries.gated import GatedDictionary
from kcbf.export import _V1_CLASSES, FORMAT, Controller, read_checkpoint, save_checkpoint
from kcbf.koopman.model import KoopmanModel

MODULE = "pointmass_robot"  # not "kcbf.": a name that merely starts with kcbf is still outside it
ROBOT_SOURCE = '''
"""A point mass in the plane: x = [px, py, vx, vy], u = [ax, ay] in [-a_max, a_max]^2."""

import torch

from kcbf.backup.base import BackupPolicy
from kcbf.dictionaries.polytrig import PolyTrigDictionary
from kcbf.systems.base import ControlAffineSystem


class PointMass(ControlAffineSystem):
    version = "1"
    n, m = 4, 2
    position_coords = (0, 1)
    translation_coords = (0, 1)

    def __init__(self, a_max=1.0, v_max=1.5):
        self.a_max, self.v_max = float(a_max), float(v_max)

    @property
    def max_speed(self):
        return self.v_max

    @property
    def u_max(self):
        return torch.full((2,), self.a_max, dtype=torch.float64)

    def f(self, x):
        return torch.cat((x[:, 2:], torch.zeros_like(x[:, 2:])), dim=1)

    def g(self, x):
        g = torch.zeros(x.shape[0], 4, 2, dtype=x.dtype)
        g[:, 2, 0] = g[:, 3, 1] = 1.0
        return g

    def config(self):
        return {"a_max": self.a_max, "v_max": self.v_max}


class OtherMass(PointMass):
    """The same dynamics under another class: not the checkpoint's."""


class Brake(BackupPolicy):
    """a = -a_max clip(v / v_scale, -1, 1)."""

    def __init__(self, system, v_scale=0.5):
        super().__init__(system)
        self.v_scale = float(v_scale)

    def __call__(self, x):
        return -self.system.a_max * torch.clamp(x[:, 2:] / self.v_scale, -1.0, 1.0)

    def config(self):
        return {"v_scale": self.v_scale}


class MyPoly(PolyTrigDictionary):
    """A user's dictionary class (the shipped lift under another name)."""
'''
LO, HI = [-1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, 1.0]


def _env() -> dict:
    """The fresh interpreters import this worktree's kcbf; the robot module only from their cwd."""
    return {**os.environ, "PYTHONPATH": str(REPO)}


def _run(code: str, cwd: Path) -> dict:
    """Run `code` in a fresh interpreter in `cwd`; it prints one JSON line, returned parsed."""
    head = ("import json, sys, numpy as np, torch, kcbf\n"
            f"assert kcbf.__file__.startswith({str(REPO)!r}), kcbf.__file__\n")
    out = subprocess.run([sys.executable, "-c", head + textwrap.dedent(code)], cwd=cwd, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _states(lo, hi, n: int = 32, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, (n, len(lo)))


def _outputs(ctrl: Controller, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, Q = ctrl.predict(x)
    return xs.numpy(), Q.numpy(), ctrl.error_bound(x).numpy()


def _assert_same(a: Controller, b: Controller, x: np.ndarray) -> None:
    for u, v in zip(_outputs(a, x), _outputs(b, x), strict=True):
        np.testing.assert_array_equal(u, v)


@pytest.fixture(scope="module")
def dubins_ckpt(small_dubins_checkpoint) -> Path:
    return small_dubins_checkpoint


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    """The user's module, importable from its folder (and, in this process, on sys.path)."""
    folder = tmp_path_factory.mktemp("user")
    (folder / f"{MODULE}.py").write_text(ROBOT_SOURCE)
    sys.path.insert(0, str(folder))
    try:
        yield import_class(MODULE), folder
    finally:
        sys.path.remove(str(folder))
        sys.modules.pop(MODULE, None)


@pytest.fixture(scope="module")
def robot_ckpt(robot):
    """A controller for the point mass, trained with the Python API, saved next to the module."""
    from kcbf import pipeline
    from kcbf.config import load_config
    from kcbf.data import collect_backup_data

    mod, folder = robot
    cfg = load_config(["progress=false", "logger=none", "dictionary=monomial", "dictionary.angle_coords=[]",
                       "dictionary.poly_coords=[2,3]", "bound.symmetry=auto", "data.n_samples=33"])
    system = mod.PointMass()
    backup = mod.Brake(system)
    data = collect_backup_data(system, backup, LO, HI, 120, 33, 0.1, 0.02, seed=0, progress=False)
    ctrl = pipeline.fit_controller(cfg, system, backup, data)
    path = ctrl.save(folder / "controller.pt")
    x = _states(LO, HI)
    np.save(folder / "x.npy", x)
    return ctrl, path, x


def _v1_file(payload: dict, path: Path) -> Path:
    """A format-1 checkpoint of a format-2 payload: registry names only, no classes, no backup version, no
    components table, a gated dictionary's base a bare spec (the layout kcbf wrote before)."""
    p = copy.deepcopy(payload)
    del p["components"]
    p["system"] = {k: v for k, v in p["system"].items() if k != "class"}
    p["backup"] = {k: v for k, v in p["backup"].items() if k not in ("class", "version")}

    def bare(spec: dict) -> dict:
        return {**spec, "base": bare(spec["base"]["spec"])} if spec["type"] == "gated" else spec

    p["dictionary"] = {"spec": bare(p["dictionary"]["spec"]), "state_dict": p["dictionary"]["state_dict"]}
    buf = io.BytesIO()
    torch.save(p, buf)
    raw = buf.getvalue()
    torch.save({"format": FORMAT, "format_version": 1, "sha256": hashlib.sha256(raw).hexdigest(),
                "payload": torch.frombuffer(bytearray(raw), dtype=torch.uint8)}, path)
    return path


# ---- shipped components ----------------------------------------------------------------------------------
def test_shipped_round_trip_bit_identical_and_recorded(dubins_ckpt, tmp_path):
    a = load_controller(dubins_ckpt)
    b = load_controller(a.save(tmp_path / "copy.pt"))
    _assert_same(a, b, _states([-1.5, -1.0, 0.0, 0.0], [1.5, 1.0, 0.15, 6.28]))
    p = read_checkpoint(dubins_ckpt)
    assert p["components"]["system"] == {"class": "kcbf.systems.dubins.DubinsCar", "name": "dubins",
                                         "version": "1", "config": {"v_max": 0.15, "a_max": 0.1,
                                                                    "r_max": pytest.approx(np.pi)}}
    assert p["components"]["backup"] == {"class": "kcbf.backup.dubins.BrakeAndTurn", "name": "brake_and_turn",
                                         "version": "0", "config": {"stop_tolerance": None, "s0_speed": 0.01}}
    assert p["components"]["dictionary"]["class"] == "kcbf.dictionaries.polytrig.PolyTrigDictionary"
    assert p["dictionary"]["class"] == p["components"]["dictionary"]["class"]
    assert p["system"] == p["components"]["system"] and p["backup"] == p["components"]["backup"]
    assert b.components == a.components == p["components"]
    assert b.cfg == a.cfg and b.cfg["system"]["_target_"] == "kcbf.systems.dubins.DubinsCar"  # as trained


def test_shipped_system_name_and_object_forms(dubins_ckpt):
    """The older form (a system name to check) still works; the object form checks the config."""
    from kcbf.systems.dubins import DubinsCar

    assert load_controller(dubins_ckpt, system="dubins").system.name == "dubins"
    with pytest.raises(CheckpointError, match="trained for system 'dubins', not 'quadrotor'"):
        load_controller(dubins_ckpt, system="quadrotor")
    car = DubinsCar()
    assert load_controller(dubins_ckpt, system=car).system is car
    with pytest.raises(CheckpointError, match=r"system: the system passed has a different config: "
                                              r"config\['v_max'\] is 0\.2, the checkpoint's 0\.15"):
        load_controller(dubins_ckpt, system=DubinsCar(v_max=0.2))


def test_version_1_tables_name_the_shipped_classes():
    for table in _V1_CLASSES.values():
        for path in table.values():
            assert class_path(import_class(path)) == path


def test_version_1_checkpoint_loads(dubins_ckpt, tmp_path):
    v1 = _v1_file(read_checkpoint(dubins_ckpt), tmp_path / "v1.pt")
    assert torch.load(v1, weights_only=True)["format_version"] == 1
    p = read_checkpoint(v1)  # upgraded on read
    assert p["system"]["class"] == "kcbf.systems.dubins.DubinsCar" and p["backup"]["version"] == "0"
    a, b = load_controller(dubins_ckpt), load_controller(v1)
    _assert_same(a, b, _states([-1.5, -1.0, 0.0, 0.0], [1.5, 1.0, 0.15, 6.28]))
    assert b.components == a.components
    bad = read_checkpoint(dubins_ckpt)
    bad["system"] = {**bad["system"], "name": "hovercraft"}
    with pytest.raises(CheckpointError, match=r"system\.name: unknown system 'hovercraft' in a version-1 "
                                              r"checkpoint; known: \['dubins'"):
        load_controller(_v1_file(bad, tmp_path / "bad.pt"))


def test_gated_dictionary_records_its_base_class_and_loads_from_both_versions(dubins_ckpt, tmp_path):
    ctrl = load_controller(dubins_ckpt)
    gated = GatedDictionary(ctrl.model.dictionary, 2, [0.05], 0.02)  # two speed bands
    model = KoopmanModel(gated, torch.block_diag(ctrl.model.A, ctrl.model.A), ctrl.K)
    saved = Controller(ctrl.system, ctrl.backup, model, ctrl.bound, ctrl.Ts, ctrl.ts)
    path = saved.save(tmp_path / "g.pt")
    spec = read_checkpoint(path)["dictionary"]["spec"]
    assert spec["base"]["class"] == "kcbf.dictionaries.polytrig.PolyTrigDictionary"
    x = _states([-1.5, -1.0, 0.0, 0.0], [1.5, 1.0, 0.15, 6.28])
    g2, g1 = load_controller(path), load_controller(_v1_file(read_checkpoint(path), tmp_path / "g1.pt"))
    assert isinstance(g2.model.dictionary, GatedDictionary) and g2.model.dictionary.spec() == gated.spec()
    _assert_same(g2, g1, x)
    np.testing.assert_array_equal(g2.predict(x)[0].numpy(), saved.predict(x)[0].numpy())
    np.testing.assert_array_equal(g2.model.predict(torch.from_numpy(x))[0].numpy(),
                                  model.predict(torch.from_numpy(x))[0].numpy())


# ---- a user's robot --------------------------------------------------------------------------------------
def test_user_components_recorded(robot_ckpt):
    ctrl, path, _ = robot_ckpt
    c = read_checkpoint(path)["components"]
    assert c["system"] == {"class": f"{MODULE}.PointMass", "name": "PointMass", "version": "1",
                           "config": {"a_max": 1.0, "v_max": 1.5}}
    assert c["backup"] == {"class": f"{MODULE}.Brake", "name": "Brake", "version": "0",
                           "config": {"v_scale": 0.5}}
    assert c["dictionary"]["class"] == "kcbf.dictionaries.polytrig.PolyTrigDictionary"
    assert ctrl.components == c


def test_user_checkpoint_in_a_fresh_process_imports_only_when_allowed(robot_ckpt):
    ctrl, path, x = robot_ckpt
    out = _run(f'''
        from kcbf import CheckpointError, load_controller
        try:
            load_controller("controller.pt")
            refused = None
        except CheckpointError as exc:
            refused = str(exc)
        imported_then = {MODULE!r} in sys.modules
        c = load_controller("controller.pt", allow_imports=True)
        x = np.load("x.npy")
        xs, Q = c.predict(x)
        np.savez("out.npz", xs=xs.numpy(), Q=Q.numpy(), e=c.error_bound(x).numpy())
        print(json.dumps({{"refused": refused, "imported_then": imported_then,
                          "system": type(c.system).__module__, "components": c.components}}))
    ''', path.parent)
    assert out["refused"] == (f"checkpoint controller.pt: system class {MODULE}.PointMass is not part of "
                              f"kcbf; pass allow_imports=True to import it, or system=PointMass(...) (the "
                              f"same class, version and config)")
    assert not out["imported_then"]  # refused before any import
    assert out["system"] == MODULE and out["components"] == json.loads(json.dumps(ctrl.components))
    got = np.load(path.parent / "out.npz")
    for key, want in zip(("xs", "Q", "e"), _outputs(ctrl, x), strict=True):
        np.testing.assert_array_equal(got[key], want)


def test_user_checkpoint_in_a_fresh_process_from_the_objects(robot_ckpt):
    ctrl, path, x = robot_ckpt
    out = _run(f'''
        from kcbf import CheckpointError, load_controller
        from {MODULE} import Brake, OtherMass, PointMass

        def message(**objects):
            try:
                load_controller("controller.pt", **objects)
            except CheckpointError as exc:
                return str(exc)
            return None

        robot = PointMass()
        c = load_controller("controller.pt", system=robot, backup=Brake(robot))
        assert c.system is robot and c.backup.system is robot
        only_backup = load_controller("controller.pt", backup=Brake(PointMass()))  # its system is the one
        x = np.load("x.npy")
        same = all(np.array_equal(a.numpy(), b.numpy())
                   for a, b in zip(c.predict(x), only_backup.predict(x)))
        np.savez("objects.npz", xs=c.predict(x)[0].numpy(), e=c.error_bound(x).numpy())
        newer = PointMass()
        newer.version = "2"
        print(json.dumps({{
            "same": same,
            "no_backup": message(system=robot),
            "other_class": message(system=OtherMass(), backup=Brake(robot)),
            "other_version": message(system=newer, backup=Brake(newer)),
            "other_config": message(system=PointMass(a_max=1.5), backup=Brake(robot)),
            "other_backup_config": message(system=robot, backup=Brake(robot, v_scale=0.7)),
            "other_system_object": message(system=robot, backup=Brake(PointMass())),
        }}))
    ''', path.parent)
    got = np.load(path.parent / "objects.npz")
    xs, _, e = _outputs(ctrl, x)
    np.testing.assert_array_equal(got["xs"], xs)
    np.testing.assert_array_equal(got["e"], e)
    assert out["same"]
    start = "checkpoint controller.pt: "
    assert out["no_backup"] == (f"{start}backup class {MODULE}.Brake is not part of kcbf; pass "
                                f"allow_imports=True to import it, or backup=Brake(system, ...) (the same "
                                f"class, version and config)")
    assert out["other_class"] == (f"{start}system: the system passed is a {MODULE}.OtherMass, the "
                                  f"checkpoint's is a {MODULE}.PointMass")
    assert out["other_version"] == (f"{start}system: the system passed has version '2', the checkpoint's "
                                    f"has version '1'")
    assert out["other_config"] == (f"{start}system: the system passed has a different config: "
                                   f"config['a_max'] is 1.5, the checkpoint's 1.0")
    assert out["other_backup_config"] == (f"{start}backup: the backup passed has a different config: "
                                          f"config['v_scale'] is 0.7, the checkpoint's 0.5")
    assert re.match(rf"{start}backup: the backup passed does not drive the system passed",
                    out["other_system_object"])


def test_failed_import_names_the_module(robot_ckpt, tmp_path, monkeypatch):
    """With allow_imports, a module that cannot be found is named, with how to make it importable; one that
    fails to import is named with its own error."""
    _, path, _ = robot_ckpt
    p = read_checkpoint(path)
    p["system"]["class"] = "no_such_robot_pkg.PointMass"  # the components' record is the same object
    bad = save_checkpoint(p, tmp_path / "c.pt")
    with pytest.raises(CheckpointError) as info:
        load_controller(bad, allow_imports=True)
    assert str(info.value) == (f"checkpoint {bad}: system.class: cannot import no_such_robot_pkg.PointMass: "
                               f"no module named 'no_such_robot_pkg': make it importable (run from the "
                               f"folder that holds it, or add that folder to PYTHONPATH)")
    (tmp_path / "broken_robot.py").write_text("import no_such_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p["system"]["class"] = "broken_robot.PointMass"
    with pytest.raises(CheckpointError, match=r"system\.class: cannot import broken_robot\.PointMass: "
                                              r"importing module 'broken_robot' failed \(No module named "
                                              r"'no_such_dependency'\)$"):
        load_controller(save_checkpoint(p, tmp_path / "c.pt"), allow_imports=True)


def test_user_dictionary_needs_allow_imports(robot, robot_ckpt, tmp_path):
    """A dictionary class outside kcbf (also as a gated dictionary's base) is imported only when allowed;
    it cannot be passed, since the checkpoint holds its trained tensors."""
    mod, _ = robot
    ctrl, _, x = robot_ckpt
    d = ctrl.model.dictionary
    mine = mod.MyPoly.from_spec(d.spec())
    mine.load_state_dict(d.state_dict())
    robot_objects = {"system": ctrl.system, "backup": ctrl.backup}
    path = Controller(ctrl.system, ctrl.backup, KoopmanModel(mine, ctrl.model.A, ctrl.K), ctrl.bound, ctrl.Ts,
                      ctrl.ts).save(tmp_path / "mine.pt")
    with pytest.raises(CheckpointError, match=rf"dictionary class {MODULE}\.MyPoly is not part of kcbf; "
                                              r"pass allow_imports=True to import it \(a dictionary cannot "
                                              r"be passed"):
        load_controller(path, **robot_objects)
    loaded = load_controller(path, allow_imports=True)
    assert type(loaded.model.dictionary) is mod.MyPoly
    _assert_same(loaded, ctrl, x)

    gated = GatedDictionary(mine, 2, [0.0], 0.1)
    model = KoopmanModel(gated, torch.block_diag(ctrl.model.A, ctrl.model.A), ctrl.K)
    saved = Controller(ctrl.system, ctrl.backup, model, ctrl.bound, ctrl.Ts, ctrl.ts)
    path = saved.save(tmp_path / "g.pt")
    with pytest.raises(CheckpointError, match=rf"dictionary\.spec\.base class {MODULE}\.MyPoly is not "
                                              r"part of kcbf"):
        load_controller(path, **robot_objects)
    assert type(load_controller(path, allow_imports=True).model.dictionary.base) is mod.MyPoly


# ---- what a Controller records ---------------------------------------------------------------------------
def test_components_given_by_the_pipeline(robot_ckpt):
    """The pipeline may pass the class (any import path of it) and the kwargs it built the parts with."""
    ctrl, _, _ = robot_ckpt
    parts = (ctrl.system, ctrl.backup, ctrl.model, ctrl.bound, ctrl.Ts, ctrl.ts)
    given = {"system": {"class": f"{MODULE}.PointMass", "config": {"a_max": 1, "v_max": 1.5}},
             "backup": {"config": {"v_scale": 0.5}}}
    c = Controller(*parts, components=given).components
    assert c["system"]["config"] == {"a_max": 1, "v_max": 1.5} and c["system"]["version"] == "1"
    with pytest.raises(ValueError, match=rf"components\.system\.class: {MODULE}\.OtherMass is not the "
                                         rf"system's class {MODULE}\.PointMass"):
        Controller(*parts, components={"system": {"class": f"{MODULE}.OtherMass"}})
    with pytest.raises(ValueError, match=r"components\.backup: unknown field\(s\) \['_target_'\]"):
        Controller(*parts, components={"backup": {"_target_": f"{MODULE}.Brake"}})
    with pytest.raises(ValueError, match=r"components: unknown key\(s\) \['dictionary'\]"):
        Controller(*parts, components={"dictionary": {}})
    # its repr: np.float64(1.0) with numpy 2, 1.0 with numpy 1.26 (the floor); the type is named in both
    with pytest.raises(ValueError, match=r"system\.config\['a_max'\]: (np\.float64\(1\.0\)|1\.0) "
                                         r"\(numpy\.float64\) is not a plain value"):
        Controller(*parts, components={"system": {"config": {"a_max": np.float64(1.0)}}})


def test_config_comparison_is_exact():
    """Passed configs are compared value by value: numbers without tolerance (1 == 1.0), lists equal to
    tuples, bools only to bools."""
    from kcbf.export import _difference

    assert _difference({"a": [1, 2.0], "b": None}, {"a": (1.0, 2), "b": None}, "config") is None
    assert _difference({"a": 0.1 + 0.2}, {"a": 0.3}, "config") == ("config['a']", 0.1 + 0.2, 0.3)
    assert _difference({"a": True}, {"a": 1}, "config") == ("config['a']", True, 1)
    assert _difference({"a": [1, 2]}, {"a": [1]}, "config") == ("len(config['a'])", 2, 1)
    assert _difference({"a": 1}, {}, "config")[0] == "config['a']"
    assert _difference({}, {"z": 1}, "config")[2] == 1
