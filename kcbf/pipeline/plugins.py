"""Plug-in points: the task side (systems, backups, legacy controllers, scenarios, data collectors) and the
lift are built from config nodes that name a class or function with ``_target_`` (Hydra's instantiate).
The shipped configs carry ``_target_`` too, so a class outside kcbf is one override away:

    python train.py system._target_=mymod.MyRobot backup._target_=mymod.MyBackup ...

**Replacing a target on the command line replaces the node.** An override ``<node>._target_=X`` (command line,
or the override list of `kcbf.config.load_config`) keeps, of the node the defaults composed, only the keys
that are themselves overridden (``<node>.<key>=v``): the keyword arguments of the shipped class it replaces
(the Dubins car's ``v_max``, say) are not passed to X, and the log says which were left out. A user's own
config file for the node (``system=my_robot`` with ``--config-dir``) is taken as written.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Sequence

from omegaconf import DictConfig, OmegaConf, open_dict

log = logging.getLogger(__name__)

TARGET = "_target_"


def override_keys(overrides: Sequence[str]) -> list[str]:
    """The dotted keys that command-line style `overrides` set ("+a.b=1" -> "a.b"; group choices such as
    "system=dubins" give "system"; deletions "~a" are left out)."""
    keys = []
    for item in overrides:
        item = str(item).strip()
        if not item or item.startswith("~") or "=" not in item:
            continue
        keys.append(item.split("=", 1)[0].lstrip("+"))
    return keys


# keys that, set on the command line, make a system-specific node the user's (its `for_system` is cleared)
OWNING_KEYS = {"data": ({"omega_lo", "omega_hi"},), "scenario": ({"start", "legacy"},)}


def apply_overrides(cfg: DictConfig, overrides: Sequence[str]) -> DictConfig:
    """What command-line `overrides` mean beyond their values, applied to `cfg` in place (and returned):
    the replace-the-node rule of ``_target_`` (module docstring), and ownership: a data box given as
    ``data.omega_lo`` and ``data.omega_hi``, or a scenario given its ``start`` and ``legacy``, is the user's,
    whatever system its file was written for (``for_system`` is cleared)."""
    keys = override_keys(overrides)
    _replace_targets(cfg, keys)
    for node, groups in OWNING_KEYS.items():
        set_here = {k.split(".")[1] for k in keys if k.startswith(node + ".") and k.count(".") >= 1}
        sub = OmegaConf.select(cfg, node, default=None)
        owned = any(g <= set_here for g in groups)
        if isinstance(sub, DictConfig) and sub.get("for_system") is not None and owned:
            log.info(
                "%s: given on the command line (%s), so not the %s one its config was written for",
                node,
                ", ".join(sorted(set_here)),
                sub.for_system,
            )
            with open_dict(sub):
                sub.for_system = None
    return cfg


def _replace_targets(cfg: DictConfig, keys: list[str]) -> None:
    for key in keys:
        if not key.endswith("." + TARGET):
            continue
        path = key[: -len(TARGET) - 1]
        node = OmegaConf.select(cfg, path, default=None)
        if not isinstance(node, DictConfig):
            continue
        explicit = {k[len(path) + 1 :].split(".", 1)[0] for k in keys if k.startswith(path + ".")}
        dropped = sorted(k for k in node.keys() if k not in explicit and k != TARGET)
        if dropped:
            log.info(
                "%s._target_=%s replaces the configured %s: not passing its keys %s (set %s.<key>=... "
                "to pass one)",
                path,
                node[TARGET],
                path,
                ", ".join(dropped),
                path,
            )
        with open_dict(node):
            for k in dropped:
                del node[k]


def target_of(node, key: str):
    """The class or function that `node` names with ``_target_`` (ValueError naming `key` when it has
    none or it cannot be imported)."""
    from hydra.utils import get_object

    if isinstance(node, DictConfig) and OmegaConf.is_missing(node, TARGET):
        raise ValueError(f"{key}._target_: must be set: the class or function to build (<module>.<Name>)")
    path = node.get(TARGET) if isinstance(node, (DictConfig, dict)) else None
    if not isinstance(path, str) or not path:
        raise ValueError(
            f"{key}: needs {TARGET}: <module>.<Class> (the class or function to build), got "
            f"{OmegaConf.to_container(node) if isinstance(node, DictConfig) else node!r}"
        )
    try:
        return get_object(path)
    except Exception as exc:  # ImportError, AttributeError, ... : say where it was looked for
        raise ValueError(
            f"{key}._target_: cannot import {path!r} ({type(exc).__name__}: {exc}); the module "
            f"must be importable (run from its folder, or put it on PYTHONPATH)"
        ) from None


def kwargs_of(node) -> dict:
    """The keyword arguments a config node gives its target (plain containers, ``_target_`` left out)."""
    if node is None:
        return {}
    out = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
    out.pop(TARGET, None)
    return out


def accepts(fn, name: str) -> bool:
    """Whether callable `fn` names a keyword parameter `name` (a **kwargs catch-all does not count: context
    is offered only to a target that asks for it by name)."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == name and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) for p in params)


def check_kwargs(fn, kwargs: dict, key: str, provided: Sequence[str] = ()) -> None:
    """Refuse, naming `key`, keyword arguments `fn` does not take (a typo, or the option of another kind).
    `provided` are the arguments the caller passes itself (not options)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    options = [
        n for n, p in params.items() if n not in provided and n != "self" and p.kind is not p.VAR_POSITIONAL
    ]
    for k in kwargs:
        if k not in params or k in provided:
            raise ValueError(
                f"{key}.{k}: not an option of {_name(fn)}; its options: {', '.join(options) or 'none'}"
            )


def build(node, key: str, *args, context: dict | None = None, **kwargs):
    """Call the target of `node` with `*args`, its keyword arguments and `kwargs`; the entries of `context`
    are passed only to a target that takes them (e.g. `system` for a legacy controller). Unknown options and
    a failing constructor raise ValueError naming `key`."""
    from omegaconf.errors import MissingMandatoryValue

    fn = target_of(node, key)
    try:
        options = kwargs_of(node)
    except MissingMandatoryValue as exc:
        missing = getattr(exc, "full_key", None) or key
        raise ValueError(f"{missing}: must be set (the config leaves it ???)") from None
    extra = {k: v for k, v in (context or {}).items() if accepts(fn, k)}
    check_kwargs(fn, options, key, provided=[*kwargs, *extra, *_positional_names(fn, len(args))])
    try:
        return fn(*args, **kwargs, **extra, **options)
    except TypeError as exc:
        raise ValueError(f"{key}: {_name(fn)}: {exc}") from exc


def spec(obj, node=None) -> dict:
    """What a checkpoint records of a built component: its class path and constructor keyword arguments:
    those of its config `node` (when it was built from one), completed by ``obj.config()`` (which names the
    defaults the node left out)."""
    cls = type(obj)
    config = kwargs_of(node) if node is not None else {}
    if hasattr(obj, "config"):
        config.update(obj.config())
    return {"class": f"{cls.__module__}.{cls.__qualname__}", "config": config}


def _positional_names(fn, n: int) -> list[str]:
    try:
        params = [p for p in inspect.signature(fn).parameters.values() if p.name != "self"]
    except (TypeError, ValueError):
        return []
    return [p.name for p in params[:n]]


def _name(fn) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"
