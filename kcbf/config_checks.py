"""Reading config values with errors that name the key: ``horizon: must be an integer, got 'abc'`` instead of
a bare ``int()`` error."""

from __future__ import annotations

import math

from omegaconf import DictConfig, OmegaConf


def require(cond: bool, key: str, msg: str) -> None:
    """Raise ``ValueError("<key>: <msg>")`` unless `cond`."""
    if not cond:
        raise ValueError(f"{key}: {msg}")


def value(cfg: DictConfig, key: str):
    """The value at dotted `key` (None when absent or null)."""
    return OmegaConf.select(cfg, key, default=None)


def number(cfg: DictConfig, key: str, *, integer: bool = False, allow_none: bool = False,
           finite: bool = True) -> float | int | None:
    """The number at dotted `key` of `cfg`.

    Args:
        cfg: the config.
        key: dotted key, e.g. ``"data.n_trajectories"``; it names the value in errors.
        integer: the value must be a whole number (returned as int).
        allow_none: null (or an absent key) is allowed and returned as None.
        finite: NaN and +-inf are refused.

    Returns:
        The value as a float (int with `integer`), or None.

    Raises:
        ValueError: naming `key`, when the value is not such a number.
    """
    return as_number(value(cfg, key), key, integer=integer, allow_none=allow_none, finite=finite)


def as_number(val, key: str, *, integer: bool = False, allow_none: bool = False,
              finite: bool = True) -> float | int | None:
    """`number` for a value at hand (e.g. an element of a list), named `key` in errors."""
    if val is None:
        require(allow_none, key, "must be set, got null")
        return None
    kind = "an integer" if integer else "a number"
    try:
        require(not isinstance(val, bool), key, f"must be {kind}, got {val!r}")
        out = float(val)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{key}: must be {kind}, got {val!r}") from None
    require(math.isfinite(out) or not finite, key, f"must be finite, got {val!r}")
    if not integer:
        return out
    require(math.isfinite(out) and out.is_integer(), key, f"must be {kind}, got {val!r}")
    return int(val) if isinstance(val, int) else int(out)


def vector(cfg: DictConfig, key: str, length: int | None = None) -> list[float]:
    """The list of finite numbers at dotted `key` (of `length` entries when given)."""
    val = value(cfg, key)
    is_list = OmegaConf.is_list(val) or isinstance(val, (list, tuple))
    require(is_list, key, f"must be a list of numbers, got {val!r}")
    out = [as_number(v, f"{key}[{i}]") for i, v in enumerate(val)]
    if length is not None:
        require(len(out) == length, key, f"must have {length} entries, got {len(out)}: {out}")
    return out


def flag(cfg: DictConfig, key: str, default: bool = False) -> bool:
    """The boolean at dotted `key` (`default` when absent); a string such as 'yes' is refused."""
    val = value(cfg, key)
    if val is None:
        return default
    require(isinstance(val, bool), key, f"must be true or false, got {val!r}")
    return val


def positive(cfg: DictConfig, key: str, *, allow_none: bool = False,
             integer: bool = False) -> float | int | None:
    """The finite number > 0 at dotted `key` (None when null and `allow_none`)."""
    val = number(cfg, key, integer=integer, allow_none=allow_none)
    require(val is None or val > 0, key, f"must be > 0, got {val}")
    return val


def points(cfg: DictConfig, key: str, dim: int) -> list[list[float]]:
    """The non-empty list of `dim`-vectors of finite numbers at dotted `key`."""
    return as_points(value(cfg, key), key, dim)


def as_points(val, key: str, dim: int) -> list[list[float]]:
    """`points` for a value at hand (a list of `dim`-lists), named `key` in errors."""
    is_list = OmegaConf.is_list(val) or isinstance(val, (list, tuple))
    require(is_list and len(val) > 0, key, f"must be a non-empty list of {dim}-vectors, got {val!r}")
    out = []
    for i, p in enumerate(val):
        require(OmegaConf.is_list(p) or isinstance(p, (list, tuple)), f"{key}[{i}]",
                f"must be a list of {dim} numbers, got {p!r}")
        require(len(p) == dim, f"{key}[{i}]", f"must have {dim} entries, got {len(p)}")
        out.append([as_number(v, f"{key}[{i}][{j}]") for j, v in enumerate(p)])
    return out
