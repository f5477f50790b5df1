"""Certificate kinds: what a bound or a margin promises, named in the checkpoint, the metrics and every
`FilterInfo`, and what a user may require of a filter (``filter.require``).

    certified    holds by proof, under the stated model (the system's `step` with the policy held every
                 inner step ts) and region (the states where the bound is finite);
    pac          holds with probability >= 1 - eps, at confidence 1 - beta over the samples it was computed
                 from, for a state drawn from the stated distribution (`kcbf.bounds.pac`: the flow gains;
                 `kcbf.bounds.pac_check`: a whole bound, pac inside its box, `ErrorBound.kinds_np`);
    statistical  split-conformal margins: marginal coverage >= their level on the calibration distribution
                 (`kcbf.bounds.conformal`; no confidence parameter, the whole error is estimated);
    estimated    a measured constant with a safety factor (`kcbf.bounds.flow_gain.estimate_flow_gain`): no
                 guarantee;
    none         no error radius at all (the non-robust QP, a nominal model taken as exact).

Requirements are ordered, a stronger kind meets every weaker requirement:

    certified  >  pac  >  statistical  >  estimated  >  none

pac is above statistical: both are probabilistic, but a pac bound computes every term of the error exactly
except the flow gains, whose violation probability is bounded with a stated confidence; the conformal margins
estimate the whole error and hold on average over calibration draws. ``filter.require: null`` requires
nothing (every kind, "none" included, meets it).
"""

from __future__ import annotations

KINDS = ("certified", "pac", "statistical", "estimated", "none")  # strongest first
BOUND_KINDS = ("certified", "pac", "estimated")  # what an `ErrorBound`'s gains can be
REQUIREMENTS = ("certified", "pac", "statistical", "estimated")  # what filter.require may name
_RANK = {k: len(KINDS) - i for i, k in enumerate(KINDS)}


def weakest(*kinds: str) -> str:
    """The weakest of `kinds` (the kind of a bound made of parts of these kinds)."""
    return min(kinds, key=_RANK.__getitem__)


def rank(kind: str) -> int:
    """The kind's place in the order (higher: stronger; `none` is 1)."""
    return _RANK[kind]


def strongest(*kinds: str) -> str:
    """The strongest of `kinds`."""
    return max(kinds, key=_RANK.__getitem__)


def satisfies(kind: str, required: str | None) -> bool:
    """Whether a certificate of `kind` meets the requirement `required` (None: no requirement)."""
    return required is None or _RANK[kind] >= _RANK[required]


def require_option(value) -> str | None:
    """`filter.require`: None or one of REQUIREMENTS (ValueError naming the key otherwise)."""
    if value is None or (isinstance(value, str) and value in REQUIREMENTS):
        return value
    raise ValueError(f"filter.require: must be null or one of {', '.join(REQUIREMENTS)}; got {value!r}")


def unmet_reason(kind: str, required: str | None, per_step: bool = False) -> str:
    """"" when `kind` meets `required`, else the fallback reason a filter reports: at every step (the
    filter's certificate never meets it), or with `per_step` at this step only (a bound whose kind depends
    on the state: pac inside its checked boxes, `ErrorBound.kinds_np`)."""
    if satisfies(kind, required):
        return ""
    if per_step:
        return (f"filter.require={required}: the certificate at this step is {kind!r} (the bound is pac only "
                f"inside its checked boxes), which does not meet it (order: {' > '.join(KINDS)}); the backup "
                f"is applied at this step")
    return (
        f"filter.require={required}: this filter's certificate is {kind!r}, which does not meet it "
        f"(order: {' > '.join(KINDS)}); the backup is applied at every step"
    )


def legacy_kind(gains_certified: bool) -> str:
    """The kind of a checkpoint's bound written before kinds were recorded."""
    return "certified" if gains_certified else "estimated"


def bound_kind(bound) -> str:
    """The kind of an `ErrorBound` (or of an object standing in for one: its `kind`, else from
    `gains_certified`)."""
    kind = getattr(bound, "kind", None)
    return kind if kind in KINDS else legacy_kind(bool(getattr(bound, "gains_certified", False)))


def requirement(kind: str, best: str, required: str | None) -> tuple[str, bool]:
    """What a filter does with `filter.require` when its certificate is `kind` at every state and `best` at
    some (a PAC-checked bound: pac inside its boxes) -> (the reason it falls back at every step, "" when
    some state meets `required`; whether the kind is decided per step, `best` stronger than `kind`)."""
    return unmet_reason(best, required), best != kind
