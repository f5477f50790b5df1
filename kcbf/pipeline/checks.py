"""Config checks at start: impossible values fail before any work, naming the key."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from kcbf.config_checks import flag, number, require
from kcbf.data import TrajectoryDataset
from kcbf.koopman.trainer import resolve_device


def check_config(cfg: DictConfig) -> None:
    """The training keys (numbers that are not numbers included). Options of the plug-ins (system, backup,
    dictionary, scenario, filter) are checked by what they build, naming their keys too."""
    horizon = number(cfg, "horizon", integer=True)
    require(horizon >= 1, "horizon", f"must be >= 1, got {horizon}")
    number(cfg, "seed", integer=True)
    flag(cfg, "overwrite")
    require(number(cfg, "edmd.ridge") >= 0, "edmd.ridge", f"must be >= 0, got {cfg.edmd.ridge}")
    require(0 <= number(cfg, "data.val_fraction") < 1, "data.val_fraction", "must be in [0, 1)")
    require(number(cfg, "bound.n_candidates", integer=True) >= 1, "bound.n_candidates", "must be >= 1")
    number(cfg, "bound.ood_margin", finite=False)
    anchors = number(cfg, "bound.max_anchors", integer=True, allow_none=True)
    require(anchors is None or anchors >= 1, "bound.max_anchors", f"must be >= 1 or null, got {anchors}")
    flag(cfg, "bound.prop2", default=True)
    _check_gains(cfg)
    require(number(cfg, "data.ts") > 0, "data.ts", f"must be > 0, got {cfg.data.ts}")
    Ts = number(cfg, "data.Ts", allow_none=cfg.data.path is not None)  # null: the recorded file's
    require(Ts is None or Ts > 0, "data.Ts", f"must be > 0, got {Ts}")
    if cfg.data.path is None:
        require(number(cfg, "data.n_trajectories", integer=True) >= 2, "data.n_trajectories", "must be >= 2")
        require(
            number(cfg, "data.n_samples", integer=True) >= horizon + 1,
            "data.n_samples",
            f"must be >= horizon + 1 = {horizon + 1} so every anchor has a recorded K-step future",
        )
    mr = number(cfg, "edmd.max_spectral_radius", allow_none=True)
    require(mr is None or mr > 0, "edmd.max_spectral_radius", f"must be > 0 or null, got {mr}")
    sc = cfg.edmd.get("spectral_cap")
    require(
        sc is None or (isinstance(sc, (int, float)) and not isinstance(sc, bool) and 0 < float(sc) <= 1.5),
        "edmd.spectral_cap",
        f"must be a number in (0, 1.5] or null, got {sc!r}",
    )
    th = cfg.get("threads")
    require(
        th is None or (isinstance(th, int) and th >= 1),
        "threads",
        f"must be an integer >= 1 or null, got {th!r}",
    )
    frame = cfg.get("predict_frame", "world")
    require(isinstance(frame, str), "predict_frame", f"must be a frame name, got {frame!r}")
    resolve_device(str(cfg.get("device", "cpu")))


def _check_gains(cfg: DictConfig) -> None:
    """bound.gains, bound.pac, bound.pac_check, bound.region (kcbf/bounds/build.py, pac_check.py)."""
    from kcbf.bounds.build import CERTIFIERS, GAINS, _interval_options
    from kcbf.bounds.pac import scenario_sample_size

    gains = cfg.bound.get("gains", "auto")
    require(gains in GAINS, "bound.gains", f"must be one of {', '.join(GAINS)}; got {gains!r}")
    certifier = cfg.bound.get("certifier", "auto")
    require(certifier in CERTIFIERS, "bound.certifier",
            f"must be one of {', '.join(CERTIFIERS)}; got {certifier!r}")
    interval = cfg.bound.get("interval")
    if interval is not None:
        require(hasattr(interval, "items"), "bound.interval", f"must be null or a mapping, got {interval!r}")
        _interval_options(dict(interval))  # ValueError naming bound.interval.<key>
    if gains in ("auto", "pac") and cfg.bound.get("pac") is not None:
        eps = number(cfg, "bound.pac.eps")
        beta = number(cfg, "bound.pac.beta")
        require(0 < eps < 1, "bound.pac.eps", f"must lie in (0, 1), got {eps}")
        require(0 < beta < 1, "bound.pac.beta", f"must lie in (0, 1), got {beta}")
        n = number(cfg, "bound.pac.samples", integer=True, allow_none=True)
        least = scenario_sample_size(eps, beta)
        require(n is None or n >= least, "bound.pac.samples",
                f"must be null or >= {least} (ceil(ln beta / ln(1 - eps))), got {n}")
        require(number(cfg, "bound.pac.pilot", integer=True) >= 1, "bound.pac.pilot", "must be >= 1")
        require(number(cfg, "bound.pac.chunk", integer=True) >= 1, "bound.pac.chunk", "must be >= 1")
    pac_check = cfg.bound.get("pac_check")
    if pac_check is not None:
        from kcbf.bounds.pac_check import check_options

        check_options(OmegaConf.to_container(pac_check) if hasattr(pac_check, "items") else pac_check)
    region = cfg.bound.get("region")
    if region is not None:
        require(hasattr(region, "items"), "bound.region", f"must be null or {{coordinate: [lo, hi]}}, got "
                f"{region!r}")
        for j, box in region.items():
            key = f"bound.region.{j}"
            ok = hasattr(box, "__len__") and len(box) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in box)
            require(ok and float(box[0]) <= float(box[1]), key,
                    f"must be [lo, hi] with lo <= hi, got {box!r}")


def check_trainer_config(cfg: DictConfig) -> None:
    """The trainer's keys (learned dictionaries only)."""
    t = cfg.trainer

    def integer(key: str, least: int) -> None:
        val = number(cfg, f"trainer.{key}", integer=True)
        require(val >= least, f"trainer.{key}", f"must be an integer >= {least}, got {val!r}")

    integer("epochs", 1)
    integer("patience", 1)
    integer("batch_size", 0)
    if t.get("window_starts") is not None:
        integer("window_starts", 1)
    integer("stability.log2_power", 0)
    for key, least in (
        ("lr", None),
        ("weight_decay", 0),
        ("ridge", 0),
        ("min_delta", 0),
        ("eigen_weight", 0),
        ("stability.weight", 0),
        ("stability.target", None),
        ("lipschitz.weight", 0),
        ("lipschitz.target", 0),
    ):
        val = number(cfg, f"trainer.{key}")
        if least is None:
            require(val > 0, f"trainer.{key}", f"must be > 0, got {val}")
        else:
            require(val >= least, f"trainer.{key}", f"must be >= {least}, got {val}")
    require(
        0 < number(cfg, "trainer.val_fraction") < 1,
        "trainer.val_fraction",
        f"must be in (0, 1), got {t.val_fraction}",
    )
    require(
        str(t.stability.kind) in ("radius", "norm"),
        "trainer.stability.kind",
        f"unknown {t.stability.kind!r}; known: radius, norm",
    )


def check_split(
    cfg: DictConfig, n_trajectories: int, learned: bool, source: str = "data.n_trajectories"
) -> None:
    """The training / validation split of `data.val_fraction` (and, for a learned dictionary, the trainer's
    own early-stopping split of the training part) must leave trajectories on each side.

    Args:
        cfg: the config.
        n_trajectories: trajectories to split.
        learned: the dictionary is trained (it splits its part again).
        source: where they come from, for the message (data.n_trajectories, or data.path's file).
    """
    vf, key = float(cfg.data.val_fraction), "data.n_trajectories / data.val_fraction"
    n_train = TrajectoryDataset.split_size(n_trajectories, 1 - vf) if vf > 0 else n_trajectories
    n_val = n_trajectories - n_train
    require(
        n_train >= 1 and (n_val >= 1 or vf == 0),
        key,
        f"{n_trajectories} trajectories ({source}) split with data.val_fraction={vf:g} leave {n_train} "
        f"for training and {n_val} for validation; need >= 1 on each side (record more trajectories or "
        f"change data.val_fraction)",
    )
    if learned:
        require(
            n_train >= 2,
            key,
            f"{n_trajectories} trajectories ({source}) leave {n_train} for training; a learned "
            f"dictionary needs >= 2 to hold some out for early stopping (trainer.val_fraction)",
        )
