"""Checkpoint content: a payload whose checksum is valid but whose meaning is not is refused at load.

Each case reads a real (tiny Dubins) checkpoint, tampers one field, re-saves it with a valid checksum
(`save_checkpoint`) and asserts that `load_controller` raises `CheckpointError` naming the file and the field;
the tampered files loaded without complaint (or failed with an unrelated message) before `check_payload`.
Files that torch refuses to unpickle safely are reported as unsafe, and their code does not run.
"""

from __future__ import annotations

import copy
import hashlib
import io
import math
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from kcbf import CheckpointError, load_controller
from kcbf.bounds.conformal import ConformalMargin
from kcbf.export import FORMAT, FORMAT_VERSION, check_payload, read_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def ckpt(small_dubins_checkpoint) -> Path:
    return small_dubins_checkpoint


@pytest.fixture(scope="module")
def payload(ckpt) -> dict:
    return read_checkpoint(ckpt)


def _states(n: int = 16, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.5, -1.0, 0.0, 0.0], dtype=torch.float64)
    hi = torch.tensor([1.5, 1.0, 0.15, 6.28], dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(n, 4, generator=g, dtype=torch.float64)


def _with_first_order(p: dict) -> None:
    """Add valid first-order constants (the quadrotor's optional bound term) to a Dubins payload: 10 anchors,
    S (10, K+1, 2 components, 1 distance coordinate: the speed)."""
    K = p["koopman"]["K"]
    p["bound"]["first_order"] = {
        "index": torch.arange(0, 30, 3, dtype=torch.int64),
        "S": torch.zeros(10, K + 1, 2, 1, dtype=torch.float32),
        "M": torch.full((K + 1,), 0.5, dtype=torch.float64),
        "weights": torch.ones(1, dtype=torch.float64),
    }
    p["bound"]["groups"] = {"x": [0], "y": [1]}


def _margin(local: str = "ridge") -> Callable[[dict], None]:
    """An edit adding valid conformal margins to a Dubins payload, with a `local` ("ridge" or "knn")
    difficulty and a support box. The second region had too few calibration windows: its normaliser and
    quantile are +inf, as `calibrate_conformal` stores them; the first region's box and the support leave
    sides open (+-inf)."""

    def edit(p: dict) -> None:
        K = p["koopman"]["K"]
        sigma = np.full((2, 2, K + 1), 0.01)
        sigma[1] = np.inf
        if local == "ridge":
            lc = {
                "kind": "ridge",
                "mean": np.zeros(4),
                "scale": np.ones(4),
                "weights": np.zeros((2, 3)),
                "log_range": np.zeros((2, 2)),
                "coords": np.array([2]),
            }
        else:  # the second region kept no fit-half windows
            starts = np.random.default_rng(0).uniform(-1.0, 1.0, (5, 4))
            lc = {
                "kind": "knn",
                "scale": np.ones(4),
                "k": 3,
                "floor": 0.05,
                "states": [starts, np.zeros((0, 4))],
                "scores": [np.linspace(0.5, 1.5, 5), np.zeros(0)],
            }
        regions = [{"name": "slow", "box": {2: [-np.inf, 0.05]}}, {"name": "rest", "box": {}}]
        m = ConformalMargin(
            {"xy": (0, 1), "v_below": {"components": [2], "side": "below"}},
            regions,
            sigma,
            np.array([1.5, np.inf]),
            np.array([40, 2]),
            0.9,
            local=lc,
            support=np.array([[-np.inf, -2.0, 0.0, -10.0], [np.inf, 2.0, 0.2, 10.0]]),
        )
        p["margin"] = m.state()

    return edit


_with_margin = _margin("ridge")


def _save(payload: dict, tmp_path: Path, *edits: Callable[[dict], None]) -> Path:
    p = copy.deepcopy(payload)
    for edit in edits:
        edit(p)
    return save_checkpoint(p, tmp_path / "controller.pt")


def _check_refused(path: Path, field: str, detail: str = "") -> None:
    """load_controller(path) raises CheckpointError naming the file and the field (regex `field`)."""
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: {field}: {detail}"):
        load_controller(path)


def _outer(data: bytes, path: Path) -> Path:
    """A checkpoint file around raw payload bytes, with their valid checksum (`save_checkpoint`'s layout)."""
    outer = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "sha256": hashlib.sha256(data).hexdigest(),
        "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8),
    }
    torch.save(outer, path)
    return path


def _set(*keys: str, value) -> Callable[[dict], None]:
    def edit(p: dict) -> None:
        d = p
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value(d[keys[-1]]) if callable(value) else value

    return edit


def _entry(*keys: str, at: tuple, to: float) -> Callable[[dict], None]:
    """Set one element of a tensor field."""

    def put(t: torch.Tensor) -> torch.Tensor:
        t = t.clone()
        t[at] = to
        return t

    return _set(*keys, value=put)


# ---- valid files load ------------------------------------------------------------------------------------
def test_valid_checkpoint_passes_and_loads_unchanged(ckpt, payload, tmp_path):
    assert check_payload(payload, ckpt) is None
    a = load_controller(ckpt)
    b = load_controller(_save(payload, tmp_path))  # the test's own re-save changes nothing
    x = _states()
    for u, v in zip(a.predict_with_bound(x)[:3], b.predict_with_bound(x)[:3], strict=True):
        assert torch.equal(u, v)


@pytest.mark.parametrize("local", ["ridge", "knn"])
def test_optional_sections_and_legitimate_infinities_load(payload, tmp_path, local):
    """first_order, groups, margins with infinities (a region without enough calibration data, open sides
    of a region and of the support) and an unlimited ood_distance all load: the checks refuse only what is
    certainly wrong."""
    path = _save(
        payload, tmp_path, _with_first_order, _margin(local), _set("bound", "ood_distance", value=math.inf)
    )
    ctrl = load_controller(path)
    assert ctrl.bound.first_order is not None and set(ctrl.bound.groups) == {"x", "y"}
    assert ctrl.margin is not None and ctrl.bound.ood_distance == math.inf
    x = _states().numpy()
    _, _, e, info = ctrl.step_quantities(x)  # the filter's path (the torch `evaluate` cannot hold groups)
    assert e.shape == (16, ctrl.K + 1) and bool((e >= 0).all()) and set(info["parts"]) == {
        "x", "y", "x_below", "x_above", "y_below", "y_above"}
    m = ctrl.margins_np(x)
    assert m.shape == (16, ctrl.K + 1, 2) and not np.isnan(m).any()


# ---- 1. the bound's constants ----------------------------------------------------------------------------
def test_negative_gain_refused_where_it_made_a_negative_bound(payload, tmp_path):
    """Flow gains of -0.8 used to load, and gave negative (unsafe) error bounds (-1.1 mm at a state)."""
    path = _save(payload, tmp_path, _set("bound", "gains", value=lambda g: g.clone().fill_(-0.8)))
    _check_refused(path, r"bound\.gains", r"must be finite and >= 0 \(min -0\.8\)")


@pytest.mark.parametrize(
    ("keys", "at", "to", "field", "detail"),
    [
        (("bound", "gains"), (3, 0), math.nan, r"bound\.gains", r"must be finite and >= 0 \(has nan\)"),
        (("bound", "gains"), (3, 0), math.inf, r"bound\.gains", r"must be finite and >= 0 \(has inf\)"),
        (("bound", "jump"), (5,), -1e-3, r"bound\.jump", r"must be finite and >= 0 \(min -0\.001\)"),
        (("bound", "jump"), (5,), math.nan, r"bound\.jump", r"must be finite"),
        (("bound", "rel_future"), (7, 2, 1), math.nan, r"bound\.rel_future", r"must be finite"),
        (("bound", "anchors"), (7, 2), -math.inf, r"bound\.anchors", r"must be finite"),
    ],
    ids=["gains-nan", "gains-inf", "jump-negative", "jump-nan", "rel_future-nan", "anchors-inf"],
)
def test_bound_constants_finite_and_nonnegative(payload, tmp_path, keys, at, to, field, detail):
    _check_refused(_save(payload, tmp_path, _entry(*keys, at=at, to=to)), field, detail)


@pytest.mark.parametrize(
    ("key", "at", "to", "field", "detail"),
    [
        ("M", (4,), -0.5, r"bound\.first_order\.M", r"must be finite and >= 0"),
        ("M", (4,), math.inf, r"bound\.first_order\.M", r"must be finite"),
        ("weights", (0,), 0.0, r"bound\.first_order\.weights", r"must be finite and > 0 \(min 0\)"),
        ("S", (2, 3, 0, 0), math.nan, r"bound\.first_order\.S", r"must be finite"),
        ("index", (9,), 10**6, r"bound\.first_order\.index", r"must lie in \[0, \d+\) \(the anchors\)"),
        ("index", (0,), -1, r"bound\.first_order\.index", r"must lie in"),
    ],
    ids=["M-negative", "M-inf", "weights-zero", "S-nan", "index-past-anchors", "index-negative"],
)
def test_first_order_constants(payload, tmp_path, key, at, to, field, detail):
    path = _save(payload, tmp_path, _with_first_order, _entry("bound", "first_order", key, at=at, to=to))
    _check_refused(path, field, detail)


def test_first_order_sensitivity_shape(payload, tmp_path):
    path = _save(
        payload,
        tmp_path,
        _with_first_order,
        _set("bound", "first_order", "S", value=lambda S: S[:, :, :1].clone()),
    )
    _check_refused(path, r"bound\.first_order\.S", r"expected shape \(10, 17, 2, 1\)")


# ---- 2. times --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("Ts", "ts", "field", "detail"),
    [
        (-0.1, 0.02, "Ts", r"must be a finite time > 0"),
        (math.nan, 0.02, "Ts", r"must be a finite time > 0"),
        (math.inf, 0.02, "Ts", r"must be a finite time > 0"),
        (0.1, 0.0, "ts", r"must be a finite time > 0"),
        (0.1, -0.02, "ts", r"must be a finite time > 0"),
        (0.1, 0.03, "Ts", r"must be an integer multiple of ts = 0\.03 s"),
        (0.01, 0.02, "Ts", r"must be an integer multiple"),
        (0.1 * (1 + 1e-6), 0.02, "Ts", r"must be an integer multiple"),
    ],
    ids=[
        "Ts-negative",
        "Ts-nan",
        "Ts-inf",
        "ts-zero",
        "ts-negative",
        "not-a-multiple",
        "Ts-below-ts",
        "multiple-off-by-1e-6",
    ],
)
def test_times_positive_and_commensurate(payload, tmp_path, Ts, ts, field, detail):
    _check_refused(_save(payload, tmp_path, _set("Ts", value=Ts), _set("ts", value=ts)), field, detail)


def test_rounded_multiple_accepted(payload, tmp_path):
    """0.3 / 0.1 is 2.9999999999999996 in floating point: a multiple within the relative tolerance 1e-9."""
    assert 0.3 / 0.1 != 3.0
    ctrl = load_controller(_save(payload, tmp_path, _set("Ts", value=0.3), _set("ts", value=0.1)))
    assert (ctrl.Ts, ctrl.ts) == (0.3, 0.1)


# ---- 3. sizes --------------------------------------------------------------------------------------------
def test_horizon_disagreeing_with_the_arrays(payload, tmp_path):
    """K = 1000 loaded (the model recomputed C A^k up to 1000) and crashed later in numpy broadcasting."""
    path = _save(payload, tmp_path, _set("koopman", "K", value=1000))
    _check_refused(
        path,
        r"koopman\.K",
        r"K = 1000, but koopman\.CA, bound\.rel_future, bound\.gains, bound\.jump "
        r"have K = 16",
    )


@pytest.mark.parametrize(
    ("keys", "cut", "field", "detail"),
    [
        (("koopman", "CA"), (slice(None), slice(0, 3)), r"koopman\.CA", r"n = 3 \(shape \(17, 3, 21\)\)"),
        (("koopman", "CA"), (slice(0, 10),), r"koopman\.CA", r"K = 9"),
        (("koopman", "C"), (slice(None), slice(0, 20)), r"koopman\.C", r"D = 20"),
        (("koopman", "A"), (slice(None), slice(0, 20)), r"koopman\.A", r"must be square \(D, D\)"),
        (
            ("koopman", "A"),
            (slice(0, 20), slice(0, 20)),
            r"koopman\.A",
            r"D = 20 \(shape \(20, 20\)\), but koopman\.C, koopman\.CA have D = 21",
        ),
        (("bound", "anchors"), (slice(None), slice(0, 3)), r"bound\.anchors", r"n = 3"),
        (("bound", "rel_future"), (slice(0, 100),), r"bound\.rel_future", r"expected shape \(5280, 17, 2\)"),
        (("bound", "rel_future"), (Ellipsis, slice(0, 1)), r"bound\.rel_future", r"expected shape"),
        (("bound", "gains"), (slice(0, 9),), r"bound\.gains", r"K = 8"),
        (("bound", "jump"), (slice(0, 9),), r"bound\.jump", r"K = 8"),
    ],
    ids=[
        "CA-n",
        "CA-K",
        "C-D",
        "A-not-square",
        "A-D",
        "anchors-n",
        "rel_future-N",
        "rel_future-p",
        "gains-K",
        "jump-K",
    ],
)
def test_array_shapes_agree(payload, tmp_path, keys, cut, field, detail):
    if keys == ("bound", "rel_future") and cut == (slice(0, 100),):
        assert payload["bound"]["anchors"].shape[0] == 5280  # the size the expected message names
    path = _save(payload, tmp_path, _set(*keys, value=lambda a: a[cut].clone()))
    _check_refused(path, field, detail)


def test_gains_for_the_distance_coordinates(payload, tmp_path):
    """SE(2) leaves one distance coordinate (the speed): gains (K+1, 1), not one column per state."""
    path = _save(payload, tmp_path, _set("bound", "gains", value=lambda g: g.repeat(1, 4)))
    _check_refused(path, r"bound\.gains", r"expected shape \(17, 1\)")


def test_dictionary_size_disagreeing_with_A(payload, tmp_path):
    """A consistent (D = 22) A, C, CA but a 21-feature dictionary: refused once the dictionary is rebuilt."""

    def grow(p: dict) -> None:
        kp = p["koopman"]
        kp["A"] = torch.nn.functional.pad(kp["A"], (0, 1, 0, 1))
        kp["C"] = torch.nn.functional.pad(kp["C"], (0, 1))
        kp["CA"] = torch.nn.functional.pad(kp["CA"], (0, 1))

    _check_refused(
        _save(payload, tmp_path, grow), r"dictionary\.spec", r"lifts n = 4 states to D = 21 features"
    )


# ---- 4. indices ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edit", "field", "detail"),
    [
        (
            _set("bound", "components", value=[0, 4]),
            r"bound\.components",
            r"indices \[0, 4\] must lie in \[0, 4\)",
        ),
        (_set("bound", "components", value=[-1, 1]), r"bound\.components", r"indices \[-1, 1\] must lie in"),
        (_set("bound", "components", value=[0, 0]), r"bound\.components", r"indices \[0, 0\] repeat"),
        (
            _set("bound", "symmetry", "components", value=[0, 2]),
            r"bound\.symmetry\.components",
            r"\[0, 2\] differ from bound\.components \[0, 1\]",
        ),
        (
            _set("bound", "symmetry", "components", value=[0, 9]),
            r"bound\.symmetry\.components",
            r"indices \[0, 9\] must lie in \[0, 4\) \(the 4 states\)",
        ),
        (
            _set("bound", "symmetry", "heading", value=7),
            r"bound\.symmetry\.heading",
            r"7 must be a state index",
        ),
        (
            _set("bound", "symmetry", "heading", value=1),
            r"bound\.symmetry\.heading",
            r"1 must be a state index in \[0, 4\) outside \[0, 1\]",
        ),
        (
            _set("bound", "symmetry", "periods", value={"9": 6.28}),
            r"bound\.symmetry\.periods\.9",
            r"'9' is not a state index",
        ),
        (
            _set("bound", "symmetry", "periods", value={"2": math.nan}),
            r"bound\.symmetry\.periods\.2",
            r"must be finite and >= 0",
        ),
        (
            _set("bound", "groups", value={"z": [2]}),
            r"bound\.groups\.z",
            r"indices \[2\] must lie in \[0, 2\) \(indices into the 2 bound components\)",
        ),
        (_set("bound", "groups", value={"xy": [1, 1]}), r"bound\.groups\.xy", r"indices \[1, 1\] repeat"),
    ],
    ids=[
        "component-past-n",
        "component-negative",
        "component-twice",
        "symmetry-components-differ",
        "symmetry-component-past-n",
        "heading-past-n",
        "heading-a-component",
        "period-past-n",
        "period-nan",
        "group-past-components",
        "group-twice",
    ],
)
def test_indices_within_the_state(payload, tmp_path, edit, field, detail):
    _check_refused(_save(payload, tmp_path, edit), field, detail)


# ---- 5. the model ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "at", "to"),
    [
        ("A", (3, 4), math.nan),
        ("A", (0, 0), math.inf),
        ("C", (1, 2), math.nan),
        ("CA", (16, 0, 5), -math.inf),
    ],
    ids=["A-nan", "A-inf", "C-nan", "CA-inf"],
)
def test_model_finite(payload, tmp_path, key, at, to):
    _check_refused(
        _save(payload, tmp_path, _entry("koopman", key, at=at, to=to)), rf"koopman\.{key}", r"must be finite"
    )


def test_dictionary_buffers_finite(payload, tmp_path):
    path = _save(payload, tmp_path, _entry("dictionary", "state_dict", "E", at=(3, 0), to=math.nan))
    _check_refused(path, r"dictionary\.state_dict\.E", r"must be finite")


def test_unknown_frame(payload, tmp_path):
    _check_refused(
        _save(payload, tmp_path, _set("koopman", "frame", value="body")),
        r"koopman\.frame",
        r"unknown prediction frame 'body'",
    )


# ---- the system ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edit", "field", "detail"),
    [
        (
            _set("system", "config", "v_max", value=-1.0),
            r"system\.config",
            r"cannot rebuild kcbf\.systems\.dubins\.DubinsCar \(ValueError: system\.v_max",
        ),
        (
            _set("system", "config", "wheels", value=3),
            r"system\.config",
            r"cannot rebuild kcbf\.systems\.dubins\.DubinsCar \(TypeError: .*wheels",
        ),
        (
            _set("system", "class", value="kcbf.systems.hovercraft.Hovercraft"),
            r"system\.class",
            r"cannot import kcbf\.systems\.hovercraft\.Hovercraft: "
            r"no module named 'kcbf\.systems\.hovercraft'",
        ),
        (
            _set("system", "class", value="kcbf.backup.dubins.BrakeAndTurn"),
            r"system\.class",
            r"kcbf\.backup\.dubins\.BrakeAndTurn is not a ControlAffineSystem class",
        ),
        (
            _set("system", "name", value="hovercraft"),
            r"system\.name",
            r"made for a system named 'hovercraft', "
            r"kcbf\.systems\.dubins\.DubinsCar names itself 'dubins' now",
        ),
        (
            _set("backup", "config", "s0_speed", value="fast"),
            r"backup\.config",
            r"cannot rebuild kcbf\.backup\.dubins\.BrakeAndTurn",
        ),
        (
            _set("backup", "version", value="7"),
            r"backup\.version",
            r"made for kcbf\.backup\.dubins\.BrakeAndTurn policy version '7', "
            r"the class is at version '0' now",
        ),
    ],
    ids=[
        "constructor-ValueError",
        "constructor-TypeError",
        "unknown-class",
        "not-a-system",
        "other-name",
        "backup-config",
        "backup-version",
    ],
)
def test_system_config_rebuilds(payload, tmp_path, edit, field, detail):
    _check_refused(_save(payload, tmp_path, edit), field, detail)


@pytest.mark.parametrize(
    ("edit", "field", "detail"),
    [
        (
            _set("system", "class", value="DubinsCar"),
            r"system\.class",
            r"must be a class path 'package\.module\.Class', got 'DubinsCar'",
        ),
        (_set("backup", "class", value=None), r"backup\.class", r"must be a class path"),
        (
            _set("dictionary", "class", value="kcbf.dictionaries.polytrig.Poly Trig"),
            r"dictionary\.class",
            r"must be a class path",
        ),
        (_set("system", "version", value=1), r"system\.version", r"must be a string, got 1"),
        (_set("backup", "config", value=[0.01]), r"backup\.config", r"must be a dict, got list"),
        (lambda p: p.pop("components"), "components", r"missing \(incomplete checkpoint\)"),
        (
            _set("components", "system", value=lambda s: {**s, "version": "2"}),
            r"components\.system",
            r"disagrees with system: system\['version'\] is '2' there, '1' in system",
        ),
        (
            _set("components", "dictionary", "class", value="kcbf.dictionaries.neural.NeuralDictionary"),
            r"components\.dictionary",
            r"disagrees with dictionary: dictionary\['class'\]",
        ),
    ],
    ids=[
        "system-class-bare",
        "backup-class-none",
        "dictionary-class-space",
        "version-int",
        "config-list",
        "no-components",
        "components-version",
        "components-dictionary",
    ],
)
def test_component_records(payload, tmp_path, edit, field, detail):
    """Each component is recorded as a class path, name, version (strings) and config (a dict), once: the
    components table holds the same records as the system, backup and dictionary entries."""
    _check_refused(_save(payload, tmp_path, edit), field, detail)


def test_missing_section_names_it(payload, tmp_path):
    path = _save(payload, tmp_path, lambda p: p["bound"].pop("jump"))
    _check_refused(path, r"bound\.jump", r"missing \(incomplete checkpoint\)")


# ---- conformal margins -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edit", "field", "detail"),
    [
        (_entry("margin", "q", at=(0,), to=math.nan), r"margin\.q", r"must be not NaN and >= 0 \(has nan\)"),
        (_entry("margin", "q", at=(0,), to=-1.5), r"margin\.q", r"must be not NaN and >= 0 \(min -1\.5\)"),
        (_entry("margin", "sigma", at=(0, 1, 3), to=math.nan), r"margin\.sigma", r"must be not NaN"),
        (
            _entry("margin", "sigma", at=(0, 1, 3), to=-0.01),
            r"margin\.sigma",
            r"must be not NaN and >= 0 \(min -0\.01\)",
        ),
        (_entry("margin", "support", at=(0, 1), to=math.nan), r"margin\.support", r"must be not NaN"),
        (_set("margin", "level", value=1.0), r"margin\.level", r"must lie in \(0, 1\), got 1\.0"),
        (_set("margin", "level", value=0.0), r"margin\.level", r"must lie in \(0, 1\)"),
        (_set("margin", "level", value=math.nan), r"margin\.level", r"must lie in \(0, 1\)"),
        (
            _set("margin", "groups", "xy", "components", value=[0, 4]),
            r"margin\.groups\.xy\.components",
            r"indices \[0, 4\] must lie in \[0, 4\)",
        ),
        (
            _set("margin", "regions", value=lambda r: [{"name": "slow", "box": {"7": [0.0, 0.05]}}, r[1]]),
            r"margin\.regions\[0\]\.box\.7",
            r"'7' is not a state index",
        ),
        (
            _set(
                "margin", "regions", value=lambda r: [{"name": "slow", "box": {"2": [math.nan, 0.05]}}, r[1]]
            ),
            r"margin\.regions\[0\]\.box\.2",
            r"must be not NaN",
        ),
        (_set("margin", "sigma", value=lambda s: s[:, :, :5].clone()), r"margin\.sigma", r"K = 4"),
        (
            _entry("margin", "local", "scale", at=(2,), to=0.0),
            r"margin\.local\.scale",
            r"must be finite and > 0",
        ),
        (
            _set("margin", "local", "coords", value=torch.tensor([5])),
            r"margin\.local\.coords",
            r"indices \[5\] must lie in \[0, 4\)",
        ),
        (_set("margin", "kind", value="bootstrap"), r"margin\.kind", r"must be 'split-conformal'"),
    ],
    ids=[
        "q-nan",
        "q-negative",
        "sigma-nan",
        "sigma-negative",
        "support-nan",
        "level-one",
        "level-zero",
        "level-nan",
        "group-past-n",
        "box-past-n",
        "box-nan",
        "sigma-K",
        "ridge-scale-zero",
        "ridge-coords",
        "kind",
    ],
)
def test_margin_content(payload, tmp_path, edit, field, detail):
    _check_refused(_save(payload, tmp_path, _with_margin, edit), field, detail)


@pytest.mark.parametrize(
    ("edit", "field", "detail"),
    [
        (_set("margin", "local", "k", value=0), r"margin\.local\.k", r"must be >= 1, got 0"),
        (
            _set("margin", "local", "scores", value=lambda v: [-v[0], v[1]]),
            r"margin\.local\.scores\[0\]",
            r"must be not NaN and >= 0 \(min -1\.5\)",
        ),
        (
            _set("margin", "local", "states", value=lambda v: [v[0].clone().fill_(math.nan), v[1]]),
            r"margin\.local\.states\[0\]",
            r"must be finite",
        ),
        (
            _set("margin", "local", "states", value=lambda v: v[:1]),
            r"margin\.local\.states",
            r"must be a list of 2 arrays",
        ),
        (
            _set("margin", "local", "scores", value=lambda v: [v[0][:4], v[1]]),
            r"margin\.local\.scores\[0\]",
            r"expected shape \(5,\)",
        ),
    ],
    ids=["k-zero", "scores-negative", "states-nan", "states-per-region", "scores-per-window"],
)
def test_knn_margin_content(payload, tmp_path, edit, field, detail):
    _check_refused(_save(payload, tmp_path, _margin("knn"), edit), field, detail)


# ---- 6. the outer layer ----------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["payload", "sha256", "format", "format_version"])
def test_outer_dict_missing_key(ckpt, tmp_path, key):
    outer = torch.load(ckpt, map_location="cpu", weights_only=True)
    del outer[key]
    path = tmp_path / "controller.pt"
    torch.save(outer, path)
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: .*'{key}'"):
        load_controller(path)


def test_payload_not_a_dict(tmp_path):
    raw = io.BytesIO()
    torch.save([1, 2, 3], raw)
    data = raw.getvalue()
    path = _outer(data, tmp_path / "controller.pt")
    _check_refused(path, "payload", "must be a dict, got list")


# ---- 7. pickled code -------------------------------------------------------------------------------------
class SomeClass:
    """Any class: torch's weights-only unpickler does not allowlist it."""


class _OpensMarker:
    """Unpickled without weights_only, this creates the marker file (``open(marker, "w")``)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


class _CallsSystem:
    """The classic payload: unpickled without weights_only, this runs a shell command."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda marker: SomeClass(), r"\S*SomeClass"),
        (_OpensMarker, r"\S*open"),
        (_CallsSystem, r"\S*system"),
    ],
    ids=["class", "reduce-open", "reduce-os-system"],
)
def test_malicious_file_refused_as_unsafe(tmp_path, make, name):
    marker = tmp_path / "marker"
    path = tmp_path / "controller.pt"
    torch.save({"format": FORMAT, "x": make(marker)}, path)
    with pytest.raises(
        CheckpointError,
        match=rf"^checkpoint {re.escape(str(path))}: refused as unsafe "
        rf"\(it contains pickled code/objects: {name}\), not loaded$",
    ):
        load_controller(path)
    assert not marker.exists()


def test_malicious_payload_with_valid_checksum_refused_and_not_run(tmp_path):
    marker = tmp_path / "marker"
    raw = io.BytesIO()
    torch.save({"x": _OpensMarker(marker)}, raw)
    data = raw.getvalue()
    # the control: unpickled without weights_only, this payload does run (and creates the marker)
    torch.load(io.BytesIO(data), weights_only=False)["x"].close()
    assert marker.exists()
    marker.unlink()
    path = _outer(data, tmp_path / "controller.pt")
    unsafe = r"payload refused as unsafe \(it contains pickled code/objects: \S*open\), not loaded$"
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: {unsafe}"):
        load_controller(path)
    assert not marker.exists()


def test_truncated_file_still_reported_as_damaged(ckpt, tmp_path):
    path = tmp_path / "controller.pt"
    path.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated or corrupted file") as info:
        load_controller(path)
    assert "unsafe" not in str(info.value)
