"""Interval arithmetic with first derivatives, evaluated through unmodified torch code (issue 15).

An `Interval` stands for every tensor whose entries lie in [lo, hi] (elementwise), together with an enclosure
[dlo, dhi] of its derivative with respect to c directions (shape (*shape, c), or none: a constant). A torch
function written for tensors (a system's `f`, `g`, `step`, a policy's `__call__` and `snap`) runs on
Intervals unchanged: Python operators are methods here, torch functions reach `Interval.__torch_function__`.
Every operation returns an enclosure: each value (and derivative) the exact operation takes on operands in
its inputs lies in the output. Rounding is not directed (float64, ~1e-16 relative per operation): the results
are enclosures of the real-number computation up to that.

Supported: + - * / (negation, reciprocal; torch.add with a number alpha), ** (a constant exponent), sin, cos,
exp, tanh, sqrt, abs, sign, clamp / clip, maximum, minimum, where, stack, cat, unbind, indexing (also
assignment), reshape, unsqueeze, expand, sum, einsum, matmul (@), comparisons, zeros_like and friends
(constants). Anything else raises `UnsupportedOperation` naming the operation.

Derivatives of the piecewise-smooth but continuous operations (abs, clamp, maximum, minimum at their kinks)
are the hull of the one-sided derivatives (Clarke's generalized derivative): the mean-value inequality holds
with it for Lipschitz maps. Discontinuous operations are tracked instead: `sign` of an interval holding 0,
and every comparison whose answer differs inside an interval (it selects a branch, e.g. through `where`).
Such an undetermined comparison is answered by `evaluate`, which runs the function once per combination of
answers (the same answer for every undetermined entry of one comparison, the comparisons being the same
sequence in every run) and keeps every run's output: for each point of the input, the run whose answers are
that point's own computed it on intervals holding its values, so the union of the runs encloses the image. A
union, not a hull: the hull of two branches (a speed snapped to 0 and one that was not) holds states
neither branch reaches, and a loop iterating it drifts. The rows with an undetermined comparison are flagged:
there the function may jump and derivatives say nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

__all__ = ["Interval", "UnsupportedOperation", "evaluate", "interval_matmul", "seed_box"]


class UnsupportedOperation(TypeError):
    """An operation the interval arithmetic does not enclose (the message names it)."""


def _t(x) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=torch.float64)


def _bshape(*xs) -> tuple[int, ...]:
    return tuple(torch.broadcast_shapes(*(tuple(x.shape) for x in xs)))


def _mul(alo, ahi, blo, bhi):
    """[alo, ahi] * [blo, bhi] (0 * inf = 0: the values are finite)."""
    if blo is bhi or alo is ahi:  # a point factor: two products
        p, q = alo * blo, ahi * bhi
        lo, hi = torch.minimum(p, q), torch.maximum(p, q)
    else:
        p, q, r, t = alo * blo, alo * bhi, ahi * blo, ahi * bhi
        lo = torch.minimum(torch.minimum(p, q), torch.minimum(r, t))
        hi = torch.maximum(torch.maximum(p, q), torch.maximum(r, t))
    if bool(torch.isnan(lo).any() | torch.isnan(hi).any()):
        ps = torch.stack(torch.broadcast_tensors(alo * blo, alo * bhi, ahi * blo, ahi * bhi))
        ps = torch.nan_to_num(ps, nan=0.0, posinf=math.inf, neginf=-math.inf)
        return ps.amin(0), ps.amax(0)
    return lo, hi


def _scale(lo, hi, s: float):
    return (lo * s, hi * s) if s >= 0 else (hi * s, lo * s)


class Interval:
    """Entries in [lo, hi], derivatives (w.r.t. c directions) in [dlo, dhi] (module docstring).

    Args:
        lo: the lower ends (float64 tensor).
        hi: the upper ends, the shape of lo, lo <= hi (None: a point, hi = lo).
        dlo: (*shape, c) the derivative enclosure's lower ends, or None (a constant).
        dhi: its upper ends (None: dlo).
        origin: (parent, "abs" | "neg" | "shift" | "scale", constant) or None: what the interval was computed
            from, so that a branch's contraction of it also contracts its parent.
    """

    __slots__ = ("lo", "hi", "dlo", "dhi", "origin")

    def __init__(self, lo: torch.Tensor | float, hi: torch.Tensor | float | None = None,
                 dlo: torch.Tensor | None = None, dhi: torch.Tensor | None = None,
                 origin: tuple | None = None):
        self.lo = _t(lo).to(torch.float64)
        self.hi = self.lo if hi is None else _t(hi).to(torch.float64)
        self.dlo, self.dhi = dlo, (dlo if dhi is None else dhi)
        self.origin = origin  # (parent, "abs" | "neg" | "shift" | "scale", constant): what a branch contracts

    # ---- what code written for tensors reads -------------------------------------------------------------
    @property
    def shape(self) -> torch.Size:
        return self.lo.shape

    @property
    def ndim(self) -> int:
        return self.lo.ndim

    def dim(self) -> int:
        return self.lo.ndim

    def size(self, d: int | None = None):
        return self.lo.shape if d is None else self.lo.shape[d]

    def __len__(self) -> int:
        return len(self.lo)

    dtype = torch.float64
    device = torch.device("cpu")

    def to(self, *args, **kwargs) -> Interval:
        return self

    def double(self) -> Interval:
        return self

    def clone(self) -> Interval:
        return Interval(self.lo.clone(), self.hi.clone(), *self._d(lambda d: d.clone()))

    def detach(self) -> Interval:
        return self

    def __bool__(self):
        raise UnsupportedOperation("interval arithmetic: Python control flow on a tensor value (bool(x)); "
                                   "write it with torch.where")

    def __repr__(self) -> str:
        return f"Interval(lo={self.lo}, hi={self.hi})"

    @property
    def mid(self) -> torch.Tensor:
        return (self.lo + self.hi) / 2

    @property
    def width(self) -> torch.Tensor:
        return self.hi - self.lo

    def _d(self, fn):
        return (None, None) if self.dlo is None else (fn(self.dlo), fn(self.dhi))

    @property
    def n_dirs(self) -> int | None:
        return None if self.dlo is None else self.dlo.shape[-1]

    def dfull(self, shape=None):
        """The derivative enclosure broadcast to (*shape, c) (zeros for a constant)."""
        shape = tuple(self.shape if shape is None else shape)
        if self.dlo is None:
            return None
        c = self.dlo.shape[-1]
        return self.dlo.expand(*shape, c), self.dhi.expand(*shape, c)

    # ---- arithmetic --------------------------------------------------------------------------------------
    def __add__(self, o):
        self = _sub(self)
        origin = (self, "shift", float(o)) if isinstance(o, int | float) else None
        o = lift(o)
        return Interval(self.lo + o.lo, self.hi + o.hi, *_dadd(self._d(_id), o._d(_id)), origin=origin)

    __radd__ = __add__

    def __neg__(self):
        self = _sub(self)
        return Interval(-self.hi, -self.lo, *((None, None) if self.dlo is None else (-self.dhi, -self.dlo)),
                        origin=(self, "neg", None))

    def __sub__(self, o):
        return self + (-lift(o))

    def __rsub__(self, o):
        return lift(o) + (-self)

    def __mul__(self, o):
        self = _sub(self)
        if isinstance(o, int | float):
            lo, hi = _scale(self.lo, self.hi, float(o))
            d = (None, None) if self.dlo is None else _scale(self.dlo, self.dhi, float(o))
            return Interval(lo, hi, *d, origin=(self, "scale", float(o)) if o != 0 else None)
        o = lift(o)
        lo, hi = _mul(self.lo, self.hi, o.lo, o.hi)
        d1 = None if self.dlo is None else _mul(self.dlo, self.dhi, o.lo[..., None], o.hi[..., None])
        d2 = None if o.dlo is None else _mul(self.lo[..., None], self.hi[..., None], o.dlo, o.dhi)
        return Interval(lo, hi, *_dadd(d1 or (None, None), d2 or (None, None)))

    __rmul__ = __mul__

    def reciprocal(self) -> Interval:
        self = _sub(self)
        pos, neg = self.lo > 0, self.hi < 0
        ok = pos | neg
        lo = torch.where(ok, 1 / self.hi, -math.inf)
        hi = torch.where(ok, 1 / self.lo, math.inf)
        out = Interval(lo, hi)
        if self.dlo is not None:  # d(1/x) = -dx / x^2 = -dx * (1/x)^2
            sq = out * out
            out.dlo, out.dhi = (-(Interval(self.dlo, self.dhi) * Interval(sq.lo[..., None], sq.hi[..., None]))
                                ).bounds()
        return out

    def __truediv__(self, o):
        if isinstance(o, int | float):
            return self * (1.0 / float(o))
        return self * lift(o).reciprocal()

    def __rtruediv__(self, o):
        return lift(o) * self.reciprocal()

    def __pow__(self, p):
        if isinstance(p, Interval | torch.Tensor):
            raise UnsupportedOperation("interval arithmetic: x ** y with a tensor exponent")
        self, p = _sub(self), float(p)
        if p == 0:
            return Interval(torch.ones_like(self.lo))
        if p == 1:
            return self
        if p < 0:
            return (self ** (-p)).reciprocal()
        if p.is_integer():
            a, b = self.lo**p, self.hi**p
            if int(p) % 2 == 0:
                lo = torch.where((self.lo <= 0) & (self.hi >= 0), 0.0, torch.minimum(a, b))
                hi = torch.maximum(a, b)
            else:
                lo, hi = a, b
        else:
            if bool((self.lo < 0).any()):
                raise UnsupportedOperation("interval arithmetic: x ** p (p not an integer) reaching below 0")
            lo, hi = self.lo**p, self.hi**p
        out = Interval(lo, hi)
        if self.dlo is not None:
            out.dlo, out.dhi = self._chain(self.value() ** (p - 1) * p)
        return out

    def _chain(self, deriv: Interval):
        """The derivative enclosure of f(self) given f'(self) enclosed by `deriv`: f' * dself."""
        dl, dh = _mul(self.dlo, self.dhi, deriv.lo[..., None], deriv.hi[..., None])
        return dl, dh

    def value(self) -> Interval:
        """The value enclosure alone (no derivatives)."""
        return Interval(self.lo, self.hi)

    def bounds(self):
        return self.lo, self.hi

    # ---- comparisons: answered by `evaluate` where undetermined -------------------------------------------
    def _compare(self, o, strict: bool, flip: bool, jump: bool = True) -> torch.Tensor:
        a, b = (lift(o), _sub(self)) if flip else (_sub(self), lift(o))  # a < b (or a <= b)
        if strict:
            yes, no = a.hi < b.lo, a.lo >= b.hi
        else:
            yes, no = a.hi <= b.lo, a.lo > b.hi

        def contract(run: _Branching, ans: torch.Tensor) -> None:
            # True: a <= b.hi and b >= a.lo; False: a >= b.lo and b <= a.hi
            run.contract(a, torch.where(ans, a.lo, torch.maximum(a.lo, b.lo)),
                         torch.where(ans, torch.minimum(a.hi, b.hi), a.hi))
            run.contract(b, torch.where(ans, torch.maximum(b.lo, a.lo), b.lo),
                         torch.where(ans, b.hi, torch.minimum(b.hi, a.hi)))

        return _answer(yes, no, contract, jump)

    def __lt__(self, o):
        return self._compare(o, True, False)

    def __le__(self, o):
        return self._compare(o, False, False)

    def __gt__(self, o):
        return self._compare(o, True, True)

    def __ge__(self, o):
        return self._compare(o, False, True)

    def __eq__(self, o):  # noqa: D105
        o = lift(o)
        yes = (self.lo == self.hi) & (o.lo == o.hi) & (self.lo == o.lo)
        no = (self.hi < o.lo) | (o.hi < self.lo)
        return _answer(yes, no)

    def __ne__(self, o):  # noqa: D105
        return ~self.__eq__(o)

    __hash__ = None

    # ---- elementwise functions ---------------------------------------------------------------------------
    def abs(self) -> Interval:
        self = _sub(self)
        pos, neg = self.lo >= 0, self.hi <= 0
        lo = torch.where(pos, self.lo, torch.where(neg, -self.hi, torch.zeros_like(self.lo)))
        hi = torch.maximum(self.hi.abs(), self.lo.abs())
        out = Interval(lo, hi, origin=(self, "abs", None))
        if self.dlo is not None:
            s = Interval(torch.where(pos, 1.0, -1.0), torch.where(neg, -1.0, 1.0))  # [-1, 1] at the kink
            out.dlo, out.dhi = self._chain(s)
        return out

    def sign(self) -> Interval:
        """Discontinuous at 0: answered like the comparisons x > 0 and x < 0 (`evaluate`)."""
        self = _sub(self)
        pos, neg = self > 0, self < 0
        val = torch.where(pos, 1.0, torch.where(neg, -1.0, 0.0)).to(torch.float64)
        out = Interval(val)
        if self.dlo is not None:
            out.dlo = out.dhi = torch.zeros_like(self.dlo)
        return out

    def sin(self) -> Interval:
        return self._trig(0.0)

    def cos(self) -> Interval:
        return self._trig(math.pi / 2)

    def _trig(self, shift: float) -> Interval:
        """sin(x + shift): the endpoints, and +-1 where a peak lies inside."""
        self = _sub(self)
        a, b = self.lo + shift, self.hi + shift
        fa, fb = torch.sin(a), torch.sin(b)
        two = 2 * math.pi
        wide = (b - a) >= two
        top = torch.ceil((a - math.pi / 2) / two) * two + math.pi / 2  # first peak >= a
        bot = torch.ceil((a + math.pi / 2) / two) * two - math.pi / 2  # first trough >= a
        hi = torch.where(wide | (top <= b), 1.0, torch.maximum(fa, fb))
        lo = torch.where(wide | (bot <= b), -1.0, torch.minimum(fa, fb))
        out = Interval(lo, hi)
        if self.dlo is not None:  # d sin(x + s) = cos(x + s) dx = sin(x + s + pi/2) dx
            out.dlo, out.dhi = self._chain(self.value()._trig(shift + math.pi / 2))
        return out

    def _monotone(self, fn, dfn) -> Interval:
        self = _sub(self)
        out = Interval(fn(self.lo), fn(self.hi))
        if self.dlo is not None:
            out.dlo, out.dhi = self._chain(dfn(self, out))
        return out

    def exp(self) -> Interval:
        return self._monotone(torch.exp, lambda x, y: y)

    def tanh(self) -> Interval:
        return self._monotone(torch.tanh, lambda x, y: 1 - y**2)

    def sqrt(self) -> Interval:
        if bool((self.lo < 0).any()):
            raise UnsupportedOperation("interval arithmetic: sqrt of an interval reaching below 0")
        return self._monotone(torch.sqrt, lambda x, y: (y * 2).reciprocal())

    def clamp(self, min=None, max=None) -> Interval:  # noqa: A002 - torch's names
        out = _sub(self)
        if min is not None:
            out = maximum(out, lift(min))
        if max is not None:
            out = minimum(out, lift(max))
        return out

    clip = clamp

    def clamp_min(self, m) -> Interval:
        return self.clamp(min=m)

    def clamp_max(self, m) -> Interval:
        return self.clamp(max=m)

    # ---- shapes ------------------------------------------------------------------------------------------
    def __getitem__(self, idx) -> Interval:
        self = _sub(self)
        idx = _index(idx)
        didx = _dindex(idx)
        return Interval(self.lo[idx], self.hi[idx], *self._d(lambda d: d[didx]))

    def __setitem__(self, idx, value) -> None:
        idx = _index(idx)
        v = lift(value)
        lo, hi = self.lo.clone(), self.hi.clone()
        lo[idx], hi[idx] = v.lo, v.hi
        if self.dlo is not None or v.dlo is not None:
            c = self.n_dirs or v.n_dirs
            dl, dh = (self.dfull() if self.dlo is not None else
                      (torch.zeros(*self.shape, c, dtype=torch.float64),) * 2)
            dl, dh = dl.clone(), dh.clone()
            sub = lo[idx].shape
            vl, vh = v.dfull(sub) if v.dlo is not None else (torch.zeros(*sub, c, dtype=torch.float64),) * 2
            didx = _dindex(idx)
            dl[didx], dh[didx] = vl, vh
            self.dlo, self.dhi = dl, dh
        self.lo, self.hi = lo, hi

    def reshape(self, *shape) -> Interval:
        shape = tuple(shape[0]) if len(shape) == 1 and not isinstance(shape[0], int) else shape
        lo = self.lo.reshape(*shape)
        return Interval(lo, self.hi.reshape(*shape), *self._d(lambda d: d.reshape(*lo.shape, d.shape[-1])))

    view = reshape

    def unsqueeze(self, dim: int) -> Interval:
        dd = dim if dim >= 0 else dim - 1
        return Interval(self.lo.unsqueeze(dim), self.hi.unsqueeze(dim), *self._d(lambda d: d.unsqueeze(dd)))

    def expand(self, *shape) -> Interval:
        shape = tuple(shape[0]) if len(shape) == 1 and not isinstance(shape[0], int) else shape
        lo = self.lo.expand(*shape)
        return Interval(lo, self.hi.expand(*shape), *self._d(lambda d: d.expand(*lo.shape, d.shape[-1])))

    def unbind(self, dim: int = 0) -> tuple[Interval, ...]:
        n = self.shape[dim]
        return tuple(self.select(dim, i) for i in range(n))

    def select(self, dim: int, i: int) -> Interval:
        dd = dim if dim >= 0 else dim - 1
        return Interval(self.lo.select(dim, i), self.hi.select(dim, i), *self._d(lambda d: d.select(dd, i)))

    def sum(self, dim=None, keepdim: bool = False) -> Interval:
        if dim is None:
            return self.reshape(-1).sum(0)
        dd = dim if dim >= 0 else dim - 1
        return Interval(self.lo.sum(dim, keepdim), self.hi.sum(dim, keepdim),
                        *self._d(lambda d: d.sum(dd, keepdim)))

    @property
    def T(self) -> Interval:  # noqa: N802 - torch's name
        if self.ndim != 2:
            raise UnsupportedOperation("interval arithmetic: .T of a tensor that is not 2-D")
        return Interval(self.lo.T, self.hi.T, *self._d(lambda d: d.transpose(0, 1)))

    def __matmul__(self, o):
        return _matmul(self, o)

    def __rmatmul__(self, o):
        return _matmul(o, self)

    # ---- constants shaped like an interval ---------------------------------------------------------------
    def new_zeros(self, *shape, **kw) -> torch.Tensor:
        return torch.zeros(*shape, dtype=torch.float64)

    def new_ones(self, *shape, **kw) -> torch.Tensor:
        return torch.ones(*shape, dtype=torch.float64)

    def new_full(self, shape, value, **kw) -> torch.Tensor:
        return torch.full(tuple(shape), float(value), dtype=torch.float64)

    def new_tensor(self, data, **kw) -> torch.Tensor:
        return torch.as_tensor(data, dtype=torch.float64)

    # ---- torch functions ---------------------------------------------------------------------------------
    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", str(func))
        impl = _TORCH.get(name)
        if impl is None:
            raise UnsupportedOperation(f"interval arithmetic: torch.{name} is not supported (kcbf.bounds."
                                       f"intervals: {', '.join(sorted(_TORCH))})")
        return impl(*args, **kwargs)


def seed_box(lo: torch.Tensor, hi: torch.Tensor, coords: Sequence[int] | None = None) -> Interval:
    """Boxes [lo, hi] as Intervals carrying the derivative of the identity, the start of a Jacobian enclosure.

    Args:
        lo: (B, n) float64 lower corners.
        hi: (B, n) upper corners (hi >= lo).
        coords: the c coordinates the derivative is taken along, or None: all n (c = n).

    Returns:
        (B, n) Interval with the point derivative dlo = dhi = (B, n, c), 1 at [:, coords[col], col] and 0
        elsewhere (with coords None the identity, one expanded (n, n) eye, read-only): a function run on it
        through `evaluate` encloses its Jacobian over the boxes in those coordinates.
    """
    B, n = lo.shape
    if coords is None:
        eye = torch.eye(n, dtype=torch.float64).expand(B, n, n)
        return Interval(lo, hi, eye, eye)
    d = torch.zeros(B, n, len(coords), dtype=torch.float64)
    for col, j in enumerate(coords):
        d[:, j, col] = 1.0
    return Interval(lo, hi, d, d.clone())


def interval_matmul(alo: torch.Tensor, ahi: torch.Tensor, blo: torch.Tensor,
                    bhi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval matrix product [alo, ahi] @ [blo, bhi] in midpoint-radius form: (R, n, n) x (R, n, c) ->
    lo, hi (R, n, c), enclosing every product of matrices from the two boxes (centre ac bc, radius |ac| br +
    ar (|bc| + br)). The interval certifiers' D <- J D (`kcbf.bounds.smooth`, `kcbf.bounds.along_anchor`)."""
    ac, ar = (alo + ahi) / 2, (ahi - alo) / 2
    bc, br = (blo + bhi) / 2, (bhi - blo) / 2
    cen = ac @ bc
    rad = ac.abs() @ br + ar @ (bc.abs() + br)
    return cen - rad, cen + rad


def _id(d):
    return d


def _dadd(a, b):
    """Sum of two derivative enclosures, either possibly (None, None)."""
    if a[0] is None:
        return b
    if b[0] is None:
        return a
    return a[0] + b[0], a[1] + b[1]


def lift(x) -> Interval:
    """A tensor or number as a constant (degenerate) Interval; an Interval as it is."""
    if isinstance(x, Interval):
        return _sub(x)
    if isinstance(x, torch.Tensor) and x.dtype == torch.bool:
        raise UnsupportedOperation("interval arithmetic: arithmetic on a boolean tensor")
    return Interval(_t(x).to(torch.float64))


def _index(idx):
    if isinstance(idx, Interval) or (isinstance(idx, tuple) and any(isinstance(i, Interval) for i in idx)):
        raise UnsupportedOperation("interval arithmetic: indexing with an interval")
    return idx


def _dindex(idx):
    """The index of the derivative (*shape, c): the same leading indices, the directions kept."""
    if isinstance(idx, tuple) and any(i is Ellipsis for i in idx):
        return idx + (slice(None),)
    return idx


def maximum(a, b) -> Interval:
    """max(a, b). Where the kink lies inside the intervals, the derivative is the hull of both (Clarke); or,
    inside `evaluate(split_kinks=True)`, a branch (a >= b or not) that does not jump, each branch keeping
    its own derivative."""
    a, b = lift(a), lift(b)
    if _ACTIVE and _ACTIVE[-1].split_kinks:
        return where(a._compare(b, False, True, jump=False), a, b)  # b <= a
    out = Interval(torch.maximum(a.lo, b.lo), torch.maximum(a.hi, b.hi))
    return _select_derivative(out, a, b, a.lo >= b.hi, b.lo >= a.hi)


def minimum(a, b) -> Interval:
    """min(a, b), as `maximum`."""
    a, b = lift(a), lift(b)
    if _ACTIVE and _ACTIVE[-1].split_kinks:
        return where(a._compare(b, False, False, jump=False), a, b)  # a <= b
    out = Interval(torch.minimum(a.lo, b.lo), torch.minimum(a.hi, b.hi))
    return _select_derivative(out, a, b, a.hi <= b.lo, b.hi <= a.lo)


def _select_derivative(out: Interval, a: Interval, b: Interval, only_a, only_b) -> Interval:
    """Derivative of max/min: a's where a is the answer throughout, b's likewise, else the hull (Clarke)."""
    if a.dlo is None and b.dlo is None:
        return out
    shape, c = out.shape, a.n_dirs or b.n_dirs
    z = torch.zeros(*shape, c, dtype=torch.float64)
    al, ah = a.dfull(shape) if a.dlo is not None else (z, z)
    bl, bh = b.dfull(shape) if b.dlo is not None else (z, z)
    oa, ob = only_a.expand(shape)[..., None], only_b.expand(shape)[..., None]
    out.dlo = torch.where(oa, al, torch.where(ob, bl, torch.minimum(al, bl)))
    out.dhi = torch.where(oa, ah, torch.where(ob, bh, torch.maximum(ah, bh)))
    return out


def where(cond, a, b) -> Interval:
    """Elementwise choice by a (determined or answered) boolean tensor."""
    if isinstance(cond, Interval):
        raise UnsupportedOperation("interval arithmetic: torch.where with an interval condition")
    a, b = lift(a), lift(b)
    shape = _bshape(cond, a.lo, b.lo)
    cond = cond.expand(shape)
    out = Interval(torch.where(cond, a.lo, b.lo), torch.where(cond, a.hi, b.hi))
    if a.dlo is not None or b.dlo is not None:
        c = a.n_dirs or b.n_dirs
        z = torch.zeros(*shape, c, dtype=torch.float64)
        al, ah = a.dfull(shape) if a.dlo is not None else (z, z)
        bl, bh = b.dfull(shape) if b.dlo is not None else (z, z)
        out.dlo, out.dhi = torch.where(cond[..., None], al, bl), torch.where(cond[..., None], ah, bh)
    return out


def _join(parts, dim: int, fn) -> Interval:
    parts = [lift(p) for p in parts]
    lo, hi = fn([p.lo for p in parts], dim), fn([p.hi for p in parts], dim)
    if all(p.dlo is None for p in parts):
        return Interval(lo, hi)
    c = next(p.n_dirs for p in parts if p.dlo is not None)
    dd = dim if dim >= 0 else dim - 1
    ds = [p.dfull() if p.dlo is not None else (torch.zeros(*p.shape, c, dtype=torch.float64),) * 2
          for p in parts]
    return Interval(lo, hi, fn([d[0] for d in ds], dd), fn([d[1] for d in ds], dd))


def stack(tensors, dim: int = 0) -> Interval:
    return _join(tensors, dim, torch.stack)


def cat(tensors, dim: int = 0) -> Interval:
    return _join(tensors, dim, torch.cat)


def einsum(eq: str, *ops) -> Interval:
    """Midpoint-radius: for A = Ac +- Ar, B = Bc +- Br, A B lies in Ac Bc +- (|Ac| Br + Ar |Bc| + Ar Br);
    the product rule for derivatives (a new index for the directions)."""
    if len(ops) == 1 and isinstance(ops[0], list | tuple):
        ops = tuple(ops[0])
    if len(ops) != 2 or "..." in eq or "->" not in eq:
        raise UnsupportedOperation("interval arithmetic: einsum of other than two operands with an explicit "
                                   "output and no '...'")
    a, b = (lift(o) for o in ops)
    (sa, sb), so = eq.split("->")[0].split(","), eq.split("->")[1]
    out = _einsum_value(eq, a.lo, a.hi, b.lo, b.hi)
    z = next(ch for ch in "ZYXWVUTSRQ" if ch not in eq)
    parts = []
    if a.dlo is not None:
        parts.append(_einsum_value(f"{sa}{z},{sb}->{so}{z}", a.dlo, a.dhi, b.lo, b.hi))
    if b.dlo is not None:
        parts.append(_einsum_value(f"{sa},{sb}{z}->{so}{z}", a.lo, a.hi, b.dlo, b.dhi))
    d = (None, None)
    for p in parts:
        d = _dadd(d, p)
    return Interval(*out, *d)


def _einsum_value(eq, alo, ahi, blo, bhi):
    ac, ar = (alo + ahi) / 2, (ahi - alo) / 2
    bc, br = (blo + bhi) / 2, (bhi - blo) / 2
    c = torch.einsum(eq, ac, bc)
    r = torch.einsum(eq, ac.abs(), br) + torch.einsum(eq, ar, bc.abs()) + torch.einsum(eq, ar, br)
    return c - r, c + r


def _matmul(a, b) -> Interval:
    a, b = lift(a), lift(b)
    if a.ndim == 2 and b.ndim == 2:
        return einsum("ij,jk->ik", a, b)
    if a.ndim == 2 and b.ndim == 1:
        return einsum("ij,j->i", a, b)
    if a.ndim == 1 and b.ndim == 2:
        return einsum("j,jk->k", a, b)
    raise UnsupportedOperation("interval arithmetic: matmul of other than 1-D / 2-D operands")


def _binary(op):
    def fn(a, b, *args, **kwargs):
        if args or kwargs:
            raise UnsupportedOperation(f"interval arithmetic: {op} with extra arguments")
        return getattr(lift(a), op)(b)

    return fn


def _method(name):
    def fn(x, *args, **kwargs):
        return getattr(lift(x), name)(*args, **kwargs)

    return fn


def _const(fn):
    def make(x, *args, **kwargs):
        kwargs.pop("dtype", None)
        kwargs.pop("device", None)
        ref = x.lo if isinstance(x, Interval) else x
        return fn(ref, *args, dtype=torch.float64, **kwargs)

    return make


def _add(a, b, *args, alpha=1, **kwargs):
    """torch.add(a, b, alpha=s) = a + b * s, s a number (`Quadrotor.step`'s RK4 stages use it)."""
    if args or kwargs or isinstance(alpha, bool) or not isinstance(alpha, int | float):
        raise UnsupportedOperation("interval arithmetic: add with extra arguments or a non-number alpha")
    return lift(a) + (b if alpha == 1 else lift(b) * alpha)


def _tensor_to(x, *args, **kwargs):
    return x.to(torch.float64) if isinstance(x, torch.Tensor) else x


_TORCH: dict[str, Callable] = {
    "add": _add, "__add__": _binary("__add__"), "__radd__": _binary("__radd__"),
    "sub": _binary("__sub__"), "__sub__": _binary("__sub__"), "__rsub__": _binary("__rsub__"),
    "mul": _binary("__mul__"), "__mul__": _binary("__mul__"), "__rmul__": _binary("__rmul__"),
    "div": _binary("__truediv__"), "true_divide": _binary("__truediv__"),
    "__truediv__": _binary("__truediv__"), "__rtruediv__": _binary("__rtruediv__"),
    "__rdiv__": _binary("__rtruediv__"),
    "matmul": lambda a, b: _matmul(a, b), "__matmul__": lambda a, b: _matmul(a, b),
    "__rmatmul__": lambda a, b: _matmul(b, a),
    **{key: _binary(f"__{op}__") for op in ("lt", "le", "gt", "ge", "eq", "ne") for key in (op, f"__{op}__")},
    "neg": _method("__neg__"), "negative": _method("__neg__"), "__neg__": _method("__neg__"),
    "pow": _binary("__pow__"), "__pow__": _binary("__pow__"),
    "reciprocal": _method("reciprocal"),
    "sin": _method("sin"), "cos": _method("cos"), "exp": _method("exp"), "tanh": _method("tanh"),
    "sqrt": _method("sqrt"), "abs": _method("abs"), "absolute": _method("abs"), "sign": _method("sign"),
    "clamp": _method("clamp"), "clip": _method("clamp"),
    "clamp_min": _method("clamp_min"), "clamp_max": _method("clamp_max"),
    "maximum": maximum, "minimum": minimum, "where": where,
    "stack": stack, "cat": cat, "concat": cat, "concatenate": cat, "einsum": einsum,
    "unbind": _method("unbind"), "select": _method("select"), "reshape": _method("reshape"),
    "unsqueeze": _method("unsqueeze"), "sum": _method("sum"),
    "__getitem__": lambda x, i: lift(x)[i],
    "zeros_like": _const(torch.zeros_like), "ones_like": _const(torch.ones_like),
    "full_like": _const(torch.full_like), "empty_like": _const(torch.zeros_like),
    "to": _tensor_to, "type_as": _tensor_to,
}


# ---- undetermined comparisons: answered by `evaluate` ------------------------------------------------------
class _Branching:
    """The state of one run of `evaluate`: the answers chosen for undetermined comparisons (by the order in
    which the comparisons are made), which comparisons were undetermined, the rows that may jump, and what
    the answers imply: the compared intervals contracted (and their origins: x for |x|, -x, x + s, s x), which
    later uses of the same objects in this run see (`_sub`), and the rows where a branch is impossible."""

    def __init__(self, answers: dict[int, bool], rows: int, split_kinks: bool = False):
        self.answers, self.rows, self.split_kinks = answers, rows, split_kinks
        self.calls = 0
        self.undetermined: list[int] = []
        self.jumps = torch.zeros(rows, dtype=torch.bool)  # an undetermined comparison that may jump
        self.forked = torch.zeros(rows, dtype=torch.bool)  # any undetermined comparison (also a kink)
        self.empty = torch.zeros(rows, dtype=torch.bool)
        self.unknown_rows: dict[int, torch.Tensor] = {}  # comparison -> the rows it was undetermined on
        self.table: dict[int, tuple[Interval, torch.Tensor, torch.Tensor]] = {}

    def _rows(self, mask: torch.Tensor) -> torch.Tensor:
        if mask.ndim >= 1 and mask.shape[0] == self.rows:
            return mask.reshape(self.rows, -1).any(dim=1)
        return torch.full((self.rows,), bool(mask.any()))

    def flag(self, mask: torch.Tensor, jump: bool = True) -> None:
        rows = self._rows(mask)
        self.forked |= rows
        if jump:
            self.jumps |= rows

    def contract(self, x: Interval, lo: torch.Tensor, hi: torch.Tensor) -> None:
        """x lies in [lo, hi] on this run's points; so do its origins, by the inverse of each step."""
        for _ in range(16):
            base = self.table.get(id(x))
            if base is not None and base[0] is x:
                lo, hi = torch.maximum(lo, base[1]), torch.minimum(hi, base[2])
            lo, hi = torch.maximum(lo, x.lo), torch.minimum(hi, x.hi)
            bad = lo > hi
            if bool(bad.any()):
                self.empty |= self._rows(bad)
                lo, hi = torch.where(bad, x.lo, lo), torch.where(bad, x.hi, hi)
            self.table[id(x)] = (x, lo, hi)
            if x.origin is None:
                return
            parent, kind, s = x.origin
            if kind == "neg":
                lo, hi = -hi, -lo
            elif kind == "shift":
                lo, hi = lo - s, hi - s
            elif kind == "scale":
                lo, hi = (lo / s, hi / s) if s > 0 else (hi / s, lo / s)
            else:  # abs: parent in [-hi, -lo] u [lo, hi] (lo clipped at 0), within its own interval
                lo0 = lo.clamp(min=0)
                pos, neg = parent.lo >= 0, parent.hi <= 0
                lo = torch.where(pos, lo0, -hi)
                hi = torch.where(neg, -lo0, hi)
            x = parent


_ACTIVE: list[_Branching] = []


def _sub(x: Interval) -> Interval:
    """x as the running branch has contracted it (the same object only)."""
    if not _ACTIVE:
        return x
    got = _ACTIVE[-1].table.get(id(x))
    if got is None or got[0] is not x:
        return x
    return Interval(got[1], got[2], x.dlo, x.dhi, origin=x.origin)


def _answer(yes: torch.Tensor, no: torch.Tensor, contract=None, jump: bool = True) -> torch.Tensor:
    """The comparison's answer where it is determined; where not, the answer the running `evaluate` chose
    (`jump`: the branches may differ there; False for a kink of a continuous function, max / min)."""
    unknown = ~(yes | no)
    if _ACTIVE:
        _ACTIVE[-1].calls += 1
    if not bool(unknown.any()):
        return yes
    if not _ACTIVE:
        raise UnsupportedOperation("interval arithmetic: a comparison undetermined on the intervals, outside "
                                   "kcbf.bounds.intervals.evaluate")
    run = _ACTIVE[-1]
    i = run.calls - 1
    run.undetermined.append(i)
    run.unknown_rows[i] = run._rows(unknown)
    run.flag(unknown, jump)
    ans = torch.where(unknown, run.answers.get(i, True), yes)
    if contract is not None:
        contract(run, ans)
    return ans


def evaluate(fn: Callable[[Interval], Interval], x: Interval, max_branches: int = 8, split_kinks: bool = False
             ) -> tuple[Interval, torch.Tensor, torch.Tensor]:
    """fn(x) over every point of x, rows (dim 0) independent, one output row per combination of answers to
    the comparisons undetermined on an input row (module docstring): their union encloses fn(x_row).

    Args:
        fn: a torch function of (B, ...) rows, e.g. one step of a closed loop.
        x: the (B, ...) input Interval.
        max_branches: at most this many undetermined comparisons in one call (2^max_branches runs).
        split_kinks: treat a kink of maximum / minimum (clamp) inside the intervals as two branches, each
            with its own derivative, instead of one derivative hull (tighter, more rows).

    Returns:
        (the (R, ...) output Interval, R >= B; owner (R,): the input row each output row encloses a part of;
        jumps (R,) bool: rows where fn may be discontinuous (some comparison undetermined)).

    Raises:
        UnsupportedOperation: an operation not enclosed, or more undetermined comparisons than allowed.
    """
    out, run = _run(fn, x, {}, split_kinks)
    B = x.shape[0]
    if not run.undetermined:
        return out, torch.arange(B), run.jumps
    rows = torch.nonzero(run.forked).flatten()
    keep = torch.nonzero(~run.forked).flatten()
    sub = x[rows]
    leaves: list[Interval] = []

    def explore(answers: dict[int, bool]) -> None:
        o, r = _run(fn, sub, answers, split_kinks)
        todo = [i for i in r.undetermined if i not in answers]
        if not todo:
            # a row drops out where the answers are impossible for it, and where an answer False was given to
            # a comparison determined on it: it computed the same as under True, which another leaf has
            keep = ~r.empty
            for i, answer in answers.items():
                if not answer:
                    keep &= r.unknown_rows.get(i, torch.zeros_like(keep))
            leaves.append((o, keep, r.jumps))
            return
        if len(answers) >= max_branches:
            raise UnsupportedOperation(f"interval arithmetic: more than {max_branches} undetermined "
                                       f"comparisons in one call of {getattr(fn, '__name__', fn)}")
        explore({**answers, todo[0]: True})
        explore({**answers, todo[0]: False})

    explore({})
    parts, owners, jumps = [out[keep]], [keep], [torch.zeros(keep.numel(), dtype=torch.bool)]
    for o, possible, jumped in leaves:
        parts.append(o[possible])
        owners.append(rows[possible])
        jumps.append(jumped[possible])
    return cat(parts, 0), torch.cat(owners), torch.cat(jumps)


def _run(fn, x: Interval, answers: dict[int, bool], split_kinks: bool = False):
    run = _Branching(answers, x.shape[0], split_kinks)
    _ACTIVE.append(run)
    try:
        out = fn(x)
    finally:
        _ACTIVE.pop()
    return lift(out), run


def _hull(a: Interval, b: Interval) -> Interval:
    out = Interval(torch.minimum(a.lo, b.lo), torch.maximum(a.hi, b.hi))
    if a.dlo is not None or b.dlo is not None:
        c = a.n_dirs or b.n_dirs
        z = torch.zeros(*a.shape, c, dtype=torch.float64)
        al, ah = a.dfull() if a.dlo is not None else (z, z)
        bl, bh = b.dfull() if b.dlo is not None else (z, z)
        out.dlo, out.dhi = torch.minimum(al, bl), torch.maximum(ah, bh)
    return out
